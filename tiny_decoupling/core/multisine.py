"""
Multisines for excitation: their design within two limits, their fade-in, and tables of them.

The building blocks of :mod:`tiny_decoupling.core.excitation`:

- :class:`Multisine`, mean + sum_k a_k sin(2 pi f_k t + phi_k), with its derivatives and
  bounds on them;
- :func:`ramp_envelope`, the fade-in e(t) from rest (a quintic smoothstep), :func:`peaks`,
  rigorous bounds on |e s| and |d(e s)/dt| from a grid, and :func:`fit`, the largest scale
  of a signal that keeps both within limits;
- :class:`Designer`, the amplitudes and phases of a multisine within a signal limit and a
  rate limit;
- :func:`hermite` and :func:`evaluate`, quintic Hermite interpolants of a tabulated motion.

No ROS here.
"""

import math
import random
from typing import NamedTuple, Sequence, Tuple

import numpy as np

__all__ = ['CANDIDATES', 'Designer', 'evaluate', 'fit', 'hermite', 'Multisine', 'peaks',
           'phase_sets', 'ramp_envelope', 'ramped', 'RAMP_RATE_BOUND', 'spread']

_TWO_PI = 2.0 * math.pi
CANDIDATES = 64  # phase sets drawn from the seed, the one of the lowest crest factors kept
# Bounds on |e|, |e'|, |e''|, |e'''| of the fade-in over 1 s (times duration^-j for another).
_ENVELOPE_BOUNDS = (1.0, 15.0 / 8.0, 10.0 / math.sqrt(3.0), 60.0)
RAMP_RATE_BOUND = _ENVELOPE_BOUNDS[1]  # max |e'| of a fade-in over 1 s


class Multisine(NamedTuple):
    """mean + sum_k amplitudes[k] sin(2 pi frequencies[k] t + phases[k])."""

    frequencies: Tuple[float, ...]  # Hz
    amplitudes: Tuple[float, ...]   # in the signal's unit (m/s, rad/s)
    phases: Tuple[float, ...]       # rad
    mean: float = 0.0

    def derivatives(self, t: np.ndarray, order: int) -> np.ndarray:
        """Return the signal and its first ``order`` time derivatives at ``t``, by rows."""
        out = np.zeros((order + 1,) + np.shape(t))
        out[0] += self.mean
        for f, a, phi in zip(self.frequencies, self.amplitudes, self.phases):
            omega = _TWO_PI * f
            angle = omega * t + phi
            s, c = np.sin(angle), np.cos(angle)
            # d^j/dt^j sin = omega^j (s, c, -s, -c)[j % 4].
            for j in range(order + 1):
                out[j] += a * omega ** j * (s, c, -s, -c)[j % 4]
        return out

    def bound(self, order: int) -> float:
        """Return a bound on |d^order/dt^order| of the signal: sum_k |a_k| omega_k^order."""
        return (abs(self.mean) if order == 0 else 0.0) + sum(
            abs(a) * (_TWO_PI * f) ** order for f, a in zip(self.frequencies, self.amplitudes))

    def scaled(self, factor: float) -> 'Multisine':
        """Return the signal times ``factor`` (its mean too)."""
        return self._replace(amplitudes=tuple(float(factor * a) for a in self.amplitudes),
                             mean=float(factor * self.mean))


def ramp_envelope(t: np.ndarray, duration: float) -> np.ndarray:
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


def ramped(signal: Multisine, t: np.ndarray, order: int, ramp: float) -> np.ndarray:
    """Return e(t) times the signal, and its first ``order`` derivatives (Leibniz), by rows."""
    raw, envelope = signal.derivatives(t, order), ramp_envelope(t, ramp)
    out = np.zeros_like(raw)
    for j in range(order + 1):
        for i in range(j + 1):
            out[j] += math.comb(j, i) * envelope[i] * raw[j - i]
    return out


def _ramped_bound(signal: Multisine, order: int, ramp: float) -> float:
    """Return a bound on |d^order/dt^order (e(t) signal(t))| for all t."""
    return sum(math.comb(order, i) * _ENVELOPE_BOUNDS[i] / ramp ** i * signal.bound(order - i)
               for i in range(order + 1))


def peaks(signal: Multisine, t: np.ndarray, ramp: float) -> Tuple[float, float]:
    """
    Return bounds on max |e s| and max |d(e s)/dt| over [t[0], t[-1]] (t evenly spaced).

    Between grid points h apart a function with |f''| <= M rises at most M h^2 / 8 above the
    larger of its two end values.
    """
    h = float(t[1] - t[0])
    values = ramped(signal, t, 1, ramp)
    return tuple(float(np.abs(values[j]).max())
                 + h * h / 8.0 * _ramped_bound(signal, j + 2, ramp) for j in range(2))


def fit(signal: Multisine, t: np.ndarray, ramp: float, limits: Tuple[float, float],
        offset: float = 0.0) -> Tuple[float, Tuple[float, float]]:
    """
    Return the largest c with e (offset + c s) and its rate within ``limits``, and bounds.

    The bounds are those of :func:`peaks` over ``t``, of f = e offset + c e s: at every grid
    point |a_i + c b_i| plus what f can rise between points, h^2 / 8 (M_a + c M_b), must keep
    to the limit; each is linear in c. Returns c and the bounds on max |f| and max |f'|.
    """
    margin = float(t[1] - t[0]) ** 2 / 8.0
    constant = Multisine((), (), (), offset)
    fixed, scaled = ramped(constant, t, 1, ramp), ramped(signal, t, 1, ramp)
    bounds = [(margin * _ramped_bound(constant, j + 2, ramp),
               margin * _ramped_bound(signal, j + 2, ramp)) for j in range(2)]
    scale = math.inf
    for a, b, limit, (fixed_margin, scaled_margin) in zip(fixed, scaled, limits, bounds):
        room = limit - fixed_margin
        # a + c b <= room - c M_b and -(a + c b) <= room - c M_b.
        scale = min(scale, float(np.min((room - a) / (np.maximum(b, 0.0) + scaled_margin))),
                    float(np.min((room + a) / (np.maximum(-b, 0.0) + scaled_margin))))
    return scale, tuple(float(np.abs(a + scale * b).max() + fixed_margin + scale * scaled_margin)
                        for a, b, (fixed_margin, scaled_margin) in zip(fixed, scaled, bounds))


def spread(allowed: Sequence[int], count: int) -> Tuple[int, ...]:
    """Return ``count`` of the harmonics ``allowed``, spread over them on a log scale."""
    pool, chosen = list(allowed), []
    for target in np.geomspace(allowed[0], allowed[-1], count):
        best = min(pool, key=lambda n: abs(math.log(n / target)))
        pool.remove(best)
        chosen.append(best)
    return tuple(sorted(chosen))


def phase_sets(rng: random.Random, count: int) -> list:
    """Return :data:`CANDIDATES` phase sets of ``count`` phases, drawn from ``rng``."""
    return [np.array([_TWO_PI * rng.random() for _ in range(count)])
            for _ in range(CANDIDATES)]


class Designer:
    """
    Multisines on ``harmonics`` of f0, of the ``candidates`` phase sets, shaped by limits.

    The sines of every candidate over one period are computed once; each call shapes them
    for a pair of limits.
    """

    def __init__(self, harmonics: Tuple[int, ...], f0: float, candidates: list) -> None:
        self.frequencies = np.array([n * f0 for n in harmonics])
        self.omega = _TWO_PI * self.frequencies
        t = np.arange(0.0, 1.0 / f0, 1.0 / (20.0 * self.frequencies[-1]))
        self.phases = np.array(candidates)  # a row per candidate
        angle = self.omega[None, :, None] * t[None, None, :] + self.phases[:, :, None]
        self._sines, self._cosines = np.sin(angle), np.cos(angle)

    def __call__(self, signal_limit: float, rate_limit: float) -> Multisine:
        """
        Return a zero-mean multisine shaped by two limits, not yet scaled.

        Each sine takes the same share of the limit that is the tighter at its frequency:
        amplitude min(signal_limit, rate_limit / omega), so the sum is as rich in the signal
        below omega = rate_limit / signal_limit as in its rate above. Of the candidates, the
        one whose signal and rate have the largest RMS against their limits, once scaled
        into both (the lowest crest factors), is kept. Peaks here are on a grid over one
        period, without the ramp; the caller sets the scale.
        """
        amplitudes = np.minimum(signal_limit, rate_limit / self.omega)
        signal = np.einsum('k,ckm->cm', amplitudes, self._sines)
        rate = np.einsum('k,ckm->cm', amplitudes * self.omega, self._cosines)
        scale = np.minimum(signal_limit / np.abs(signal).max(axis=1),
                           rate_limit / np.abs(rate).max(axis=1))
        quality = scale * (np.sqrt(np.mean(signal ** 2, axis=1)) / signal_limit
                           + np.sqrt(np.mean(rate ** 2, axis=1)) / rate_limit)
        best = int(np.argmax(quality))
        return Multisine(tuple(self.frequencies.tolist()), tuple(amplitudes.tolist()),
                         tuple(self.phases[best].tolist()))


def hermite(values: np.ndarray, rates: np.ndarray, second: np.ndarray, h: float) -> np.ndarray:
    """
    Return the quintic Hermite coefficients (c0 .. c5, in u = (t - t_i) / h) of every cell.

    ``values``, ``rates``, ``second`` are a function and its first two derivatives at the
    cell edges, h apart; the result has a row per cell. The interpolant matches all three
    at both edges, so it is twice continuously differentiable across cells.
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


def evaluate(coefficients: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Return the polynomials of ``coefficients`` (a row per cell) at u, row by row."""
    result = coefficients[:, 5:6]
    for k in range(4, -1, -1):
        result = coefficients[:, k:k + 1] + u * result
    return result
