"""
Identify a differential-drive cart's mass, inertia and friction from its recorded motion.

The plant's model (:class:`~tiny_decoupling.core.model.CartIntegrator` with viscous and
Coulomb friction) is linear in its unknowns. With v, w the axle's speed and turn rate, rho
the wheel radius, R the half track and the wheel rates omega_r,l = (v +/- R w) / rho:

    m v_dot = (tau_r + tau_l) / rho - b_v v - tau_c (sgn omega_r + sgn omega_l) / rho
    J w_dot = R (tau_r - tau_l) / rho - b_w w - R tau_c (sgn omega_r - sgn omega_l) / rho

with J = I - m d^2 the yaw inertia about the axle. The unknowns are m, J, b_v, b_w and tau_c
(the Coulomb torque at each wheel, in both equations: they are fitted together), and the
torques' timing delta, which absorbs how the torque went between samples.

:func:`identify` fits them to the first 70 % of a :class:`WheelRecord` by least squares on
the equations integrated over windows (:mod:`tiny_decoupling.core.windowed_fit`: nothing is
differentiated), with standard errors that stay honest when the residuals correlate, and
simulates the identified cart open loop over the rest (:func:`validate`). A record that
cannot pin a parameter down is refused (:class:`NotIdentifiable`) with the motion it lacks:
judged first by the motion itself against its noise (:func:`fit`), then by the fit's
conditioning and standard errors. No ROS here: numpy and the standard library only.
"""

from dataclasses import dataclass, field
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from tiny_decoupling.core.model import CartIntegrator, CartParameters
from tiny_decoupling.core.wheel_record import (
    Geometry, interval_motion, NotIdentifiable, WheelRecord)
from tiny_decoupling.core.windowed_fit import (
    at_least, autocorrelation, BLOCK, block_noise, conditioning, design_rows, inliers,
    jackknife_variances, least_squares, MIN_WINDOWS, tile_windows, window_integrals,
    Windows)

__all__ = ['cart_of', 'FIT_FRACTION', 'Fit', 'fit', 'Geometry', 'identify', 'Identification',
           'NotIdentifiable', 'PARAMETERS', 'parameters_document', 'simulate', 'Validation',
           'validate', 'WheelRecord']

# The unknowns: (name in the fit, symbol, unit).
PARAMETERS = (('mass', 'm', 'kg'), ('reduced_inertia', 'J', 'kg m^2'),
              ('linear_friction', 'b_v', 'N s/m'), ('angular_friction', 'b_w', 'N m s'),
              ('coulomb_friction', 'tau_c', 'N m'), ('torque_delay', 'delta', 's'))
# The cart's parameters are the first five; the last is the torques' timing, fitted alongside.
CART = 5
# The fraction of the data (from its start) fitted; the rest validates the fit.
FIT_FRACTION = 0.7
# The blocks over which the validation compares the measured and the simulated speeds, s.
COMPARED = 0.02
# A motion is missing when it stays within this many standard deviations of its noise.
NOISE_MULTIPLE = 5.0
# The regressors are collinear when a column's variance inflation factor exceeds this: a
# parameter's error is then sqrt(VIF) times what the column's own excitation would give.
MAX_VARIANCE_INFLATION = 1e4
# m and J must come out within this relative standard error.
MAX_RELATIVE_ERROR = 0.1
# A friction term is pinned down when one standard error of it changes the impulses the
# model explains by less than this fraction of them.
MAX_IMPULSE_SHARE = 0.05


@dataclass
class Fit:
    """
    The least-squares estimate and what it rests on.

    Attributes
    ----------
    estimate, standard_error : numpy.ndarray
        Of (m, J, b_v, b_w, tau_c, delta), in the units of :data:`PARAMETERS`.
    covariance : numpy.ndarray
        6 x 6, of the estimate: the classical one, its variances raised to Newey-West's and
        the jackknife's where those are larger.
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


def fit(record: WheelRecord, geometry: Geometry, stop: Optional[int] = None,
        window: Optional[float] = None, block: float = BLOCK) -> Fit:
    """
    Fit (m, J, b_v, b_w, tau_c, delta) to the intervals before ``stop`` (all: None).

    ``window`` and ``block`` are the windows' and their end blocks' lengths, s (None: WINDOW,
    or shorter for MIN_WINDOWS of them). Raises NotIdentifiable when the data cannot
    identify each parameter: too few samples, a motion missing (no turning, no driving, no
    change of speed or turn rate), columns so collinear that their parameters cannot be told
    apart, or an estimate too uncertain.
    """
    motion = interval_motion(record, geometry)
    stop = record.rates.shape[0] if stop is None else stop
    windows = tile_windows(motion['h'], 0, stop, window, block)
    _check_motion(motion, stop, windows, geometry)
    design, impulses = design_rows(window_integrals(motion, windows))
    kept = inliers(design, impulses)
    count = int(np.count_nonzero(kept))
    both = np.concatenate([kept, kept])
    design, impulses = design[both], impulses[both]
    estimate, covariance, scale, whitened = least_squares(design, impulses, count)
    covariance = at_least(covariance, jackknife_variances(design, impulses, count))
    condition, inflation = conditioning(design, scale, count)
    with np.errstate(invalid='ignore'):
        error = np.sqrt(np.diag(covariance))
    weights = 1.0 / np.repeat(scale, count)
    share = (error * np.linalg.norm(design * weights[:, None], axis=0)
             / max(float(np.linalg.norm(impulses * weights)), np.finfo(float).tiny))
    median = float(np.median(motion['h'][:stop]))
    outliers = record.time[windows.starts[~kept]] - record.time[0]
    result = Fit(estimate, error, covariance, count, windows.length * median,
                 windows.block * median, (float(scale[0]), float(scale[1])),
                 autocorrelation(whitened, count), condition, inflation, share,
                 tuple(float(start) for start in outliers))
    _check_fit(result)
    return result


# The motions the parameters need: (signal, what its absence is called, parameters lost).
_MOTIONS = (('w', 'no turning in the bag', ('J', 'b_w')),
            ('v', 'no driving in the bag', ('m', 'b_v')),
            ('delta_w', 'the turn rate hardly changes', ('J',)),
            ('delta_v', 'the speed hardly changes', ('m',)))
# What a parameter that cannot be told apart from another lacks.
_LACKING = {'m': 'the speed changes too little', 'J': 'the turn rate changes too little',
            'b_v': 'the speed varies too little', 'b_w': 'the turn rate varies too little',
            'tau_c': 'the speed varies too little, or the wheels never change direction'}


def _check_motion(motion: Dict[str, np.ndarray], stop: int, windows: Windows,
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
        levels[name], noises[name] = block_noise(motion[name][:stop], steps, windows.block)
    noise = max(max(noises[name] * wheel[name] for name in wheel),
                1e-6 * max(levels[name] * wheel[name] for name in wheel))
    integrals = window_integrals(motion, windows)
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
    error = result.standard_error
    collinear = [index for index in range(CART)
                 if not (result.variance_inflation[index] <= MAX_VARIANCE_INFLATION
                         and math.isfinite(error[index]))]
    problems = []
    if collinear:
        names = [symbols[index] for index in collinear]
        lacking = list(dict.fromkeys(_LACKING[name] for name in names))
        told = (' and '.join(names) if len(names) < 3
                else ', '.join(names[:-1]) + f' and {names[-1]}')
        with np.errstate(invalid='ignore', divide='ignore'):
            correlation = result.covariance / np.outer(error, error)
        pair = correlation[collinear[0], collinear[1]] if len(collinear) == 2 else math.nan
        how = (f'their estimates are {pair:+.4f} correlated' if math.isfinite(pair)
               else 'their regressors are collinear')
        problems.append(f'{told} {"is" if len(names) == 1 else "are"} not identifiable, as '
                        f'the data cannot tell them apart ({how}): {"; ".join(lacking)}')
    for index, symbol in enumerate(symbols[:CART]):
        estimate = result.estimate[index]
        told = f'{symbol} is not identifiable: {estimate:.4g} +/- {error[index]:.2g}'
        if index in collinear:
            continue
        if index < 2 and not (error[index] <= MAX_RELATIVE_ERROR * abs(estimate)
                              and (estimate > 0.0 or index == 1)):
            problems.append(f'{told} ({_LACKING[symbol]})')
        elif index >= 2 and not result.impulse_share[index] <= MAX_IMPULSE_SHARE:
            problems.append(f'{told}, {result.impulse_share[index]:.1%} of the impulses '
                            f'({_LACKING[symbol]})')
    if problems:
        raise NotIdentifiable('; '.join(problems))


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
             block: float = COMPARED) -> Validation:
    """
    Simulate the identified cart from sample ``start`` to the end and compare block means.

    The start's (v, w) is extrapolated from the first two blocks' means; the measured and
    the simulated speeds are compared as means over blocks of ``block`` s (the measured
    ones exact to the encoders' ticks).
    """
    motion = interval_motion(record, geometry)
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
        The estimate of (m, J, b_v, b_w, tau_c, delta) and its standard errors.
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
        validation = validate(record, result.estimate, geometry, stop)
    except NotIdentifiable:
        raise
    except ValueError as error:  # CartParameters refuses it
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
