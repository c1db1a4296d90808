"""Properties of the io_linearization law: what it guarantees, and what it leaves to chance."""

import math

import numpy as np
import pytest

from tiny_decoupling.core.closed_loop import run_closed_loop
from tiny_decoupling.core.control import (
    delay_margin, IoLinearizationLaw, world_velocity, wrap_angle)
from tiny_decoupling.core.model import CartParameters, generalized_acceleration
from tiny_decoupling.core.trajectory import Circle

RNG = np.random.default_rng(3)
PHYSICAL = [
    CartParameters(mass=10.0, inertia=10.5, com_offset=1.0),
    CartParameters(mass=10.0, inertia=15.0, com_offset=1.0),
    CartParameters(mass=10.0, inertia=50.0, com_offset=1.0),
    CartParameters(mass=25.0, inertia=4.0, com_offset=0.3),
]
START = (0.1, 1.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize('params', PHYSICAL + [CartParameters()])
def test_position_acceleration_is_exactly_the_outer_loop_command(params):
    """p_ddot = p_ddot_r + k1 e_dot + k0 e at any state: the error dynamics are linear."""
    k0, k1 = 1000.0, 100.0
    law = IoLinearizationLaw(params, k0, k1, feedforward=True)
    reference = Circle(2.0, 0.7, (0.3, -0.2, 0.4), params.com_offset)
    for _ in range(50):
        state = (*RNG.normal(size=2), RNG.uniform(-math.pi, math.pi), *RNG.normal(size=2) * 2)
        sample = reference.sample(RNG.uniform(0.0, 10.0))
        q_dot = world_velocity(state[:3], (state[3], params.com_offset * state[4], state[4]))
        torque = law.torque(state[:3], q_dot, sample)
        q_ddot = generalized_acceleration(state, torque, params)
        q_dot_r = world_velocity(sample.pose, sample.twist)
        expected = [sample.acceleration[i] + k1 * (q_dot_r[i] - q_dot[i])
                    + k0 * (sample.pose[i] - state[i]) for i in range(2)]
        np.testing.assert_allclose(q_ddot[:2], expected, rtol=1e-10, atol=1e-9)


def test_error_follows_the_second_order_response():
    """From a 1 m offset the error decays as e'' + k1 e' + k0 e = 0 predicts (1 ms ZOH)."""
    params = PHYSICAL[1]
    k0, k1 = 1000.0, 100.0
    result = run_closed_loop(params, IoLinearizationLaw(params, k0, k1), Circle(), START,
                             1e-4, 1.0)
    # e(0) = (-0.1, -1), e'(0) = q_dot_r(0) = (2.5, 1): solve for each axis.
    poles = np.roots([1.0, k1, k0])
    t = result.time
    for axis, (e0, de0) in enumerate([(-0.1, 2.5), (-1.0, 1.0)]):
        a, b = np.linalg.solve([[1.0, 1.0], poles], [e0, de0])
        expected = (a * np.exp(poles[0] * t) + b * np.exp(poles[1] * t)).real
        error = result.reference[:, axis] - result.state[:, axis]
        np.testing.assert_allclose(error, expected, atol=2e-3)


@pytest.mark.parametrize('params', PHYSICAL)
def test_tracks_physical_carts_where_the_paper_law_diverges(params):
    result = run_closed_loop(params, IoLinearizationLaw(params, 1000.0, 100.0), Circle(
        com_offset=params.com_offset), START, 1e-3, 20.0)
    assert not result.diverged
    assert result.position_error[-1] < 1e-6
    assert np.all(result.position_error[result.time > 1.0] < 0.01)


def test_heading_is_internal_dynamics_that_settle_when_driving_forward():
    """Position exact from the start, heading 1 rad off: the heading converges by itself."""
    params = PHYSICAL[1]
    reference = Circle()
    start = reference.sample(0.0)
    state = (*start.pose[:2], 1.0, 2.5, 1.0)
    result = run_closed_loop(params, IoLinearizationLaw(params, 1000.0, 100.0), reference,
                             state, 1e-3, 10.0)
    heading_error = np.abs([wrap_angle(a - b) for a, b in
                            zip(result.reference[:, 2], result.state[:, 2])])
    assert heading_error[0] == pytest.approx(1.0)
    assert heading_error[-1] < 1e-6
    # The position never needed to leave the reference by much to do it.
    assert result.position_error.max() < 0.05


def test_reversing_reference_keeps_position_but_flips_the_heading():
    """Backwards, the zero dynamics are unstable: the cart turns round to trail point c."""
    params = PHYSICAL[1]
    reference = Circle(linear_velocity=-1.0, angular_velocity=0.4)
    start = reference.sample(0.0)
    state = (*start.pose[:2], start.pose[2] + 0.05, -1.0, 0.4)
    result = run_closed_loop(params, IoLinearizationLaw(params, 1000.0, 100.0), reference,
                             state, 1e-3, 30.0)
    assert not result.diverged
    assert result.position_error[-1] < 1e-3
    final_heading_error = wrap_angle(result.reference[-1, 2] - result.state[-1, 2])
    assert abs(final_heading_error) > math.pi / 2
    assert result.state[-1, 3] > 0.0  # driving forwards, where the reference reverses


def test_point_on_the_axle_is_refused():
    with pytest.raises(ValueError, match='com_offset must be > 0 for law io_linearization'):
        IoLinearizationLaw(CartParameters(inertia=1.0, com_offset=0.0), 1000.0, 100.0)


def test_torque_grows_as_point_c_approaches_the_axle():
    """Det J = d: the same manoeuvre needs more yaw torque as d shrinks."""
    peaks = []
    for d in (1.0, 0.3, 0.1):
        params = CartParameters(mass=10.0, inertia=15.0, com_offset=d)
        result = run_closed_loop(params, IoLinearizationLaw(params, 1000.0, 100.0),
                                 Circle(com_offset=d), START, 1e-3, 3.0)
        assert not result.diverged and result.position_error[-1] < 1e-3
        peaks.append(np.abs(result.torque).max())
    assert peaks[0] < peaks[1] < peaks[2]


def _delayed_error_peak(k0, k1, delay, duration=4.0, h=1e-4):
    """Largest |e| over the last second of e_ddot = -k0 e - k1 e_dot fed back ``delay`` s late."""
    lag = int(round(delay / h))
    e, e_dot = [1.0] * (lag + 1), [0.0] * (lag + 1)
    for _ in range(int(duration / h)):
        a = -k0 * e[-1 - lag] - k1 * e_dot[-1 - lag]
        e_dot.append(e_dot[-1] + a * h)
        e.append(e[-1] + e_dot[-1] * h)
    return max(abs(value) for value in e[-int(1.0 / h):])


@pytest.mark.parametrize('k0, k1, expected_ms', [(1000.0, 100.0, 14.6), (100.0, 20.0, 64.7)])
def test_delay_margin_is_where_the_delayed_loop_goes_unstable(k0, k1, expected_ms):
    margin = delay_margin(k0, k1)
    assert margin * 1e3 == pytest.approx(expected_ms, abs=0.1)
    # Below the margin the error dies out; above it, it grows.
    assert _delayed_error_peak(k0, k1, 0.85 * margin) < 0.5
    assert _delayed_error_peak(k0, k1, 1.15 * margin) > 1.0
    assert delay_margin(0.0, 0.0) == math.inf
