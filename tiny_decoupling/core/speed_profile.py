"""
The speed profile of a cart's axle along a curve: time-optimal within the four limits.

:func:`speed_profile` gives the rate du/dt along a curve C(u) (a path's, or its join to the
reference's motion) at the points of a grid: as fast as |v| <= max_linear_velocity and
|w| = |v kappa| <= max_angular_velocity allow, with |v_dot| <= max_linear_acceleration and
|w_dot| <= max_angular_acceleration, from a start speed on, to rest at a goal. Its forward
and backward passes along the grid are the one part of a plan that runs in plain Python, a
step a cell; the rest is numpy. :func:`keeps_limits` answers, at a bounded cost, whether a
start speed can be kept within the limits (the question a join of a new path asks for
each length it tries). No ROS here.
"""

from typing import Tuple

import numpy as np

from tiny_decoupling.core.commanded import MotionLimits

__all__ = ['CHECK_CELLS', 'keeps_limits', 'LOOK_AHEAD', 'planned_profile', 'speed_profile']

# Cells of braking a join tried is judged on, at most, and of the passes' look-ahead beyond.
CHECK_CELLS, LOOK_AHEAD = 500, 500
# Share of the acceleration limits the speed profile leaves for its speed-dependent terms,
# and its margin on the curvature terms.
_SHARE, _MARGIN = 0.5, 1.0 + 1e-3


def _geometry(values: np.ndarray) -> np.ndarray:
    """
    Return |C'|, |g|, |g'| and |C'.C''| / |C'| of a curve's ``values`` (its evaluate_many).

    g = dtheta/du is the heading's rate along the curve, g' its derivative.
    """
    x, y, xp, yp, xpp, ypp, xppp, yppp = values
    square = xp * xp + yp * yp
    speed = np.sqrt(square)
    cross, dot = xp * ypp - yp * xpp, xp * xpp + yp * ypp
    rate = cross / square
    rate_slope = ((xp * yppp - yp * xppp) * square - cross * 2.0 * dot) / square ** 2
    return np.array((speed, np.abs(rate), np.abs(rate_slope), np.abs(dot) / speed))


def cell_geometry(curve, grid: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return |C'|, |g|, |g'| and |C'.C''| / |C'| at their largest over each cell of ``grid``.

    Each quantity's largest value in a cell: of its ends and middle, plus twice their second
    difference (the parabola through them rises by less between them), and for the
    curvature terms a margin for what a parabola does not see. A (4, len(grid) - 1) array,
    and the curve's values at the grid (its evaluate_many there).
    """
    count = len(grid)
    values = curve.evaluate_many(np.concatenate((grid, 0.5 * (grid[:-1] + grid[1:]))))
    geometry = _geometry(values)
    ends, middle = geometry[:, :count], geometry[:, count:]
    cells = (np.maximum(np.maximum(ends[:, :-1], ends[:, 1:]), middle)
             + 2.0 * np.abs(ends[:, :-1] - 2.0 * middle + ends[:, 1:]))
    cells[1:] *= _MARGIN
    return cells, values[:, :count]


class _Passes:
    """
    The speed profile's constraints on the cells of a grid, and its passes along them.

    In u_dot^2 = s: at each grid point s <= ``caps`` (from |v| <= v_max and |w| <= w_max
    over the cells either side, and the u_dot^2 terms of the accelerations), and across a
    cell s' <= p s + q for each acceleration limit (:meth:`forward`, :meth:`backward`).
    """

    def __init__(self, geometry: np.ndarray, steps: np.ndarray, limits: MotionLimits) -> None:
        speed, rate, rate_slope, along = geometry
        v_max, w_max = limits.max_linear_velocity, limits.max_angular_velocity
        a_max, alpha_max = limits.max_linear_acceleration, limits.max_angular_acceleration
        twice = 2.0 * steps
        # A rate of turn that is 0 or nearly (a straight, a denormal) sets no limit: inf.
        with np.errstate(divide='ignore', over='ignore'):
            cell_limit = np.minimum.reduce([
                v_max / speed, w_max / rate, np.sqrt(_SHARE * alpha_max / rate_slope),
                np.sqrt(_SHARE * a_max / along)])
            self.caps = np.minimum(np.concatenate((cell_limit[:1], cell_limit)),
                                   np.concatenate((cell_limit, cell_limit[-1:]))) ** 2
            # The largest s' at the far end of a cell from s at its near end: the
            # acceleration (s' - s) / (2 step) must keep both limits at the faster end, where
            # they are tightest: s' = s + 2 step (c - k s') for the linear limit (c = a_max /
            # |C'|, k = (C'.C'') / |C'|^2) and the angular one (c = alpha_max / g, k = g' / g).
            linear = speed + twice * along
            turning = rate > 0.0
            angular = np.where(turning, rate + twice * rate_slope, 1.0)
            self._cells = (speed / linear, twice * a_max / linear,
                           np.where(turning, rate / angular, 1.0),
                           np.where(turning, twice * alpha_max / angular, np.inf))
            # Braking at the linear limit: s falls by 2 a_max step / |C'| across a cell.
            self._braking = twice * a_max / speed

    def forward(self, first: float, cells: int) -> np.ndarray:
        """Return s at points 0..cells: ``first``, then as fast as the limits allow."""
        return _reach(first, *(values[:cells].tolist() for values in self._cells),
                      self.caps[1:cells + 1].tolist())

    def backward(self, last: int, value: float) -> np.ndarray:
        """Return s at points 0..last: ``value`` at ``last``, and before it as fast as can stop."""
        if last == 0:
            return np.array([value])
        return _reach(value, *(values[last - 1::-1].tolist() for values in self._cells),
                      self.caps[last - 1::-1].tolist())[::-1]

    def braking(self, first: float) -> np.ndarray:
        """Return s at every point braking from ``first`` at the linear limit, to rest."""
        return np.maximum(first - np.concatenate(([0.0], np.cumsum(self._braking))), 0.0)


def _reach(first: float, slopes: list, offsets: list, turn_slopes: list, turn_offsets: list,
           caps: list) -> np.ndarray:
    """
    Return s_0 = ``first``, s_{i+1} = min(caps[i], p s_i + q, p' s_i + q') of each cell i.

    (p, q) are the linear limit's ``slopes`` and ``offsets``, (p', q') the angular one's:
    the speed profile's pass along its grid, in plain floats (it is the plan's one loop).
    """
    values = [first]
    append = values.append
    value = first
    for slope, offset, turn_slope, turn_offset, cap in zip(slopes, offsets, turn_slopes,
                                                           turn_offsets, caps):
        value_linear = slope * value + offset
        value_turn = turn_slope * value + turn_offset
        value = value_turn if value_turn < value_linear else value_linear
        if cap < value:
            value = cap
        append(value)
    return np.array(values)


def speed_profile(curve, grid: np.ndarray, goal: int, start_rate: float,
                  limits: MotionLimits) -> Tuple[np.ndarray, bool]:
    """
    Return the rate du/dt at each grid point: time-optimal along ``curve`` within the limits.

    The constraints, with speed v = u_dot |C'| and w = u_dot g (g = dtheta/du), are
    |v| <= v_max, |w| <= w_max, |v_dot| = |u_ddot |C'| + u_dot^2 (C'.C'')/|C'|| <= a_max and
    |w_dot| = |u_ddot g + u_dot^2 g'| <= alpha_max, each taken at its largest over a cell
    (:func:`cell_geometry`); u_ddot is constant in a cell. Half of each acceleration limit
    is kept for the u_dot^2 terms. The rate starts at ``start_rate`` and is zero from grid
    index ``goal`` on; the usual forward and backward passes give the profile, and where the
    start is faster than they allow, braking at the linear limit from ``start_rate`` takes
    precedence (the profile is their maximum), so the rate never jumps. Returns the profile
    and whether it keeps every limit (False: the braking took over somewhere).
    """
    return planned_profile(curve, grid, goal, start_rate, limits)[:2]


def planned_profile(curve, grid: np.ndarray, goal: int, start_rate: float,
                    limits: MotionLimits) -> Tuple[np.ndarray, bool, np.ndarray]:
    """Return :func:`speed_profile`'s profile and verdict, and the curve's values at grid."""
    geometry, values = cell_geometry(curve, grid)
    passes = _Passes(geometry, np.diff(grid), limits)
    count, first = len(grid), start_rate * start_rate
    end = min(goal, count - 1)
    backward = np.zeros(count)
    backward[:end + 1] = passes.backward(end, 0.0)
    within = np.minimum(passes.forward(first, count - 1), backward)
    braking = passes.braking(first)
    profile = np.sqrt(np.maximum(within, braking))
    profile[0] = start_rate
    return profile, bool((braking[1:] <= within[1:] * (1.0 + 1e-9)).all()), values


def keeps_limits(curve, grid: np.ndarray, goal: int, start_rate: float,
                 limits: MotionLimits) -> bool:
    """
    Return whether :func:`speed_profile` would keep every limit, looking a bounded way ahead.

    The braking from ``start_rate`` is judged over CHECK_CELLS cells at most, against the
    passes of CHECK_CELLS + LOOK_AHEAD cells (the backward pass from their end, where it
    does not reach the goal, at the speed limit there): a bounded cost for each join tried,
    and the answer of the whole profile's unless braking takes longer than that.
    """
    if start_rate == 0.0:  # from rest: no braking to judge
        return True
    window = min(len(grid) - 1, CHECK_CELLS + LOOK_AHEAD)
    passes = _Passes(cell_geometry(curve, grid[:window + 1])[0], np.diff(grid[:window + 1]),
                     limits)
    first = start_rate * start_rate
    braking = passes.braking(first)
    at_rest = np.flatnonzero(braking[1:] <= 0.0)
    check = min(int(at_rest[0]) if len(at_rest) else window, CHECK_CELLS)
    if check == 0:
        return True
    last = min(goal, check + LOOK_AHEAD, window)
    backward = np.zeros(check + 1)
    known = min(last, check) + 1
    backward[:known] = passes.backward(last, 0.0 if last == goal else passes.caps[last])[:known]
    within = np.minimum(passes.forward(first, check), backward)
    return bool((braking[1:check + 1] <= within[1:] * (1.0 + 1e-9)).all())
