"""`bench` runs end to end: every loop of a small fleet against its two floors, and the JSON."""

import json
import subprocess
import sys


def test_bench_measures_each_loop_against_its_floor(tmp_path):
    out = tmp_path / 'bench.json'
    result = subprocess.run(
        [sys.executable, '-m', 'tiny_decoupling.bench.lockstep', '--steps', '500', '--repeat', '1',
         '--carts', '1', '2', '--no-paper', '--out', str(out)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path)  # as installed, not the tree
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.splitlines()[0].split()[:3] == ['carts', 'nodes', 'in']
    report = json.loads(out.read_text())
    rows = {(row['carts'], row['composition']): row for row in report['rows']}
    assert sorted(rows) == [(1, 'composed'), (1, 'processes'), (2, 'composed'),
                            (2, 'processes')]
    for row in rows.values():
        assert row['floor_us_per_step'] > 0 and row['bytes_floor_us_per_step'] > 0
        assert row['us_per_step'] > 0
        assert row['vs_floor'] == row['us_per_step'] / row['floor_us_per_step']
        assert row['vs_bytes_floor'] == row['us_per_step'] / row['bytes_floor_us_per_step']
    assert rows[(1, 'processes')]['per_cart_vs_single'] == 1.0
    # Each floor was run for each fleet, each composition, as its own nodes.
    for carts in (1, 2):
        for composition in ('processes', 'composed'):
            for kind in ('floor', 'bytes floor', 'package'):
                assert len(report['runs']['loops'][f'{carts} {composition} {kind}']) == 1
    # The lean loop (the bytes floor's nodes reading, computing and writing), one cart only.
    for composition in ('processes', 'composed'):
        lean = rows[(1, composition)]
        assert lean['lean_vs_bytes_floor'] == (lean['lean_us_per_step']
                                               / lean['bytes_floor_us_per_step'])
        assert 'lean_us_per_step' not in rows[(2, composition)]
    assert 'lean loop, 1 cart, composed:' in result.stdout
    assert len(report['runs']['math core']) == 1
