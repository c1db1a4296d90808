"""
The comparison shows what it is meant to: the paper's law only for the paper's numbers.

The default matrix is run once (3 s a run, every row, no delay search) and the facts of its
table are checked against it: the paper's law tracks the paper's cart and diverges for
physical ones, the io_linearization law tracks every cart, the model-mismatch row tracks
within the error that the plant's unmodelled friction explains, the torque limit holds, and
the real cart's imperfections cost io_linearization less than a millimetre. The closed loop
with the real cart's imperfections is checked against the ideal one and against the chain of
nodes' measured numbers, and the delay search against the gains' delay margin. Then the
command line writes its files.
"""

from dataclasses import replace
import json
import math
from pathlib import Path

import numpy as np
import pytest

from tiny_decoupling.core.closed_loop import ClosedLoopResult, Imperfections, run_closed_loop
from tiny_decoupling.core.control import delay_margin, IoLinearizationLaw, LAWS
from tiny_decoupling.core.model import CartParameters
from tiny_decoupling.core.trajectory import make_reference
from tiny_decoupling.tools import comparison
from tiny_decoupling.tools.compare import main, markdown_table
from tiny_decoupling.tools.comparison import (
    CARTS, Configuration, default_configurations, measure, REAL_CART, run_comparison,
    run_configuration, Settings, start_state)
import yaml

CONFIG = Path(__file__).resolve().parents[1] / 'config'

DURATION = 3.0  # s: the paper's law reaches 1 cm after 1.34 s, diverges for I = 15 at 1.36 s
PHYSICAL = [name for name, cart in CARTS.items() if cart.is_physical]


@pytest.fixture(scope='module')
def table():
    """Run the default rows, 3 s a run: outcomes by (law, cart, reference, ff, group)."""
    configurations = [replace(c, measure_delay=False) for c in default_configurations()]
    outcomes = run_comparison(configurations, Settings(duration=DURATION))
    return {(c.law, c.cart, c.reference, c.feedforward, c.group): outcome
            for c, outcome in zip(configurations, outcomes)}


def rows(table, law=None, cart=None, reference=None, feedforward=None, group='matrix'):
    """Return the outcomes of the rows that match every given field."""
    wanted = (law, cart, reference, feedforward, group)
    return [outcome for key, outcome in table.items()
            if all(value is None or value == field for value, field in zip(wanted, key))]


def test_default_matrix_covers_the_question():
    configurations = default_configurations()
    assert {c.law for c in configurations} == set(LAWS) >= {'paper', 'io_linearization'}
    assert {c.cart for c in configurations} == set(CARTS)
    assert {c.reference for c in configurations} == {'circle', 'figure_eight'}
    assert {c.feedforward for c in configurations} == {False, True}
    assert {c.group for c in configurations} == {'matrix', 'model mismatch', 'torque limit',
                                                 'real cart'}
    assert len(set(configurations)) == len(configurations)
    assert [name for name, cart in CARTS.items() if not cart.is_physical] == ['paper']
    for law in LAWS:
        mine = [c for c in configurations if c.law == law]
        assert sum(c.group == 'model mismatch' for c in mine) == 2
        assert sum(c.group == 'torque limit' for c in mine) == 1
        real = [c for c in mine if c.group == 'real cart']
        assert {(c.cart, c.reference) for c in real} == {
            (cart, reference) for cart in PHYSICAL for reference in comparison.REFERENCES}
        assert all(c.imperfections == REAL_CART and c.feedforward for c in real)
        # The delay is searched on one row of each law and cart: the circle, feed-forward on.
        searched = [c for c in mine if c.measure_delay]
        assert {(c.cart, c.group) for c in searched} == (
            {(cart, 'matrix') for cart in CARTS} | {(cart, 'real cart') for cart in PHYSICAL})
        assert {(c.reference, c.feedforward) for c in searched} == {('circle', True)}


def test_a_new_law_gets_every_row(monkeypatch):
    """Adding a law to LAWS is all it takes for compare to run it everywhere."""
    class Extra(IoLinearizationLaw):
        name = 'extra'

    monkeypatch.setitem(LAWS, 'extra', Extra)
    configurations = default_configurations()
    groups = {c.group for c in configurations if c.law == 'extra'}
    assert groups == {'matrix', 'model mismatch', 'torque limit', 'real cart'}
    assert (len([c for c in configurations if c.law == 'extra'])
            == len([c for c in configurations if c.law == 'io_linearization']))
    extra, = [c for c in configurations if c.law == 'extra' and c.group == 'real cart'
              and c.cart == 'inertia_15' and c.reference == 'circle']
    assert run_configuration(replace(extra, measure_delay=False),
                             Settings(duration=0.05)).metrics['steps'] == 50


def test_real_cart_is_the_imperfections_of_its_params_file():
    plant = yaml.safe_load((CONFIG / 'real_cart.yaml').read_text())['plant']['ros__parameters']
    controller = yaml.safe_load(
        (CONFIG / 'real_cart.yaml').read_text())['controller']['ros__parameters']
    assert (REAL_CART.encoder_resolution, REAL_CART.velocity_noise, REAL_CART.sensor_delay,
            REAL_CART.actuator_time_constant, REAL_CART.coulomb_friction, REAL_CART.seed) == (
        plant['encoder_resolution'], plant['joint_velocity_noise'], plant['sensor_delay'],
        plant['actuator_time_constant'], plant['coulomb_friction'], plant['seed'])
    assert comparison.REAL_CART_FRICTION == (plant['linear_friction'],
                                             plant['angular_friction'])
    assert comparison.REAL_CART_FRICTION_MODEL == (
        controller['linear_friction'], controller['angular_friction'],
        controller['coulomb_friction'])
    assert REAL_CART.odometry and controller['odom_point'] == 'axle'


def test_every_reference_starts_at_the_origin_and_the_cart_at_the_papers_start():
    for name in comparison.REFERENCES:
        reference = comparison.build_reference(name, 1.0)
        assert reference.sample(0.0).pose == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
        assert start_state(reference, Settings().start_offset) == pytest.approx(
            (0.1, 1.0, 0.0, 0.0, 0.0), abs=1e-12)


@pytest.mark.parametrize('feedforward', [False, True])
def test_paper_law_tracks_the_papers_cart(table, feedforward):
    metrics = table[('paper', 'paper', 'circle', feedforward, 'matrix')].metrics
    assert metrics['outcome'] == 'tracks'
    assert metrics['time_to_1cm_s'] == pytest.approx(1.3, abs=0.1)
    # Without feed-forward the error settles near |q_ddot_r| / k0 = 2.7 mm.
    assert metrics['final_position_error_m'] < (3e-3 if not feedforward else 1e-5)


@pytest.mark.parametrize('cart', ['inertia_10.5', 'inertia_15'])
def test_paper_law_is_reported_diverged_for_physical_carts(table, cart):
    for outcome in rows(table, law='paper', cart=cart, reference='circle'):
        metrics = outcome.metrics
        assert metrics['diverged'] and metrics['outcome'] == 'diverged'
        assert 'exceeds max_position_error 5 m' in metrics['reason']
        assert metrics['time_to_1cm_s'] is None
        assert metrics['stopped_at_s'] < (0.1 if cart == 'inertia_10.5' else 1.5)
        assert metrics['steps'] == round(metrics['stopped_at_s'] / 1e-3)


def test_paper_law_tracks_no_physical_cart(table):
    outcomes = [outcome for cart in PHYSICAL for outcome in rows(table, law='paper', cart=cart)]
    assert len(outcomes) == 2 * 2 * len(PHYSICAL)
    assert all(outcome.metrics['outcome'] != 'tracks' for outcome in outcomes)


@pytest.mark.parametrize('cart', list(CARTS))
def test_io_linearization_tracks_every_cart(table, cart):
    for outcome in rows(table, law='io_linearization', cart=cart):
        metrics = outcome.metrics
        assert metrics['outcome'] == 'tracks', outcome.configuration
        assert metrics['time_to_1cm_s'] < 0.5
        # Feed-forward leaves only the error of holding the torque over a period.
        bound = 1e-6 if outcome.configuration.feedforward else 3e-3
        assert metrics['final_position_error_m'] < bound


def test_model_mismatch_with_friction_tracks_within_the_friction_error(table):
    """
    On the circle the plant's friction b nu is what the controller's model must supply.

    In steady state nu_dot = 0, so the law's nu_dot command is D_model^-1 (b_v v, b_w w)
    and k0 e = J(theta) of it: e = |(b_v v / m', d b_w w / (I' - m' d^2))| / k0, with m', I'
    the controller's mass and inertia (+10 %, -10 %). Measured: 0.60 mm after 3 s and 20 s.
    """
    outcome, = rows(table, 'io_linearization', 'inertia_15', group='model mismatch')
    metrics, configuration = outcome.metrics, outcome.configuration
    model = comparison.controller_model(CARTS['inertia_15'], configuration.model_error)
    assert model.reduced_inertia == pytest.approx(2.5)  # half the plant's 5 kg m^2
    b_v, b_w = configuration.friction
    predicted = math.hypot(b_v * 2.5 / model.mass, b_w * 1.0 / model.reduced_inertia) / 1000.0
    assert predicted == pytest.approx(6.05e-4, rel=1e-2)
    assert metrics['outcome'] == 'tracks'
    assert metrics['final_position_error_m'] < 1e-3
    assert metrics['final_position_error_m'] == pytest.approx(predicted, rel=0.03)


def test_model_mismatch_that_flips_the_sign_of_the_yaw_inertia_diverges(table):
    """10 % off on the cart with I - m d^2 = 0.5 makes the model's I' - m' d^2 negative."""
    outcome, = rows(table, 'io_linearization', 'inertia_10.5', group='model mismatch')
    model = comparison.controller_model(CARTS['inertia_10.5'], outcome.configuration.model_error)
    assert model.reduced_inertia < 0.0 < CARTS['inertia_10.5'].reduced_inertia
    assert outcome.metrics['diverged']


def test_torque_limit_is_respected_and_the_cart_still_tracks(table):
    outcome, = rows(table, 'io_linearization', group='torque limit')
    metrics, limit = outcome.metrics, outcome.configuration.max_torque
    unlimited = table[('io_linearization', 'inertia_50', 'circle', True, 'matrix')].metrics
    assert unlimited['peak_torque_nm'] > 10.0 * limit  # the limit does bind
    assert metrics['torque_limit_respected'] is True
    assert metrics['peak_torque_nm'] == pytest.approx(limit)
    # A wheel is at the limit for 0.42 s of the start transient, then no more.
    saturated_time = metrics['saturated_fraction'] * metrics['steps'] * 1e-3
    assert saturated_time == pytest.approx(0.42, abs=0.05)
    assert metrics['outcome'] == 'tracks' and metrics['time_to_1cm_s'] < 1.0


def test_real_cart_costs_io_linearization_less_than_a_millimetre_on_the_circle(table):
    """
    The real cart's imperfections leave 0.03-0.2 mm on the circle, ideal 1e-8 m after 3 s.

    Along the figure eight it tracks too, within 1 cm: a wheel that stops and turns back
    (after some 2.5 s, for 1 s) costs up to 6 mm, through the Coulomb friction.
    """
    for cart in PHYSICAL:
        for reference in comparison.REFERENCES:
            outcome, = rows(table, 'io_linearization', cart, reference, group='real cart')
            ideal, = rows(table, 'io_linearization', cart, reference, True)
            metrics = outcome.metrics
            assert metrics['outcome'] == 'tracks'
            error = metrics['final_position_error_m']
            assert ideal.metrics['final_position_error_m'] < error
            if reference == 'circle':
                assert 1e-5 < error < 1e-3
                assert ideal.metrics['final_position_error_m'] < 1e-7
            # The encoders' ticks make the torque noisy: more effort for the same motion.
            assert metrics['rms_torque_nm'] > ideal.metrics['rms_torque_nm']


def test_measure_of_a_run_that_stopped():
    result = ClosedLoopResult(
        time=np.arange(3) * 1e-3, state=np.array([[0.0, 0.0, 0, 0, 0]] * 3),
        reference=np.array([[0.001, 0.0, 0.0], [0.5, 0.0, 0.0], [4.0, 0.0, 0.0]]),
        torque=np.array([[1.0, -2.0], [3.0, 0.0], [-5.0, 4.0]]), diverged=True,
        reason='position error 6 m exceeds max_position_error 5 m')
    metrics = measure(result, 1e-3, max_torque=5.0)
    assert metrics['stopped_at_s'] == pytest.approx(3e-3)
    assert metrics['final_position_error_m'] == pytest.approx(4.0)
    assert metrics['time_to_1cm_s'] is None and metrics['outcome'] == 'diverged'
    assert metrics['peak_torque_nm'] == 5.0 and metrics['torque_limit_respected'] is True
    assert metrics['saturated_fraction'] == pytest.approx(1.0 / 3.0)
    assert metrics['rms_torque_nm'] == pytest.approx(math.sqrt(55.0 / 6.0))


def test_parallel_and_serial_runs_agree():
    configurations = default_configurations()[:3]
    settings = Settings(duration=0.2)
    serial = run_comparison(configurations, settings, jobs=1)
    parallel = run_comparison(configurations, settings, jobs=2)
    assert [o.metrics for o in serial] == [o.metrics for o in parallel]
    assert run_configuration(configurations[0], settings).metrics == serial[0].metrics


def test_command_line_writes_table_json_and_plots(tmp_path, capsys):
    out = tmp_path / 'compare'
    assert main(['--out', str(out), '--quick', '--duration', '0.3']) == 0
    text = (out / 'comparison.md').read_text()
    assert 'Settings: control period 1 ms, 0.3 s per run, k0 = 1000, k1 = 100' in text
    assert 'tolerates 14.6 ms of loop delay' in text
    table_rows = [line for line in text.splitlines() if line.startswith('| ')]
    assert len(table_rows) == 1 + len(default_configurations())  # the header and a row a run
    assert '| RMS torque [N m] | sensor delay tolerated [ms] |' in table_rows[0]
    assert capsys.readouterr().out.startswith(text)
    data = json.loads((out / 'comparison.json').read_text())
    assert data['settings']['duration'] == 0.3
    assert len(data['runs']) == len(default_configurations())
    assert {'final_position_error_m', 'rms_position_error_m', 'time_to_1cm_s',
            'peak_torque_nm', 'rms_torque_nm', 'diverged', 'reason'} <= set(data['runs'][0])
    searched = [run for run in data['runs'] if run['measure_delay']]
    # In 0.3 s most rows do not get below 1 cm: those are not searched further; the few
    # that do (the kinematic laws on the lighter carts) are.
    assert searched
    for run in searched:
        if run['outcome'] == 'tracks':
            assert run['delay_runs'] > 0 and run['tolerated_delay_s'] is not None
        else:
            assert run['tolerated_delay_s'] is None and run['delay_runs'] == 0
    assert any(run['outcome'] != 'tracks' for run in searched)
    assert all('tolerated_delay_s' not in run for run in data['runs']
               if not run['measure_delay'])
    real = [run for run in data['runs'] if run['group'] == 'real cart']
    assert real[0]['imperfections']['encoder_resolution'] == 4096
    for name in ('comparison_error', 'comparison_circle', 'comparison_figure_eight'):
        assert (out / f'{name}.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_an_out_that_cannot_be_written_is_refused_before_the_runs(tmp_path, capsys,
                                                                  monkeypatch):
    """It used to be found after all 124 runs, in a traceback."""
    def runs(*_):
        pytest.fail('the runs started before --out was checked')
    monkeypatch.setattr('tiny_decoupling.tools.compare.run_comparison', runs)
    a_file = tmp_path / 'a_file'
    a_file.write_text('x')
    for out, why in ((a_file, 'is a file, not a directory'),
                     (a_file / 'below', 'cannot write there: Not a directory')):
        assert main(['--out', str(out)]) == 2
        assert capsys.readouterr().err == f'compare: --out {out}: {why}\n'


@pytest.mark.parametrize('arguments', [['--duration', '0'], ['--duration', 'nan'],
                                       ['--jobs', '0']])
def test_command_line_refuses_bad_values(tmp_path, arguments, capsys):
    assert main(['--out', str(tmp_path), *arguments]) == 2
    assert 'compare: --' in capsys.readouterr().err
    assert not (tmp_path / 'comparison.md').exists()


# The closed loop with a real cart's imperfections.

def circle_run(imperfections=None, duration=0.3, law='io_linearization', **options):
    """Run a law on the cart with I = 15 along the circle, ``duration`` s."""
    cart = CARTS['inertia_15']
    reference = comparison.build_reference('circle', cart.com_offset)
    return run_closed_loop(
        cart, LAWS[law](cart, 1000.0, 100.0, True), reference,
        start_state(reference, Settings().start_offset), 1e-3, duration,
        max_position_error=5.0, imperfections=imperfections, **options)


@pytest.mark.parametrize('law', LAWS)
def test_every_effect_off_is_the_ideal_run_to_the_bit(law):
    ideal, measured = circle_run(law=law), circle_run(Imperfections(), law=law)
    assert ideal.time.size == measured.time.size == 300
    for name in ('time', 'state', 'reference', 'torque'):
        np.testing.assert_array_equal(getattr(measured, name), getattr(ideal, name))


# Encoder ticks and rate noise reach the controller through the odometry (the twist from
# the rates, for the noise): each is switched on on top of that.
ODOMETRY = Imperfections(odometry=True, position_feedback=False)


@pytest.mark.parametrize('base, change', [
    (Imperfections(), {'sensor_delay': 0.002}),
    (Imperfections(), {'actuator_time_constant': 0.01}),
    (Imperfections(), {'coulomb_friction': 0.15}),
    (Imperfections(), {'odometry': True}),
    (Imperfections(), {'measure_every': 2}),
    (ODOMETRY, {'encoder_resolution': 4096}),
    (ODOMETRY, {'velocity_noise': 0.05}),
])
def test_each_effect_changes_the_run(base, change):
    before, after = circle_run(base), circle_run(replace(base, **change))
    assert not after.diverged
    assert not np.array_equal(before.state, after.state)
    assert not np.array_equal(before.torque, after.torque)


def test_rate_noise_changes_nothing_when_the_twist_is_of_the_positions():
    """As odometry_node with position_feedback (the default): the rates are not read."""
    positions = Imperfections(encoder_resolution=4096, odometry=True)
    np.testing.assert_array_equal(circle_run(positions).state,
                                  circle_run(replace(positions, velocity_noise=0.05)).state)


def test_a_seeded_run_repeats_exactly():
    noisy = replace(ODOMETRY, velocity_noise=0.05, seed=3)
    np.testing.assert_array_equal(circle_run(noisy).state, circle_run(noisy).state)
    assert not np.array_equal(circle_run(noisy).state,
                              circle_run(replace(noisy, seed=4)).state)


def test_a_sensor_delay_builds_up_then_each_torque_answers_a_late_measurement():
    """
    As the plant node's LockstepDelay: the delay builds up, then it holds.

    While it builds up a period answers the oldest measurement held if the one before
    answered none (the first answers the start at once); once built up each period answers
    the measurement of 5 periods before.
    """
    class Recording(IoLinearizationLaw):
        def torque(self, q, q_dot, reference):
            self.poses = getattr(self, 'poses', []) + [tuple(q)]
            return super().torque(q, q_dot, reference)

    cart = CARTS['inertia_15']
    reference = comparison.build_reference('circle', cart.com_offset)
    law = Recording(cart, 1000.0, 100.0, True)
    late = run_closed_loop(cart, law, reference, start_state(reference, (0.1, 1.0, 0.0)),
                           1e-3, 0.03, imperfections=Imperfections(sensor_delay=0.005))
    ideal = circle_run(duration=0.03)
    np.testing.assert_array_equal(late.torque[0], ideal.torque[0])
    np.testing.assert_array_equal(late.torque[1], late.torque[0])  # held: nothing answered
    assert len(law.poses) == 30 - 5
    assert law.poses[-1] == tuple(late.state[-1 - 5, :3])
    assert not np.array_equal(late.state, ideal.state)


def test_the_law_advances_by_the_time_since_its_last_torque():
    class Recording(IoLinearizationLaw):
        def __init__(self, *arguments):
            super().__init__(*arguments)
            self.calls = []

        def advance(self, dt):
            self.calls.append(('advance', dt))

        def torque(self, q, q_dot, reference):
            self.calls.append(('torque',))
            return super().torque(q, q_dot, reference)

    cart = CARTS['inertia_15']
    reference = comparison.build_reference('circle', cart.com_offset)
    for imperfections, every in ((None, 1), (Imperfections(measure_every=10), 10)):
        law = Recording(cart, 1000.0, 100.0, True)
        run_closed_loop(cart, law, reference, start_state(reference, (0.1, 1.0, 0.0)), 1e-3,
                        0.05, imperfections=imperfections)
        assert law.calls[0::2] == [('advance', 0.0)] + [('advance', every * 1e-3)] * (
            50 // every - 1)
        assert law.calls[1::2] == [('torque',)] * (50 // every)


def test_the_real_cart_tracks_as_the_chain_of_nodes_measured():
    """
    config/real_cart.yaml run in the math core: the chain's numbers, in order of magnitude.

    The chain of nodes in lockstep (bench.effects, docs/real_cart.md) ends 0.112 mm off the
    reference after 20 s with every imperfection on, 1.82 mm with no friction model in the
    controller; this loop gives 0.112 mm and 1.83 mm after 20 s. 6 s here.
    """
    document = yaml.safe_load((CONFIG / 'real_cart.yaml').read_text())
    plant = document['plant']['ros__parameters']
    controller = document['controller']['ros__parameters']
    shape = document['reference']['ros__parameters']
    cart = CartParameters(**{name: plant[name] for name in (
        'mass', 'inertia', 'wheel_radius', 'half_track', 'com_offset')})
    reference = make_reference('circle', linear_velocity=shape['linear_velocity'],
                               angular_velocity=shape['angular_velocity'],
                               initial_pose=tuple(shape['initial_pose']),
                               com_offset=cart.com_offset)
    imperfections = Imperfections(
        plant['encoder_resolution'], plant['joint_velocity_noise'], plant['sensor_delay'],
        plant['actuator_time_constant'], plant['coulomb_friction'], odometry=True,
        measure_every=round(1.0 / (plant['publish_rate'] * plant['control_period'])),
        seed=plant['seed'])
    assert imperfections.measure_every == 10

    def final_error(friction_model):
        law = LAWS[controller['law']](cart, controller['k0'], controller['k1'],
                                      controller['feedforward'])
        result = run_closed_loop(
            cart, law, reference, (*plant['initial_pose'], 0.0, 0.0), plant['control_period'],
            6.0, friction=(plant['linear_friction'], plant['angular_friction']),
            max_position_error=5.0, imperfections=imperfections, friction_model=friction_model)
        assert not result.diverged
        return result.position_error[-1]

    assert 0.03e-3 < final_error((controller['linear_friction'],
                                  controller['angular_friction'],
                                  controller['coulomb_friction'])) < 0.4e-3
    assert 1.0e-3 < final_error((0.0, 0.0, 0.0)) < 4.0e-3


# The delay a law tolerates.

def test_the_delay_search_bisects_to_the_last_delay_that_tracks(monkeypatch):
    tried = []

    def tracks(configuration, delay, settings):
        tried.append(delay)
        return delay <= 7

    monkeypatch.setattr(comparison, 'tracks_with_delay', tracks)
    row = Configuration('io_linearization', 'inertia_15', 'circle', True)
    found = comparison.tolerated_delay(row, Settings(max_delay=0.032))
    assert found == {'tolerated_delay_s': pytest.approx(0.007), 'tolerated_delay_bound': '',
                     'delay_runs': 6}
    assert tried[0] == 32 and len(tried) == 6
    # A row with a delay of its own starts there; one that tracks even at the bound says so.
    real = replace(row, imperfections=REAL_CART)
    assert comparison.tolerated_delay(real, Settings(max_delay=0.006))[
        'tolerated_delay_bound'] == '>='
    assert comparison.tolerated_delay(row, tracks=False)['tolerated_delay_s'] is None


def test_the_measured_delay_tolerated_matches_the_delay_margin():
    """
    The PD of k0 = 1000, k1 = 100 tolerates 14.6 ms of loop delay (control.delay_margin).

    The loop adds half a period of holding the torque to the sensor delay: 13 ms of sensor
    delay (13.5 ms in all) still tracks, 15 ms (15.5 ms in all) diverges. (14 ms keeps an
    error of some 0.1-0.4 m that neither grows nor decays: the edge.)
    """
    margin = delay_margin(1000.0, 100.0)
    assert margin == pytest.approx(0.0146, abs=1e-4)
    row = Configuration('io_linearization', 'inertia_15', 'circle', True)
    settings = Settings(duration=5.0, delay_duration=5.0)
    assert comparison.tracks_with_delay(row, 13, settings)
    assert 13.5e-3 < margin < 15.5e-3
    assert not comparison.tracks_with_delay(row, 15, settings)


def test_a_law_that_refuses_the_model_is_a_refused_row_not_a_crash():
    # kanayama_pi's PI cannot hold a wheel that sees a negative inertia: the mismatch row
    # whose model flips the sign of I - m d^2 is refused, and compare goes on.
    configuration = next(c for c in default_configurations() if c.law == 'kanayama_pi'
                         and c.group == 'model mismatch' and c.cart == 'inertia_10.5')
    outcome = comparison.run_configuration(configuration, Settings(duration=0.5))
    assert outcome.metrics['outcome'] == 'refused'
    assert outcome.metrics['steps'] == 0
    assert 'non-positive inertia' in outcome.metrics['reason']
    table = markdown_table([outcome], Settings(duration=0.5))
    assert '| refused: inertia: a wheel of this cart sees a non-positive inertia' in table


# docs/physical.md, "Which law to pick": the claims of its table, on the 3 s runs above.

def test_with_a_torque_limit_only_io_linearization_tracks_the_heavy_cart(table):
    outcomes = {law: outcome.metrics['outcome']
                for (law, _, _, _, group), outcome in table.items() if group == 'torque limit'}
    assert outcomes['io_linearization'] == 'tracks'
    assert all(outcome != 'tracks' for law, outcome in outcomes.items()
               if law != 'io_linearization'), outcomes


def test_with_model_error_and_friction_kanayamas_integrators_leave_no_steady_error(table):
    def final(law):
        outcome, = rows(table, law, 'inertia_15', group='model mismatch')
        assert outcome.metrics['outcome'] == 'tracks'
        return outcome.metrics['final_position_error_m']
    assert final('kanayama_pi') < 1e-9
    # The laws without an integrator keep the friction's error: some 0.6 and 0.8 mm.
    assert 3e-4 < final('io_linearization') < 1e-3
    assert 3e-4 < final('backstepping') < 1e-3


def test_a_model_whose_reduced_inertia_changes_sign_is_tracked_by_no_law(table):
    outcomes = {law: outcome.metrics['outcome'] for law in LAWS
                for outcome in rows(table, law, 'inertia_10.5', group='model mismatch')}
    assert set(outcomes) == set(LAWS)
    assert 'tracks' not in outcomes.values(), outcomes
    assert outcomes['kanayama_pi'] == 'refused'


def test_backstepping_tolerates_more_sensor_delay_than_io_linearization():
    # 15 ms of sensor delay on the I = 15 cart: past the PD's 14.6 ms margin.
    settings = Settings(duration=5.0, delay_duration=5.0)
    assert comparison.tracks_with_delay(
        Configuration('backstepping', 'inertia_15', 'circle', True), 15, settings)
    assert not comparison.tracks_with_delay(
        Configuration('io_linearization', 'inertia_15', 'circle', True), 15, settings)
