"""
A reference cart that drives along a planner's path, within velocity and acceleration limits.

:class:`PathReference` takes paths (lists of points, as a nav_msgs/Path carries them) and
drives its axle along the smooth curve of the newest one (:mod:`tiny_decoupling.core.
path_curve`), heading along it, forwards, and stops at its end. Each new path is planned
from the reference's state when it arrives:

- at rest, the cart first turns on the spot (axle still) to the heading of the new curve at
  its point nearest the axle; a cart in motion keeps going;
- a :class:`~tiny_decoupling.core.path_curve.Blend` joins the axle's position, heading and
  curvature to the new curve, so the pose, v and w continue without a jump;
- the motion along the joined curve is time-parameterized
  (:func:`~tiny_decoupling.core.speed_profile.speed_profile`): as fast
  as |v| <= max_linear_velocity and |w| = |v kappa| <= max_angular_velocity allow, with
  |v_dot| <= max_linear_acceleration and |w_dot| = |v_dot kappa + v^2 kappa'| <=
  max_angular_acceleration, from the current speed on, to rest at the path's end. A path
  too short to stop on from the current speed is overrun, braking at the linear limit,
  straight on past its end.

No ROS here.
"""

from bisect import bisect_right
from dataclasses import replace
import math
from typing import Optional, Sequence

import numpy as np

from tiny_decoupling.core.commanded import (
    axle_at_rest, AxleState, MotionLimits, PlannedMotion, Rest, stopped, twist_phases)
from tiny_decoupling.core.control import wrap_angle
from tiny_decoupling.core.path_curve import (
    Blend, cell_of, MAX_LENGTH, path_points, path_splines, SPACING, Spline)
from tiny_decoupling.core.speed_profile import keeps_limits, planned_profile, speed_profile

__all__ = ['PathReference', 'speed_profile', 'waypoints_from_parameter']

_TWO_PI = 2.0 * math.pi
REST_SPEED = 1e-6        # m/s: slower than this, the cart is at rest and may turn on the spot
TURN_THRESHOLD = 0.01    # rad: a smaller misalignment at rest is left to the blend
GOAL_TOLERANCE = 0.01    # m: a path that ends nearer than this has nothing left to drive
BLEND_MIN = 0.5          # m: the shortest join of the current motion to a new path
JOIN_TRIES = 5           # lengthenings of a join before the start speed is given up
# Cells of a join's grid and of the overrun's, at most (the work of a plan is bounded).
_MAX_JOIN_CELLS, _MAX_OVERRUN_CELLS = 10_000, 1_000


def waypoints_from_parameter(values: Sequence[float]) -> Optional[np.ndarray]:
    """
    Return the points of a flat list [x0, y0, x1, y1, ...], or None for an empty list.

    Raises ValueError naming ``path_waypoints`` for an odd count or a bad path.
    """
    values = list(values or [])
    if not values:
        return None
    if len(values) % 2:
        raise ValueError(f'path_waypoints must be pairs x, y: got {len(values)} numbers')
    try:
        return path_points(np.reshape(np.asarray(values, dtype=float), (-1, 2)))
    except (TypeError, ValueError) as error:
        raise ValueError(f'path_waypoints: {error}') from None


def _rotation(start: float, state: AxleState, turn: float, limits: MotionLimits) -> list:
    """
    Return the phases (start, theta, w, w_dot) that turn the heading by ``turn`` to rest.

    Time-optimal within |w| <= max_angular_velocity and |w_dot| <= max_angular_acceleration,
    from the current rate ``state.w``: accelerate (or brake), cruise, brake.
    """
    alpha, w_max = limits.max_angular_acceleration, limits.max_angular_velocity
    w0 = state.w
    stopping = w0 * abs(w0) / (2.0 * alpha)
    direction = 1.0 if turn - stopping >= 0.0 else -1.0
    distance, rate = direction * turn, direction * w0
    peak = min(math.sqrt(max(alpha * distance + 0.5 * rate * rate, 0.0)), w_max)
    first = abs(peak - rate) / alpha
    cruise = max(distance - 0.5 * (peak + rate) * first - 0.5 * peak * peak / alpha, 0.0)
    pieces = [(first, direction * math.copysign(alpha, peak - rate)),
              (cruise / peak if peak > 0.0 else 0.0, 0.0), (peak / alpha, -direction * alpha)]
    phases, t, theta, w = [], start, state.theta, w0
    for duration, w_dot in pieces:
        if duration > 0.0:
            phases.append((t, theta, w, w_dot))
            t += duration
            theta += duration * (w + 0.5 * w_dot * duration)
            w += w_dot * duration
    phases.append((t, theta, 0.0, 0.0))
    return phases


class _Drive:
    """The drive along a curve from time ``start``: u(t) from a speed profile, then rest."""

    def __init__(self, start: float, curve, grid: np.ndarray, profile: np.ndarray,
                 heading: float, values: Optional[np.ndarray] = None) -> None:
        self.curve, self.start = curve, start
        stop = int(np.argmax(profile[1:] == 0.0)) + 1 if (profile[1:] == 0.0).any() else None
        if stop is None:
            raise ValueError('the speed profile does not come to rest')
        grid, profile = grid[:stop + 1], profile[:stop + 1]
        steps = np.diff(grid)
        durations = 2.0 * steps / (profile[:-1] + profile[1:])
        self._times = np.concatenate(([0.0], np.cumsum(durations)))
        # The curve's values at the grid, if given (as the speed profile evaluated them).
        values = curve.evaluate_many(grid) if values is None else values[:, :stop + 1]
        angles = np.unwrap(np.arctan2(values[3], values[2]))
        # The heading continues the cart's own (not wrapped to (-pi, pi]).
        headings = angles + _TWO_PI * round((heading - angles[0]) / _TWO_PI)
        acceleration = (profile[1:] ** 2 - profile[:-1] ** 2) / (2.0 * steps)
        # Each cell's u, rate, acceleration and heading where it starts: a row for one t.
        self._rows = np.column_stack((grid, profile, np.append(acceleration, 0.0), headings))
        self._cell = 0  # of the latest time sampled, where the next is looked for first
        self._duration = self._times.item(-1)
        self.rest_time = start + self._duration
        self._rest = stopped(self._at(len(grid) - 1, grid[-1].item(), 0.0, 0.0))

    def state(self, t: float) -> AxleState:
        """Return the axle's state at time t (at rest at the end after it)."""
        tau = t - self.start
        if tau >= self._duration:
            return self._rest
        times = self._times
        cell = self._cell = cell_of(times, tau, self._cell)
        tau -= times.item(cell)
        u, rate, acceleration, _ = self._rows[cell].tolist()
        u += tau * (rate + 0.5 * acceleration * tau)
        return self._at(cell, u, rate + acceleration * tau, acceleration)

    def _at(self, cell: int, u: float, rate: float, acceleration: float) -> AxleState:
        x, y, xp, yp, xpp, ypp, xppp, yppp = self.curve.evaluate(u)
        square = xp * xp + yp * yp
        cross, dot = xp * ypp - yp * xpp, xp * xpp + yp * ypp
        g = cross / square
        g_slope = ((xp * yppp - yp * xppp) * square - 2.0 * cross * dot) / square ** 2
        theta = math.atan2(yp, xp)
        theta += _TWO_PI * round((self._rows.item(cell, 3) - theta) / _TWO_PI)
        return AxleState(x, y, theta, rate * math.sqrt(square), rate * g,
                         xpp * rate * rate + xp * acceleration,
                         ypp * rate * rate + yp * acceleration,
                         g_slope * rate * rate + g * acceleration)


class _PathPlan:
    """A turn on the spot (maybe none), then a drive (maybe none), then rest."""

    def __init__(self, position: AxleState, turn: list, drive: Optional[_Drive]) -> None:
        self._position, self._turn, self._drive = position, turn, drive
        self._turn_starts = [phase[0] for phase in turn]
        self._turn_end = turn[-1][0]
        self.rest_time = drive.rest_time if drive is not None else self._turn_end

    def state(self, t: float) -> AxleState:
        """Return the axle's state at time t."""
        if t >= self._turn_end and self._drive is not None:
            return self._drive.state(t)
        start, theta, w, w_dot = self._turn[max(bisect_right(self._turn_starts, t) - 1, 0)]
        tau = max(t - start, 0.0)
        return AxleState(self._position.x, self._position.y,
                         theta + tau * (w + 0.5 * w_dot * tau), 0.0, w + w_dot * tau,
                         0.0, 0.0, w_dot)


class _Then:
    """A plan that runs ``first`` until ``switch``, then ``then``."""

    def __init__(self, first, switch: float, then) -> None:
        self._first, self._switch, self._then = first, switch, then
        self.rest_time = then.rest_time

    def state(self, t: float) -> AxleState:
        """Return the axle's state at time t."""
        return self._first.state(t) if t < self._switch else self._then.state(t)


def _blend_length(offset: float, misalignment: float, bend: float, speed: float,
                  limits: MotionLimits) -> float:
    """
    Return how long (m) the join to a new curve is at first: longer for more to correct.

    The join of length L adds a curvature of up to 7.5 |e0| / L^2 + 5.0 |delta| / L + |e2|
    and a curvature rate of up to 52.5 |e0| / L^3 + 26.6 |delta| / L^2 + 7.35 |e2| / L (the
    septic basis' peaks) for an offset e0, a heading error delta and a curvature error e2;
    L is chosen so that each of them alone keeps w = v kappa and the v^2 kappa' part of
    w_dot within their limits at the current speed, and so that the join is not steep.
    """
    w_max, alpha = limits.max_angular_velocity, limits.max_angular_acceleration
    square = speed * speed
    return max(BLEND_MIN, 4.0 * offset, math.sqrt(7.5 * offset * speed / w_max),
               (105.0 * offset * square / alpha) ** (1 / 3),
               3.0 * misalignment * max(speed / w_max, 0.3),
               math.sqrt(53.0 * misalignment * square / alpha), 15.0 * bend * square / alpha)


def _start_derivatives(state: AxleState, theta: float, moving: bool,
                       base_derivatives: tuple) -> tuple:
    """
    Return C', C'' and C''' the joined curve starts with, per unit of its length.

    In motion: the unit tangent, kappa n and kappa' n - kappa^2 t of the current motion
    (kappa = w / v, kappa' = (w_dot - kappa v_dot) / v^2), so that w and w_dot continue. At
    rest: the tangent of the heading and the base curve's own higher derivatives.
    """
    tangent = (math.cos(theta), math.sin(theta))
    if not moving:
        return tangent, base_derivatives[4:6], base_derivatives[6:8]
    normal = (-tangent[1], tangent[0])
    kappa = state.w / state.v
    v_dot = state.ax * tangent[0] + state.ay * tangent[1]
    # Bounded, for a cart that only just started to move (w_dot / v^2 is then ill-posed).
    kappa_rate = max(min((state.w_dot - kappa * v_dot) / (state.v * state.v), 100.0), -100.0)
    second = (kappa * normal[0], kappa * normal[1])
    third = tuple(kappa_rate * n - kappa * kappa * t for n, t in zip(normal, tangent))
    return tangent, second, third


def _plan(start: float, state: AxleState, base, limits: MotionLimits):
    """Plan the motion onto and along ``base`` (a Spline) from ``state`` at ``start``."""
    sigma, distance = base.closest(state.x, state.y)
    remaining = base.length - sigma
    moving = state.v > REST_SPEED
    derivatives = base.evaluate(sigma)
    misalignment = wrap_angle(math.atan2(derivatives[3], derivatives[2]) - state.theta)
    if moving and abs(misalignment) > 0.5 * math.pi:
        # The path goes back the way the cart came: stop (keeping the curvature), then turn.
        braking = twist_phases(start, state, (0.0, 0.0), start, limits)
        switch = braking.rest_time
        return _Then(braking, switch, _plan(switch, stopped(braking.state(switch)), base,
                                            limits))
    turn = [(start, state.theta, state.w, 0.0)]
    theta, speed = state.theta, max(state.v, 0.0)
    if not moving:
        if remaining <= GOAL_TOLERANCE:  # nothing to drive: come to rest where it is
            stopping = state.w * abs(state.w) / (2.0 * limits.max_angular_acceleration)
            return _PathPlan(state, _rotation(start, state, stopping, limits), None)
        if abs(misalignment) > TURN_THRESHOLD or state.w != 0.0:
            turn = _rotation(start, state, misalignment, limits)
            theta = turn[-1][1]
            misalignment = 0.0
    start_derivatives = _start_derivatives(state, theta, moving, derivatives)
    offset = (state.x - derivatives[0], state.y - derivatives[1])
    join = [offset] + [tuple(want - have for want, have in zip(wanted, derivatives[2 * k:]))
                       for k, wanted in enumerate(start_derivatives, start=1)]
    length = _blend_length(distance, abs(misalignment), math.hypot(*join[2]), speed, limits)
    if remaining > GOAL_TOLERANCE:
        length = min(length, remaining)
    goal = remaining if remaining > GOAL_TOLERANCE else 0.0
    # Lengthen the join until the start speed can be kept within every limit (or give up
    # after a few tries: the linear brake then takes over where it must).
    # Limits lowered below the current speed (at run time) call for braking, not a longer
    # join: the join is judged with them raised to the current v and w.
    relaxed = replace(limits, max_linear_velocity=max(limits.max_linear_velocity, speed),
                      max_angular_velocity=max(limits.max_angular_velocity, abs(state.w)))
    for _ in range(JOIN_TRIES):
        blend = _regular_blend(base, sigma, join, length)
        grid = _grid(base, sigma, blend, goal, speed, limits)
        goal_index = int(np.searchsorted(grid, goal))
        feasible = keeps_limits(blend, grid, goal_index, speed, limits)
        if not feasible and relaxed != limits:
            feasible = keeps_limits(blend, grid, goal_index, speed, relaxed)
        if feasible:
            break
        length = blend.length * 1.6
    profile, _, values = planned_profile(blend, grid, goal_index, speed, limits)
    position = state._replace(theta=theta)
    if profile[0] == 0.0 and profile[1] == 0.0:  # no way to go: stays where it turned to
        return _PathPlan(position, turn, None)
    return _PathPlan(position, turn, _Drive(turn[-1][0], blend, grid, profile, theta, values))


def _plan_parts(start: float, state: AxleState, bases: Sequence[Spline], limits: MotionLimits):
    """Plan the motion along the parts ``bases`` of a path: each to rest, then the next."""
    plan = _plan(start, state, bases[0], limits)
    for base in bases[1:]:
        switch = plan.rest_time
        plan = _Then(plan, switch, _plan(switch, stopped(plan.state(switch)), base, limits))
    return plan


def _regular_blend(base, sigma: float, join: list, length: float) -> Blend:
    """Return the join of ``length`` (doubled until the curve has no cusp or crawl)."""
    for _ in range(8):
        blend = Blend(base, sigma, join, length)
        speeds = np.hypot(*blend.evaluate_many(np.linspace(0.0, length, 129))[2:4])
        if speeds.min() > 0.25:
            break
        length *= 2.0
    return blend


def _grid(base, sigma: float, blend: Blend, goal: float, speed: float,
          limits: MotionLimits) -> np.ndarray:
    """Return the grid of u of a plan: the join finely, the base's knots, then the overrun."""
    length = blend.length
    cells = min(max(int(math.ceil(length / SPACING)), 8), _MAX_JOIN_CELLS)
    fine = np.linspace(0.0, length, cells + 1)
    knots = base.knots[base.knots > sigma + length] - sigma
    end = max(goal, length)
    # Far enough that braking at the linear limit from the start speed comes to rest on it.
    stretch = np.hypot(*blend.evaluate_many(fine)[2:4]).max()
    overrun = speed * speed * max(stretch, 1.0) / limits.max_linear_acceleration + 0.1
    cells = min(max(int(math.ceil(overrun / 0.05)), 2), _MAX_OVERRUN_CELLS)  # a straight line
    beyond = end + np.linspace(0.0, overrun, cells + 1)[1:]
    return np.unique(np.concatenate((fine, knots, [goal, end], beyond)))


class PathReference(PlannedMotion):
    """
    A reference cart that drives its axle along the newest path it was given.

    Parameters
    ----------
    limits : MotionLimits, optional
        Velocity and acceleration limits (the defaults of :class:`MotionLimits` if None).
    smoothing : float
        Standard deviation (m) of the Gaussian that smooths each path (see
        :func:`tiny_decoupling.core.path_curve.path_spline`).
    initial_pose : sequence of float
        Point c at rest, (x, y, theta), until the first path, when there are no
        ``waypoints``.
    com_offset : float
        Distance d of point c ahead of the axle (m).
    waypoints : sequence of (x, y), optional
        A path given at the start: the cart then starts at rest with its axle at the path's
        start, heading along it (``initial_pose`` is not used), and drives it from t = 0.

    """

    def __init__(self, limits: Optional[MotionLimits] = None, smoothing: float = 0.1,
                 initial_pose: Sequence[float] = (0.0, 0.0, 0.0), com_offset: float = 1.0,
                 waypoints: Optional[Sequence[Sequence[float]]] = None) -> None:
        self.limits = limits or MotionLimits()
        self.smoothing = float(smoothing)
        self._points, self._bases = None, None
        start = axle_at_rest(initial_pose, float(com_offset))
        bases = None
        if waypoints is not None:
            points = path_points(waypoints)
            bases = path_splines(points, self.smoothing)
            x, y, xp, yp = bases[0].evaluate(0.0)[:4]
            start = AxleState(x, y, math.atan2(yp, xp), 0.0, 0.0, 0.0, 0.0, 0.0)
        super().__init__(com_offset, Rest(start))
        if bases is not None:
            self._follow(0.0, points, bases)

    def set_path(self, t: float, points: Sequence[Sequence[float]]) -> None:
        """
        Drive along ``points`` from time t on (or from the current time, if t is earlier).

        A path that turns back on itself is driven part by part (see
        :func:`tiny_decoupling.core.path_curve.path_splines`): to rest where it turns back,
        a turn on the spot, and on.

        Raises
        ------
        ValueError
            For a bad path (see :func:`tiny_decoupling.core.path_curve.path_points`), one of
            more than MAX_PARTS parts, or one that starts more than MAX_LENGTH from where the
            reference cart is then (the join to it is driven too, and is held to the same
            length); the motion is left as it was.

        """
        points = path_points(points)
        t = self._input_time(t)
        here = self.state(t)
        gap = math.hypot(points[0][0] - here.x, points[0][1] - here.y)
        if gap > MAX_LENGTH:
            raise ValueError(
                f'path starts {gap:.6g} m from the reference cart, farther than '
                f'{MAX_LENGTH:g} m: send a path from where the cart is (in its frame)')
        bases = path_splines(points, self.smoothing)
        self._follow(t, points, bases)

    def reconfigure(self, limits: MotionLimits, smoothing: float) -> None:
        """
        Take new limits and smoothing from the current time on, for the newest path.

        Should the newest path smoothed anew have more than MAX_PARTS parts, it is driven
        as smoothed before (the new smoothing applies from the next path on).
        """
        smoothing = float(smoothing)
        bases = self._bases
        if self._points is not None and smoothing != self.smoothing:
            try:
                bases = path_splines(self._points, smoothing)
            except ValueError:
                pass
        self.limits, self.smoothing = limits, smoothing
        if bases is not None:
            self._follow(self._input_time(self._time), self._points, bases)

    def _follow(self, t: float, points: np.ndarray, bases: Sequence[Spline]) -> None:
        self._install(t, _plan_parts(t, self.state(t), bases, self.limits))
        self._points, self._bases = points, list(bases)
