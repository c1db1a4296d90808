"""
Lagrangian model of the nonholonomic differential-drive platform (paper, section II).

Generalised coordinates q = (x, y, theta): (x, y) is the point c at distance d ahead of the
wheel axle, theta the heading. The wheels roll without slipping, A(q) q_dot = 0 with
A = [-sin theta, cos theta, -d], so q_dot = S(q) (v, w) where v is the forward speed of the
axle and w the yaw rate. Multiplying the equation of motion (5) by S^T removes the
constraint force and leaves the reduced dynamics

    m v_dot = (tau_r + tau_l) / rho
    (I - m d^2) w_dot = R (tau_r - tau_l) / rho

which :class:`CartIntegrator` integrates on the state (x, y, theta, v, w), inlined. M is
positive definite only if I > m d^2; the paper's numbers (m = 10, I = 5, d = 1) are not a
physical cart.

The paper's printed forms, M, C, E, A, S and lambda (friction F neglected), and the reduced
model lifted back to q (:func:`generalized_velocity`, :func:`generalized_acceleration`,
:func:`body_acceleration`) are used only by the tests, to check the fast form against the
paper's equation (5). Everything here is numpy or plain floats: no ROS.
"""

from collections.abc import Sequence
from dataclasses import dataclass
import math

import numpy as np

__all__ = ['body_acceleration', 'CartIntegrator', 'CartParameters', 'constraint_force',
           'constraint_matrix', 'coriolis_matrix', 'generalized_acceleration',
           'generalized_velocity', 'input_matrix', 'kinematics_matrix', 'mass_matrix']


@dataclass(frozen=True)
class CartParameters:
    """
    Physical parameters of the cart, validated on construction.

    Parameters
    ----------
    mass : float
        m, kg.
    inertia : float
        I, moment of inertia about point c, kg m^2.
    wheel_radius : float
        rho, m.
    half_track : float
        R, distance from the cart's centre line to each wheel, m.
    com_offset : float
        d, distance of point c ahead of the wheel axle, m.

    """

    mass: float = 10.0
    inertia: float = 5.0
    wheel_radius: float = 0.05
    half_track: float = 0.5
    com_offset: float = 1.0

    def __post_init__(self):
        for name in ('mass', 'inertia', 'wheel_radius', 'half_track'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be a finite number > 0, got {value!r}')
        if not (math.isfinite(self.com_offset) and self.com_offset >= 0.0):
            raise ValueError(
                f'com_offset must be a finite number >= 0, got {self.com_offset!r}')
        if math.isclose(self.reduced_inertia, 0.0, abs_tol=1e-12 * self.inertia):
            raise ValueError(
                f'inertia must differ from mass*com_offset^2 = {self.mass * self.com_offset**2!r}'
                ' (the mass matrix is singular there)')

    @property
    def reduced_inertia(self) -> float:
        """I - m d^2: the yaw inertia of the reduced dynamics (about the wheel axle)."""
        return self.inertia - self.mass * self.com_offset ** 2

    @property
    def is_physical(self) -> bool:
        """Say whether the mass matrix M is positive definite (I > m d^2)."""
        return self.reduced_inertia > 0.0


# The paper's printed forms: the tests check the fast forms against these.

def mass_matrix(q: Sequence[float], params: CartParameters) -> np.ndarray:
    """
    Return the paper's M(q), 3x3.

    See Also
    --------
    body_acceleration : the reduced dynamics, with S^T M S = diag(m, I - m d^2).

    """
    m, d, s, c = params.mass, params.com_offset, math.sin(q[2]), math.cos(q[2])
    return np.array([[m, 0.0, m * d * s], [0.0, m, -m * d * c],
                     [m * d * s, -m * d * c, params.inertia]])


def coriolis_matrix(q: Sequence[float], q_dot: Sequence[float],
                    params: CartParameters) -> np.ndarray:
    """Return the paper's C(q, q_dot), 3x3."""
    md_w = params.mass * params.com_offset * q_dot[2]
    return np.array([[0.0, 0.0, md_w * math.cos(q[2])], [0.0, 0.0, md_w * math.sin(q[2])],
                     [0.0, 0.0, 0.0]])


def input_matrix(q: Sequence[float], params: CartParameters) -> np.ndarray:
    """
    Return the paper's E(q), 3x2: the generalised forces of (tau_r, tau_l).

    See Also
    --------
    body_acceleration : the reduced dynamics, with S^T E = [[1, 1], [R, -R]] / rho.

    """
    c, s, rho, r = math.cos(q[2]), math.sin(q[2]), params.wheel_radius, params.half_track
    return np.array([[c, c], [s, s], [r, -r]]) / rho


def constraint_matrix(q: Sequence[float], params: CartParameters) -> np.ndarray:
    """Return the paper's A(q), 1x3: A q_dot = 0 is the no-side-slip constraint (1)."""
    return np.array([[-math.sin(q[2]), math.cos(q[2]), -params.com_offset]])


def kinematics_matrix(q: Sequence[float], params: CartParameters) -> np.ndarray:
    """Return the paper's S(q), 3x2, with q_dot = S(q) (v, w) (7): the null space of A(q)."""
    c, s, d = math.cos(q[2]), math.sin(q[2]), params.com_offset
    return np.array([[c, -d * s], [s, d * c], [0.0, 1.0]])


def constraint_force(q: Sequence[float], q_dot: Sequence[float],
                     params: CartParameters) -> float:
    """Return the paper's lambda = -m (x_dot cos + y_dot sin) theta_dot: the wheels' side force."""
    c, s = math.cos(q[2]), math.sin(q[2])
    return -params.mass * (q_dot[0] * c + q_dot[1] * s) * q_dot[2]


def generalized_velocity(state: Sequence[float], params: CartParameters) -> np.ndarray:
    """Return q_dot = S(q) (v, w) of a state (x, y, theta, v, w), as a numpy 3-vector."""
    return kinematics_matrix(state, params) @ np.asarray(state[3:5], dtype=float)


def generalized_acceleration(state: Sequence[float], torque: Sequence[float],
                             params: CartParameters) -> np.ndarray:
    """
    Return q_ddot of the reduced dynamics: d/dt (S(q) nu) = S_dot nu + S nu_dot.

    Used to check the reduced model against the full equation of motion (5).
    """
    _, _, theta, v, w = state
    d = params.com_offset
    v_dot, w_dot = body_acceleration(v, w, torque, params)
    c, s = math.cos(theta), math.sin(theta)
    return np.array([-s * w * v - d * c * w * w + c * v_dot - d * s * w_dot,
                     c * w * v - d * s * w * w + s * v_dot + d * c * w_dot, w_dot])


def body_acceleration(v: float, w: float, torque: Sequence[float], params: CartParameters,
                      friction: Sequence[float] = (0.0, 0.0)) -> tuple[float, float]:
    """
    Return (v_dot, w_dot) of the reduced dynamics S^T M S nu_dot = S^T E tau.

    ``friction`` holds viscous coefficients (b_v, b_w) acting on v and w (0 in the paper).

    See Also
    --------
    CartIntegrator.step : integrates these, inlined.
    mass_matrix, input_matrix : the printed M and E, whose S^T M S and S^T E these invert.

    """
    tau_r, tau_l = torque
    rho = params.wheel_radius
    # m v_dot = (tau_r + tau_l) / rho - b_v v
    v_dot = ((tau_r + tau_l) / rho - friction[0] * v) / params.mass
    # (I - m d^2) w_dot = R (tau_r - tau_l) / rho - b_w w
    w_dot = (params.half_track * (tau_r - tau_l) / rho - friction[1] * w) / params.reduced_inertia
    return v_dot, w_dot


class CartIntegrator:
    """
    Fixed-step RK4 of the reduced dynamics under a zero-order-hold torque.

    Parameters
    ----------
    params : CartParameters
        The cart.
    substeps : int
        RK4 steps per call of :meth:`step` (the torque is held over all of them).
    friction : tuple of float
        Viscous coefficients (b_v, b_w) in N s and N m s (0 in the paper).

    """

    def __init__(self, params: CartParameters, substeps: int = 1,
                 friction: Sequence[float] = (0.0, 0.0)) -> None:
        if substeps < 1:
            raise ValueError(f'substeps must be >= 1, got {substeps!r}')
        self.params = params
        self.substeps = int(substeps)
        self.friction = (float(friction[0]), float(friction[1]))

    def step(self, state: Sequence[float], torque: Sequence[float],
             period: float) -> tuple[float, float, float, float, float]:
        """
        Advance a state (x, y, theta, v, w) by ``period`` seconds; return the new one.

        A state that blows up comes back as NaNs rather than raising.

        See Also
        --------
        body_acceleration : the reduced dynamics this integrates, written out.

        """
        p = self.params
        d = p.com_offset
        b_v, b_w = self.friction
        # Under a held torque the wheel force and yaw moment are constant over the period.
        force = (torque[0] + torque[1]) / p.wheel_radius
        moment = p.half_track * (torque[0] - torque[1]) / p.wheel_radius
        inv_m, inv_j = 1.0 / p.mass, 1.0 / p.reduced_inertia
        cos, sin = math.cos, math.sin
        h = period / self.substeps
        half, sixth = 0.5 * h, h / 6.0
        x, y, th, v, w = state
        try:
            for _ in range(self.substeps):
                # Classical RK4, written out: the derivative depends on (theta, v, w) only,
                #   x_dot = v cos - d w sin, y_dot = v sin + d w cos, theta_dot = w,
                #   v_dot = (F - b_v v) / m, w_dot = (M - b_w w) / (I - m d^2).
                v1, w1 = v, w
                a1, b1 = (force - b_v * v1) * inv_m, (moment - b_w * w1) * inv_j
                c1, s1 = cos(th), sin(th)
                v2, w2, th2 = v + half * a1, w + half * b1, th + half * w1
                a2, b2 = (force - b_v * v2) * inv_m, (moment - b_w * w2) * inv_j
                c2, s2 = cos(th2), sin(th2)
                v3, w3, th3 = v + half * a2, w + half * b2, th + half * w2
                a3, b3 = (force - b_v * v3) * inv_m, (moment - b_w * w3) * inv_j
                c3, s3 = cos(th3), sin(th3)
                v4, w4, th4 = v + h * a3, w + h * b3, th + h * w3
                a4, b4 = (force - b_v * v4) * inv_m, (moment - b_w * w4) * inv_j
                c4, s4 = cos(th4), sin(th4)
                x += sixth * ((v1 * c1 - d * w1 * s1) + 2.0 * (v2 * c2 - d * w2 * s2)
                              + 2.0 * (v3 * c3 - d * w3 * s3) + (v4 * c4 - d * w4 * s4))
                y += sixth * ((v1 * s1 + d * w1 * c1) + 2.0 * (v2 * s2 + d * w2 * c2)
                              + 2.0 * (v3 * s3 + d * w3 * c3) + (v4 * s4 + d * w4 * c4))
                th += sixth * (w1 + 2.0 * w2 + 2.0 * w3 + w4)
                v += sixth * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
                w += sixth * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        except (ValueError, OverflowError):  # cos(inf): the state has blown up
            return (math.nan,) * 5
        return (x, y, th, v, w)
