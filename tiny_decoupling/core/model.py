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

A cart under ros2_control is not driven by the torque it is commanded: its motors follow the
command with a first-order lag, and each wheel's bearing and gearbox hold it with a Coulomb
friction. :class:`CartIntegrator` adds both on request (:func:`wheel_friction` decides the
friction of a step); without them it is the paper's ideal cart, at its old cost.

The paper's printed forms, M, C, E, A, S and lambda (friction F neglected), and the reduced
model lifted back to q (:func:`generalized_velocity`, :func:`generalized_acceleration`,
:func:`body_acceleration`) are used only by the tests, to check the fast form against the
paper's equation (5). Everything here is numpy or plain floats: no ROS.
"""

from collections.abc import Sequence
from dataclasses import dataclass
import math
from typing import Optional

import numpy as np

__all__ = ['body_acceleration', 'CartIntegrator', 'CartParameters', 'constraint_force',
           'constraint_matrix', 'coriolis_matrix', 'generalized_acceleration',
           'generalized_velocity', 'input_matrix', 'kinematics_matrix', 'mass_matrix',
           'wheel_friction', 'wheel_rates']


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


def wheel_rates(v: float, w: float, params: CartParameters) -> tuple[float, float]:
    """Return the wheel rates (right, left) in rad/s of a cart moving with (v, w)."""
    r = params.half_track
    return (v + r * w) / params.wheel_radius, (v - r * w) / params.wheel_radius


# The combinations of wheel motion wheel_friction tries, once the wheels do not simply slide
# on as they turn: 0 a wheel that sticks, +1 / -1 one that slides forward / backward.
_FRICTION_MODES = ((0, 0), (0, 1), (0, -1), (1, 0), (-1, 0),
                   (1, 1), (1, -1), (-1, 1), (-1, -1))


def _sign(value: float) -> int:
    return (value > 0.0) - (value < 0.0)


def wheel_friction(rates: Sequence[float], free_rates: Sequence[float], same: float,
                   cross: float, limit: float,
                   h: float) -> tuple[float, float, bool, bool]:
    """
    Return the Coulomb friction torques (f_r, f_l) of a step, and which wheels stick.

    Over a step of ``h`` s the wheel rates go from ``rates`` to ``free_rates`` without this
    friction, and a friction torque f held over the step adds h (same f_i + cross f_j) to
    wheel i's end rate. The friction is that of the implicit (velocity-level) step: a wheel
    that ends the step turning gets ``limit`` against its end rate; one that ends it at rest
    sticks, with whatever friction of at most ``limit`` holds it there. A wheel that would
    stop within the step is thus stopped exactly, by a friction that cannot exceed what stops
    it, and one at rest stays at rest while the torque on it is less than ``limit``: the
    friction neither chatters nor does work that speeds a wheel up. For a cart with a positive
    definite mass matrix the combination found is the only one; for one without (I < m d^2)
    the first of ``_FRICTION_MODES`` that holds is taken, or if none does, the friction that
    stops both wheels, capped at ``limit``; a wheel at rest is first tried as sticking.

    Parameters
    ----------
    rates, free_rates : (float, float)
        Wheel rates (right, left) in rad/s at the start of the step, and at its end without
        Coulomb friction.
    same, cross : float
        Wheel angular acceleration per N m of torque on the same wheel and on the other one,
        (1/m +- R^2 / (I - m d^2)) / rho^2.
    limit : float
        Coulomb friction of each wheel, N m.
    h : float
        The step, s.

    """
    free_r, free_l = free_rates
    # The usual case first: both wheels turn, and go on turning through the step.
    s_r, s_l = _sign(rates[0]), _sign(rates[1])
    if s_r and s_l:
        found = _friction_of(s_r, s_l, free_r, free_l, same, cross, limit, h)
        if found is not None:
            return found
    for mode_r, mode_l in _FRICTION_MODES:
        found = _friction_of(mode_r, mode_l, free_r, free_l, same, cross, limit, h)
        if found is not None:
            return found
    # No combination holds (an indefinite mass matrix): stop what can be stopped.
    determinant = same * same - cross * cross
    if determinant == 0.0:
        return 0.0, 0.0, False, False
    f_r = -(same * free_r - cross * free_l) / (h * determinant)
    f_l = -(same * free_l - cross * free_r) / (h * determinant)
    return max(-limit, min(limit, f_r)), max(-limit, min(limit, f_l)), False, False


def _friction_of(mode_r: int, mode_l: int, free_r: float, free_l: float, same: float,
                 cross: float, limit: float,
                 h: float) -> Optional[tuple[float, float, bool, bool]]:
    """Return wheel_friction's answer if the wheels move as the modes say, else None."""
    bound = limit * (1.0 + 1e-12)
    if mode_r == mode_l == 0:  # both stick: the friction that ends both rates at zero
        determinant = same * same - cross * cross
        if determinant == 0.0:
            return None
        f_r = -(same * free_r - cross * free_l) / (h * determinant)
        f_l = -(same * free_l - cross * free_r) / (h * determinant)
        return (f_r, f_l, True, True) if abs(f_r) <= bound and abs(f_l) <= bound else None
    if mode_r == 0 or mode_l == 0:  # one sticks while the other slides
        if same == 0.0:
            return None
        slides, free_stuck, free_sliding = ((mode_l, free_r, free_l) if mode_r == 0
                                            else (mode_r, free_l, free_r))
        f_sliding = -limit * slides
        f_stuck = -(free_stuck / h + cross * f_sliding) / same
        end = free_sliding + h * (same * f_sliding + cross * f_stuck)
        if abs(f_stuck) > bound or slides * end <= 0.0:
            return None
        return ((f_stuck, f_sliding, True, False) if mode_r == 0
                else (f_sliding, f_stuck, False, True))
    f_r, f_l = -limit * mode_r, -limit * mode_l  # both slide, each on in its direction
    if (mode_r * (free_r + h * (same * f_r + cross * f_l)) > 0.0
            and mode_l * (free_l + h * (cross * f_r + same * f_l)) > 0.0):
        return f_r, f_l, False, False
    return None


class CartIntegrator:
    """
    Fixed-step RK4 of the reduced dynamics under a zero-order-hold torque command.

    Ideal (the defaults), the wheels get the command itself. With an actuator time constant
    T the torque they get lags behind it, tau_applied' = (tau_cmd - tau_applied) / T, exact
    over a step with the command held (:attr:`applied` is its state, and RK4 evaluates it at
    its stage times); with a Coulomb friction each wheel is held by that torque against its
    rotation, decided for each RK4 step by :func:`wheel_friction`, and a wheel that sticks
    ends the step at rest exactly.

    Parameters
    ----------
    params : CartParameters
        The cart.
    substeps : int
        RK4 steps per call of :meth:`step` (the command is held over all of them).
    friction : tuple of float
        Viscous coefficients (b_v, b_w) in N s and N m s (0 in the paper).
    actuator_time_constant : float
        T of the motors' first-order lag, s; 0: none.
    coulomb_friction : float
        Coulomb friction torque at each wheel, N m; 0: none.

    Attributes
    ----------
    applied : tuple of float
        With a lag: the torque (right, left) the wheels get now, N m.

    """

    def __init__(self, params: CartParameters, substeps: int = 1,
                 friction: Sequence[float] = (0.0, 0.0), actuator_time_constant: float = 0.0,
                 coulomb_friction: float = 0.0) -> None:
        if substeps < 1:
            raise ValueError(f'substeps must be >= 1, got {substeps!r}')
        for name, value in (('actuator_time_constant', actuator_time_constant),
                            ('coulomb_friction', coulomb_friction)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'{name} must be a finite number >= 0, got {value!r}')
        self.params = params
        self.substeps = int(substeps)
        self.friction = (float(friction[0]), float(friction[1]))
        self.actuator_time_constant = float(actuator_time_constant)
        self.coulomb_friction = float(coulomb_friction)
        self.applied = (0.0, 0.0)
        self._driven = self.actuator_time_constant > 0.0 or self.coulomb_friction > 0.0
        self._constants_of = None  # the params that _constants are of

    def applied_torque(self, command: Sequence[float]) -> tuple[float, float]:
        """Return the torque the wheels get under ``command``: itself, or the lagged one."""
        if self.actuator_time_constant > 0.0:
            return self.applied
        return (command[0], command[1])

    def step(self, state: Sequence[float], torque: Sequence[float],
             period: float) -> tuple[float, float, float, float, float]:
        """
        Advance a state (x, y, theta, v, w) by ``period`` seconds; return the new one.

        ``torque`` is the command (right, left), held over the period. A state that blows up
        comes back as NaNs rather than raising.

        See Also
        --------
        body_acceleration : the reduced dynamics this integrates, written out.

        """
        if self._driven:
            return self._driven_step(state, torque, period)
        p = self.params
        if p is not self._constants_of:  # the cart's constants, derived once
            self._constants_of = p
            self._constants = (p.com_offset, p.wheel_radius, p.half_track, 1.0 / p.mass,
                               1.0 / p.reduced_inertia)
        d, rho, half_track, inv_m, inv_j = self._constants
        b_v, b_w = self.friction
        # Under a held torque the wheel force and yaw moment are constant over the period.
        force = (torque[0] + torque[1]) / rho
        moment = half_track * (torque[0] - torque[1]) / rho
        cos, sin = math.cos, math.sin
        h = period / self.substeps
        half, sixth = 0.5 * h, h / 6.0
        x, y, th, v, w = state
        if not (b_v or b_w):
            # Without viscous friction the accelerations a = F / m and b = M / (I - m d^2) are
            # the same at the four stages: the same RK4, its repeated stages folded (v and w
            # are then exact).
            a, b = force * inv_m, moment * inv_j
            dv, dw = sixth * (a + 2.0 * a + 2.0 * a + a), sixth * (b + 2.0 * b + 2.0 * b + b)
            half_a, half_b, h_a, h_b = half * a, half * b, h * a, h * b
            try:
                for _ in range(self.substeps):
                    v2, w2 = v + half_a, w + half_b  # the second stage's, and the third's
                    v4, w4 = v + h_a, w + h_b
                    th2, th3 = th + half * w, th + half * w2
                    th4 = th + h * w2
                    c1, s1, c2, s2 = cos(th), sin(th), cos(th2), sin(th2)
                    c3, s3, c4, s4 = cos(th3), sin(th3), cos(th4), sin(th4)
                    x += sixth * ((v * c1 - d * w * s1) + 2.0 * (v2 * c2 - d * w2 * s2)
                                  + 2.0 * (v2 * c3 - d * w2 * s3) + (v4 * c4 - d * w4 * s4))
                    y += sixth * ((v * s1 + d * w * c1) + 2.0 * (v2 * s2 + d * w2 * c2)
                                  + 2.0 * (v2 * s3 + d * w2 * c3) + (v4 * s4 + d * w4 * c4))
                    th += sixth * (w + 2.0 * w2 + 2.0 * w2 + w4)
                    v += dv
                    w += dw
            except (ValueError, OverflowError):  # cos(inf): the state has blown up
                return (math.nan,) * 5
            return (x, y, th, v, w)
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

    def _driven_step(self, state: Sequence[float], torque: Sequence[float],
                     period: float) -> tuple[float, float, float, float, float]:
        """Do :meth:`step` with the actuator lag and the Coulomb friction."""
        p = self.params
        rho, r = p.wheel_radius, p.half_track
        b_v, b_w = self.friction
        inv_m, inv_j = 1.0 / p.mass, 1.0 / p.reduced_inertia
        h = period / self.substeps
        command_r, command_l = torque
        lag, coulomb = self.actuator_time_constant, self.coulomb_friction
        if lag > 0.0:
            # tau(t) = tau_cmd + (tau_0 - tau_cmd) exp(-t / T): at the RK4 stage times 0,
            # h/2 and h, and (for the friction's decision) its mean over the step.
            decay_half, decay = math.exp(-0.5 * h / lag), math.exp(-h / lag)
            mean = -lag * math.expm1(-h / lag) / h
            applied_r, applied_l = self.applied
        else:
            decay_half = decay = mean = 0.0
            applied_r, applied_l = command_r, command_l
        same = (inv_m + r * r * inv_j) / (rho * rho)
        cross = (inv_m - r * r * inv_j) / (rho * rho)
        state = tuple(state)
        try:
            for _ in range(self.substeps):
                v, w = state[3], state[4]
                gap_r, gap_l = applied_r - command_r, applied_l - command_l
                stages = [(applied_r, applied_l),
                          (command_r + gap_r * decay_half, command_l + gap_l * decay_half)]
                applied_r, applied_l = command_r + gap_r * decay, command_l + gap_l * decay
                stages.append((applied_r, applied_l))
                f_r = f_l = 0.0
                stuck_r = stuck_l = False
                if coulomb > 0.0:
                    mean_r, mean_l = command_r + gap_r * mean, command_l + gap_l * mean
                    v_free = v + h * ((mean_r + mean_l) / rho - b_v * v) * inv_m
                    w_free = w + h * (r * (mean_r - mean_l) / rho - b_w * w) * inv_j
                    f_r, f_l, stuck_r, stuck_l = wheel_friction(
                        wheel_rates(v, w, p), wheel_rates(v_free, w_free, p), same, cross,
                        coulomb, h)
                if stuck_r and stuck_l and v == 0.0 and w == 0.0:
                    continue  # held at rest: not even rounding moves it
                forces = [((right + left + f_r + f_l) / rho, r * (right - left + f_r - f_l) / rho)
                          for right, left in stages]
                state = _rk4_varying(state, forces, h, p.com_offset, b_v, b_w, inv_m, inv_j)
                if stuck_r or stuck_l:
                    # A wheel that sticks ends the step at rest, exactly: no creep, no chatter.
                    right, left = wheel_rates(state[3], state[4], p)
                    right, left = (0.0 if stuck_r else right), (0.0 if stuck_l else left)
                    state = (*state[:3], 0.5 * rho * (right + left),
                             0.5 * rho * (right - left) / r)
        except (ValueError, OverflowError):  # cos(inf): the state has blown up
            return (math.nan,) * 5
        self.applied = (applied_r, applied_l)
        return state


def _rk4_varying(state: Sequence[float], forces: Sequence[tuple[float, float]], h: float,
                 d: float, b_v: float, b_w: float, inv_m: float,
                 inv_j: float) -> tuple[float, float, float, float, float]:
    """
    Return one RK4 step of CartIntegrator.step's dynamics under a torque that varies.

    ``forces`` holds the (force, moment) at the stages' times: the start, half-way (both
    middle stages), the end.
    """
    (force1, moment1), (force2, moment2), (force4, moment4) = forces
    cos, sin = math.cos, math.sin
    half, sixth = 0.5 * h, h / 6.0
    x, y, th, v, w = state
    v1, w1 = v, w
    a1, b1 = (force1 - b_v * v1) * inv_m, (moment1 - b_w * w1) * inv_j
    c1, s1 = cos(th), sin(th)
    v2, w2, th2 = v + half * a1, w + half * b1, th + half * w1
    a2, b2 = (force2 - b_v * v2) * inv_m, (moment2 - b_w * w2) * inv_j
    c2, s2 = cos(th2), sin(th2)
    v3, w3, th3 = v + half * a2, w + half * b2, th + half * w2
    a3, b3 = (force2 - b_v * v3) * inv_m, (moment2 - b_w * w3) * inv_j
    c3, s3 = cos(th3), sin(th3)
    v4, w4, th4 = v + h * a3, w + h * b3, th + h * w3
    a4, b4 = (force4 - b_v * v4) * inv_m, (moment4 - b_w * w4) * inv_j
    c4, s4 = cos(th4), sin(th4)
    return (x + sixth * ((v1 * c1 - d * w1 * s1) + 2.0 * (v2 * c2 - d * w2 * s2)
                         + 2.0 * (v3 * c3 - d * w3 * s3) + (v4 * c4 - d * w4 * s4)),
            y + sixth * ((v1 * s1 + d * w1 * c1) + 2.0 * (v2 * s2 + d * w2 * c2)
                         + 2.0 * (v3 * s3 + d * w3 * c3) + (v4 * s4 + d * w4 * c4)),
            th + sixth * (w1 + 2.0 * w2 + 2.0 * w3 + w4),
            v + sixth * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
            w + sixth * (b1 + 2.0 * b2 + 2.0 * b3 + b4))
