"""
A cart's recorded wheel motion and torques, as the identification reads them.

:class:`WheelRecord` holds a recording as its sample intervals: the wheels' mean rates and
the torques they got in each, made from joint states (positions or rates, and efforts) or
from odometry and torque commands. :func:`interval_motion` turns it into what the model's
equations are written in: the axle's speed v and turn rate w, the wheels' force and moment,
and the directions of their Coulomb friction. No ROS here: numpy and the standard library.
"""

from dataclasses import dataclass
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from tiny_decoupling.core.model import CartParameters

__all__ = ['Geometry', 'interval_motion', 'NotIdentifiable', 'SIGN_SPAN', 'WheelRecord']

# The span over which the wheels' rates are smoothed to tell the Coulomb friction's
# direction, s: a slow wheel's rate from position differences flickers between 0 and a
# tick an interval, and a span of a few ticks' time tells its direction.
SIGN_SPAN = 0.05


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


def interval_motion(record: WheelRecord, geometry: Geometry) -> Dict[str, np.ndarray]:
    """Return per interval: v, w, force, moment and the Coulomb friction's directions."""
    rho, half_track = geometry.wheel_radius, geometry.half_track
    right, left = record.rates[:, 0], record.rates[:, 1]
    tau_r, tau_l = record.torques[:, 0], record.torques[:, 1]
    steps = np.diff(record.time)
    span = max(1, int(round(SIGN_SPAN / float(np.median(steps))))) if steps.size else 1
    # The friction's direction from rates smoothed over SIGN_SPAN.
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
