"""
A reference cart that excites a cart's dynamics for identification: within limits, in a disc.

Fitting m, J = I - m d^2, viscous b_v, b_w and Coulomb friction from recorded torques and
wheel motion (the reduced dynamics are linear in them) needs a motion whose v, w, v_dot,
w_dot and wheel-rate signs are all rich. :class:`Excitation` drives its axle with

    v(t) = e(t) (V_0 + sum_k a_k sin(2 pi f_k t + phi_k)),
    w(t) = e(t) (W_0 + sum_k b_k sin(2 pi g_k t + psi_k)),

two multisines (:mod:`tiny_decoupling.core.multisine`) on the harmonics of f_0, the band's
low end, faded in from rest by e(t) (a quintic smoothstep over :data:`RAMP` s: v, w and
their rates start at 0 and the acceleration never jumps). v takes the odd harmonics, w the
even ones (so the two never share a frequency), each ``components`` of them spread over the
band on a log scale. Each sine takes the same share of the limit that is the tighter at its
frequency (a_k proportional to min(v_max, a_max / omega_k), b_k to min(w_max,
alpha_max / omega_k)); the phases are drawn from ``seed`` for a low crest factor.

Two kinds, and why the disc holds for all time, whatever the amplitudes and phases:

- **forward** (the default): V_0 = max |sum_k a_k sin(...)|, so v >= 0, and w turns on average
  by W_0 = 2 pi / (n P), P = 1 / f_0, with n >= 2 the fewest periods for which W_0 keeps to a
  third of the turn-rate limit. v and w repeat every P and the heading gains 2 pi / n a
  period, so each period's path is the one before turned by 2 pi / n: after n of them the
  path closes. A controller whose heading is internal dynamics that are stable forward only
  (the io_linearization law, point c ahead of the axle) follows it in v and w, not only in
  position.
- **reverse**: V_0 = W_0 = 0. After the ramp v(t + P/2) = -v(t) and w(t + P/2) = w(t) (odd
  and even harmonics), so the heading after half a period is what it was, the velocity is
  the opposite, and the second half of each period undoes the first. Both wheels reverse
  often. A point-c tracking law turns the cart around when the reference reverses.

Either way the motion from :data:`RAMP` on repeats with :attr:`Excitation.period` (the
heading gaining :attr:`Excitation.turning`), so the axle's largest distance from its start
is that of the ramp and one period, computed once.

The scale of each multisine is the largest that keeps |v| <= max_linear_velocity,
|v_dot| <= max_linear_acceleration, |w| <= max_angular_velocity and |w_dot| <=
max_angular_acceleration (peaks on a grid plus a bound on what a peak can rise between its
points). When the axle would leave ``radius``, v is designed for a lower speed limit, found
by bisection, and in the end scaled down (positions scale with v; the heading does not
depend on it).

A sample is a table look-up: the axle's x, y, theta, v and w are quintic Hermite
interpolants (value, rate and second rate matched at both ends of every cell, so v_dot and
w_dot are continuous) on cells of at most 10 ms over the ramp and a period; later times
wrap onto the period. The sample is point c, ``com_offset`` ahead of the axle, as
:func:`~tiny_decoupling.core.commanded.point_c_sample` has it. No ROS here.
"""

import math
import random
from typing import Sequence, Tuple

import numpy as np

from tiny_decoupling.core.commanded import axle_at_rest, AxleState, MotionLimits
from tiny_decoupling.core.multisine import (
    Designer, evaluate, fit, hermite, Multisine, peaks, phase_sets, RAMP_RATE_BOUND, ramped,
    spread)
from tiny_decoupling.core.trajectory import ReferenceSample

__all__ = ['Excitation', 'MAX_COMPONENTS', 'RAMP']

_TWO_PI = 2.0 * math.pi
RAMP = 5.0            # s over which the motion fades in from rest
MAX_COMPONENTS = 32   # sines in each of v and w, at most
MAX_CELLS = 50_000    # cells of the table (the ramp and a period)
_CELL = 0.01          # s, the longest cell, and at most 1 / (50 f_high)
_RADIUS_TRIES = 8     # designs of v for a smaller speed, before it is only scaled down
_TURN_SHARE = 1.0 / 3.0  # of the turn-rate limits, at most, for a forward excitation's mean
_SAFETY = 1.0 - 1e-6  # margin on every limit, for the rounding of the interpolants
# 8-point Gauss-Legendre nodes on [0, 1] and their weights.
_GAUSS = np.polynomial.legendre.leggauss(8)
_GAUSS_U, _GAUSS_W = 0.5 * (_GAUSS[0] + 1.0), 0.5 * _GAUSS[1]


def _checked_band(band: Sequence[float]) -> Tuple[float, float]:
    try:
        low, high = (float(value) for value in band)
    except (TypeError, ValueError):
        low = high = math.nan
    if not (math.isfinite(low) and math.isfinite(high) and 0.0 < low < high):
        raise ValueError('excitation_band must be 2 finite frequencies [low, high] with '
                         f'0 < low < high (Hz), got {band!r}')
    return low, high


def _checked_count(name: str, value, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
            or not low <= value <= high:
        raise ValueError(f'{name} must be an integer in [{low}, {high}], got {value!r}')
    return int(value)


def _harmonics(low: float, high: float, components: int) -> tuple:
    """Return the odd and the even harmonics of ``low`` up to ``high``."""
    top = int(math.floor(high / low * (1.0 + 1e-12)))
    odd, even = list(range(1, top + 1, 2)), list(range(2, top + 1, 2))
    if len(even) < components:
        raise ValueError(
            f'excitation_band {[low, high]} holds {len(odd)} odd and {len(even)} even '
            f'harmonics of its low end, fewer than excitation_components = {components}: '
            'widen the band or take fewer components')
    return odd, even


def _laps(period: float, limits: MotionLimits) -> int:
    """Return n >= 2, the fewest periods whose mean turn 2 pi / (n P) keeps to its share."""
    allowed = _TURN_SHARE * min(limits.max_angular_velocity,
                                limits.max_angular_acceleration * RAMP / RAMP_RATE_BOUND)
    return max(2, math.ceil(_TWO_PI / (period * allowed) * (1.0 - 1e-12)))


class Excitation:
    """
    A reference cart whose multisine motion excites a cart's dynamics, bounded in a disc.

    Parameters
    ----------
    limits : MotionLimits
        |v|, |w|, |v_dot| and |w_dot| of the axle stay within these (defaults if None).
    radius : float
        The axle never leaves this distance of its start (m, > 0).
    band : (float, float)
        Frequencies [low, high] (Hz): the sines are harmonics of low up to high.
    components : int
        Sines in each of v and w (1 .. :data:`MAX_COMPONENTS`); the band must hold as many
        odd harmonics of low (for v) and as many even ones (for w).
    seed : int
        Seed of the phases (>= 0): the same seed, the same motion.
    reverse : bool
        Drive back and forth (v and w of zero mean) instead of forward (v >= 0).
    initial_pose : (float, float, float)
        Point c's pose at t = 0, at rest; the motion starts along its heading.
    com_offset : float
        Distance d of point c ahead of the axle (m, >= 0).

    Raises
    ------
    ValueError
        Naming the reference node's parameter (``excitation_radius``, ``excitation_band``,
        ``excitation_components``, ``excitation_seed``, ``initial_pose``, ``com_offset``)
        that is out of range.

    Attributes
    ----------
    speed, turn_rate : Multisine
        v(t) and w(t) after the ramp, scaled (their means V_0, W_0 included).
    period : float
        From :data:`RAMP` on the motion repeats every ``period`` s: 1 / band[0] reversing,
        n / band[0] forward.
    turning : float
        What the heading gains every period: 2 pi forward, 0 reversing.
    reach : float
        A bound (m, <= radius) on the axle's distance from its start, for all time.
    peaks : (float, float, float, float)
        Bounds on |v|, |w|, |v_dot| and |w_dot| over all time.

    """

    def __init__(self, limits: MotionLimits = None, radius: float = 2.0,
                 band: Sequence[float] = (0.1, 2.0), components: int = 6, seed: int = 0,
                 reverse: bool = False, initial_pose: Sequence[float] = (0.0, 0.0, 0.0),
                 com_offset: float = 1.0):
        self.limits = lim = limits if limits is not None else MotionLimits()
        radius = float(radius)
        if not (math.isfinite(radius) and radius > 0.0):
            raise ValueError(f'excitation_radius must be a finite number > 0, got {radius!r}')
        low, high = _checked_band(band)
        components = _checked_count('excitation_components', components, 1, MAX_COMPONENTS)
        seed = _checked_count('excitation_seed', seed, 0, 2 ** 63 - 1)
        com_offset = float(com_offset)
        if not (math.isfinite(com_offset) and com_offset >= 0.0):
            raise ValueError(f'com_offset must be a finite number >= 0, got {com_offset!r}')
        start = axle_at_rest(initial_pose, com_offset)
        self.radius, self.band, self.components, self.seed = radius, (low, high), components, seed
        self.reverse, self.com_offset = bool(reverse), com_offset
        odd, even = _harmonics(low, high, components)
        self.period = (1 if self.reverse else _laps(1.0 / low, lim)) / low
        self.turning = 0.0 if self.reverse else _TWO_PI
        cells = int(math.ceil((RAMP + self.period) / min(_CELL, 0.02 / high)))
        if cells > MAX_CELLS:
            raise ValueError(
                f'excitation_band {[low, high]} is too wide for a table of the ramp and a '
                f'period ({self.period:g} s) in cells of at most 10 ms: {cells} cells, more '
                f'than {MAX_CELLS} (forward, a max_angular_velocity too low for the mean turn '
                'lengthens the period too)')
        rng = random.Random(seed)
        turn_phases, speed_phases = (phase_sets(rng, components) for _ in range(2))
        self._h = (RAMP + self.period) / cells
        grid = np.linspace(0.0, RAMP + self.period, cells + 1)
        turn, turn_peaks = self._turn(spread(even, components), turn_phases, grid)
        speed, speed_peaks, table, self.reach = self._within_radius(
            spread(odd, components), speed_phases, turn, grid)
        self.speed, self.turn_rate = speed, turn
        self.peaks = (speed_peaks[0], turn_peaks[0], speed_peaks[1], turn_peaks[1])
        self._start = start
        self._cells = self._coefficients(table, start)
        self._rate, self._end = 1.0 / self._h, RAMP + self.period
        self._last = len(self._cells) - 1
        self._rest = (start.x, start.y, start.theta, 0.0, 0.0, 0.0, 0.0, math.cos(start.theta),
                      math.sin(start.theta))

    def _turn(self, harmonics: Tuple[int, ...], candidates: list,
              grid: np.ndarray) -> Tuple[Multisine, Tuple[float, float]]:
        """Return w's multisine and bounds on its peaks, its mean (which closes a path) exact."""
        lim = self.limits
        mean = self.turning / self.period
        limits = (lim.max_angular_velocity, lim.max_angular_acceleration)
        # The sines are shaped for what the mean leaves; the scale is that of the sum.
        shape = Designer(harmonics, self.band[0], candidates)(
            limits[0] - mean, limits[1] - RAMP_RATE_BOUND / RAMP * mean)
        scale, _ = fit(shape, grid, RAMP, limits, offset=mean)
        turn = shape.scaled(_SAFETY * scale)._replace(mean=mean)
        return turn, peaks(turn, grid, RAMP)

    def _within_radius(self, harmonics: Tuple[int, ...], candidates: list, turn: Multisine,
                       grid: np.ndarray) -> tuple:
        """
        Return v's multisine, its peaks, the table and the reach, the axle within the radius.

        The reach is the axle's largest distance from its start at the grid points, plus
        what it can move within half a cell. When it is too far at the full speed limit, v
        is designed for a lower one (which takes from the low frequencies, those that move
        it far, and leaves the acceleration of the high ones), the largest that keeps the
        axle in found by bisection within 1 %. Should no design of :data:`_RADIUS_TRIES`
        keep it in, the last is scaled down, which scales the positions with it, exactly.
        """
        lim, radius = self.limits, _SAFETY * self.radius
        designer = Designer(harmonics, self.band[0], candidates)
        heading = self._heading(turn, grid)

        def attempt(speed_limit):
            # Forward, the sines take half the limit and the mean the other half: v >= 0.
            shape = designer(speed_limit * (1.0 if self.reverse else 0.5),
                             lim.max_linear_acceleration)
            if not self.reverse:
                shape = shape._replace(mean=peaks(shape, grid, RAMP)[0])
            speed, speed_peaks = self._fit(shape, grid, speed_limit, lim.max_linear_acceleration)
            table = self._table(speed, heading, grid)
            reach = (float(np.hypot(table['x'][0], table['y'][0]).max())
                     + speed_peaks[0] * self._h / 2)
            return speed, speed_peaks, table, reach

        inside, outside = 0.0, math.inf  # speed limits known to keep the axle in, and not
        speed_limit, best = lim.max_linear_velocity, None
        for _ in range(_RADIUS_TRIES):
            result = attempt(speed_limit)
            if result[3] <= radius:
                inside, best = speed_limit, result
                if outside == math.inf:
                    return best
            else:
                outside, last = speed_limit, result
            if outside - inside < 0.01 * outside:
                break
            # From outside only, as if the reach went with the speed; then by halves.
            speed_limit = (result[1][0] * radius / result[3] if best is None
                           else 0.5 * (inside + outside))
        if best is not None:
            return best
        speed, speed_peaks, table, reach = last
        factor = radius / reach
        for name in ('x', 'y', 'v'):
            table[name] *= factor
        return (speed.scaled(factor), tuple(factor * p for p in speed_peaks), table,
                factor * reach)

    @staticmethod
    def _fit(signal: Multisine, grid: np.ndarray, signal_limit: float,
             rate_limit: float) -> Tuple[Multisine, Tuple[float, float]]:
        """Return ``signal`` scaled to its limits over the ramp and a period, and its peaks."""
        scale, _ = fit(signal, grid, RAMP, (signal_limit, rate_limit))
        scale *= _SAFETY
        return signal.scaled(scale), peaks(signal.scaled(scale), grid, RAMP)

    def _heading(self, turn: Multisine, grid: np.ndarray) -> tuple:
        """
        Return w and its rates, the heading at the grid points, its cos and sin within cells.

        The cosine and sine are at the 8 Gauss-Legendre nodes of every cell. The heading
        integrates w by 8-point Gauss-Legendre on every cell, from 0; within a cell it is its
        quintic Hermite interpolant.
        """
        h = self._h
        w = ramped(turn, grid, 2, RAMP)
        w_inner = ramped(turn, grid[:-1, None] + h * _GAUSS_U[None, :], 0, RAMP)[0]
        theta = np.concatenate(([0.0], np.cumsum(h * w_inner @ _GAUSS_W)))
        theta_inner = evaluate(hermite(theta, w[0], w[1], h), _GAUSS_U[None, :])
        return w, theta, np.cos(theta_inner), np.sin(theta_inner)

    def _table(self, speed: Multisine, heading: tuple, grid: np.ndarray) -> dict:
        """
        Return the axle's motion at the grid points, in the local frame (start at 0, heading 0).

        Each entry is (value, rate, second rate) at the points. The position integrates
        v (cos, sin)(theta) by 8-point Gauss-Legendre on every cell (see :meth:`_heading`).
        """
        h = self._h
        w, theta, cos_inner, sin_inner = heading
        v = ramped(speed, grid, 2, RAMP)
        v_inner = ramped(speed, grid[:-1, None] + h * _GAUSS_U[None, :], 0, RAMP)[0]
        x = np.concatenate(([0.0], np.cumsum(h * (v_inner * cos_inner) @ _GAUSS_W)))
        y = np.concatenate(([0.0], np.cumsum(h * (v_inner * sin_inner) @ _GAUSS_W)))
        c, s = np.cos(theta), np.sin(theta)
        return {'x': np.array([x, v[0] * c, v[1] * c - v[0] * w[0] * s]),
                'y': np.array([y, v[0] * s, v[1] * s + v[0] * w[0] * c]),
                'theta': np.array([theta, w[0], w[1]]), 'v': v, 'w': w}

    def _coefficients(self, table: dict, start: AxleState) -> list:
        """
        Return the cells' interpolants in the world, as one tuple of 40 floats a cell.

        x, y, theta, v, w: 6 coefficients each (u^0 .. u^5); then v_dot and w_dot: the
        derivatives' 5 coefficients, in 1/s.
        """
        h = self._h
        cos0, sin0 = math.cos(start.theta), math.sin(start.theta)
        x, y = table['x'], table['y']
        origin = np.array([1.0, 0.0, 0.0])[:, None]  # a shift moves the value, not its rates
        parts = [hermite(*(start.x * origin + cos0 * x - sin0 * y), h),
                 hermite(*(start.y * origin + sin0 * x + cos0 * y), h),
                 hermite(*(start.theta * origin + table['theta']), h),
                 hermite(*table['v'], h), hermite(*table['w'], h)]
        parts += [coefficients[:, 1:] * np.arange(1.0, 6.0) / h for coefficients in parts[3:5]]
        return [tuple(row) for row in np.column_stack(parts).tolist()]

    def state(self, t: float) -> AxleState:
        """Return the axle's state at time t (s): at rest at its start before t = 0."""
        x, y, theta, v, w, v_dot, w_dot, c, s = self._axle(t)
        return AxleState(x, y, theta, v, w, v_dot * c - v * w * s, v_dot * s + v * w * c, w_dot)

    def sample(self, t: float) -> ReferenceSample:
        """
        Return the reference at time t (s): point c, as ``point_c_sample`` of :meth:`state`.

        Written out here (a sample is taken at every step): pose (p_axle + d (cos, sin),
        theta), twist (v, d w, w), acceleration a_axle + d (w_dot (-sin, cos) - w^2 (cos, sin)).
        """
        x, y, theta, v, w, v_dot, w_dot, c, s = self._axle(t)
        d = self.com_offset
        ax, ay = v_dot - d * w * w, v * w + d * w_dot  # in the cart's frame
        return ReferenceSample((x + d * c, y + d * s, theta), (v, d * w, w),
                               (ax * c - ay * s, ax * s + ay * c, w_dot))

    def _axle(self, t: float) -> tuple:
        """Return x, y, theta, v, w, v_dot, w_dot, cos theta, sin theta of the axle at t."""
        if not t > 0.0:
            if t != t:
                raise ValueError(f'time must be finite, got {t!r}')
            return self._rest
        turned = 0.0
        if t >= self._end:
            if t == math.inf:
                raise ValueError(f'time must be finite, got {t!r}')
            laps = (t - RAMP) // self.period
            t, turned = t - laps * self.period, laps * self.turning
            if t >= self._end:  # rounding
                t, turned = t - self.period, turned + self.turning
        k = t * self._rate
        i = int(k)
        if i >= self._last:
            i = self._last
        u = k - i
        (x0, x1, x2, x3, x4, x5, y0, y1, y2, y3, y4, y5, h0, h1, h2, h3, h4, h5,
         v0, v1, v2, v3, v4, v5, w0, w1, w2, w3, w4, w5,
         a1, a2, a3, a4, a5, b1, b2, b3, b4, b5) = self._cells[i]
        theta = turned + h0 + u * (h1 + u * (h2 + u * (h3 + u * (h4 + u * h5))))
        return (x0 + u * (x1 + u * (x2 + u * (x3 + u * (x4 + u * x5)))),
                y0 + u * (y1 + u * (y2 + u * (y3 + u * (y4 + u * y5)))), theta,
                v0 + u * (v1 + u * (v2 + u * (v3 + u * (v4 + u * v5)))),
                w0 + u * (w1 + u * (w2 + u * (w3 + u * (w4 + u * w5)))),
                a1 + u * (a2 + u * (a3 + u * (a4 + u * a5))),
                b1 + u * (b2 + u * (b3 + u * (b4 + u * b5))), math.cos(theta), math.sin(theta))
