"""
Tracking laws: wheel torques that make the cart follow a reference cart (paper, section IV).

The paper's two-loop law: the inner loop cancels the Coriolis and constraint terms of the
decoupled dynamics (9), the outer loop injects a PD term on the error of q = (x, y, theta):

    tau = M_bar(q) u + C_bar(q, q_dot) q_dot + A_bar(q) lambda(q, q_dot)
    u   = k0 (q_r - q) + k1 (q_dot_r - q_dot)  [+ q_ddot_r, feed-forward, optional]

with the heading error wrapped to (-pi, pi]. Equivalently tau = psi(q) (M u + C q_dot +
A^T lambda), which is how :meth:`PaperLaw.torque` evaluates it, in plain floats; the
matrices as printed (:mod:`tiny_decoupling.core.decoupling`) only check it in the tests.
"""

from collections.abc import Sequence
import math

import numpy as np

from tiny_decoupling.core.model import CartParameters
from tiny_decoupling.core.trajectory import ReferenceSample

__all__ = ['delay_margin', 'friction_torque', 'IoLinearizationLaw', 'LAWS', 'PaperLaw',
           'reference_acceleration', 'saturate', 'world_velocity', 'wrap_angle']

_TWO_PI = 2.0 * math.pi


def wrap_angle(angle: float | np.ndarray) -> float | np.ndarray:
    """
    Wrap an angle, or each angle of an array or sequence, to (-pi, pi]: angle - 2 pi k, exact.

    A float for a float, so that the laws pay no numpy call a step; an array gets the very
    same values.
    """
    if type(angle) is float or not isinstance(angle, (np.ndarray, list, tuple)):
        wrapped = math.remainder(angle, _TWO_PI)
        return math.pi if wrapped == -math.pi else wrapped
    # fmod is exact, and so is the shift by 2 pi of a remainder beyond pi (Sterbenz).
    wrapped = np.fmod(np.asarray(angle, dtype=float), _TWO_PI)
    wrapped = np.where(wrapped > np.pi, wrapped - _TWO_PI, wrapped)
    return np.where(wrapped <= -np.pi, wrapped + _TWO_PI, wrapped)


def saturate(torque: Sequence[float], limit: float | None) -> tuple[float, float]:
    """Clamp each wheel's torque to [-limit, limit] (no limit if ``limit`` is 0 or None)."""
    if not limit:
        return torque
    return (min(limit, max(-limit, torque[0])), min(limit, max(-limit, torque[1])))


def world_velocity(pose: Sequence[float], twist: Sequence[float]) -> tuple[float, float, float]:
    """Return q_dot = (x_dot, y_dot, theta_dot) of a pose and its REP-105 body twist."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return (twist[0] * c - twist[1] * s, twist[0] * s + twist[1] * c, twist[2])


def reference_acceleration(pose: Sequence[float], twist: Sequence[float],
                           previous: Sequence[float] | None,
                           dt: float) -> tuple[float, float, float]:
    """
    Return the world-frame q_ddot of a reference from its twist and the one ``dt`` s earlier.

    For a body twist (v_x, v_y, w) with rates (a_x, a_y, alpha):
    q_ddot = R(theta) (a_x - w v_y, a_y + w v_x), theta_ddot = alpha. Without an earlier
    twist (``previous`` None or ``dt`` <= 0) the rates are taken as zero.
    """
    v_x, v_y, w = twist
    if previous is None or dt <= 0.0:
        a_x, a_y, alpha = 0.0 - w * v_y, 0.0 + w * v_x, 0.0
    else:
        a_x = (v_x - previous[0]) / dt - w * v_y
        a_y = (v_y - previous[1]) / dt + w * v_x
        alpha = (w - previous[2]) / dt
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return (a_x * c - a_y * s, a_x * s + a_y * c, alpha)


def delay_margin(k0: float, k1: float) -> float:
    """
    Return the loop delay (s) the outer loop's PD tolerates.

    The error dynamics e_ddot = -k0 e - k1 e_dot, fed back tau seconds late, are unstable for
    tau above it. The loop gain (k1 s + k0) / s^2 crosses 1 at w_c, where
    w^4 = k1^2 w^2 + k0^2; the phase margin there is atan2(k1 w_c, k0), and a delay tau takes
    w_c tau of it. Infinite when k0 = k1 = 0 (no feedback).
    """
    if k0 <= 0.0 and k1 <= 0.0:
        return math.inf
    crossover = math.sqrt(0.5 * (k1 * k1 + math.sqrt(k1 ** 4 + 4.0 * k0 * k0)))
    return math.atan2(k1 * crossover, k0) / crossover


# Wheel rate (rad/s) below which the Coulomb friction compensated for ramps down to zero, so
# that a cart asked to stand still is not pushed one way and the other.
COULOMB_RAMP = 0.05


def friction_torque(params: CartParameters, v: float, w: float,
                    viscous: Sequence[float] = (0.0, 0.0),
                    coulomb: float = 0.0) -> tuple[float, float]:
    """
    Return the wheel torques (tau_r, tau_l) that cancel the cart's friction at (v, w).

    The friction is that of the plant's model: viscous b_v on the axle speed v and b_w on
    the yaw rate w, m v_dot = (tau_r + tau_l)/rho - b_v v and (I - m d^2) w_dot =
    R (tau_r - tau_l)/rho - b_w w, and a Coulomb torque tau_c at each wheel against its
    rate (v +/- R w)/rho, ramped linearly to zero below COULOMB_RAMP. Evaluated at the
    reference's (v, w) it is a feed-forward: smooth, with no measurement noise in it.
    """
    rho, half_track = params.wheel_radius, params.half_track
    forward = 0.5 * rho * viscous[0] * v
    turning = 0.5 * rho * viscous[1] * w / half_track
    torques = [forward + turning, forward - turning]
    if coulomb > 0.0:
        for index, rate in enumerate(((v + half_track * w) / rho, (v - half_track * w) / rho)):
            torques[index] += coulomb * max(-1.0, min(1.0, rate / COULOMB_RAMP))
    return torques[0], torques[1]


class PaperLaw:
    """
    The paper's decoupling law (eqs. 9-12) with gains H0 = k0 I, H1 = k1 I.

    Parameters
    ----------
    params : CartParameters
        The controller's model of the cart (may differ from the plant).
    k0, k1 : float
        Position and velocity gains (1/s^2, 1/s).
    feedforward : bool
        Add the reference acceleration q_ddot_r to u (the paper omits it).

    """

    name = 'paper'

    def __init__(self, params: CartParameters, k0: float, k1: float,
                 feedforward: bool = False) -> None:
        self.params = params
        self.k0, self.k1, self.feedforward = float(k0), float(k1), bool(feedforward)

    def torque(self, q: Sequence[float], q_dot: Sequence[float],
               reference: ReferenceSample) -> tuple[float, float]:
        """
        Return the wheel torques (tau_r, tau_l) in N m: tau = psi (M u + C q_dot + A^T lambda).

        Parameters
        ----------
        q, q_dot : sequence of float
            The cart's (x, y, theta) and its time derivative.
        reference : ReferenceSample
            The target pose, twist and acceleration.

        See Also
        --------
        tiny_decoupling.core.decoupling.m_bar : M_bar as printed; M_bar u + C_bar q_dot +
            A_bar lambda (with c_bar, a_bar and model.constraint_force) is what this inlines.

        """
        p = self.params
        m, d, inertia = p.mass, p.com_offset, p.inertia
        k0, k1 = self.k0, self.k1
        x_r, y_r, theta_r = reference.pose
        v_r, lateral_r, w_r = reference.twist
        c_r, s_r = math.cos(theta_r), math.sin(theta_r)  # q_dot_r: world_velocity, inlined
        u0 = k0 * (x_r - q[0]) + k1 * (v_r * c_r - lateral_r * s_r - q_dot[0])
        u1 = k0 * (y_r - q[1]) + k1 * (v_r * s_r + lateral_r * c_r - q_dot[1])
        heading_error = math.remainder(theta_r - q[2], _TWO_PI)  # wrap_angle, inlined
        if heading_error == -math.pi:
            heading_error = math.pi
        u2 = k0 * heading_error + k1 * (w_r - q_dot[2])
        if self.feedforward:
            a = reference.acceleration
            u0, u1, u2 = u0 + a[0], u1 + a[1], u2 + a[2]
        c, s = math.cos(q[2]), math.sin(q[2])
        w = q_dot[2]
        lam = -m * (q_dot[0] * c + q_dot[1] * s) * w
        # f = M u + C q_dot + A^T lambda, the generalised force the law asks for.
        md = m * d
        f1 = m * u0 + md * s * u2 + md * w * w * c - s * lam
        f2 = m * u1 - md * c * u2 + md * w * w * s + c * lam
        f3 = md * s * u0 - md * c * u1 + inertia * u2 - d * lam
        # tau = psi f: psi is the left inverse of E.
        along = 0.5 * p.wheel_radius * (c * f1 + s * f2)
        turn = 0.5 * p.wheel_radius * f3 / p.half_track
        return (along + turn, along - turn)


class IoLinearizationLaw:
    """
    Exact input-output linearization of point c: the paper's two loops, made exact.

    Inner loop: the acceleration of p = (x, y) is an invertible affine map of the torques,
    p_ddot = J(theta) D^-1 B tau + J_dot nu, with J = [[cos, -d sin], [sin, d cos]]
    (det J = d), D = S^T M S = diag(m, I - m d^2) and B = S^T E = [[1, 1], [R, -R]] / rho.
    Inverting it makes p_ddot = a for any a. Outer loop: a = k0 e + k1 e_dot [+ p_ddot_r],
    so the position error obeys e_ddot + k1 e_dot + k0 e = 0 exactly; the heading is left
    as internal dynamics. Needs d > 0. Parameters as for :class:`PaperLaw`, except that
    feed-forward is on by default.

    See Also
    --------
    tiny_decoupling.core.model.body_acceleration : nu_dot = D^-1 B tau, which this inverts.

    """

    name = 'io_linearization'

    def __init__(self, params: CartParameters, k0: float, k1: float,
                 feedforward: bool = True) -> None:
        if params.com_offset <= 0.0:
            raise ValueError('com_offset must be > 0 for law io_linearization: the position '
                             'of point c is not controllable through the torques when d = 0')
        self.params = params
        self.k0, self.k1, self.feedforward = float(k0), float(k1), bool(feedforward)

    def torque(self, q: Sequence[float], q_dot: Sequence[float],
               reference: ReferenceSample) -> tuple[float, float]:
        """Return the wheel torques (tau_r, tau_l) in N m; arguments as for PaperLaw.torque."""
        p = self.params
        d = p.com_offset
        q_r = reference.pose
        q_dot_r = world_velocity(q_r, reference.twist)
        a = [self.k0 * (q_r[i] - q[i]) + self.k1 * (q_dot_r[i] - q_dot[i]) for i in range(2)]
        if self.feedforward:
            a = [a[i] + reference.acceleration[i] for i in range(2)]
        c, s = math.cos(q[2]), math.sin(q[2])
        w = q_dot[2]
        v = q_dot[0] * c + q_dot[1] * s  # forward speed of the axle
        # Remove J_dot nu = w (-v s - d w c, v c - d w s), then invert J.
        a_x = a[0] + v * w * s + d * w * w * c
        a_y = a[1] - v * w * c + d * w * w * s
        v_dot = c * a_x + s * a_y
        w_dot = (-s * a_x + c * a_y) / d
        # tau = B^-1 D nu_dot.
        force, moment = p.mass * v_dot, p.reduced_inertia * w_dot
        half = 0.5 * p.wheel_radius
        return (half * (force + moment / p.half_track), half * (force - moment / p.half_track))


LAWS = {law.name: law for law in (PaperLaw, IoLinearizationLaw)}
