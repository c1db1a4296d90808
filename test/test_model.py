"""The paper's model, Theorem 1 and the two-loop law, checked without ROS."""

import math

import numpy as np
import pytest

from tiny_decoupling.core.closed_loop import run_closed_loop
from tiny_decoupling.core.control import PaperLaw, world_velocity, wrap_angle
from tiny_decoupling.core.decoupling import a_bar, c_bar, m_bar, m_bar_pinv, psi
from tiny_decoupling.core.model import (
    CartIntegrator, CartParameters, constraint_force, constraint_matrix, coriolis_matrix,
    generalized_acceleration, generalized_velocity, input_matrix, kinematics_matrix,
    mass_matrix)
from tiny_decoupling.core.trajectory import Circle

PAPER = CartParameters()
CARTS = [
    PAPER,
    CartParameters(mass=10.0, inertia=15.0, wheel_radius=0.05, half_track=0.5, com_offset=1.0),
    CartParameters(mass=25.0, inertia=4.0, wheel_radius=0.1, half_track=0.25, com_offset=0.3),
    CartParameters(mass=3.0, inertia=0.2, wheel_radius=0.03, half_track=0.12, com_offset=0.0),
]
THETAS = np.linspace(-2 * math.pi, 2 * math.pi, 37)
RNG = np.random.default_rng(7)


@pytest.mark.parametrize('params', CARTS)
@pytest.mark.parametrize('theta', THETAS)
def test_psi_is_a_left_inverse_of_e(params, theta):
    q = (0.3, -0.2, theta)
    np.testing.assert_allclose(psi(q, params) @ input_matrix(q, params), np.eye(2), atol=1e-14)
    np.testing.assert_allclose(psi(q, params), np.linalg.pinv(input_matrix(q, params)),
                               atol=1e-12)


@pytest.mark.parametrize('params', CARTS)
@pytest.mark.parametrize('theta', THETAS)
def test_closed_forms_of_theorem_1(params, theta):
    q = (1.0, 2.0, theta)
    q_dot = RNG.normal(size=3)
    p = psi(q, params)
    np.testing.assert_allclose(m_bar(q, params), p @ mass_matrix(q, params), atol=1e-13)
    np.testing.assert_allclose(c_bar(q, q_dot, params), p @ coriolis_matrix(q, q_dot, params),
                               atol=1e-13)
    np.testing.assert_allclose(a_bar(q, params), p @ constraint_matrix(q, params).T, atol=1e-13)
    np.testing.assert_allclose(m_bar_pinv(q, params), np.linalg.pinv(m_bar(q, params)),
                               rtol=1e-10, atol=1e-12)


def test_printed_pseudo_inverse_denominator_is_a_typo():
    """The paper prints I d^2 m rho + d^2 m^3 rho; that is only right when it equals m rho k."""
    q = (0.0, 0.0, 0.4)
    m, d, inertia, rho = PAPER.mass, PAPER.com_offset, PAPER.inertia, PAPER.wheel_radius
    printed = inertia * d ** 2 * m * rho + d ** 2 * m ** 3 * rho
    corrected = m * rho * (inertia ** 2 + d ** 2 * m ** 2)
    assert not math.isclose(printed, corrected)
    as_printed = m_bar_pinv(q, PAPER)
    as_printed[:2] *= corrected / printed
    assert not np.allclose(as_printed, np.linalg.pinv(m_bar(q, PAPER)))


@pytest.mark.parametrize('params', CARTS)
def test_reduced_dynamics_satisfy_the_full_equation_of_motion(params):
    """M q_ddot + C q_dot = E tau - A^T lambda, with the paper's lambda, at random states."""
    for _ in range(50):
        state = (*RNG.normal(size=2), RNG.uniform(-math.pi, math.pi), *RNG.normal(size=2) * 3)
        torque = tuple(RNG.normal(size=2))
        q, q_dot = state[:3], generalized_velocity(state, params)
        q_ddot = generalized_acceleration(state, torque, params)
        lam = constraint_force(q, q_dot, params)
        residual = (mass_matrix(q, params) @ q_ddot + coriolis_matrix(q, q_dot, params) @ q_dot
                    - input_matrix(q, params) @ torque
                    + constraint_matrix(q, params).T[:, 0] * lam)
        np.testing.assert_allclose(residual, 0.0, atol=1e-11)


@pytest.mark.parametrize('params', CARTS)
def test_projected_matrices(params):
    """S^T M S = diag(m, I - m d^2), S^T (M S_dot + C S) = 0, S^T E = [[1, 1], [R, -R]] / rho."""
    theta, w = 0.7, -1.3
    q, q_dot = (0.0, 0.0, theta), np.array([0.0, 0.0, w])
    s = kinematics_matrix(q, params)
    d = params.com_offset
    s_dot = w * np.array([[-math.sin(theta), -d * math.cos(theta)],
                          [math.cos(theta), -d * math.sin(theta)], [0.0, 0.0]])
    np.testing.assert_allclose(s.T @ mass_matrix(q, params) @ s,
                               np.diag([params.mass, params.reduced_inertia]), atol=1e-12)
    np.testing.assert_allclose(
        s.T @ (mass_matrix(q, params) @ s_dot + coriolis_matrix(q, q_dot, params) @ s), 0.0,
        atol=1e-12)
    r = params.half_track
    np.testing.assert_allclose(s.T @ input_matrix(q, params),
                               np.array([[1.0, 1.0], [r, -r]]) / params.wheel_radius, atol=1e-12)
    np.testing.assert_allclose(constraint_matrix(q, params) @ s, 0.0, atol=1e-15)


def test_integrator_matches_analytic_solution_under_constant_torque():
    """With tau_r = tau_l the cart accelerates straight: x = x0 + a t^2 / 2."""
    integrator = CartIntegrator(PAPER, substeps=3)
    state = (0.0, 0.0, 0.0, 0.0, 0.0)
    for _ in range(1000):
        state = integrator.step(state, (0.5, 0.5), 1e-3)
    a = 1.0 / PAPER.wheel_radius / PAPER.mass
    np.testing.assert_allclose(state, (a / 2, 0.0, 0.0, a, 0.0), atol=1e-12)


def test_constraint_holds_along_a_run():
    """Finite differences of the integrated pose satisfy A(q) q_dot = 0 to O(dt^2)."""
    result = run_closed_loop(PAPER, PaperLaw(PAPER, 1000.0, 100.0), Circle(),
                             (0.1, 1.0, 0.0, 0.0, 0.0), 1e-3, 3.0)
    q = result.state[:, :3]
    q_dot = (q[2:] - q[:-2]) / (2e-3)
    a = np.stack([constraint_matrix(row, PAPER)[0] for row in q[1:-1]])
    violation = np.abs(np.sum(a * q_dot, axis=1))
    speed = np.linalg.norm(q_dot[:, :2], axis=1)
    assert violation.max() < 1e-4 * max(1.0, speed.max())


def test_integrator_returns_nan_instead_of_raising_when_it_blows_up():
    integrator = CartIntegrator(PAPER)
    assert all(math.isnan(value) for value in integrator.step((0, 0, 0, 1e300, 1e300),
                                                              (1e308, -1e308), 1.0))


@pytest.mark.parametrize('params', CARTS)
def test_paper_law_is_the_matrix_form_of_eq_9(params):
    law = PaperLaw(params, 1000.0, 100.0, feedforward=True)
    for _ in range(20):
        state = (*RNG.normal(size=2), RNG.uniform(-3, 3), *RNG.normal(size=2))
        reference = Circle(2.0, 0.5, (0.5, -0.5, 1.0), params.com_offset).sample(RNG.uniform(0, 9))
        q = np.array(state[:3])
        q_dot = generalized_velocity(state, params)
        q_r = np.array(reference.pose)
        q_dot_r = np.array(world_velocity(q_r, reference.twist))
        e = q_r - q
        e[2] = wrap_angle(e[2])
        u = 1000.0 * e + 100.0 * (q_dot_r - q_dot) + np.array(reference.acceleration)
        expected = (m_bar(q, params) @ u + c_bar(q, q_dot, params) @ q_dot
                    + a_bar(q, params)[:, 0] * constraint_force(q, q_dot, params))
        np.testing.assert_allclose(law.torque(q, q_dot, reference), expected, rtol=1e-12,
                                   atol=1e-9)


@pytest.mark.parametrize('angle, wrapped', [
    (0.0, 0.0), (math.pi, math.pi), (-math.pi, math.pi), (3 * math.pi, math.pi),
    (2 * math.pi + 0.1, 0.1), (-2 * math.pi - 0.1, -0.1), (7.0, 7.0 - 2 * math.pi)])
def test_wrap_angle(angle, wrapped):
    assert wrap_angle(angle) == pytest.approx(wrapped, abs=1e-12)


def test_circle_reference_is_a_feasible_cart_motion():
    circle = Circle(2.5, 1.0, (0.0, 0.0, 0.0), com_offset=1.0)
    assert circle.sample(0.0).pose == pytest.approx((0.0, 0.0, 0.0))
    dt = 1e-5
    for t in np.linspace(0.0, 7.0, 15):
        sample = circle.sample(t)
        q_dot = np.array(world_velocity(sample.pose, sample.twist))
        assert constraint_matrix(sample.pose, PAPER) @ q_dot == pytest.approx(0.0, abs=1e-12)
        ahead = np.array(world_velocity(circle.sample(t + dt).pose, circle.sample(t + dt).twist))
        np.testing.assert_allclose((ahead - q_dot) / dt, sample.acceleration, atol=1e-4)
    # The axle starts at (-d, 0) and circles (-d, v/w); point c runs on a circle of radius
    # sqrt((v/w)^2 + d^2) about the same centre.
    poses = np.array([circle.sample(t).pose for t in np.linspace(0, 6.3, 50)])
    np.testing.assert_allclose(np.hypot(poses[:, 0] + 1.0, poses[:, 1] - 2.5),
                               math.hypot(2.5, 1.0))


@pytest.mark.parametrize('feedforward, final_bound', [(False, 3e-3), (True, 1e-3)])
def test_paper_experiment_tracks(feedforward, final_bound):
    """Section V: the cart from (0.1, 1, 0) at rest converges onto the circle."""
    result = run_closed_loop(PAPER, PaperLaw(PAPER, 1000.0, 100.0, feedforward), Circle(),
                             (0.1, 1.0, 0.0, 0.0, 0.0), 1e-3, 20.0)
    error = result.position_error
    assert not result.diverged
    assert error[-1] <= final_bound
    assert np.all(error[result.time >= 2.0] < 0.01)
    if not feedforward:
        # Without feed-forward the error settles near |q_ddot_r| / k0.
        assert error[-1] == pytest.approx(math.hypot(2.5, 1.0) / 1000.0, rel=0.1)


@pytest.mark.parametrize('inertia', [10.5, 15.0])
def test_paper_law_diverges_for_a_physical_cart(inertia):
    params = CartParameters(inertia=inertia)
    assert params.is_physical
    result = run_closed_loop(params, PaperLaw(params, 1000.0, 100.0), Circle(),
                             (0.1, 1.0, 0.0, 0.0, 0.0), 1e-3, 5.0)
    assert result.diverged


@pytest.mark.parametrize('field, value, words', [
    ('mass', 0.0, 'mass must be a finite number > 0'),
    ('mass', math.nan, 'mass must be a finite number > 0'),
    ('inertia', -1.0, 'inertia must be a finite number > 0'),
    ('wheel_radius', math.inf, 'wheel_radius must be a finite number > 0'),
    ('half_track', 0.0, 'half_track must be a finite number > 0'),
    ('com_offset', -0.1, 'com_offset must be a finite number >= 0'),
    ('inertia', 10.0, 'singular'),
])
def test_parameters_are_validated(field, value, words):
    with pytest.raises(ValueError, match=words):
        CartParameters(**{field: value})


def test_paper_numbers_are_not_a_physical_cart():
    assert PAPER.reduced_inertia == pytest.approx(-5.0)
    assert not PAPER.is_physical
