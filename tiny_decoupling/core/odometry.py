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

The twist (v, w) is that of the wheel rates when they are given and finite (diff_drive_
controller's ``position_feedback: false``), else the mean over the interval of the position
differences (ds / dt, d_theta / dt). Over a rolling window of the last N samples, each
weighted by its interval, it is the mean motion over the window: for position differences
the distance covered in the window over its duration, whatever the spacing of the samples.

The pose reported is that of the axle centre (REP-105 ``base_link``) or of the paper's point
c, ``com_offset`` ahead of it (:mod:`tiny_decoupling.core.frames`). No ROS here.
"""

from collections import deque
from collections.abc import Sequence
import math
from typing import Optional, Tuple

from tiny_decoupling.core.frames import from_point_c, POINTS, Pose, to_point_c, Twist
from tiny_decoupling.core.guards import MAX_PLAUSIBLE_SPEED, MAX_PLAUSIBLE_TURN_RATE

__all__ = ['STRAIGHT_THRESHOLD', 'WheelOdometry']

# rad of turn in one interval below which the arc is taken as a straight line at the mid
# heading (diff_drive_controller's threshold).
STRAIGHT_THRESHOLD = 1e-6
# s: a sample this much later than the newest one is taken only once the next sample
# confirms that the stream has moved on; alone it is a stranger's, or a corrupt stamp, which
# would otherwise lock out every true sample after it as older.
MAX_INTERVAL = 1.0


def _plausible(v: float, w: float) -> bool:
    """Say whether a cart can move at speed ``v`` (m/s) and turn rate ``w`` (rad/s)."""
    return abs(v) <= MAX_PLAUSIBLE_SPEED and abs(w) <= MAX_PLAUSIBLE_TURN_RATE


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

    """

    def __init__(self, wheel_radius: float, half_track: float, com_offset: float = 0.0,
                 point: str = 'axle', pose: Sequence[float] = (0.0, 0.0, 0.0),
                 window: int = 1) -> None:
        if point not in POINTS:
            raise ValueError(f'point must be one of {", ".join(POINTS)}, got {point!r}')
        if not (isinstance(window, int) and window >= 1):
            raise ValueError(f'window must be an integer >= 1, got {window!r}')
        self.point = point
        self.window = window
        self.configure(wheel_radius, half_track, com_offset)
        self.initial_pose = self._checked_pose(pose)
        self.stamp_ns: Optional[int] = None  # of the newest sample taken
        self._angles = (0.0, 0.0)             # (right, left) of that sample, rad
        self._restarted = False
        self._leap = None  # (stamp, angles) of a sample too far ahead, until one confirms it
        # Of each interval in the window: (dt, v dt, w dt).
        self._motion: deque = deque(maxlen=window)
        self.reset()

    def configure(self, wheel_radius: float, half_track: float, com_offset: float) -> None:
        """Take new cart dimensions: the intervals from now on are integrated with them."""
        for name, value in (('wheel_radius', wheel_radius), ('half_track', half_track)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be a finite number > 0, got {value!r}')
        if not (math.isfinite(com_offset) and com_offset >= 0.0):
            raise ValueError(f'com_offset must be a finite number >= 0, got {com_offset!r}')
        self.wheel_radius = float(wheel_radius)
        self.half_track = float(half_track)
        self.com_offset = float(com_offset)

    @staticmethod
    def _checked_pose(pose: Sequence[float]) -> Pose:
        if len(pose) != 3 or not all(math.isfinite(value) for value in pose):
            raise ValueError(f'pose must be 3 finite numbers [x, y, theta], got {pose!r}')
        return tuple(float(value) for value in pose)

    def reset(self, pose: Optional[Sequence[float]] = None) -> None:
        """
        Put the reported point at ``pose`` (the initial pose if None), at rest.

        The newest wheel angles are kept, so the next sample is integrated from the pose set
        here; the twist's window starts empty. A next sample stamped before the newest one
        (a simulation started over, a bag played again) starts the odometry afresh instead of
        being refused.
        """
        x, y, theta = self.initial_pose if pose is None else self._checked_pose(pose)
        if self.point == 'c':
            x, y, theta = from_point_c('axle', (x, y, theta), (0.0, 0.0, 0.0),
                                       self.com_offset)[0]
        self.axle_pose: Pose = (x, y, math.remainder(theta, math.tau))
        self.axle_twist: Twist = (0.0, 0.0, 0.0)
        self._motion.clear()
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

        Return True when it closed an interval (the pose and twist moved on), False for the
        first sample, which only sets where the intervals start: the pose stays, the twist is
        that of the rates if given, else zero. Raise ValueError, the state unchanged, for
        non-finite angles and for a stamp not after the newest one. A sample that would move
        the cart faster than any cart moves
        (:data:`~tiny_decoupling.core.guards.MAX_PLAUSIBLE_SPEED`: an encoder reset, a
        glitch) raises ValueError too, and the intervals start afresh from it, the pose kept.
        """
        if not (math.isfinite(right_angle) and math.isfinite(left_angle)):
            raise ValueError('wheel angle is not finite')
        last = self.stamp_ns
        if last is not None and stamp_ns <= last and not self._restarted:
            what = 'repeats' if stamp_ns == last else 'is older than'
            raise ValueError(f'stamp {stamp_ns} ns {what} the newest one ({last} ns)')
        if last is not None and not self._restarted and (stamp_ns - last) * 1e-9 > MAX_INTERVAL:
            leap, self._leap = self._leap, (stamp_ns, right_angle, left_angle)
            if leap is None or not 0 < (stamp_ns - leap[0]) * 1e-9 <= MAX_INTERVAL:
                raise ValueError(f'stamp {stamp_ns} ns is {(stamp_ns - last) * 1e-9:.3g} s after '
                                 'the newest one: taken once the next one follows it')
            self._start(*leap, None)  # the stream did move on: the intervals go on from there
            last = leap[0]
        self._leap = None
        rates = self._rates_twist(right_rate, left_rate)
        if last is None or stamp_ns <= last:
            self._start(stamp_ns, right_angle, left_angle, rates)
            return False
        dt = (stamp_ns - last) * 1e-9
        d_right, d_left = right_angle - self._angles[0], left_angle - self._angles[1]
        ds = 0.5 * self.wheel_radius * (d_right + d_left)
        d_theta = 0.5 * self.wheel_radius * (d_right - d_left) / self.half_track
        v, w = rates or (ds / dt, d_theta / dt)
        if not (_plausible(ds / dt, d_theta / dt) and _plausible(v, w)):
            self._start(stamp_ns, right_angle, left_angle, None)
            raise ValueError(
                f'wheels turned by ({d_right:.3g}, {d_left:.3g}) rad in {dt:.3g} s at '
                f'({v:.3g} m/s, {w:.3g} rad/s), as no cart does; odometry goes on from there')
        self._integrate(ds, d_theta)
        self._motion.append((dt, v * dt, w * dt))
        if self.window > 1:
            duration = sum(entry[0] for entry in self._motion)
            v = sum(entry[1] for entry in self._motion) / duration
            w = sum(entry[2] for entry in self._motion) / duration
        self.axle_twist = (v, 0.0, w)
        self.stamp_ns, self._angles = stamp_ns, (right_angle, left_angle)
        return True

    def _rates_twist(self, right_rate: Optional[float],
                     left_rate: Optional[float]) -> Optional[Tuple[float, float]]:
        """Return (v, w) of the wheel rates, or None unless both are given and finite."""
        if (right_rate is None or left_rate is None
                or not (math.isfinite(right_rate) and math.isfinite(left_rate))):
            return None
        return (0.5 * self.wheel_radius * (right_rate + left_rate),
                0.5 * self.wheel_radius * (right_rate - left_rate) / self.half_track)

    def _start(self, stamp_ns: int, right_angle: float, left_angle: float,
               rates: Optional[Tuple[float, float]]) -> None:
        """Start the intervals at this sample: the pose kept, the twist the rates' or zero."""
        self.stamp_ns, self._angles = stamp_ns, (right_angle, left_angle)
        self._restarted = False
        v, w = rates if rates and _plausible(*rates) else (0.0, 0.0)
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
