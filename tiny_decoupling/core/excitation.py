"""
A reference cart that excites a cart's dynamics for identification: within limits, in a disc.

Fitting m, J = I - m d^2, viscous b_v, b_w and Coulomb friction from recorded torques and
wheel motion (the reduced dynamics are linear in them) needs a motion whose v, w, v_dot,
w_dot and wheel-rate signs are all rich. :class:`Excitation` drives its axle with

    v(t) = V e(t) sum_k a_k sin(2 pi f_k t + phi_k),   w(t) = W e(t) sum_k b_k sin(...),

two multisines on the harmonics of f_0 = the band's low end, faded in from rest by a ramp
e(t) (a quintic smoothstep over :data:`RAMP` s, so v, w and their rates start at 0 and the
acceleration never jumps). v takes the odd harmonics of f_0, w the even ones, each
``components`` of them spread over the band on a log scale. Each sine takes the same share
of the limit that is the tighter at its frequency (a_k proportional to min(v_max,
a_max / omega_k), b_k to min(w_max, alpha_max / omega_k)), and the phases are drawn from
``seed`` for a low crest factor.

Why odd and even: after the ramp, v(t + P/2) = -v(t) and w(t + P/2) = w(t) with P = 1 / f_0,
so the heading after half a period is what it was, the cart's velocity is the opposite of
what it was, and the second half of every period undoes the first. The motion is periodic
(period P) for any amplitudes and phases, so the axle's largest distance from its start is
that of the ramp and one period, computed once: a bound for all time, not only for a run.

V and W are the largest that keep |v| <= max_linear_velocity, |v_dot| <=
max_linear_acceleration, |w| <= max_angular_velocity and |w_dot| <= max_angular_acceleration
(peaks over the ramp and a period on a grid, plus a bound on what a peak can rise between
its points), and V is lowered further, if needed, so that the axle stays within ``radius``
of its start (positions scale with V; the heading does not depend on it).

A sample is a table look-up: the axle's x, y, theta, v and w are quintic Hermite
interpolants (value, rate and second rate matched at the ends of every cell, so v_dot and
w_dot are continuous) on cells of at most 10 ms over the ramp and a period; later times
wrap onto the period. The sample is point c, ``com_offset`` ahead of the axle
(:func:`~tiny_decoupling.core.commanded.point_c_sample`). No ROS here.
"""

import math
import random
from typing import NamedTuple, Sequence, Tuple

import numpy as np

from tiny_decoupling.core.commanded import axle_at_rest, AxleState, MotionLimits
from tiny_decoupling.core.trajectory import ReferenceSample

__all__ = ['Excitation', 'MAX_COMPONENTS', 'Multisine', 'RAMP', 'ramp_envelope']

_TWO_PI = 2.0 * math.pi
RAMP = 5.0            # s over which the motion fades in from rest
MAX_COMPONENTS = 32   # sines in each of v and w, at most
MAX_CELLS = 50_000    # cells of the table (the ramp and a period)
_CELL = 0.01          # s, the longest cell, and at most 1 / (50 f_high)
_CANDIDATES = 64      # phase sets drawn from the seed, the one of the lowest peaks kept
_RADIUS_TRIES = 8      # designs of v for a smaller speed, before it is only scaled down
_SAFETY = 1.0 - 1e-6  # margin on every limit, for the rounding of the interpolants
# 8-point Gauss-Legendre nodes on [0, 1] and their weights.
_GAUSS = np.polynomial.legendre.leggauss(8)
_GAUSS_U, _GAUSS_W = 0.5 * (_GAUSS[0] + 1.0), 0.5 * _GAUSS[1]


class Multisine(NamedTuple):
    """One signal of the design: sum_k amplitudes[k] sin(2 pi frequencies[k] t + phases[k])."""

    frequencies: Tuple[float, ...]  # Hz
    amplitudes: Tuple[float, ...]   # in the signal's unit (m/s, rad/s)
    phases: Tuple[float, ...]       # rad

    def derivatives(self, t: np.ndarray, order: int) -> np.ndarray:
        """Return the signal and its first ``order`` time derivatives at ``t``, by rows."""
        out = np.zeros((order + 1,) + np.shape(t))
        for f, a, phi in zip(self.frequencies, self.amplitudes, self.phases):
            omega = _TWO_PI * f
            angle = omega * t + phi
            s, c = np.sin(angle), np.cos(angle)
            # d^j/dt^j sin = omega^j (s, c, -s, -c)[j % 4].
            for j in range(order + 1):
                out[j] += a * omega ** j * (s, c, -s, -c)[j % 4]
        return out

    def bound(self, order: int) -> float:
        """Return sum_k |a_k| (2 pi f_k)^order: a bound on |d^order/dt^order| of the signal."""
        return sum(abs(a) * (_TWO_PI * f) ** order
                   for f, a in zip(self.frequencies, self.amplitudes))

    def scaled(self, factor: float) -> 'Multisine':
        """Return the signal with every amplitude times ``factor``."""
        return self._replace(amplitudes=tuple(float(factor * a) for a in self.amplitudes))


def ramp_envelope(t: np.ndarray, duration: float = RAMP) -> np.ndarray:
    """
    Return the fade-in e(t) and its first three derivatives at ``t``, by rows.

    e = 10 s^3 - 15 s^4 + 6 s^5 with s = t / duration clipped to [0, 1]: 0 before the start,
    1 after the ramp, with e' and e'' zero at both ends.
    """
    s = np.clip(np.asarray(t, dtype=float) / duration, 0.0, 1.0)
    return np.array([s ** 3 * (10.0 + s * (-15.0 + 6.0 * s)),
                     30.0 * s ** 2 * (1.0 - s) ** 2 / duration,
                     60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / duration ** 2,
                     60.0 * (1.0 - 6.0 * s * (1.0 - s)) * ((s > 0.0) & (s < 1.0))
                     / duration ** 3])


# Bounds on |e'|, |e''|, |e'''| for a ramp of 1 s (times duration^-j for another).
_ENVELOPE_BOUNDS = (1.0, 15.0 / 8.0, 10.0 / math.sqrt(3.0), 60.0)


def _ramped(signal: Multisine, t: np.ndarray, order: int) -> np.ndarray:
    """Return e(t) times the signal, and its first ``order`` derivatives (Leibniz), by rows."""
    raw, envelope = signal.derivatives(t, order), ramp_envelope(t)
    out = np.zeros_like(raw)
    for j in range(order + 1):
        for i in range(j + 1):
            out[j] += math.comb(j, i) * envelope[i] * raw[j - i]
    return out


def _ramped_bound(signal: Multisine, order: int) -> float:
    """Return a bound on |d^order/dt^order (e(t) signal(t))| for all t."""
    return sum(math.comb(order, i) * _ENVELOPE_BOUNDS[i] / RAMP ** i * signal.bound(order - i)
               for i in range(order + 1))


def _peaks(signal: Multisine, t: np.ndarray) -> Tuple[float, float]:
    """
    Return bounds on max |e s| and max |d(e s)/dt| over [t[0], t[-1]] (t evenly spaced).

    Between grid points h apart a function with |f''| <= M rises at most M h^2 / 8 above the
    larger of its two end values.
    """
    h = t[1] - t[0]
    values = _ramped(signal, t, 1)
    return tuple(float(np.abs(values[j]).max()) + h * h / 8.0 * _ramped_bound(signal, j + 2)
                 for j in range(2))


def _spread(allowed: Sequence[int], count: int) -> Tuple[int, ...]:
    """Return ``count`` of the harmonics ``allowed``, spread over them on a log scale."""
    pool, chosen = list(allowed), []
    for target in np.geomspace(allowed[0], allowed[-1], count):
        best = min(pool, key=lambda n: abs(math.log(n / target)))
        pool.remove(best)
        chosen.append(best)
    return tuple(sorted(chosen))


def _phase_sets(rng: random.Random, count: int) -> list:
    """Return :data:`_CANDIDATES` phase sets of ``count`` phases, drawn from ``rng``."""
    return [np.array([_TWO_PI * rng.random() for _ in range(count)])
            for _ in range(_CANDIDATES)]


def _design(harmonics: Tuple[int, ...], f0: float, speed_limit: float, rate_limit: float,
            phase_sets: list) -> Multisine:
    """
    Return a multisine on ``harmonics`` of f0 shaped by its two limits, not yet scaled.

    Each sine takes the same share of the limit that is the tighter at its frequency:
    amplitude min(speed_limit, rate_limit / omega), so the sum is as rich in the signal
    below omega = rate_limit / speed_limit as in its rate above. Of the phase sets, the one
    whose signal and rate have the largest RMS against their limits, once scaled into both
    (the lowest crest factors), is kept. Peaks here are on a grid over one period, without
    the ramp; the caller sets the scale.
    """
    frequencies = np.array([n * f0 for n in harmonics])
    omega = _TWO_PI * frequencies
    amplitudes = np.minimum(speed_limit, rate_limit / omega)
    t = np.arange(0.0, 1.0 / f0, 1.0 / (20.0 * frequencies[-1]))
    phases = np.array(phase_sets)  # a row per candidate
    angle = omega[None, :, None] * t[None, None, :] + phases[:, :, None]
    signal = np.einsum('k,ckm->cm', amplitudes, np.sin(angle))
    rate = np.einsum('k,ckm->cm', amplitudes * omega, np.cos(angle))
    scale = np.minimum(speed_limit / np.abs(signal).max(axis=1),
                       rate_limit / np.abs(rate).max(axis=1))
    quality = scale * (np.sqrt(np.mean(signal ** 2, axis=1)) / speed_limit
                       + np.sqrt(np.mean(rate ** 2, axis=1)) / rate_limit)
    best = int(np.argmax(quality))
    return Multisine(tuple(frequencies.tolist()), tuple(amplitudes.tolist()),
                     tuple(phases[best].tolist()))


def _hermite(values: np.ndarray, rates: np.ndarray, second: np.ndarray, h: float) -> np.ndarray:
    """
    Return the quintic Hermite coefficients (c0 .. c5, in u = (t - t_i) / h) of every cell.

    ``values``, ``rates``, ``second`` are a function and its first two derivatives at the
    cell edges; the result has a row per cell.
    """
    f0, f1 = values[:-1], values[1:]
    d0, d1 = h * rates[:-1], h * rates[1:]
    s0, s1 = h * h * second[:-1], h * h * second[1:]
    delta = f1 - f0
    return np.column_stack((
        f0, d0, 0.5 * s0,
        10.0 * delta - 6.0 * d0 - 4.0 * d1 - 1.5 * s0 + 0.5 * s1,
        -15.0 * delta + 8.0 * d0 + 7.0 * d1 + 1.5 * s0 - s1,
        6.0 * delta - 3.0 * (d0 + d1) - 0.5 * (s0 - s1)))


def _evaluate(coefficients: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Return the polynomials of ``coefficients`` (a row per cell) at u, row by row."""
    result = coefficients[:, 5:6]
    for k in range(4, -1, -1):
        result = coefficients[:, k:k + 1] + u * result
    return result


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
    """Return the odd and the even harmonics of ``low`` up to ``high``, and the table's cells."""
    top = int(math.floor(high / low * (1.0 + 1e-12)))
    odd, even = list(range(1, top + 1, 2)), list(range(2, top + 1, 2))
    if len(even) < components:
        raise ValueError(
            f'excitation_band {[low, high]} holds {len(odd)} odd and {len(even)} even '
            f'harmonics of its low end, fewer than excitation_components = {components}: '
            'widen the band or take fewer components')
    cells = int(math.ceil((RAMP + 1.0 / low) / min(_CELL, 0.02 / high)))
    if cells > MAX_CELLS:
        raise ValueError(f'excitation_band {[low, high]} is too wide: its table would have '
                         f'{cells} cells, more than {MAX_CELLS}')
    return odd, even, cells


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
        Frequencies [low, high] (Hz): the motion's period is 1 / low, its sines are
        harmonics of low up to high.
    components : int
        Sines in each of v and w (1 .. :data:`MAX_COMPONENTS`); the band must hold as many
        odd harmonics of low (for v) and as many even ones (for w).
    seed : int
        Seed of the phases (>= 0): the same seed, the same motion.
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
        v(t) and w(t) after the ramp, their amplitudes scaled.
    period : float
        P = 1 / band[0], s: from :data:`RAMP` on, the motion repeats every P.
    reach : float
        A bound (m, <= radius) on the axle's distance from its start, for all time.
    peaks : (float, float, float, float)
        Bounds on |v|, |w|, |v_dot| and |w_dot| over all time.

    """

    def __init__(self, limits: MotionLimits = None, radius: float = 2.0,
                 band: Sequence[float] = (0.1, 2.0), components: int = 6, seed: int = 0,
                 initial_pose: Sequence[float] = (0.0, 0.0, 0.0), com_offset: float = 1.0):
        self.limits = limits if limits is not None else MotionLimits()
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
        self.com_offset = com_offset
        self.period = 1.0 / low
        odd, even, cells = _harmonics(low, high, components)
        rng = random.Random(seed)
        turn_phases, speed_phases = (_phase_sets(rng, components) for _ in range(2))
        lim = self.limits
        self._h = (RAMP + self.period) / cells
        grid = np.linspace(0.0, RAMP + self.period, cells + 1)
        turn, turn_peaks = self._fit(
            _design(_spread(even, components), low, lim.max_angular_velocity,
                    lim.max_angular_acceleration, turn_phases),
            grid, lim.max_angular_velocity, lim.max_angular_acceleration)
        speed, speed_peaks, table, self.reach = self._within_radius(
            _spread(odd, components), speed_phases, turn, grid)
        self.speed, self.turn_rate = speed, turn
        self.peaks = (speed_peaks[0], turn_peaks[0], speed_peaks[1], turn_peaks[1])
        self._start = start
        self._cells = self._coefficients(table, start)
        self._rate, self._end = 1.0 / self._h, RAMP + self.period
        self._last = len(self._cells) - 1
        self._rest = (start.x, start.y, start.theta, 0.0, 0.0, 0.0, 0.0, math.cos(start.theta),
                      math.sin(start.theta))

    def _within_radius(self, harmonics: Tuple[int, ...], phase_sets: list, turn: Multisine,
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

        def attempt(speed_limit):
            speed, peaks = self._fit(
                _design(harmonics, self.band[0], speed_limit, lim.max_linear_acceleration,
                        phase_sets), grid, speed_limit, lim.max_linear_acceleration)
            table = self._table(speed, turn, grid)
            reach = float(np.hypot(table['x'][0], table['y'][0]).max()) + peaks[0] * self._h / 2
            return speed, peaks, table, reach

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
        speed, peaks, table, reach = last
        factor = radius / reach
        for name in ('x', 'y', 'v'):
            table[name] *= factor
        return speed.scaled(factor), tuple(factor * p for p in peaks), table, factor * reach

    @staticmethod
    def _fit(signal: Multisine, grid: np.ndarray, speed_limit: float,
             rate_limit: float) -> Tuple[Multisine, Tuple[float, float]]:
        """Return ``signal`` scaled to its limits over the ramp and a period, and its peaks."""
        peak, rate_peak = _peaks(signal, grid)
        scale = _SAFETY * min(speed_limit / peak, rate_limit / rate_peak)
        return signal.scaled(scale), (float(scale * peak), float(scale * rate_peak))

    def _table(self, speed: Multisine, turn: Multisine, grid: np.ndarray) -> dict:
        """
        Return the axle's motion at the grid points, in the local frame (start at 0, heading 0).

        Each entry is (value, rate, second rate) at the points. The heading integrates w by
        8-point Gauss-Legendre on every cell; the position integrates v (cos, sin)(theta)
        the same way, theta within a cell from its quintic Hermite interpolant.
        """
        h = self._h
        v, w = _ramped(speed, grid, 2), _ramped(turn, grid, 2)
        inner = (grid[:-1, None] + h * _GAUSS_U[None, :])
        w_inner = _ramped(turn, inner, 0)[0]
        theta = np.concatenate(([0.0], np.cumsum(h * w_inner @ _GAUSS_W)))
        theta_inner = _evaluate(_hermite(theta, w[0], w[1], h), _GAUSS_U[None, :])
        v_inner = _ramped(speed, inner, 0)[0]
        x = np.concatenate(([0.0], np.cumsum(h * (v_inner * np.cos(theta_inner)) @ _GAUSS_W)))
        y = np.concatenate(([0.0], np.cumsum(h * (v_inner * np.sin(theta_inner)) @ _GAUSS_W)))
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
        parts = [_hermite(*(start.x * origin + cos0 * x - sin0 * y), h),
                 _hermite(*(start.y * origin + sin0 * x + cos0 * y), h),
                 _hermite(*(start.theta * origin + table['theta']), h),
                 _hermite(*table['v'], h), _hermite(*table['w'], h)]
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
        if t >= self._end:
            if t == math.inf:
                raise ValueError(f'time must be finite, got {t!r}')
            t = RAMP + math.fmod(t - RAMP, self.period)
        k = t * self._rate
        i = int(k)
        if i >= self._last:
            i = self._last
        u = k - i
        (x0, x1, x2, x3, x4, x5, y0, y1, y2, y3, y4, y5, h0, h1, h2, h3, h4, h5,
         v0, v1, v2, v3, v4, v5, w0, w1, w2, w3, w4, w5,
         a1, a2, a3, a4, a5, b1, b2, b3, b4, b5) = self._cells[i]
        theta = h0 + u * (h1 + u * (h2 + u * (h3 + u * (h4 + u * h5))))
        return (x0 + u * (x1 + u * (x2 + u * (x3 + u * (x4 + u * x5)))),
                y0 + u * (y1 + u * (y2 + u * (y3 + u * (y4 + u * y5)))), theta,
                v0 + u * (v1 + u * (v2 + u * (v3 + u * (v4 + u * v5)))),
                w0 + u * (w1 + u * (w2 + u * (w3 + u * (w4 + u * w5)))),
                a1 + u * (a2 + u * (a3 + u * (a4 + u * a5))),
                b1 + u * (b2 + u * (b3 + u * (b4 + u * b5))), math.cos(theta), math.sin(theta))
