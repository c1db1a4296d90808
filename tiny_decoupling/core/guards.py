"""
What stands between the inputs and the wheels of a real cart: input checks and command shaping.

One place decides what an acceptable input is: :class:`InputGuard` judges every odometry and
reference any node takes in (the controller's inputs, the plant's reference for its
divergence check, the chased cart of a reference), and :class:`DropCounter` is how every node
drops what it refuses: a throttled warning per stream and a count on /diagnostics.

No ROS here: the nodes feed these with stamps in nanoseconds and plain tuples.
"""

from collections.abc import Callable, Sequence
import math
import time

from tiny_decoupling.core.control import saturate, world_velocity
from tiny_decoupling.core.trajectory import ReferenceSample

__all__ = ['DropCounter', 'extrapolate', 'implausible', 'InputGuard', 'MAX_PLAUSIBLE_POSITION',
           'MAX_PLAUSIBLE_SPEED', 'MAX_PLAUSIBLE_TURN_RATE', 'TorqueShaper']

# What no odometry or reference of a cart can say, whatever the cart: beyond these a value is
# a fault (a unit error, a corrupted message, a state that has blown up), not a motion.
MAX_PLAUSIBLE_POSITION = 1e6   # m from the frame's origin
MAX_PLAUSIBLE_SPEED = 1e3      # m/s, each linear component of the twist
MAX_PLAUSIBLE_TURN_RATE = 1e3  # rad/s
# Their negatives, made once: every message of the loop is tested against both bounds.
_MIN_POSITION, _MIN_SPEED, _MIN_TURN_RATE = (
    -MAX_PLAUSIBLE_POSITION, -MAX_PLAUSIBLE_SPEED, -MAX_PLAUSIBLE_TURN_RATE)


def implausible(pose: Sequence[float], twist: Sequence[float]) -> str:
    """Say why a planar pose and body twist cannot describe a cart ('' if they can)."""
    # One chained test for what every message of the loop is (NaN fails it too); which bound
    # a value breaks is worked out only then.
    if (_MIN_POSITION <= pose[0] <= MAX_PLAUSIBLE_POSITION
            and _MIN_POSITION <= pose[1] <= MAX_PLAUSIBLE_POSITION
            and _MIN_SPEED <= twist[0] <= MAX_PLAUSIBLE_SPEED
            and _MIN_SPEED <= twist[1] <= MAX_PLAUSIBLE_SPEED
            and _MIN_TURN_RATE <= twist[2] <= MAX_PLAUSIBLE_TURN_RATE):
        return ''
    if not (abs(pose[0]) <= MAX_PLAUSIBLE_POSITION and abs(pose[1]) <= MAX_PLAUSIBLE_POSITION):
        return (f'position ({pose[0]:.3g}, {pose[1]:.3g}) m is beyond '
                f'{MAX_PLAUSIBLE_POSITION:g} m of the origin')
    if not (abs(twist[0]) <= MAX_PLAUSIBLE_SPEED and abs(twist[1]) <= MAX_PLAUSIBLE_SPEED):
        return f'speed ({twist[0]:.3g}, {twist[1]:.3g}) m/s is beyond {MAX_PLAUSIBLE_SPEED:g} m/s'
    if not abs(twist[2]) <= MAX_PLAUSIBLE_TURN_RATE:
        return f'turn rate {twist[2]:.3g} rad/s is beyond {MAX_PLAUSIBLE_TURN_RATE:g} rad/s'
    return ''


class InputGuard:
    """
    Accept or refuse the messages of one input stream (odometry or reference).

    Always refused: a pose or twist no cart can have (:func:`implausible`). With a clock
    (``now_ns`` given, real time), also a stamp more than ``max_lead`` s ahead of now (more
    than the clocks of two hosts can disagree) or more than ``horizon`` s behind it (stale),
    and, when ``ordered``, a stamp not newer than the newest accepted one (late or out of
    order). When ``max_jump`` is set, a position more than ``max_jump`` m from where the
    newest accepted message said the cart would be at this stamp is refused too, for as long
    as that message is recent: at most ``horizon`` s old by the clock (or, without one, by the
    stamps). A stamp ahead of now therefore buys no extrapolation the jump check would not
    see, and after a silence longer than the horizon the stream starts afresh (a watchdog has
    held by then), so that refused messages cannot lock the stream out for good.
    """

    def __init__(self, name: str, max_jump: float = 0.0, horizon: float = 0.1,
                 max_lead: float = 0.05, ordered: bool = True) -> None:
        self.name = name
        self.max_jump = max_jump
        self.horizon = horizon
        self.max_lead = max_lead
        self.ordered = ordered
        self.latest = None  # (stamp_ns, pose, twist)

    def check(self, stamp_ns: int, pose: Sequence[float], twist: Sequence[float],
              now_ns: int | None = None) -> str:
        """Return the reason to refuse this message, or '' to accept it (and remember it)."""
        # implausible(pose, twist), its test written out.
        if not (_MIN_POSITION <= pose[0] <= MAX_PLAUSIBLE_POSITION
                and _MIN_POSITION <= pose[1] <= MAX_PLAUSIBLE_POSITION
                and _MIN_SPEED <= twist[0] <= MAX_PLAUSIBLE_SPEED
                and _MIN_SPEED <= twist[1] <= MAX_PLAUSIBLE_SPEED
                and _MIN_TURN_RATE <= twist[2] <= MAX_PLAUSIBLE_TURN_RATE):
            return f'{self.name} {implausible(pose, twist)}'
        if now_ns is not None:
            lead = (stamp_ns - now_ns) * 1e-9
            if lead > self.max_lead:
                return f"{self.name} stamp is {lead:.3f} s ahead of this node's clock"
            if -lead > self.horizon:
                return f'{self.name} stamp is {-lead:.3f} s old'
        latest = self.latest
        if latest is not None:
            latest_ns, latest_pose, latest_twist = latest
            if self.ordered and stamp_ns <= latest_ns:
                return f'{self.name} is older than the newest one (late or out of order)'
            max_jump = self.max_jump
            if max_jump and ((stamp_ns if now_ns is None else now_ns) - latest_ns) * 1e-9 <= (
                    self.horizon):
                dt = (stamp_ns - latest_ns) * 1e-9
                # Where the newest one was heading: its world velocity (world_velocity).
                theta, v_x, v_y = latest_pose[2], latest_twist[0], latest_twist[1]
                c, s = math.cos(theta), math.sin(theta)
                jump = math.hypot(pose[0] - latest_pose[0] - (v_x * c - v_y * s) * dt,
                                  pose[1] - latest_pose[1] - (v_x * s + v_y * c) * dt)
                if jump > max_jump:
                    return (f'{self.name} jumped by {jump:.3g} m from where the last one was '
                            'heading')
        self.latest = (stamp_ns, pose, twist)
        return ''

    def age(self, now_ns: int) -> float:
        """Return the seconds since the newest accepted stamp (infinite if none yet)."""
        return math.inf if self.latest is None else (now_ns - self.latest[0]) * 1e-9


class Throttle:
    """
    Let a call through at most once a ``period`` (s) of monotonic time.

    For a warning a loop may repeat every period: rclpy's throttled logging finds its
    caller's frame and source file on every call, the suppressed ones too (tens of µs), and
    the message is formatted before it is suppressed.
    """

    def __init__(self, period: float) -> None:
        self._period = period
        self._next = -math.inf

    def __call__(self) -> bool:
        """Return whether the call may go through now (and if so, start a new period)."""
        now = time.monotonic()
        if now < self._next:
            return False
        self._next = now + self._period
        return True


class DropCounter:
    """
    Count what a node refused, per input stream, and warn about it at most once a period.

    The warnings are per stream (with how many more were dropped since), so a flood of bad
    messages on one topic neither floods the log nor hides another topic's first one.
    """

    def __init__(self, warn: Callable[[str], None], period: float = 1.0) -> None:
        self._warn = warn
        self._period = period
        self.counts = {}
        self._warned = {}  # stream: (monotonic time of its last warning, count then)

    def drop(self, stream: str, reason: str) -> None:
        """Count one refused message of ``stream`` and warn if its period has passed."""
        count = self.counts[stream] = self.counts.get(stream, 0) + 1
        now = time.monotonic()
        last, count_then = self._warned.get(stream, (-math.inf, 0))
        if now - last >= self._period:
            since = count - count_then - 1
            more = f' ({since} more dropped since the last warning)' if since else ''
            self._warn(f'dropped {stream}: {reason}{more}')
            self._warned[stream] = (now, count)

    def values(self) -> dict[str, int]:
        """Return the counts as diagnostics key-values: ``dropped_<stream>``."""
        return {f'dropped_{stream}': count for stream, count in self.counts.items()}


def extrapolate(sample: ReferenceSample, dt: float) -> ReferenceSample:
    """Return the reference ``dt`` s later (or earlier), at point c's constant acceleration."""
    if dt == 0.0:
        return sample
    q_dot = world_velocity(sample.pose, sample.twist)
    a = sample.acceleration
    pose = tuple(sample.pose[i] + q_dot[i] * dt + 0.5 * a[i] * dt * dt for i in range(3))
    # The body twist of the reference is kept; its world velocity turns with the heading.
    return ReferenceSample(pose, sample.twist, a)


class TorqueShaper:
    """Saturate each wheel's torque at ``max_torque`` and its rate at ``max_torque_rate`` N m/s."""

    def __init__(self, max_torque: float = 0.0, max_torque_rate: float = 0.0) -> None:
        self.max_torque = max_torque
        self.max_torque_rate = max_torque_rate
        self.last = (0.0, 0.0)

    def shape(self, torque: Sequence[float], dt: float) -> tuple[float, float]:
        """Return the command to send ``dt`` seconds after the last one."""
        if self.max_torque:
            torque = saturate(torque, self.max_torque)
        if self.max_torque_rate and dt > 0.0:
            step = self.max_torque_rate * dt
            torque = tuple(min(last + step, max(last - step, value))
                           for value, last in zip(torque, self.last))
        self.last = torque
        return torque

    def stop(self) -> tuple[float, float]:
        """Zero the command at once (a watchdog stop is not rate limited) and return it."""
        self.last = (0.0, 0.0)
        return self.last
