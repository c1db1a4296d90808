"""
What stands between the inputs and the wheels of a real cart: input checks and command shaping.

No ROS here: the controller node feeds these with stamps in nanoseconds and plain tuples.
"""

import math

from .control import saturate, world_velocity
from .trajectory import ReferenceSample


class InputGuard:
    """
    Accept or refuse the messages of one input stream (odometry or reference) by stamp.

    Refused, with the reason: a stamp not newer than the newest accepted one (late or out of
    order), a stamp more than ``max_future`` s ahead of now, and, when ``max_jump`` is set,
    a position more than ``max_jump`` m from where the newest accepted message said the
    cart would be by then. The jump is judged only against a message at most ``horizon`` s
    older: after a longer silence the stream starts afresh (the watchdog has held by then),
    so that one refused message cannot lock the stream out for good.
    """

    def __init__(self, name, max_future=0.5, max_jump=0.0, horizon=0.1):
        self.name = name
        self.max_future_ns = int(max_future * 1e9)
        self.max_jump = max_jump
        self.horizon = horizon
        self.latest = None  # (stamp_ns, pose, twist)

    def check(self, stamp_ns, pose, twist, now_ns):
        """The reason to refuse this message, or '' to accept it (and remember it)."""
        if stamp_ns - now_ns > self.max_future_ns:
            return (f'{self.name} stamp is {(stamp_ns - now_ns) * 1e-9:.3f} s in the future')
        if self.latest is not None:
            latest_ns, latest_pose, latest_twist = self.latest
            if stamp_ns <= latest_ns:
                return f'{self.name} is older than the newest one (late or out of order)'
            dt = (stamp_ns - latest_ns) * 1e-9
            if self.max_jump and dt <= self.horizon:
                velocity = world_velocity(latest_pose, latest_twist)
                jump = math.hypot(pose[0] - latest_pose[0] - velocity[0] * dt,
                                  pose[1] - latest_pose[1] - velocity[1] * dt)
                if jump > self.max_jump:
                    return f'{self.name} jumped by {jump:.3g} m (max_reference_jump)'
        self.latest = (stamp_ns, pose, twist)
        return ''

    def age(self, now_ns):
        """Seconds since the newest accepted stamp (infinite if none yet)."""
        return math.inf if self.latest is None else (now_ns - self.latest[0]) * 1e-9


def extrapolate(sample, dt):
    """The reference ``dt`` seconds later, at constant acceleration of point c (dt may be < 0)."""
    if dt == 0.0:
        return sample
    q_dot = world_velocity(sample.pose, sample.twist)
    a = sample.acceleration
    pose = tuple(sample.pose[i] + q_dot[i] * dt + 0.5 * a[i] * dt * dt for i in range(3))
    # The body twist of the reference is kept; its world velocity turns with the heading.
    return ReferenceSample(pose, sample.twist, a)


class TorqueShaper:
    """Saturate each wheel's torque at ``max_torque`` and its rate at ``max_torque_rate`` N m/s."""

    def __init__(self, max_torque=0.0, max_torque_rate=0.0):
        self.max_torque = max_torque
        self.max_torque_rate = max_torque_rate
        self.last = (0.0, 0.0)

    def shape(self, torque, dt):
        """The command to send after ``dt`` seconds since the last one."""
        torque = saturate(torque, self.max_torque)
        if self.max_torque_rate and dt > 0.0:
            step = self.max_torque_rate * dt
            torque = tuple(min(last + step, max(last - step, value))
                           for value, last in zip(torque, self.last))
        self.last = torque
        return torque

    def stop(self):
        """Zero torque at once (a watchdog stop is not rate limited); returns it."""
        self.last = (0.0, 0.0)
        return self.last
