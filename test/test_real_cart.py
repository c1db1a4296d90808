"""
The whole chain of a real cart in sim: encoders, odometry_node, base_link, friction.

config/real_cart.yaml and config/path.yaml run the plant with encoders, noise, late sensors,
lagging motors and friction; the controller reads odometry_node's axle odometry and knows
the friction; the ground truth is recorded apart.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from sim_runs import sim_main, sim_summary

from tiny_decoupling.bags.reader import read_messages
from tiny_decoupling.bench.effects import EFFECTS, table, variants
from tiny_decoupling.core.closed_loop import run_closed_loop
from tiny_decoupling.core.control import friction_torque, IoLinearizationLaw
from tiny_decoupling.core.model import CartParameters
from tiny_decoupling.core.trajectory import Circle
from tiny_decoupling.nodes.runtime import ConfigurationError
from tiny_decoupling.tools import sim as sim_tool
from tiny_decoupling.tools.analysis import load_run
import yaml

CONFIG = Path(__file__).resolve().parents[1] / 'config'
CART = CartParameters(mass=30.0, inertia=2.2, wheel_radius=0.1, half_track=0.25,
                      com_offset=0.2)


def sim(params_file, duration, out, *options):
    """Run sim composed (--in-process) in this process; return its summary."""
    return sim_summary(params_file, duration, out, '--in-process', *options)


class WithFriction:
    """A law with friction_torque's feed-forward at the reference's speed."""

    def __init__(self, law, viscous):
        self.law, self.viscous = law, viscous

    def torque(self, q, q_dot, reference):
        tau = self.law.torque(q, q_dot, reference)
        extra = friction_torque(CART, reference.twist[0], reference.twist[2], self.viscous)
        return tau[0] + extra[0], tau[1] + extra[1]


def test_friction_feed_forward_takes_away_the_steady_error_friction_leaves():
    """Unmodelled viscous friction b_v v leaves e = b_v v / (m k0) on a circle; modelled, ~0."""
    viscous, k0, k1 = (3.0, 0.3), 100.0, 20.0
    law = IoLinearizationLaw(CART, k0, k1, feedforward=True)
    reference = Circle(0.8, 0.4, com_offset=0.2)
    start = reference.sample(0.0)
    state = (*start.pose, start.twist[0], start.twist[2])
    errors = {}
    for name, candidate in (('without', law), ('with', WithFriction(law, viscous))):
        run = run_closed_loop(CART, candidate, reference, state, 1e-3, 10.0, friction=viscous)
        errors[name] = math.dist(run.state[-1][:2], reference.sample(run.time[-1]).pose[:2])
    assert errors['without'] == pytest.approx(viscous[0] * 0.8 / (CART.mass * k0), rel=0.2)
    assert errors['with'] < 1e-3 * errors['without']


def test_coulomb_compensation_pushes_each_wheel_along_its_rate_and_not_at_rest():
    right, left = friction_torque(CART, 0.5, 1.0, coulomb=0.15)  # both wheels forward
    assert (right, left) == (0.15, 0.15)
    right, left = friction_torque(CART, 0.0, 1.0, coulomb=0.15)  # turning on the spot
    assert (right, left) == (0.15, -0.15)
    assert friction_torque(CART, 0.0, 0.0, coulomb=0.15) == (0.0, 0.0)


def test_real_cart_tracks_through_its_encoders_and_the_ground_truth_is_recorded(tmp_path):
    summary = sim(CONFIG / 'real_cart.yaml', 4.0, tmp_path)
    assert not summary['diverged']
    assert summary['final_position_error_m'] < 1e-3
    assert 0.0 < summary['odometry_drift_m'] < 1e-3
    bag = tmp_path / 'bag'
    truth, estimate = load_run(bag, odom_topic='ground_truth'), load_run(bag)
    # 100 Hz joint states, one 10 ms period late: 400 steps, the last not yet measured.
    assert truth.odom_time.size == estimate.odom_time.size == 399
    # The controller's odometry is of base_link at the axle, com_offset behind point c.
    common, mine, theirs = np.intersect1d(estimate.odom_time, truth.odom_time,
                                          return_indices=True)
    axle_x = truth.odom_x[theirs] - 0.2 * np.cos(truth.odom_theta[theirs])
    axle_y = truth.odom_y[theirs] - 0.2 * np.sin(truth.odom_theta[theirs])
    assert np.max(np.hypot(estimate.odom_x[mine] - axle_x, estimate.odom_y[mine] - axle_y)) < 1e-3
    frames = {topic for topic, _, _, _ in read_messages(bag, ['/odom', '/ground_truth'])}
    assert frames == {'/odom', '/ground_truth'}


def test_the_chain_holds_in_real_time_on_wall_time(tmp_path):
    """The same chain on wall time: 100 Hz joint states, a 1 kHz controller extrapolating."""
    summary = sim(CONFIG / 'real_cart.yaml', 3.0, tmp_path, '--realtime')
    assert not summary['diverged']
    assert summary['final_position_error_m'] < 0.01
    assert summary['odometry_drift_m'] < 1e-3
    assert summary['command_spacing_median_ms'] == pytest.approx(1.0, rel=0.2)


def test_the_papers_gains_do_not_hold_on_the_real_cart(tmp_path):
    """k0 = 1000, k1 = 100 tolerate 14.6 ms of loop delay; this cart's loop has some 25."""
    document = yaml.safe_load((CONFIG / 'real_cart.yaml').read_text())
    document['controller']['ros__parameters'].update(k0=1000.0, k1=100.0)
    params = tmp_path / 'paper_gains.yaml'
    params.write_text(yaml.safe_dump(document))
    assert sim_main(params, 2, tmp_path / 'out', '--in-process') == 1
    assert json.loads((tmp_path / 'out' / 'summary.json').read_text())['diverged']


def test_the_cart_tracks_a_planners_path_and_stops_at_its_end(tmp_path):
    summary = sim(CONFIG / 'path.yaml', 12.0, tmp_path)
    assert not summary['diverged']
    assert summary['max_position_error_m'] < 0.02
    truth = load_run(tmp_path / 'bag', odom_topic='ground_truth')
    # At rest at the path's end (3, 3), point c 0.2 m further along the last straight.
    assert math.dist((truth.odom_x[-1], truth.odom_y[-1]), (3.0, 3.2)) < 0.01
    assert abs(truth.odom_v[-1]) < 0.01
    # The reference keeps below its speed limit; the cart, late by its sensors, nearly so.
    assert np.max(np.abs(truth.reference_v)) <= 0.8 + 1e-9
    assert np.max(np.abs(truth.odom_v)) < 0.8 * 1.03


def test_the_effects_are_each_alone_then_all_and_a_failed_run_says_why():
    document = yaml.safe_load((CONFIG / 'real_cart.yaml').read_text())
    runs = dict(variants(document))
    plant = document['plant']['ros__parameters']
    alone = [name for name in runs if '=' in name and not name.startswith('all')]
    assert len(alone) == len(EFFECTS)
    for name in alone:
        effect = name.split(' = ')[0]
        values = runs[name]['plant']['ros__parameters']
        assert [key for key in EFFECTS if values[key] != EFFECTS[key]] == [effect]
        assert values[effect] == plant[effect]
    assert runs['all of them']['plant']['ros__parameters'] == plant
    text = table([('ideal', {'final_position_error_m': 1.5e-3, 'tail_rms_position_error_m': 0,
                             'time_to_1cm_s': None, 'max_abs_torque_nm': 2.0,
                             'odometry_drift_m': 1e-4}),
                  ('late', 'diverged at t=1 s')])
    assert '| ideal | 1.5 | 0 | — | 2 | 0.1 |' in text
    assert '| late | diverged at t=1 s |' in text


def variant(tmp_path, change, name='variant.yaml'):
    """Write config/real_cart.yaml changed by ``change(document)``; return its path."""
    document = yaml.safe_load((CONFIG / 'real_cart.yaml').read_text())
    change(document)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(document))
    return path


def test_an_odometry_the_controller_would_misread_is_refused_and_a_miscalibrated_one_said(
        tmp_path):
    def other_point(document):
        document['odometry']['ros__parameters']['odom_point'] = 'c'
    with pytest.raises(ConfigurationError, match='odometry reports odom of c .* controller '
                       'reads it as axle'):
        sim_tool.check_configuration(variant(tmp_path, other_point), 1.0, tmp_path / 'out')

    def bigger_wheels(document):
        document['odometry']['ros__parameters']['wheel_radius'] = 0.11
    warnings = sim_tool.check_configuration(variant(tmp_path, bigger_wheels), 1.0,
                                            tmp_path / 'out')
    assert any("odometry's wheel_radius 0.11 is not the plant's 0.1" in line
               for line in warnings), warnings


def test_the_odometry_starts_at_the_plants_axle_and_drift_is_against_the_plants_point_c(
        tmp_path):
    """The odometry's own com_offset does not move an axle odometry (it once did)."""
    def other_offset(document):
        document['odometry']['ros__parameters']['com_offset'] = 0.3
    params = variant(tmp_path, other_offset)
    spec = sim_tool.odometry_start(sim_tool.NodeSpec('odometry'), str(params))
    assert spec.parameters['initial_pose'] == pytest.approx([0.1 - 0.2, -0.1, 0.0])


def test_a_run_that_cannot_step_fails_with_what_the_nodes_dropped(tmp_path, monkeypatch):
    """Wheel joints the odometry never finds: once a run crept on forever, a step a second."""
    def other_joints(document):
        document['odometry']['ros__parameters']['joints'] = ['wheel_r', 'wheel_l']
    monkeypatch.setattr(sim_tool.Experiment, 'STALL_TIMEOUT', 3.0)
    with pytest.raises(sim_tool.RunFailed, match='no step for 3 s .*odometry.*joint_states'):
        sim_tool.run_experiment(variant(tmp_path, other_joints), 2.0, tmp_path / 'out',
                                in_process=True)
