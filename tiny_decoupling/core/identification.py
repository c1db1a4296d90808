"""
Identify a differential-drive cart's mass, inertia and friction from its recorded motion.

The plant's model (:class:`~tiny_decoupling.core.model.CartIntegrator` with viscous and
Coulomb friction) is linear in its unknowns. With v, w the axle's speed and turn rate, rho
the wheel radius, R the half track and the wheel rates omega_r,l = (v +/- R w) / rho:

    m v_dot = (tau_r + tau_l) / rho - b_v v - tau_c (sgn omega_r + sgn omega_l) / rho
    J w_dot = R (tau_r - tau_l) / rho - b_w w - R tau_c (sgn omega_r - sgn omega_l) / rho

with J = I - m d^2 the yaw inertia about the axle. The unknowns are m, J, b_v, b_w and tau_c
(the Coulomb torque at each wheel, in both equations: they are fitted together).

Nothing is differentiated. Each equation is integrated over non-overlapping windows, with
each window's end speeds taken as means over a short block at either end: averaging
m (v(t) - v(s)) = integral of the forces over s in the first block and t in the last gives

    m (mean v over the last block - mean v over the first) = integral of K(u) * forces du

with K ramping from 0 to 1 over the first block and back over the last. A block's mean speed
is the encoders' position difference over it divided by its length, exact to a tick, so the
regression needs positions (or rates) and torques only. Both equations' rows are weighted by
their residuals' scale and solved by least squares; the standard errors are the larger of
the classical ones and Newey-West's, which stay honest when neighbouring windows' residuals
are correlated (a model error spans windows). A bag that cannot pin a parameter down is
refused (:class:`NotIdentifiable`) with the motion it lacks; the last part of the data is
kept back to simulate the identified cart open loop against it (:func:`validate`).
No ROS here: numpy and the standard library only.
"""

from dataclasses import dataclass, field
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from tiny_decoupling.core.model import CartIntegrator, CartParameters

__all__ = ['FIT_FRACTION', 'Fit', 'Geometry', 'identify', 'Identification', 'NotIdentifiable',
           'PARAMETERS', 'parameters_document', 'simulate', 'Validation', 'validate',
           'WheelRecord']

# The unknowns: (name in the fit, symbol, unit).
PARAMETERS = (('mass', 'm', 'kg'), ('reduced_inertia', 'J', 'kg m^2'),
              ('linear_friction', 'b_v', 'N s/m'), ('angular_friction', 'b_w', 'N m s'),
              ('coulomb_friction', 'tau_c', 'N m'), ('torque_delay', 'delta', 's'))
# The cart's parameters are the first five; the last is the torques' timing, fitted alongside.
CART = 5
# The fraction of the data (from its start) fitted; the rest validates the fit.
FIT_FRACTION = 0.7
# Windows of the integrated equations, s, unless the data is too short for enough of them.
WINDOW = 0.5
MIN_WINDOWS = 20
# The blocks whose mean speeds end a window, s (at least one sample interval).
BLOCK = 0.02
# An interval this many times the median one is a gap (messages lost): no window spans it.
GAP_FACTOR = 5.0
# A window is an outlier when its residual is beyond this many robust standard deviations;
# at most this fraction of the windows is left out.
OUTLIER = 5.0
MAX_OUTLIERS = 0.1
# A motion is missing when it stays within this many standard deviations of its noise.
NOISE_MULTIPLE = 5.0
# The regressors are collinear when a column's variance inflation factor exceeds this: a
# parameter's error is then sqrt(VIF) times what the column's own excitation would give.
MAX_VARIANCE_INFLATION = 1e4
# Groups of the jackknife's estimate of the standard errors.
JACKKNIFE = 10
# m and J must come out within this relative standard error.
MAX_RELATIVE_ERROR = 0.1
# A friction term is pinned down when one standard error of it changes the impulses the
# model explains by less than this fraction of them.
MAX_IMPULSE_SHARE = 0.05


class NotIdentifiable(ValueError):
    """The data cannot identify the model; the message says which parameter and why."""


@dataclass(frozen=True)
class Geometry:
    """
    What the identification takes as known: the cart's dimensions.

    Parameters
    ----------
    wheel_radius : float
        rho, m.
    half_track : float
        R, m.
    com_offset : float
        d, m (point c ahead of the axle: only for I = J + m d^2).

    """

    wheel_radius: float = CartParameters.wheel_radius
    half_track: float = CartParameters.half_track
    com_offset: float = CartParameters.com_offset

    def __post_init__(self):
        for name in ('wheel_radius', 'half_track'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be a finite number > 0, got {value!r}')
        if not (math.isfinite(self.com_offset) and self.com_offset >= 0.0):
            raise ValueError(f'com_offset must be a finite number >= 0, got '
                             f'{self.com_offset!r}')


@dataclass(frozen=True)
class WheelRecord:
    """
    A cart's recorded motion as sample intervals: the wheels' mean rates and torques in each.

    Attributes
    ----------
    time : numpy.ndarray
        The N sample times, s, increasing.
    rates : numpy.ndarray
        (N - 1, 2): mean (right, left) wheel rate over each interval, rad/s.
    torques : numpy.ndarray
        (N - 1, 2): mean (right, left) torque the wheels got over each interval, N m.
    description : str
        What the rates and torques were made of.

    """

    time: np.ndarray
    rates: np.ndarray
    torques: np.ndarray
    description: str = ''

    def __post_init__(self):
        count = self.time.size
        if self.rates.shape != (count - 1, 2) or self.torques.shape != (count - 1, 2):
            raise ValueError(f'{count} samples need ({count - 1}, 2) rates and torques, got '
                             f'{self.rates.shape} and {self.torques.shape}')

    @classmethod
    def from_joint_states(cls, time: Sequence[float], efforts: np.ndarray,
                          positions: Optional[np.ndarray] = None,
                          velocities: Optional[np.ndarray] = None) -> 'WheelRecord':
        """
        Make a record of wheel joint states: (right, left) efforts and positions or rates.

        The mean rates are the position differences over each interval when positions are
        given (exact to an encoder tick), else the trapezoid of the rates; the torques are
        the trapezoid of the efforts (the torques applied at the samples' times). Samples with
        a stamp already seen, or not finite, are dropped.
        """
        if positions is None and velocities is None:
            raise ValueError('joint states need positions or velocities')
        time = np.asarray(time, dtype=float)
        columns = [np.asarray(efforts, dtype=float).reshape(-1, 2)]
        columns += [np.asarray(values, dtype=float).reshape(-1, 2)
                    for values in (positions, velocities) if values is not None]
        time, columns = _clean(time, columns)
        efforts = columns[0]
        if positions is not None:
            rates = np.diff(columns[1], axis=0) / np.diff(time)[:, None]
            made_of = 'wheel positions'
        else:
            rates = 0.5 * (columns[1][1:] + columns[1][:-1])
            made_of = 'wheel velocities'
        return cls(time, rates, 0.5 * (efforts[1:] + efforts[:-1]),
                   f'rates from the {made_of}, torques from the efforts')

    @classmethod
    def from_twist(cls, time: Sequence[float], v: Sequence[float], w: Sequence[float],
                   torque_time: Sequence[float], torques: np.ndarray,
                   geometry: Geometry) -> 'WheelRecord':
        """
        Make a record of odometry (v, w) and torque commands, each held until the next.

        The rates are the trapezoid of the odometry's; an interval's torque is the last
        command at or before its start. Intervals before the first command are dropped.
        """
        time, (motion,) = _clean(np.asarray(time, dtype=float), [np.column_stack([v, w])])
        torque_time = np.asarray(torque_time, dtype=float)
        torques = np.asarray(torques, dtype=float).reshape(-1, 2)
        order = np.argsort(torque_time, kind='stable')
        torque_time, torques = torque_time[order], torques[order]
        held = np.searchsorted(torque_time, time[:-1], side='right') - 1
        first = int(np.searchsorted(held, 0))  # held is non-decreasing
        time, motion, held = time[first:], motion[first:], held[first:]
        rho, half_track = geometry.wheel_radius, geometry.half_track
        wheel = np.column_stack([motion[:, 0] + half_track * motion[:, 1],
                                 motion[:, 0] - half_track * motion[:, 1]]) / rho
        return cls(time, 0.5 * (wheel[1:] + wheel[:-1]), torques[held],
                   'rates from the odometry, torques from the commands held')


def _clean(time: np.ndarray, columns: List[np.ndarray]) -> Tuple[np.ndarray, List[np.ndarray]]:
    """Return the samples in time order, without repeated stamps or values not finite."""
    for values in columns:
        if values.shape[0] != time.size:
            raise ValueError(f'{time.size} stamps for {values.shape[0]} samples')
    finite = np.isfinite(time) & np.all([np.all(np.isfinite(c), axis=1) for c in columns], axis=0)
    time, columns = time[finite], [c[finite] for c in columns]
    time, first = np.unique(time, return_index=True)
    return time, [c[first] for c in columns]


@dataclass
class Fit:
    """
    The least-squares estimate and what it rests on.

    Attributes
    ----------
    estimate, standard_error : numpy.ndarray
        Of (m, J, b_v, b_w, tau_c), in the units of :data:`PARAMETERS`.
    covariance : numpy.ndarray
        5 x 5, of the estimate.
    windows : int
        Windows fitted (each gives one row of each equation).
    window, block : float
        Their length and that of the blocks ending them, s.
    residual : tuple of float
        RMS residual of the speed and the turn equation (N s, N m s).
    autocorrelation : float
        Lag-1 autocorrelation of the weighted residuals.
    condition : float
        Condition number of the weighted design, its columns scaled to unit norm.
    variance_inflation : numpy.ndarray
        Each column's variance inflation factor (1: uncorrelated with the others).
    impulse_share : numpy.ndarray
        How much of the impulses one standard error of each parameter would change.
    outliers : tuple of float
        Start (s from the record's first sample) of each window left out as an outlier.

    """

    estimate: np.ndarray
    standard_error: np.ndarray
    covariance: np.ndarray
    windows: int
    window: float
    block: float
    residual: Tuple[float, float]
    autocorrelation: float
    condition: float
    variance_inflation: np.ndarray
    impulse_share: np.ndarray = field(default_factory=lambda: np.zeros(len(PARAMETERS)))
    outliers: Tuple[float, ...] = ()


def _motion(record: WheelRecord, geometry: Geometry) -> Dict[str, np.ndarray]:
    """Return per interval: v, w, force, moment and the Coulomb friction's directions."""
    rho, half_track = geometry.wheel_radius, geometry.half_track
    right, left = record.rates[:, 0], record.rates[:, 1]
    tau_r, tau_l = record.torques[:, 0], record.torques[:, 1]
    steps = np.diff(record.time)
    span = max(1, int(round(BLOCK / float(np.median(steps))))) if steps.size else 1
    # The friction's direction from rates smoothed over a block: a slow wheel's rate from
    # position differences flickers between 0 and a tick an interval.
    sign_r, sign_l = (np.sign(_smoothed(rates, span)) for rates in (right, left))
    return {'h': steps,
            'v': 0.5 * rho * (right + left), 'w': 0.5 * rho * (right - left) / half_track,
            'force': (tau_r + tau_l) / rho, 'moment': half_track * (tau_r - tau_l) / rho,
            'push': (sign_r + sign_l) / rho, 'turn': half_track * (sign_r - sign_l) / rho}


def _smoothed(values: np.ndarray, span: int) -> np.ndarray:
    """Return the centred moving mean of ``values`` over ``span`` samples (shorter at the ends)."""
    if span <= 1:
        return values
    kernel = np.ones(span)
    return (np.convolve(values, kernel, mode='same')
            / np.convolve(np.ones_like(values), kernel, mode='same'))


@dataclass(frozen=True)
class _Windows:
    """Where the windows lie: their first intervals, and their and their blocks' lengths."""

    starts: np.ndarray
    length: int  # intervals a window
    block: int  # intervals a block


def _windows(steps: np.ndarray, start: int, stop: int, window: Optional[float],
             block: float) -> _Windows:
    """Tile intervals [start, stop) with windows; none spans a gap (NotIdentifiable)."""
    if stop - start < 2:
        raise NotIdentifiable(f'too few samples: {stop - start + 1} to fit')
    median = float(np.median(steps[start:stop]))
    duration = float(np.sum(steps[start:stop]))
    block_intervals = max(1, int(round(block / median)))
    if window is None:
        window = min(WINDOW, duration / MIN_WINDOWS)
    length = int(window / median + 1e-9)
    if length < 3 * block_intervals:
        raise NotIdentifiable(
            f'too few samples: {duration:.3g} s of data to fit at {1.0 / median:.4g} Hz give '
            f'fewer than {MIN_WINDOWS} windows of three {block_intervals * median:.3g} s blocks')
    starts = np.arange(start, stop - length + 1, length)
    gaps = np.flatnonzero(steps[start:stop] > GAP_FACTOR * median) + start
    spans_gap = np.searchsorted(gaps, starts + length) > np.searchsorted(gaps, starts)
    starts = starts[~spans_gap]
    if starts.size < MIN_WINDOWS:
        raise NotIdentifiable(f'too few samples: {starts.size} windows of {length * median:.3g}'
                              f' s without a gap to fit, fewer than {MIN_WINDOWS}')
    return _Windows(starts, length, block_intervals)


def _integrals(motion: Dict[str, np.ndarray], windows: _Windows) -> Dict[str, np.ndarray]:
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


def _design(integrals: Dict[str, np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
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


def _block_noise(values: np.ndarray, steps: np.ndarray, block: int) -> Tuple[float, float]:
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


def _least_squares(design: np.ndarray, impulses: np.ndarray,
                   windows: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    Solve the weighted least squares of both equations' rows.

    Each equation's rows are weighted by its residuals' scale (two passes: first by the
    impulses' scale). Returns the estimate, its covariance (the classical one, its
    variances raised to Newey-West's where those are larger), the residual scales and the
    weighted residuals.
    """
    equation = np.repeat([0, 1], windows)
    scale = np.array([_rms(impulses[:windows]), _rms(impulses[windows:])])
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
    return estimate, _at_least(inverse, np.diag(robust)), scale, whitened


def _at_least(covariance: np.ndarray, variances: np.ndarray) -> np.ndarray:
    """Return the covariance scaled so that each variance is at least ``variances``'."""
    own = np.maximum(np.diag(covariance), np.finfo(float).tiny)
    larger = np.sqrt(np.maximum(own, variances) / own)
    return covariance * np.outer(larger, larger)


def _jackknife(design: np.ndarray, impulses: np.ndarray, windows: int) -> np.ndarray:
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
        estimates.append(_least_squares(design[both], impulses[both],
                                        int(np.count_nonzero(keep)))[0])
    estimates = np.array(estimates)
    count = len(groups)
    return (count - 1) / count * np.sum((estimates - estimates.mean(axis=0)) ** 2, axis=0)


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values ** 2))) if values.size else 0.0


def _conditioning(design: np.ndarray, scale: np.ndarray,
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


def fit(record: WheelRecord, geometry: Geometry, stop: Optional[int] = None,
        window: Optional[float] = None, block: float = BLOCK) -> Fit:
    """
    Fit (m, J, b_v, b_w, tau_c) to the intervals before ``stop`` (all: None).

    Raises NotIdentifiable when the data cannot identify each parameter: too few samples,
    a motion missing (no turning, no driving, no change of speed or turn rate), columns so
    collinear that their parameters cannot be told apart, or an estimate too uncertain.
    """
    motion = _motion(record, geometry)
    stop = record.rates.shape[0] if stop is None else stop
    windows = _windows(motion['h'], 0, stop, window, block)
    _check_motion(motion, stop, windows, geometry)
    design, impulses = _design(_integrals(motion, windows))
    kept = _inliers(design, impulses)
    count = int(np.count_nonzero(kept))
    both = np.concatenate([kept, kept])
    design, impulses = design[both], impulses[both]
    estimate, covariance, scale, whitened = _least_squares(design, impulses, count)
    covariance = _at_least(covariance, _jackknife(design, impulses, count))
    condition, inflation = _conditioning(design, scale, count)
    error = np.sqrt(np.diag(covariance))
    weights = 1.0 / np.repeat(scale, count)
    share = (error * np.linalg.norm(design * weights[:, None], axis=0)
             / max(float(np.linalg.norm(impulses * weights)), np.finfo(float).tiny))
    autocorrelation = _autocorrelation(whitened, count)
    median = float(np.median(motion['h'][:stop]))
    starts = record.time[windows.starts[~kept]] - record.time[0]
    result = Fit(estimate, error, covariance, count, windows.length * median,
                 windows.block * median,
                 (float(scale[0]), float(scale[1])), autocorrelation, condition, inflation,
                 share, tuple(float(start) for start in starts))
    _check_fit(result)
    return result


def _inliers(design: np.ndarray, impulses: np.ndarray) -> np.ndarray:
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
        _, _, scale, whitened = _least_squares(design[both], impulses[both], fitted)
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


def _autocorrelation(whitened: np.ndarray, windows: int) -> float:
    """Return the lag-1 autocorrelation of each equation's residuals, pooled."""
    pairs = [(part[1:], part[:-1]) for part in (whitened[:windows], whitened[windows:])]
    numerator = sum(float(np.dot(a, b)) for a, b in pairs)
    denominator = float(np.dot(whitened, whitened))
    return numerator / denominator if denominator > 0.0 else 0.0


# The motions the parameters need: (signal, what its absence is called, parameters lost).
_MOTIONS = (('w', 'no turning in the bag', ('J', 'b_w')),
            ('v', 'no driving in the bag', ('m', 'b_v')),
            ('delta_w', 'the turn rate hardly changes', ('J',)),
            ('delta_v', 'the speed hardly changes', ('m',)))
# What a parameter that cannot be told apart from another lacks.
_LACKING = {'m': 'the speed changes too little', 'J': 'the turn rate changes too little',
            'b_v': 'the speed varies too little', 'b_w': 'the turn rate varies too little',
            'tau_c': 'the speed varies too little, or the wheels never change direction'}


def _check_motion(motion: Dict[str, np.ndarray], stop: int, windows: _Windows,
                  geometry: Geometry) -> None:
    """
    Raise NotIdentifiable when the speed or the turn rate, or their changes, hide in noise.

    A motion shows in a window when it exceeds NOISE_MULTIPLE times its noise there; it
    must show in at least MIN_WINDOWS / 2 windows. Both signals come from the same wheels,
    so their noise is compared as the wheels' rates: the larger of the two noises, at least
    a millionth of the larger motion (rounding).
    """
    steps = motion['h'][:stop]
    wheel = {'v': 1.0 / geometry.wheel_radius,
             'w': geometry.half_track / geometry.wheel_radius}
    levels, noises = {}, {}
    for name in wheel:
        levels[name], noises[name] = _block_noise(motion[name][:stop], steps, windows.block)
    noise = max(max(noises[name] * wheel[name] for name in wheel),
                1e-6 * max(levels[name] * wheel[name] for name in wheel))
    integrals = _integrals(motion, windows)
    duration = integrals['duration']
    signals = {'v': integrals['v'] / duration, 'w': integrals['w'] / duration,
               'delta_v': integrals['delta_v'], 'delta_w': integrals['delta_w']}
    problems, lost = [], set()
    for signal, reason, parameters in _MOTIONS:
        name = signal[-1]
        threshold = NOISE_MULTIPLE * noise / wheel[name] * (
            math.sqrt(2.0) if signal.startswith('delta') else 1.0)
        showing = int(np.count_nonzero(np.abs(signals[signal]) > threshold))
        if showing < MIN_WINDOWS / 2 and not set(parameters) <= lost:
            lost.update(parameters)
            what = {'v': 'the speed', 'w': 'the turn rate'}[name]
            if signal not in wheel:
                what = f'the change of {what[4:]} over a window'
            problems.append(
                f'{reason}: {" and ".join(parameters)} '
                f'{"is" if len(parameters) == 1 else "are"} not identifiable ({what} exceeds '
                f'{threshold:.2g} {"m/s" if name == "v" else "rad/s"}, {NOISE_MULTIPLE:g} '
                f'times its noise, in {showing} of {signals[signal].size} windows, fewer than '
                f'{math.ceil(MIN_WINDOWS / 2)})')
    if problems:
        raise NotIdentifiable('; '.join(problems))


def _check_fit(result: Fit) -> None:
    """Raise NotIdentifiable for collinear columns or an estimate the data leaves loose."""
    symbols = [symbol for _, symbol, _ in PARAMETERS]
    correlation = result.covariance / np.outer(result.standard_error, result.standard_error)
    problems = []
    for index, symbol in enumerate(symbols[:CART]):
        estimate, error = result.estimate[index], result.standard_error[index]
        told = f'{symbol} is not identifiable: {estimate:.4g} +/- {error:.2g}'
        if result.variance_inflation[index] > MAX_VARIANCE_INFLATION:
            partner = _partner(correlation, index)
            problems.append(
                f'{told}, which cannot be told from {symbols[partner]} (their estimates are '
                f'{correlation[index, partner]:+.4f} correlated): {_LACKING[symbol]}')
        elif index < 2 and not (error <= MAX_RELATIVE_ERROR * abs(estimate)
                                and (estimate > 0.0 or index == 1)):
            problems.append(f'{told} ({_LACKING[symbol]})')
        elif index >= 2 and not result.impulse_share[index] <= MAX_IMPULSE_SHARE:
            problems.append(f'{told}, {result.impulse_share[index]:.1%} of the impulses '
                            f'({_LACKING[symbol]})')
    if problems:
        raise NotIdentifiable('; '.join(problems))


def _partner(correlation: np.ndarray, index: int) -> int:
    others = np.abs(correlation[index, :CART]).copy()
    others[index] = -1.0
    return int(np.argmax(others))


def cart_of(estimate: Sequence[float], geometry: Geometry) -> CartParameters:
    """Return the cart of an estimate (m, J, ...): I = J + m d^2 (ValueError: not a cart)."""
    mass, reduced = float(estimate[0]), float(estimate[1])
    return CartParameters(mass=mass, inertia=reduced + mass * geometry.com_offset ** 2,
                          wheel_radius=geometry.wheel_radius, half_track=geometry.half_track,
                          com_offset=geometry.com_offset)


def simulate(record: WheelRecord, estimate: Sequence[float], geometry: Geometry, start: int,
             initial: Tuple[float, float]) -> np.ndarray:
    """
    Return (v, w) at each sample from ``start`` on, driven open loop by the record's torques.

    The identified cart (:class:`~tiny_decoupling.core.model.CartIntegrator` with its
    viscous and Coulomb friction, each at least 0) starts at ``initial`` = (v, w) at sample
    ``start``, and each interval's mean torque is held over it, taken ``estimate[5]`` (the
    torques' timing, delta) later when the estimate has it. Returns an (N - start, 2) array.
    """
    steps = np.diff(record.time[start:])
    substeps = max(1, int(math.ceil(float(np.median(steps)) / 1e-3 - 1e-9))) if steps.size else 1
    # Friction as the params file has it: a slightly negative estimate of none is none.
    integrator = CartIntegrator(cart_of(estimate, geometry), substeps,
                                (max(0.0, float(estimate[2])), max(0.0, float(estimate[3]))),
                                coulomb_friction=max(0.0, float(estimate[4])))
    state = (0.0, 0.0, 0.0, float(initial[0]), float(initial[1]))
    result = np.empty((steps.size + 1, 2))
    result[0] = initial
    torques = _shifted(record, float(estimate[5]) if len(estimate) > CART else 0.0)
    torques = torques[start:].tolist()
    for index, (step, torque) in enumerate(zip(steps.tolist(), torques), 1):
        state = integrator.step(state, torque, step)
        result[index] = state[3], state[4]
    return result


def _shifted(record: WheelRecord, delay: float) -> np.ndarray:
    """Return the intervals' torques as they act ``delay`` s after their samples' times."""
    if delay == 0.0:
        return record.torques
    middles = 0.5 * (record.time[1:] + record.time[:-1])
    return np.column_stack([np.interp(middles - delay, middles, record.torques[:, wheel])
                            for wheel in (0, 1)])


@dataclass
class Validation:
    """
    The identified cart simulated open loop against the data it was not fitted to.

    Attributes
    ----------
    time : numpy.ndarray
        Middle of each block compared, s.
    measured, predicted : numpy.ndarray
        (blocks, 2): mean (v, w) over each block, measured and simulated.
    nrmse : tuple of float
        RMS error of v and of w over the range (max - min) of the measured one.

    """

    time: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray
    nrmse: Tuple[float, float]


def validate(record: WheelRecord, estimate: Sequence[float], geometry: Geometry, start: int,
             block: float = BLOCK) -> Validation:
    """
    Simulate the identified cart from sample ``start`` to the end and compare block means.

    The start's (v, w) is extrapolated from the first two blocks' means; the measured and
    the simulated speeds are compared as means over blocks of ``block`` s (the measured
    ones exact to the encoders' ticks).
    """
    motion = _motion(record, geometry)
    steps = motion['h'][start:]
    per_block = max(1, int(round(block / float(np.median(steps)))))
    count = steps.size // per_block
    if count < 3:
        raise NotIdentifiable(f'too few samples to validate: {steps.size + 1}')
    used = count * per_block
    lengths = steps[:used].reshape(count, per_block).sum(axis=1)
    measured = np.column_stack([
        (motion[name][start:start + used] * steps[:used]).reshape(count, per_block).sum(axis=1)
        / lengths for name in ('v', 'w')])
    initial = 1.5 * measured[0] - 0.5 * measured[1]
    simulated = simulate(record, estimate, geometry, start, (initial[0], initial[1]))
    means = 0.5 * (simulated[1:] + simulated[:-1])[:used] * steps[:used, None]
    predicted = means.reshape(count, per_block, 2).sum(axis=1) / lengths[:, None]
    ends = record.time[start] + np.cumsum(lengths)
    with np.errstate(over='ignore', invalid='ignore'):
        error = np.sqrt(np.mean((predicted - measured) ** 2, axis=0))
    error[~np.isfinite(error)] = math.inf
    spread = np.ptp(measured, axis=0)
    nrmse = tuple(float(e / s) if s > 0.0 else math.inf for e, s in zip(error, spread))
    return Validation(ends - 0.5 * lengths, measured, predicted, nrmse)


@dataclass
class Identification:
    """
    What :func:`identify` found: the fit, the cart it makes and its validation.

    Attributes
    ----------
    fit : Fit
        The estimate of (m, J, b_v, b_w, tau_c) and its standard errors.
    geometry : Geometry
        The dimensions taken as known.
    inertia : tuple of float
        I = J + m d^2 about point c and its standard error, kg m^2.
    validation : Validation
        The open-loop simulation over the data held back.
    fitted_time : tuple of float
        First and last time fitted, s.

    """

    fit: Fit
    geometry: Geometry
    inertia: Tuple[float, float]
    validation: Validation
    fitted_time: Tuple[float, float]

    def table(self) -> List[Tuple[str, str, float, float]]:
        """Return (name, unit, estimate, standard error) of each parameter, and I."""
        rows = [(f'{symbol} ({name})', unit, float(value), float(error))
                for (name, symbol, unit), value, error in zip(
                    PARAMETERS, self.fit.estimate, self.fit.standard_error)]
        rows.insert(2, ('I (inertia, about point c)', 'kg m^2', *self.inertia))
        return rows


def identify(record: WheelRecord, geometry: Geometry, fit_fraction: float = FIT_FRACTION,
             window: Optional[float] = None, block: float = BLOCK) -> Identification:
    """
    Fit the model to the first ``fit_fraction`` of the record's time; validate on the rest.

    Raises NotIdentifiable (a ValueError) with the reason when the data cannot identify
    every parameter, or the estimate is no cart.
    """
    if not 0.0 < fit_fraction < 1.0:
        raise ValueError(f'fit_fraction must be in (0, 1), got {fit_fraction!r}')
    if record.time.size < 3:
        raise NotIdentifiable(f'too few samples: {record.time.size}')
    if not np.any(record.torques != 0.0):
        raise NotIdentifiable('no torques in the data: every torque is zero')
    split = record.time[0] + fit_fraction * (record.time[-1] - record.time[0])
    stop = int(np.searchsorted(record.time, split, side='right')) - 1
    result = fit(record, geometry, stop, window, block)
    d2 = geometry.com_offset ** 2
    covariance = result.covariance
    inertia_error = math.sqrt(max(0.0, covariance[1, 1] + d2 * d2 * covariance[0, 0]
                                  + 2.0 * d2 * covariance[0, 1]))
    inertia = float(result.estimate[1] + d2 * result.estimate[0])
    try:
        validation = validate(record, result.estimate, geometry, stop, block)
    except ValueError as error:
        raise NotIdentifiable(f'the estimate is no cart: {error}') from None
    return Identification(result, geometry, (inertia, inertia_error), validation,
                          (float(record.time[0]), float(record.time[stop])))


def parameters_document(identification: Identification) -> Dict[str, Dict[str, dict]]:
    """
    Return a ROS 2 params document of the identified cart: ``plant`` and ``controller``.

    Both sections hold the cart's ``mass``, ``inertia``, ``wheel_radius``, ``half_track``,
    ``com_offset`` and its friction ``linear_friction``, ``angular_friction`` and
    ``coulomb_friction`` (a negative estimate written as 0).
    """
    estimate = identification.fit.estimate
    geometry = identification.geometry
    values = {'mass': float(estimate[0]), 'inertia': identification.inertia[0],
              'wheel_radius': geometry.wheel_radius, 'half_track': geometry.half_track,
              'com_offset': geometry.com_offset,
              'linear_friction': max(0.0, float(estimate[2])),
              'angular_friction': max(0.0, float(estimate[3])),
              'coulomb_friction': max(0.0, float(estimate[4]))}
    return {section: {'ros__parameters': dict(values)} for section in ('plant', 'controller')}
