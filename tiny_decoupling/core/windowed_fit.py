"""
Least squares on a cart's equations integrated over windows, with honest standard errors.

A record's intervals (:func:`~tiny_decoupling.core.wheel_record.interval_motion`) are tiled
with non-overlapping windows (:func:`tile_windows`), each ended by a block at either end.
Averaging m (v(t) - v(s)) = integral of the forces from s to t over s in the first block and
t in the last gives

    m (mean v over the last block - mean v over the first) = integral of K(u) * forces du

with K ramping from 0 to 1 over the first block and back over the last
(:func:`window_integrals`): nothing is differentiated, and a block's mean speed is the
encoders' position difference over it divided by its length, exact to a tick. The same holds
for the turn rate. :func:`design_rows` makes one row of each equation a window;
:func:`least_squares` weights each equation by its residuals' scale and solves them
together. Windows of high leverage that the model does not fit (the start of a run) are
found by their deleted residuals and left out (:func:`inliers`). The standard errors are the
largest of the classical ones, Newey-West's (residuals correlated from one window to the
next) and a delete-a-group jackknife's (an error that changes along the run). No ROS here.
"""

from dataclasses import dataclass
import math
from typing import Dict, Optional, Tuple

import numpy as np

from tiny_decoupling.core.wheel_record import NotIdentifiable

__all__ = ['at_least', 'autocorrelation', 'block_noise', 'BLOCK', 'conditioning',
           'design_rows', 'inliers', 'jackknife_variances', 'least_squares', 'MIN_WINDOWS',
           'rms', 'tile_windows', 'window_integrals', 'WINDOW', 'Windows']

# Windows of the integrated equations, s, unless the data is too short for enough of them.
WINDOW = 0.5
MIN_WINDOWS = 20
# The blocks whose mean speeds end a window, s: at most a third of a window, at least one
# sample interval. Longer blocks average the encoders' ticks out of the mean speeds.
BLOCK = 0.05
# An interval this many times the median one is a gap (messages lost): no window spans it.
GAP_FACTOR = 5.0
# A window is an outlier when its residual is beyond this many robust standard deviations;
# at most this fraction of the windows is left out.
OUTLIER = 5.0
MAX_OUTLIERS = 0.1
# Groups of the jackknife's estimate of the standard errors.
JACKKNIFE = 10


@dataclass(frozen=True)
class Windows:
    """Where the windows lie: their first intervals, and their and their blocks' lengths."""

    starts: np.ndarray
    length: int  # intervals a window
    block: int  # intervals a block


def tile_windows(steps: np.ndarray, start: int, stop: int, window: Optional[float],
                 block: float) -> Windows:
    """Tile intervals [start, stop) with windows; none spans a gap (NotIdentifiable)."""
    if stop - start < 2:
        raise NotIdentifiable(f'too few samples: {stop - start + 1} to fit')
    median = float(np.median(steps[start:stop]))
    duration = float(np.sum(steps[start:stop]))
    if window is None:
        window = min(WINDOW, duration / MIN_WINDOWS)
    length = int(window / median + 1e-9)
    block_intervals = max(1, min(int(round(block / median)), length // 3))
    if length < 3:
        raise NotIdentifiable(
            f'too few samples: {duration:.3g} s of data to fit at {1.0 / median:.4g} Hz give '
            f'fewer than {MIN_WINDOWS} windows of three samples')
    starts = np.arange(start, stop - length + 1, length)
    gaps = np.flatnonzero(steps[start:stop] > GAP_FACTOR * median) + start
    spans_gap = np.searchsorted(gaps, starts + length) > np.searchsorted(gaps, starts)
    starts = starts[~spans_gap]
    if starts.size < MIN_WINDOWS:
        raise NotIdentifiable(f'too few samples: {starts.size} windows of {length * median:.3g}'
                              f' s without a gap to fit, fewer than {MIN_WINDOWS}')
    return Windows(starts, length, block_intervals)


def window_integrals(motion: Dict[str, np.ndarray], windows: Windows) -> Dict[str, np.ndarray]:
    """
    Return each window's block-mean differences of v, w and kernel integrals of the rest.

    The kernel K ramps from 0 to 1 over the first block and back to 0 over the last; an
    interval's weight is K at its middle times its length (exact for K linear over it).
    """
    index = windows.starts[:, None] + np.arange(windows.length)[None, :]
    steps = motion['h'][index]
    ends = np.cumsum(steps, axis=1)
    middles = ends - 0.5 * steps
    total = ends[:, -1:]
    first, last = slice(0, windows.block), slice(windows.length - windows.block, None)
    first_length = ends[:, windows.block - 1:windows.block]
    last_length = total - ends[:, -windows.block - 1:-windows.block]
    kernel = np.ones_like(steps)
    kernel[:, first] = middles[:, first] / first_length
    kernel[:, last] = (total - middles[:, last]) / last_length
    weight = kernel * steps
    result = {name: np.sum(weight * motion[name][index], axis=1)
              for name in ('v', 'w', 'force', 'moment', 'push', 'turn')}
    result['duration'] = np.sum(weight, axis=1)
    for name in ('v', 'w', 'force', 'moment'):
        values = motion[name][index] * steps
        result['delta_' + name] = (np.sum(values[:, last], axis=1) / last_length[:, 0]
                                   - np.sum(values[:, first], axis=1) / first_length[:, 0])
    return result


def design_rows(integrals: Dict[str, np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return the rows (speed equation's, then the turn's) and their impulses.

    The last column is the torques' timing: torques that act delta later than their
    samples say add delta (F(end) - F(start)) to a window's impulse, to first order. Between
    samples nothing says how a torque went: the trapezoid of torques held from one sample to
    the next is off by half an interval, and that of a motor's lagging torque by a fraction
    of one. Both act as such a shift, and fitted, it does not bias the cart's parameters.
    """
    zero = np.zeros_like(integrals['v'])
    speed = np.column_stack([integrals['delta_v'], zero, integrals['v'], zero,
                             integrals['push'], integrals['delta_force']])
    turn = np.column_stack([zero, integrals['delta_w'], zero, integrals['w'],
                            integrals['turn'], integrals['delta_moment']])
    return np.vstack([speed, turn]), np.concatenate([integrals['force'], integrals['moment']])


def block_noise(values: np.ndarray, steps: np.ndarray, block: int) -> Tuple[float, float]:
    """
    Return the RMS of a signal's block means and the standard deviation of their noise.

    The noise is read off the second differences of consecutive block means (robustly, by
    their median): a motion smooth over three blocks hardly changes them.
    """
    count = values.size // block
    if count < 3:
        return float(np.sqrt(np.mean(values ** 2))), 0.0
    weighted = (values[:count * block] * steps[:count * block]).reshape(count, block)
    means = weighted.sum(axis=1) / steps[:count * block].reshape(count, block).sum(axis=1)
    second = means[2:] - 2.0 * means[1:-1] + means[:-2]
    noise = 1.4826 * float(np.median(np.abs(second))) / math.sqrt(6.0)
    return float(np.sqrt(np.mean(means ** 2))), noise


def least_squares(design: np.ndarray, impulses: np.ndarray,
                  windows: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    Solve the weighted least squares of both equations' rows.

    Each equation's rows are weighted by its residuals' scale (two passes: first by the
    impulses' scale). Returns the estimate, its covariance (the classical one, its
    variances raised to Newey-West's where those are larger), the residual scales and the
    weighted residuals.
    """
    equation = np.repeat([0, 1], windows)
    scale = np.array([rms(impulses[:windows]), rms(impulses[windows:])])
    scale[~(scale > 0.0)] = 1.0
    for _ in range(2):
        weights = 1.0 / scale[equation]
        rows, target = design * weights[:, None], impulses * weights
        estimate = np.linalg.lstsq(rows, target, rcond=None)[0]
        residual = impulses - design @ estimate
        # Each equation fits four of the six parameters (tau_c and delta in both).
        dof = max(windows - 4, 1)
        fitted = np.array([math.sqrt(np.sum(residual[:windows] ** 2) / dof),
                           math.sqrt(np.sum(residual[windows:] ** 2) / dof)])
        scale = np.where(fitted > 0.0, fitted, scale)
    weights = 1.0 / scale[equation]
    rows, whitened = design * weights[:, None], residual * weights
    normal = rows.T @ rows
    inverse = np.linalg.pinv(normal)
    # Newey-West: the scores of a window (both equations', at the same time) may correlate
    # with those of the windows near it.
    scores = rows[:windows] * whitened[:windows, None] + rows[windows:] * whitened[windows:, None]
    lags = int(4.0 * (windows / 100.0) ** (2.0 / 9.0))
    meat = scores.T @ scores
    for lag in range(1, lags + 1):
        product = scores[lag:].T @ scores[:-lag]
        meat += (1.0 - lag / (lags + 1.0)) * (product + product.T)
    robust = inverse @ meat @ inverse
    return estimate, at_least(inverse, np.diag(robust)), scale, whitened


def at_least(covariance: np.ndarray, variances: np.ndarray) -> np.ndarray:
    """Return the covariance scaled so that each variance is at least ``variances``'."""
    own = np.maximum(np.diag(covariance), np.finfo(float).tiny)
    larger = np.sqrt(np.maximum(own, variances) / own)
    return covariance * np.outer(larger, larger)


def jackknife_variances(design: np.ndarray, impulses: np.ndarray, windows: int) -> np.ndarray:
    """
    Return the delete-a-group jackknife's variances of the estimate, over JACKKNIFE groups.

    The groups are runs of consecutive windows: an error that changes along the run (the
    cart's state, the floor) shows in how the estimate moves without each part of it.
    """
    groups = np.array_split(np.arange(windows), min(JACKKNIFE, windows))
    estimates = []
    for group in groups:
        keep = np.ones(windows, dtype=bool)
        keep[group] = False
        both = np.concatenate([keep, keep])
        estimates.append(least_squares(design[both], impulses[both],
                                       int(np.count_nonzero(keep)))[0])
    estimates = np.array(estimates)
    count = len(groups)
    return (count - 1) / count * np.sum((estimates - estimates.mean(axis=0)) ** 2, axis=0)


def rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values ** 2))) if values.size else 0.0


def conditioning(design: np.ndarray, scale: np.ndarray,
                 windows: int) -> Tuple[float, np.ndarray]:
    """Return the condition number and each column's variance inflation factor."""
    rows = design / np.repeat(scale, windows)[:, None]
    norms = np.linalg.norm(rows, axis=0)
    normalized = rows / np.where(norms > 0.0, norms, 1.0)
    singular = np.linalg.svd(normalized, compute_uv=False)
    condition = float(singular[0] / singular[-1]) if singular[-1] > 0.0 else math.inf
    gram = normalized.T @ normalized
    try:
        inflation = np.diag(np.linalg.inv(gram)) * np.diag(gram)
    except np.linalg.LinAlgError:
        inflation = np.full(design.shape[1], math.inf)
    inflation = np.where(norms > 0.0, inflation, math.inf)
    return condition, inflation


def inliers(design: np.ndarray, impulses: np.ndarray) -> np.ndarray:
    """
    Return which windows to fit: those whose residuals are not outliers.

    A window is judged by its deleted residual, its residual in a fit without it
    ((1 - H)^-1 r, H its block of the hat matrix): a window of high leverage, such as the
    start of a run (torques stepped from rest, which the samples do not follow closely),
    draws a least-squares fit towards itself and hides its own error, but not from this.
    The window furthest beyond OUTLIER robust standard deviations (1.4826 times the median
    absolute deleted residual) of either equation is left out, then the next, at most
    MAX_OUTLIERS of the windows.
    """
    count = design.shape[0] // 2
    kept = np.ones(count, dtype=bool)
    for _ in range(int(MAX_OUTLIERS * count)):
        both = np.concatenate([kept, kept])
        fitted = int(np.count_nonzero(kept))
        _, _, scale, whitened = least_squares(design[both], impulses[both], fitted)
        rows = design[both] / np.repeat(scale, fitted)[:, None]
        basis = np.linalg.qr(rows)[0]
        first, second = basis[:fitted], basis[fitted:]
        # Each window's 2 x 2 block of I - H, and its deleted residuals.
        a = 1.0 - np.sum(first * first, axis=1)
        b = -np.sum(first * second, axis=1)
        c = 1.0 - np.sum(second * second, axis=1)
        determinant = np.maximum(a * c - b * b, 1e-12)
        r1, r2 = whitened[:fitted], whitened[fitted:]
        deleted = np.abs(np.vstack([(c * r1 - b * r2), (a * r2 - b * r1)]) / determinant)
        spread = 1.4826 * np.median(deleted, axis=1)
        distance = np.max(deleted / np.where(spread > 0.0, spread, np.inf)[:, None], axis=0)
        worst = int(np.argmax(distance))
        if not distance[worst] > OUTLIER:
            break
        kept[np.flatnonzero(kept)[worst]] = False
    return kept


def autocorrelation(whitened: np.ndarray, windows: int) -> float:
    """Return the lag-1 autocorrelation of each equation's residuals, pooled."""
    pairs = [(part[1:], part[:-1]) for part in (whitened[:windows], whitened[windows:])]
    numerator = sum(float(np.dot(a, b)) for a, b in pairs)
    denominator = float(np.dot(whitened, whitened))
    return numerator / denominator if denominator > 0.0 else 0.0
