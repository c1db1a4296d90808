"""
Know the cart, then track with what was found: excite, record, identify, track again.

The controller starts with a rough model of config/real_cart.yaml's cart (mass and inertia
30 % high, no friction: config/excitation.yaml); `identify` fits the bag of its excitation;
the circle is then tracked with the wrong model and with the identified one.
"""

from contextlib import redirect_stdout
import io
from pathlib import Path

import pytest
from sim_runs import sim_summary
from tiny_decoupling.tools import identify
import yaml

CONFIG = Path(__file__).resolve().parents[1] / 'config'
TRUTH = {'mass': 30.0, 'reduced_inertia': 2.2 - 30.0 * 0.2 ** 2, 'linear_friction': 3.0,
         'angular_friction': 0.3, 'coulomb_friction': 0.15}
MODEL = ('mass', 'inertia', 'linear_friction', 'angular_friction', 'coulomb_friction')


def sim(params_file, duration, out):
    """Run sim composed (--in-process) in this process; return its summary."""
    return sim_summary(params_file, duration, out, '--in-process')


def with_controller_model(tmp_path, name, model):
    document = yaml.safe_load((CONFIG / 'real_cart.yaml').read_text())
    document['controller']['ros__parameters'].update(model)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(document))
    return path


@pytest.fixture(scope='module')
def identified(tmp_path_factory):
    out = tmp_path_factory.mktemp('identify')
    sim(CONFIG / 'excitation.yaml', 30.0, out / 'excitation')
    table = io.StringIO()
    with redirect_stdout(table):
        code = identify.main([str(out / 'excitation' / 'bag'), '--wheel-radius', '0.1',
                              '--half-track', '0.25', '--com-offset', '0.2',
                              '--out', str(out / 'identified.yaml')])
    assert code == 0
    return out, table.getvalue()


def estimates(table):
    """Return {name: (estimate, standard error)} of identify's table."""
    rows = {}
    for line in table.splitlines():
        cells = [cell.strip() for cell in line.strip('|').split('|')]
        if len(cells) == 4 and '(' in cells[0]:
            rows[cells[0].split('(')[1].rstrip(')')] = (float(cells[1]), float(cells[2]))
    return rows


def test_the_excited_cart_is_identified_within_its_errors(identified):
    _, table = identified
    found = estimates(table)
    for name, true in TRUTH.items():
        value, error = found[name]
        assert abs(value - true) <= 3.0 * error, (name, value, error, true)
    assert found['mass'][0] == pytest.approx(30.0, rel=0.05)
    assert found['reduced_inertia'][0] == pytest.approx(TRUTH['reduced_inertia'], rel=0.05)
    assert found['linear_friction'][0] == pytest.approx(3.0, rel=0.2)


def test_the_identified_model_tracks_better_than_the_rough_one(identified, tmp_path):
    out, _ = identified
    rough = yaml.safe_load((CONFIG / 'excitation.yaml').read_text())
    rough = {name: rough['controller']['ros__parameters'][name] for name in MODEL}
    found = yaml.safe_load((out / 'identified.yaml').read_text())['controller']
    before = sim(with_controller_model(tmp_path, 'rough.yaml', rough), 6.0, tmp_path / 'r')
    after = sim(with_controller_model(tmp_path, 'found.yaml', found['ros__parameters']), 6.0,
                tmp_path / 'f')
    assert after['tail_rms_position_error_m'] < 0.2 * before['tail_rms_position_error_m']
    assert after['tail_rms_position_error_m'] < 2e-4
