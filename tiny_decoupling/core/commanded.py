"""
References driven from outside: a reference cart that follows velocity commands.

The fixed shapes of :mod:`tiny_decoupling.core.trajectory` are functions of time. The
references here change with what arrives: velocity commands (:class:`TwistReference`, as
teleop or a Nav2 controller sends on ``cmd_vel``) or paths
(:class:`tiny_decoupling.core.path_following.PathReference`, as a Nav2 planner sends).
Both are a :class:`PlannedMotion`: between inputs the motion is a known function of time
(a plan), and an input replaces the plan from the reference's current time on, starting from
the state the old plan had reached then, so the pose and the velocities never jump.

- :meth:`PlannedMotion.sample` ``(t)`` is for non-decreasing t, and the same t gives the same
  sample; an input at a time before the newest sample (which is already published) takes
  effect at that newest time. A t earlier than that is answered by the plan in force then.
- :meth:`PlannedMotion.preview` samples without moving the current time (to draw the plan).
- The motion respects :class:`MotionLimits` (|v|, |w|, |v_dot|, |w_dot|).
- The same inputs at the same times give the same samples: no wall clock, no randomness.

The state of the reference cart is that of its axle (:class:`AxleState`); the sample is that
of its point c, ``com_offset`` ahead, as for every reference (:func:`point_c_sample`). No ROS.
"""

from bisect import bisect_right
from dataclasses import dataclass, fields
import math
from typing import List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from tiny_decoupling.core.trajectory import ReferenceSample

__all__ = ['AxleState', 'axle_at_rest', 'MotionLimits', 'PlannedMotion', 'point_c_sample',
           'Rest', 'TwistReference']

# 8-point Gauss-Legendre nodes and weights on [-1, 1], as plain floats.
_GAUSS_NODES, _GAUSS_WEIGHTS = (tuple(float(x) for x in array)
                                for array in np.polynomial.legendre.leggauss(8))


@dataclass(frozen=True)
class MotionLimits:
    """
    The velocity and acceleration limits of a reference cart (all > 0).

    Attributes
    ----------
    max_linear_velocity : float
        |v| of the axle, m/s.
    max_angular_velocity : float
        |w|, rad/s.
    max_linear_acceleration : float
        |v_dot|, m/s^2.
    max_angular_acceleration : float
        |w_dot|, rad/s^2.

    """

    max_linear_velocity: float = 1.0
    max_angular_velocity: float = 1.0
    max_linear_acceleration: float = 1.0
    max_angular_acceleration: float = 2.0

    def __post_init__(self):
        for field in fields(self):
            value = getattr(self, field.name)
            try:
                number = float(value)
            except (TypeError, ValueError):
                number = math.nan
            if not (math.isfinite(number) and number > 0.0):
                raise ValueError(f'{field.name} must be a finite number > 0, got {value!r}')
            object.__setattr__(self, field.name, number)

    def clip(self, v: float, w: float) -> Tuple[float, float]:
        """
        Return the command (v, w) scaled into the velocity limits, keeping its turn radius.

        Both are scaled by the same factor, so the cart drives the arc that was asked for,
        only slower (clipping each alone would change the radius v / w).
        """
        scale = 1.0
        if abs(v) > self.max_linear_velocity:
            scale = self.max_linear_velocity / abs(v)
        if abs(w) * scale > self.max_angular_velocity:
            scale = self.max_angular_velocity / abs(w)
        return v * scale, w * scale


class AxleState(NamedTuple):
    """The reference cart's axle centre: pose, body velocities and their rates."""

    x: float
    y: float
    theta: float
    v: float
    w: float
    ax: float     # world-frame acceleration of the axle centre, m/s^2
    ay: float
    w_dot: float  # rad/s^2


def point_c_sample(state: AxleState, com_offset: float) -> ReferenceSample:
    """
    Return the reference sample of point c, ``com_offset`` ahead of the axle of ``state``.

    Pose (p_axle + d (cos, sin), theta), twist (v, d w, w) and world-frame acceleration
    (a_axle + d (w_dot (-sin, cos) - w^2 (cos, sin)), w_dot).
    """
    d = com_offset
    c, s = math.cos(state.theta), math.sin(state.theta)
    w, w_dot = state.w, state.w_dot
    return ReferenceSample(
        pose=(state.x + d * c, state.y + d * s, state.theta),
        twist=(state.v, d * w, w),
        acceleration=(state.ax - d * (w_dot * s + w * w * c),
                      state.ay + d * (w_dot * c - w * w * s), w_dot))


def axle_at_rest(pose: Sequence[float], com_offset: float) -> AxleState:
    """Return the axle at rest of a cart whose point c is at ``pose`` = (x, y, theta)."""
    try:
        x, y, theta = (float(value) for value in pose)
    except (TypeError, ValueError):
        x = y = theta = math.nan
    if not all(map(math.isfinite, (x, y, theta))):
        raise ValueError(f'initial_pose must be 3 finite numbers [x, y, theta], got {pose!r}')
    return AxleState(x - com_offset * math.cos(theta), y - com_offset * math.sin(theta), theta,
                     0.0, 0.0, 0.0, 0.0, 0.0)


def stopped(state: AxleState) -> AxleState:
    """Return ``state`` with its velocities and accelerations zero."""
    return AxleState(state.x, state.y, state.theta, 0.0, 0.0, 0.0, 0.0, 0.0)


class Rest:
    """A plan that stays at one pose, at rest, for ever."""

    def __init__(self, state: AxleState, start: float = -math.inf):
        self._state = stopped(state)
        self.rest_time = start

    def state(self, t: float) -> AxleState:
        """Return the pose at rest (at any time)."""
        return self._state


def _finite_time(t: float) -> float:
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f'time must be finite, got {t!r}')
    return t


class PlannedMotion:
    """
    A reference cart whose motion is planned from its inputs: the base of the driven shapes.

    A subclass installs a new plan (anything with ``state(t) -> AxleState`` and
    ``rest_time``, the time from which it stands still) with :meth:`_install` when an input
    arrives. The last :attr:`HISTORY` plans are kept, so that a sample for a time before the
    newest input is still answered by the plan in force then.
    """

    HISTORY = 16

    def __init__(self, com_offset: float, plan) -> None:
        com_offset = float(com_offset)
        if not (math.isfinite(com_offset) and com_offset >= 0.0):
            raise ValueError(f'com_offset must be a finite number >= 0, got {com_offset!r}')
        self.com_offset = com_offset
        self._starts: List[float] = [-math.inf]
        self._plans: list = [plan]
        self._time = -math.inf

    @property
    def time(self) -> float:
        """Return the reference's current time: the newest time sampled or input (s)."""
        return self._time

    @property
    def rest_time(self) -> float:
        """Return the time from which the reference stands still, unless an input comes (s)."""
        return self._plans[-1].rest_time

    def sample(self, t: float) -> ReferenceSample:
        """Return point c of the reference at time t (s), and make t the current time."""
        t = _finite_time(t)
        if t > self._time:
            self._time = t
        return point_c_sample(self.state(t), self.com_offset)

    def preview(self, t: float) -> ReferenceSample:
        """Return point c at time t as planned now, leaving the current time as it is."""
        return point_c_sample(self.state(_finite_time(t)), self.com_offset)

    def state(self, t: float) -> AxleState:
        """Return the axle's state at time t, as the plan in force at t has it."""
        index = max(bisect_right(self._starts, t) - 1, 0)
        return self._plans[index].state(t)

    def _input_time(self, t: float) -> float:
        """Return when an input given at ``t`` takes effect: not before the current time."""
        return max(_finite_time(t), self._time)

    def _install(self, t: float, plan) -> None:
        """Replace the plan from time ``t`` (the input's, see :meth:`_input_time`) on."""
        self._starts.append(t)
        self._plans.append(plan)
        self._time = max(self._time, t)
        if len(self._plans) > self.HISTORY:
            del self._starts[0], self._plans[0]


class _Phase:
    """
    A motion with v and w linear in time: v = v0 + a tau, w = w0 + alpha tau, from t0 on.

    The heading is then exact, theta0 + w0 tau + alpha tau^2 / 2; the position too when
    a = alpha = 0 (an arc); otherwise it is the integral of v (cos, sin)(theta), taken by
    8-point Gauss-Legendre on panels of PANEL s anchored at t0 (exact to rounding for the
    smooth integrand), the sums at the panel edges kept as they are first needed.
    """

    PANEL = 0.1  # s

    def __init__(self, start: float, duration: float, state: AxleState, a: float,
                 alpha: float):
        self.start, self.duration = start, duration
        self._x, self._y, self._theta = state.x, state.y, state.theta
        self._v, self._w = state.v, state.w
        self._a, self._alpha = a, alpha
        self._edges = [(state.x, state.y)]  # position at the panel edges k PANEL

    def state(self, t: float) -> AxleState:
        """Return the axle's state at time t (held at the phase's ends outside it)."""
        tau = min(max(t - self.start, 0.0), self.duration)
        v, w = self._v + self._a * tau, self._w + self._alpha * tau
        theta = self._theta + tau * (self._w + 0.5 * self._alpha * tau)
        x, y = self._position(tau)
        c, s = math.cos(theta), math.sin(theta)
        return AxleState(x, y, theta, v, w, self._a * c - v * w * s, self._a * s + v * w * c,
                         self._alpha)

    def _position(self, tau: float) -> Tuple[float, float]:
        if self._a == 0.0 and self._alpha == 0.0:
            # An arc: the chord v tau sinc(w tau / 2) along the mean heading, exact.
            if self._v == 0.0:
                return self._x, self._y
            half = 0.5 * self._w * tau
            sinc = math.sin(half) / half if half != 0.0 else 1.0
            chord, mean = self._v * tau * sinc, self._theta + half
            return self._x + chord * math.cos(mean), self._y + chord * math.sin(mean)
        panel = int(tau // self.PANEL)
        while len(self._edges) <= panel:
            k = len(self._edges) - 1
            dx, dy = self._integral(k * self.PANEL, (k + 1) * self.PANEL)
            x, y = self._edges[-1]
            self._edges.append((x + dx, y + dy))
        x, y = self._edges[panel]
        dx, dy = self._integral(panel * self.PANEL, tau)
        return x + dx, y + dy

    def _integral(self, low: float, high: float) -> Tuple[float, float]:
        """Return the integral of v (cos theta, sin theta) over [low, high] (Gauss-Legendre)."""
        half, mid = 0.5 * (high - low), 0.5 * (high + low)
        sum_x = sum_y = 0.0
        for node, weight in zip(_GAUSS_NODES, _GAUSS_WEIGHTS):
            tau = mid + half * node
            theta = self._theta + tau * (self._w + 0.5 * self._alpha * tau)
            speed = weight * (self._v + self._a * tau)
            sum_x += speed * math.cos(theta)
            sum_y += speed * math.sin(theta)
        return half * sum_x, half * sum_y


class Phases:
    """A plan made of consecutive phases, the last one lasting for ever."""

    def __init__(self, phases: Sequence) -> None:
        self._phases = list(phases)
        self._starts = [phase.start for phase in self._phases]
        self.rest_time = self._starts[-1]

    def state(self, t: float) -> AxleState:
        """Return the axle's state at time t: that of the phase running then."""
        return self._phases[max(bisect_right(self._starts, t) - 1, 0)].state(t)


def twist_phases(start: float, state: AxleState, target: Tuple[float, float],
                 stop_time: float, limits: MotionLimits) -> Phases:
    """
    Plan from ``state`` at ``start``: go to ``target`` (v, w), hold it, stop at ``stop_time``.

    (v, w) moves to each goal along a straight line in the (v, w) plane, as fast as the
    tighter of the two acceleration limits allows, so that v and w arrive together: from rest
    (or back to rest) the turn radius v / w stays that of the command all along. From
    ``stop_time`` on (the command's timeout) the goal is rest.
    """
    phases = []
    t, current = start, state

    def add(duration: float, a: float, alpha: float, end_velocity=None) -> None:
        nonlocal t, current
        phase = _Phase(t, duration, current, a, alpha)
        phases.append(phase)
        if math.isfinite(duration):
            t += duration
            current = phase.state(t)
            if end_velocity is not None:  # the goal reached, to the bit
                current = current._replace(v=end_velocity[0], w=end_velocity[1])

    goals = [(target, stop_time)] if start < stop_time else []
    for (goal_v, goal_w), until in goals + [((0.0, 0.0), math.inf)]:
        ramp = max(abs(goal_v - current.v) / limits.max_linear_acceleration,
                   abs(goal_w - current.w) / limits.max_angular_acceleration)
        if ramp > 0.0:
            duration = min(ramp, until - t)
            add(duration, (goal_v - current.v) / ramp, (goal_w - current.w) / ramp,
                (goal_v, goal_w) if duration == ramp else None)
        if t < until < math.inf:
            add(until - t, 0.0, 0.0)
    add(math.inf, 0.0, 0.0)
    return Phases(phases)


class TwistReference(PlannedMotion):
    """
    A reference cart driven by velocity commands (v of the axle, w), as cmd_vel carries them.

    A command is scaled into the velocity limits (:meth:`MotionLimits.clip`) and followed
    within the acceleration limits (:func:`twist_phases`); ``timeout`` s after the newest
    command the cart comes to rest, within the same limits, as diff_drive_controller does
    after its ``cmd_vel_timeout``. The cart starts at rest with point c at ``initial_pose``.
    """

    def __init__(self, limits: Optional[MotionLimits] = None, timeout: float = 0.5,
                 initial_pose: Sequence[float] = (0.0, 0.0, 0.0), com_offset: float = 1.0):
        super().__init__(com_offset, Rest(axle_at_rest(initial_pose, float(com_offset))))
        self.limits = limits or MotionLimits()
        self.timeout = _positive('cmd_vel_timeout', timeout)
        self.target = (0.0, 0.0)
        self._last_command: Optional[float] = None

    def command(self, t: float, v: float, w: float) -> None:
        """
        Drive at (v, w) from time t on (or from the current time, if t is earlier).

        Raises
        ------
        ValueError
            For a non-finite t, v or w; the motion is left as it was.

        """
        v, w = float(v), float(w)
        if not (math.isfinite(v) and math.isfinite(w)):
            raise ValueError(f'velocity command must be finite, got v = {v!r}, w = {w!r}')
        t = self._input_time(t)
        self.target = self.limits.clip(v, w)
        self._last_command = t
        self._plan(t)

    def reconfigure(self, limits: MotionLimits, timeout: float) -> None:
        """Take new limits and timeout from the current time on, for the newest command."""
        timeout = _positive('cmd_vel_timeout', timeout)
        self.limits, self.timeout = limits, timeout
        if self._last_command is not None:
            self.target = limits.clip(*self.target)
            self._plan(self._input_time(self._time))

    def _plan(self, t: float) -> None:
        self._install(t, twist_phases(t, self.state(t), self.target,
                                      self._last_command + self.timeout, self.limits))


def _positive(name: str, value: float) -> float:
    number = float(value)
    if not (math.isfinite(number) and number > 0.0):
        raise ValueError(f'{name} must be a finite number > 0, got {value!r}')
    return number
