"""
Dead reckoning of a differential-drive cart from its wheel encoders, as diff_drive_controller.

Each interval between two samples of the wheel angles (phi_r, phi_l) moves the axle centre
along an arc (ros2_control's ``Odometry::integrateExact``):

    ds = rho (d_r + d_l) / 2,    d_theta = rho (d_r - d_l) / (2 R)
    x += ds / d_theta (sin(theta + d_theta) - sin theta)
    y -= ds / d_theta (cos(theta + d_theta) - cos theta)

and along the straight line at the interval's mid heading when |d_theta| < 1e-6 rad. The arc
is written here in its chord form, 2 sin(d_theta / 2) / d_theta (cos, sin)(theta +
d_theta / 2) ds: the same numbers, without the cancellation of the difference of sines. The
pose is that of the wheel angles alone, exact for any motion of constant curvature over the
interval.

The twist (v, w) is that of the wheel rates when they are given, finite and within the cart's
limits (diff_drive_controller's ``position_feedback: false``), else the mean over the
interval of the position differences (ds / dt, d_theta / dt). Over a rolling window of the
last N samples, each weighted by its interval, it is the mean motion over the window: for
position differences the distance covered in the window over its duration, whatever the
spacing of the samples.

Which samples are taken: a sample is taken when it *follows* the newest one taken: stamped
after it, at most :data:`MAX_INTERVAL` later, with the wheels moved within the cart's limits
over the interval (``max_speed``, ``max_turn_rate``). Any other sample is refused and becomes
a candidate; candidates chain while each follows the one before, and a sample that follows
the newest taken one clears the chain. A chain of :data:`CONFIRM` candidates says that the
stream has moved on (a driver restarted, an encoder reset, a bag looped, a clock jumped): the
intervals start afresh from its first sample, the pose kept, and the chain's own intervals
are integrated. So a glitch followed by true samples costs the glitch alone, strays fewer
than :data:`CONFIRM` in a row are outvoted by the true stream, and a reset encoder costs the
one interval across the reset. After :meth:`WheelOdometry.reset` the next sample is taken
whatever its stamp.

The pose reported is that of the axle centre (REP-105 ``base_link``) or of the paper's point
c, ``com_offset`` ahead of it (:mod:`tiny_decoupling.core.frames`). No ROS here.
"""

from collections import deque
from collections.abc import Sequence
import math
from typing import List, NamedTuple, Optional, Tuple

from tiny_decoupling.core.frames import from_point_c, POINTS, Pose, to_point_c, Twist
from tiny_decoupling.core.guards import MAX_PLAUSIBLE_SPEED, MAX_PLAUSIBLE_TURN_RATE

__all__ = ['CONFIRM', 'DEFAULT_MAX_SPEED', 'DEFAULT_MAX_TURN_RATE', 'MAX_INTERVAL',
           'STRAIGHT_THRESHOLD', 'WheelOdometry']

# rad of turn in one interval below which the arc is taken as a straight line at the mid
# heading (diff_drive_controller's threshold).
STRAIGHT_THRESHOLD = 1e-6
# s: the longest interval integrated. A sample later than this after the newest one is a
# candidate (a stranger's stamp, or a pause the stream's next samples confirm), so that one
# stray stamp far ahead cannot lock out every true sample after it as older.
MAX_INTERVAL = 1.0
# Candidates in a row, each following the one before, that show the stream has moved on.
# Two strays in a row are outvoted by the true stream; three is what a restart costs.
CONFIRM = 3
# The cart's plausible limits, m/s and rad/s, judged over each interval. Twice the fastest
# the package's own cart goes (5.1 m/s and 14.5 rad/s in the first steps of the paper's
# gains), and more than any differential-drive ground robot's top speed of a few m/s; an
# encoder that restarts its count, or reads 0 for one sample, moves the wheels by far more.
DEFAULT_MAX_SPEED = 10.0
DEFAULT_MAX_TURN_RATE = 30.0


class _Sample(NamedTuple):
    """One sample of the wheels: angles in rad, the twist (v, w) of their rates or None."""

    stamp_ns: int
    right: float
    left: float
    rates: Optional[Tuple[float, float]] = None


class _Step(NamedTuple):
    """The interval from one sample to the next, and why it is no cart's ('' if it is)."""

    refusal: str
    dt: float = 0.0
    ds: float = 0.0
    d_theta: float = 0.0


class WheelOdometry:
    """
    The pose and twist of a differential-drive cart from samples of its two wheel angles.

    Parameters
    ----------
    wheel_radius : float
        rho, m.
    half_track : float
        R, half the distance between the wheels, m.
    com_offset : float
        d, distance of point c ahead of the axle, m (used for ``point`` 'c' only).
    point : str
        What :attr:`pose` and :attr:`twist` describe: 'axle' (the axle centre, REP-105
        ``base_link``) or 'c' (the paper's point c).
    pose : sequence of float
        (x, y, theta) of ``point`` where the odometry starts; :meth:`reset` returns there.
    window : int
        Samples the twist is averaged over (1: the newest interval only).
    max_speed, max_turn_rate : float
        The fastest the axle centre moves (m/s) and the cart turns (rad/s), judged over each
        interval: wheels that moved faster are a glitch or a reset encoder, not a motion.

    """

    def __init__(self, wheel_radius: float, half_track: float, com_offset: float = 0.0,
                 point: str = 'axle', pose: Sequence[float] = (0.0, 0.0, 0.0),
                 window: int = 1, max_speed: float = DEFAULT_MAX_SPEED,
                 max_turn_rate: float = DEFAULT_MAX_TURN_RATE) -> None:
        if point not in POINTS:
            raise ValueError(f'point must be one of {", ".join(POINTS)}, got {point!r}')
        if not (isinstance(window, int) and window >= 1):
            raise ValueError(f'window must be an integer >= 1, got {window!r}')
        self.point = point
        self.window = window
        self.max_speed = self.max_turn_rate = math.nan
        self.configure(wheel_radius, half_track, com_offset, max_speed, max_turn_rate)
        self.initial_pose = self._checked_pose(pose)
        self.stamp_ns: Optional[int] = None  # of the newest sample taken
        self._angles = (0.0, 0.0)             # (right, left) of that sample, rad
        self._restarted = False  # reset since the newest sample: the next one is taken
        self._chain: List[_Sample] = []  # the candidates in a row, each following the last
        self._chain_reason = ''          # why the chain's first one was refused
        self.restarts = 0  # times a chain of candidates took over
        self.restart_note = ''  # what the newest of them was
        # Of each interval in the window: (dt, v dt, w dt).
        self._motion: deque = deque(maxlen=window)
        self.reset()

    def configure(self, wheel_radius: float, half_track: float, com_offset: float,
                  max_speed: Optional[float] = None,
                  max_turn_rate: Optional[float] = None) -> None:
        """
        Take new cart dimensions (and limits, unless None): the intervals from now on use them.

        Raise ValueError naming a value out of range, nothing changed.
        """
        for name, value in (('wheel_radius', wheel_radius), ('half_track', half_track)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be a finite number > 0, got {value!r}')
        if not (math.isfinite(com_offset) and com_offset >= 0.0):
            raise ValueError(f'com_offset must be a finite number >= 0, got {com_offset!r}')
        max_speed = self.max_speed if max_speed is None else max_speed
        max_turn_rate = self.max_turn_rate if max_turn_rate is None else max_turn_rate
        for name, value, limit, unit in (
                ('max_speed', max_speed, MAX_PLAUSIBLE_SPEED, 'm/s'),
                ('max_turn_rate', max_turn_rate, MAX_PLAUSIBLE_TURN_RATE, 'rad/s')):
            if not 0.0 < value <= limit:
                raise ValueError(f'{name} must be in (0, {limit:g}] {unit}, got {value!r}')
        self.wheel_radius = float(wheel_radius)
        self.half_track = float(half_track)
        self.com_offset = float(com_offset)
        self.max_speed = float(max_speed)
        self.max_turn_rate = float(max_turn_rate)

    @staticmethod
    def _checked_pose(pose: Sequence[float]) -> Pose:
        if len(pose) != 3 or not all(math.isfinite(value) for value in pose):
            raise ValueError(f'pose must be 3 finite numbers [x, y, theta], got {pose!r}')
        return tuple(float(value) for value in pose)

    def reset(self, pose: Optional[Sequence[float]] = None) -> None:
        """
        Put the reported point at ``pose`` (the initial pose if None), at rest.

        The newest wheel angles are kept, so a next sample that follows them is integrated
        from the pose set here; the twist's window starts empty. The next sample is taken
        whatever its stamp (a simulation started over, a bag played again): when it does not
        follow the newest one the intervals start afresh from it. The checks apply again from
        the sample after it.
        """
        x, y, theta = self.initial_pose if pose is None else self._checked_pose(pose)
        if self.point == 'c':
            x, y, theta = from_point_c('axle', (x, y, theta), (0.0, 0.0, 0.0),
                                       self.com_offset)[0]
        self.axle_pose: Pose = (x, y, math.remainder(theta, math.tau))
        self.axle_twist: Twist = (0.0, 0.0, 0.0)
        self._motion.clear()
        self._chain.clear()
        self._restarted = self.stamp_ns is not None

    def reported(self) -> Tuple[Pose, Twist]:
        """Return the pose (x, y, theta) and body twist (v_x, v_y, w) of the reported point."""
        if self.point == 'axle':
            return self.axle_pose, self.axle_twist
        return to_point_c('axle', self.axle_pose, self.axle_twist, self.com_offset)

    @property
    def pose(self) -> Pose:
        """Return (x, y, theta) of the reported point."""
        return self.reported()[0]

    @property
    def twist(self) -> Twist:
        """Return the reported point's body velocity (v_x, v_y, w): (v, d w, w) for c."""
        return self.reported()[1]

    def update(self, stamp_ns: int, right_angle: float, left_angle: float,
               right_rate: Optional[float] = None, left_rate: Optional[float] = None) -> bool:
        """
        Take one sample of the wheels: angles in rad, rates (optional) in rad/s.

        Return True when it closed an interval (the pose and twist moved on), False when it
        only set where the intervals start (the first sample, or the one after a
        :meth:`reset` that does not follow the newest): the pose stays, the twist is that of
        the rates if given, else zero.

        Raise ValueError, the pose and twist unchanged, for non-finite angles, and for a
        sample that does not follow the newest one taken: stamped at or before it, more than
        :data:`MAX_INTERVAL` after it, or with the wheels moved beyond ``max_speed`` or
        ``max_turn_rate`` over the interval (an encoder reset, a glitch). Such a sample is a
        candidate: the :data:`CONFIRM`-th of a chain of them, each following the one before,
        is taken as a restart of the stream (:attr:`restarts` counts them,
        :attr:`restart_note` says the newest), and returns True.
        """
        if not (math.isfinite(right_angle) and math.isfinite(left_angle)):
            raise ValueError('wheel angle is not finite')
        sample = _Sample(stamp_ns, float(right_angle), float(left_angle),
                         self._rates_twist(right_rate, left_rate))
        if self.stamp_ns is None:
            self._start(sample)
            return False
        step = self._step(_Sample(self.stamp_ns, *self._angles), sample)
        if step.refusal and self._restarted:
            self._chain.clear()
            self._start(sample)  # the first sample after a reset, whatever its stamp
            return False
        if step.refusal:
            return self._candidate(sample, step.refusal)
        self._chain.clear()
        self._take(sample, step)
        return True

    def _step(self, start: _Sample, end: _Sample) -> _Step:
        """Return the interval from ``start`` to ``end``, refused unless ``end`` follows it."""
        if end.stamp_ns <= start.stamp_ns:
            what = 'repeats' if end.stamp_ns == start.stamp_ns else 'is older than'
            return _Step(f'stamp {end.stamp_ns} ns {what} the newest one ({start.stamp_ns} ns)')
        dt = (end.stamp_ns - start.stamp_ns) * 1e-9
        if dt > MAX_INTERVAL:
            return _Step(f'stamp {end.stamp_ns} ns is {dt:.3g} s after the newest one (more '
                         f'than {MAX_INTERVAL:g} s)')
        d_right, d_left = end.right - start.right, end.left - start.left
        ds = 0.5 * self.wheel_radius * (d_right + d_left)
        d_theta = 0.5 * self.wheel_radius * (d_right - d_left) / self.half_track
        # Written so that an overflow to infinity or NaN is refused too.
        if not (abs(ds) <= self.max_speed * dt and abs(d_theta) <= self.max_turn_rate * dt):
            return _Step(f'wheels turned by ({d_right:.3g}, {d_left:.3g}) rad in {dt:.3g} s, '
                         f'({ds / dt:.3g} m/s, {d_theta / dt:.3g} rad/s): beyond max_speed '
                         f'{self.max_speed:g} m/s or max_turn_rate {self.max_turn_rate:g} '
                         'rad/s')
        return _Step('', dt, ds, d_theta)

    def _candidate(self, sample: _Sample, refusal: str) -> bool:
        """Chain a refused sample; take the chain as a restart at CONFIRM, else raise."""
        chain = self._chain
        if chain and sample == chain[-1]:
            pass  # the same candidate again: the chain neither grows nor breaks
        elif chain and not self._step(chain[-1], sample).refusal:
            chain.append(sample)
        else:
            chain[:] = [sample]
            self._chain_reason = refusal
        more = CONFIRM - len(chain)
        if more > 0:
            follow = 'follows' if more == 1 else 'follow'
            raise ValueError(f'{refusal}; taken as a restart of the stream if {more} more '
                             f'{follow} it, or after ~/reset')
        self._start(chain[0])
        for start, end in zip(chain, chain[1:]):
            self._take(end, self._step(start, end))
        self.restarts += 1
        self.restart_note = (
            f'the stream restarted at stamp {chain[0].stamp_ns} ns: {CONFIRM} samples in a '
            f'row followed each other but not the newest one taken ({self._chain_reason}); '
            'the odometry goes on from them, the pose kept')
        chain.clear()
        return True

    def _take(self, sample: _Sample, step: _Step) -> None:
        """Integrate the interval ``step`` that ``sample`` closes, and make it the newest."""
        self._integrate(step.ds, step.d_theta)
        v, w = sample.rates or (step.ds / step.dt, step.d_theta / step.dt)
        self._motion.append((step.dt, v * step.dt, w * step.dt))
        if self.window > 1:
            duration = sum(entry[0] for entry in self._motion)
            v = sum(entry[1] for entry in self._motion) / duration
            w = sum(entry[2] for entry in self._motion) / duration
        self.axle_twist = (v, 0.0, w)
        self.stamp_ns, self._angles = sample.stamp_ns, (sample.right, sample.left)
        self._restarted = False

    def _rates_twist(self, right_rate: Optional[float],
                     left_rate: Optional[float]) -> Optional[Tuple[float, float]]:
        """Return (v, w) of the wheel rates, or None unless both are given, finite, plausible."""
        if (right_rate is None or left_rate is None
                or not (math.isfinite(right_rate) and math.isfinite(left_rate))):
            return None
        v = 0.5 * self.wheel_radius * (right_rate + left_rate)
        w = 0.5 * self.wheel_radius * (right_rate - left_rate) / self.half_track
        if not (abs(v) <= self.max_speed and abs(w) <= self.max_turn_rate):
            return None  # a glitch of the velocity fields: the positions' twist instead
        return v, w

    def _start(self, sample: _Sample) -> None:
        """Start the intervals at this sample: the pose kept, the twist the rates' or zero."""
        self.stamp_ns, self._angles = sample.stamp_ns, (sample.right, sample.left)
        self._restarted = False
        v, w = sample.rates or (0.0, 0.0)
        self.axle_twist = (v, 0.0, w)
        self._motion.clear()

    def _integrate(self, ds: float, d_theta: float) -> None:
        """Move the axle centre by ``ds`` along an arc turning by ``d_theta``."""
        x, y, theta = self.axle_pose
        mid = theta + 0.5 * d_theta
        if abs(d_theta) < STRAIGHT_THRESHOLD:
            chord = ds
        else:
            chord = ds * math.sin(0.5 * d_theta) / (0.5 * d_theta)
        self.axle_pose = (x + chord * math.cos(mid), y + chord * math.sin(mid),
                          math.remainder(theta + d_theta, math.tau))
