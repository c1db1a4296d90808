"""`bench` runs end to end: every loop of a small fleet against its two floors, and the JSON."""

import json
import os
import shutil
import subprocess
import sys

import pytest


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


REALTIME_KEYS = ('p50_us', 'p99_us', 'p999_us', 'max_us')


def test_bench_realtime_measures_the_loop_against_both_floors_idle_and_loaded(tmp_path):
    out, figure = tmp_path / 'realtime.json', tmp_path / 'realtime.png'
    result = subprocess.run(
        [sys.executable, '-m', 'tiny_decoupling.bench.lockstep', '--realtime', '--duration',
         '1', '--slice', '0.5', '--warmup', '0.3', '--repeat', '1', '--out', str(out),
         '--figure', str(figure)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(out.read_text())
    measured = ['rclpy_timer', 'package'] + ['cyclictest'] * bool(shutil.which('cyclictest'))
    for load in ('realtime', 'realtime_loaded'):
        for which in measured:
            row = report[load][which]
            assert 0 < row['p50_us'] <= row['p99_us'] <= row['p999_us'] <= row['max_us']
            assert len(report['runs'][load][which]) == 1
        ratios = report[load]['ratios']
        assert ratios['package_vs_rclpy_timer_p99'] == pytest.approx(
            report[load]['package']['p99_us'] / report[load]['rclpy_timer']['p99_us'])
    # Two slices of half a second of 1 ms periods, each counted once, on time or missed; the
    # pauses between the slices, and the settling after them, not at all.
    assert report['slice_s'] == 0.5
    for which in ('rclpy_timer', 'package'):
        run = report['runs']['realtime'][which][0]
        assert 800 <= run['periods'] + run['missed_periods'] <= 1200
    assert sum(run['histogram'].values()) == run['periods']
    assert report['delay_margin_ms'] == pytest.approx(14.6, abs=0.05)
    # The timers ran on every CPU but the load's (the last), the load on the other core.
    cpus = sorted(os.sched_getaffinity(0))
    assert report['cpus'] == (cpus[:-1] or cpus)
    if 'cyclictest' in measured:  # the witness ran alongside each slice of the other two
        for load in ('realtime', 'realtime_loaded'):
            for which in ('rclpy_timer', 'package'):
                row = report[load][which]
                assert row['slices'] == 2 and 0 <= row['host_stalled_slices'] <= 2
                assert row['host_max_us'] > 0
                if row['host_stalled_slices'] < 2:
                    assert 0 < row['max_us_host_clear'] <= row['max_us']
        assert 'the machine itself (cyclictest alongside) later than the margin in' \
            in result.stdout
    assert figure.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    if 'cyclictest' not in measured:
        assert 'cyclictest   not installed (make rt-tests)' in result.stdout


# cyclictest -q -h 4: latencies of 0-3 µs in the histogram, the rest only counted.
CYCLICTEST_OUTPUT = """# /dev/cpu_dma_latency set to 0us
000000 000000
000001 000002
000002 000005
000003 000001
# Total: 000000008
# Min Latencies: 00001
# Avg Latencies: 00002
# Max Latencies: 00950
# Histogram Overflows: 00002
# Histogram Overflow at cycle number:
# Thread 0: 00003 00007
"""


def test_cyclictest_histograms_are_read_with_the_periods_beyond_their_range():
    from tiny_decoupling.bench.realtime import parse_cyclictest
    run = parse_cyclictest(CYCLICTEST_OUTPUT)
    assert run['periods'] == 10 and run['max_us'] == 950.0
    # 2 µs is the 5th of 10, and the two beyond the histogram are at its maximum.
    assert run['p50_us'] == pytest.approx(2.5, rel=0.03)
    assert run['p99_us'] == pytest.approx(950.0, rel=0.03)
    with pytest.raises(RuntimeError, match='no maximum'):
        parse_cyclictest('000001 000002\n')


# cyclictest -t 2 -a 0,1 -q -h 3: the witness, a thread on each CPU, a column each.
WITNESS_OUTPUT = """000000 000000\t000000
000001 000004\t000001
000002 000000\t000003
# Total: 000000005 000000004
# Min Latencies: 00001 00001
# Avg Latencies: 00001 00120
# Max Latencies: 00002 00480
# Histogram Overflows: 00000 00001
# Histogram Overflow at cycle number:
# Thread 0:
# Thread 1: 00004
"""


def test_the_witness_has_a_thread_on_every_cpu_and_its_worst_is_any_thread_s():
    from tiny_decoupling.bench import realtime
    options = realtime.parser().parse_args(['--priority', '50'])
    command = realtime.cyclictest_command(options, 2.0, every_cpu=True)
    if command is None:
        pytest.skip('cyclictest is not installed')
    cpus = sorted(os.sched_getaffinity(0))
    assert command[command.index('-t') + 1] == str(len(cpus))
    assert command[command.index('-a') + 1] == ','.join(map(str, cpus))
    # Every CPU is watched whatever --cpus says (the plant and the reference run on any);
    # the measured cyclictest has one thread, on the timers' CPUs.
    options = realtime.parser().parse_args(['--cpus', str(cpus[0])])
    watched = realtime.cyclictest_command(options, 2.0, every_cpu=True)
    assert watched[watched.index('-t') + 1] == str(len(cpus))
    assert watched[watched.index('-a') + 1] == ','.join(map(str, cpus))
    single = realtime.cyclictest_command(options, 2.0)
    assert single[single.index('-t') + 1] == '1'
    assert single[single.index('-a') + 1] == str(cpus[0])
    # By default the timers run on every CPU but the load's, the last one.
    assert realtime.load_cpu() == cpus[-1]
    assert realtime.timer_cpus() == (cpus[:-1] or cpus)
    # The plant and the reference, the cart's hardware, on the others: with the load.
    assert realtime.hardware_cpus(realtime.timer_cpus()) == (cpus[-1:] if cpus[:-1] else cpus)
    assert realtime.hardware_cpus(cpus) == cpus  # timers on every CPU: the plant on any
    # The stall of the second CPU's thread is the witness's, its periods pooled.
    run = realtime.parse_cyclictest(WITNESS_OUTPUT)
    assert run['max_us'] == 480.0 and run['periods'] == 9


def test_bench_realtime_refuses_cpus_it_may_not_use_in_one_line(capsys):
    from tiny_decoupling.bench import realtime
    absent = max(os.sched_getaffinity(0)) + 1
    assert realtime.main(['--cpus', str(absent)]) == 2
    said = capsys.readouterr().err
    assert said.count('\n') == 1 and f'--cpus {absent} is not among the CPUs' in said


def test_bench_realtime_says_when_cyclictest_is_absent(monkeypatch, capsys):
    from tiny_decoupling.bench import realtime
    monkeypatch.setattr(realtime.shutil, 'which', lambda name: None)
    options = realtime.parser().parse_args([])
    assert realtime.cyclictest(options) is None
    table = realtime.medians({'realtime': {'cyclictest': [None], 'rclpy_timer': [],
                                           'package': []}})
    realtime.print_report(table, options, 14.6)
    assert 'cyclictest   not installed (make rt-tests)' in capsys.readouterr().out


def _slice(max_us, host_max_us):
    """Return a slice's latencies: 9 periods 50 µs late and one ``max_us`` late."""
    from tiny_decoupling.bench.realtime import measured
    from tiny_decoupling.core.wake_statistics import bin_of, BINS, LatencySummary
    import numpy as np
    counts = np.zeros(BINS, dtype=np.int64)
    counts[bin_of(50_000)] += 9
    counts[bin_of(round(max_us * 1e3))] += 1
    result = measured(LatencySummary.of(counts, 0, round(max_us * 1e3)), counts)
    return dict(result, host_max_us=host_max_us)


def test_a_slice_in_which_the_machine_itself_stalled_is_told_apart():
    from tiny_decoupling.bench.realtime import medians, pooled
    slices = [_slice(2_000, 1_000), _slice(5_000, 3_000), _slice(99_000, 99_900)]
    run = pooled(slices, margin_ms=14.6)
    assert run['max_us'] == pytest.approx(99_000) and run['periods'] == 30
    assert run['slices'] == 3 and run['host_stalled_slices'] == 1
    assert run['host_max_us'] == 99_900 and run['max_us_host_clear'] == pytest.approx(5_000)
    # A slice late by the margin exactly is not the machine's stall.
    assert pooled([_slice(20_000, 14_600)], 14.6)['max_us_host_clear'] == pytest.approx(20_000)
    # Every slice stalled: nothing to judge the timer by.
    stalled = pooled([_slice(99_000, 99_900)], 14.6)
    assert stalled['host_stalled_slices'] == 1 and stalled['max_us_host_clear'] is None
    # No witness in some slice (cyclictest absent), or no margin: no account of the machine.
    assert 'host_stalled_slices' not in pooled([_slice(2_000, None)] + slices, 14.6)
    assert 'host_stalled_slices' not in pooled(slices)
    # Over runs: slices summed, latencies the medians of the runs'.
    table = medians({'realtime_loaded': {'cyclictest': [None], 'rclpy_timer': [],
                                         'package': [run, stalled, run]}})
    package = table['realtime_loaded']['package']
    assert package['slices'] == 7 and package['host_stalled_slices'] == 3
    assert package['host_max_us'] == 99_900
    assert package['max_us_host_clear'] == pytest.approx(5_000)
