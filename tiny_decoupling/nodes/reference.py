"""
The reference cart: publishes the target's pose and twist for every tick of /clock.

In lockstep the plant publishes /clock once a step; the reference answers each tick with the
target one step later, stamped with that time, so the controller already holds the reference
of a step when the odometry of that step comes, and a step costs the loop two hops (plant to
controller and back), not three. The step is the spacing of the last two ticks; a tick that
was not foreseen (the first two, or after an irregular one) is answered for itself too.
The whole path is published once, latched, on ``reference_path`` for RViz and Foxglove.
With ``shape: chase`` the reference is another cart: each message on ``target_topic`` is
passed on as the reference, stamp and all.
"""

from dataclasses import dataclass
import math
import sys
from typing import Any, Dict, List, Optional

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry, Path
from rosgraph_msgs.msg import Clock

from tiny_decoupling.bags.cdr import MAX_STAMP_NS, OdometryWriter, read_stamp
from tiny_decoupling.core.guards import InputGuard
from tiny_decoupling.core.trajectory import make_reference, SHAPES
from tiny_decoupling.nodes.messages import PlanarReader, time_from_ns
from tiny_decoupling.nodes.qos import LATCHED_QOS
from tiny_decoupling.nodes.runtime import (
    ConfiguredNode, Diagnostics, LOOP_PARAMETERS, Parameter)
from tiny_decoupling.nodes.session import run

PARAMETERS = [
    Parameter('shape', 'circle', 'Reference motion; chase follows target_topic',
              choices=SHAPES + ('chase',), read_only=True),
    Parameter('linear_velocity', 2.5,
              'Forward speed v_r of the circle, line or sinusoid (m/s)', -100.0, 100.0),
    Parameter('angular_velocity', 1.0, 'Yaw rate w_r of the circle (rad/s)', -100.0, 100.0),
    Parameter('size', 2.0, 'Half-width of the figure eight (m)', 0.0, 1e4),
    Parameter('period', 20.0, 'Period of the figure eight or sinusoid (s)', 0.0, 1e6),
    Parameter('amplitude', 0.5, 'Amplitude of the sinusoid (m)', 0.0, 1e4),
    Parameter('initial_pose', [0.0, 0.0, 0.0],
              "Start of the reference cart's point c and the shape's heading "
              '[x (m), y (m), theta (rad)]'),
    Parameter('com_offset', 1.0, "Distance d of the reference's point c ahead of its axle (m)",
              0.0, 1e3),
    Parameter('target_topic', 'target/odom', 'Odometry of the cart to chase (shape chase)',
              read_only=True),
    Parameter('path_duration', 0.0,
              'Time span drawn on reference_path (s); 0 draws one period (10 s if none)',
              0.0, 1e5),
    Parameter('mode', 'lockstep', 'lockstep: answer each /clock tick; realtime: publish on '
              'wall time at publish_rate', choices=('lockstep', 'realtime'), read_only=True),
    Parameter('publish_rate', 100.0, 'Realtime: rate of the reference (Hz)', 1e-3, 1e6,
              read_only=True),
    Parameter('reference_subscribers', 1, 'Subscribers of reference to wait for before the '
              'first message (the controllers of a fleet)', 0, 1000, read_only=True),
    Parameter('frame_id', 'odom', 'Frame of the published pose', read_only=True),
    Parameter('child_frame_id', 'reference', 'Frame of the reference cart', read_only=True),
] + LOOP_PARAMETERS


@dataclass(frozen=True)
class ReferenceConfiguration:
    """The reference motion (None when chasing) and how much of it to draw."""

    trajectory: Any  # a trajectory of tiny_decoupling.core.trajectory, with sample(t)
    path_duration: float

    @staticmethod
    def build(values: Dict[str, Any]) -> 'ReferenceConfiguration':
        """Build and validate from parameter values (ValueError names a bad one)."""
        shape = values['shape']
        if shape == 'chase':
            return ReferenceConfiguration(None, 0.0)
        values = dict(values, initial_pose=tuple(values['initial_pose']))
        trajectory = make_reference(shape, **values)
        span = values['path_duration']
        if span == 0.0:
            w = abs(values['angular_velocity'])
            span = {'circle': 2.0 * math.pi / w if w > 1e-9 else 10.0,
                    'figure_eight': values['period'], 'sinusoid': values['period']}.get(
                        shape, 10.0)
        return ReferenceConfiguration(trajectory, span)


class ReferenceNode(ConfiguredNode):
    """The target cart: /clock in; reference and reference_path out."""

    PATH_POINTS = 400

    def __init__(self, **kwargs: Any):
        super().__init__('reference', PARAMETERS, ReferenceConfiguration.build, **kwargs)
        get = self.get_parameter
        self._frames = (get('frame_id').value, get('child_frame_id').value)
        self._message = OdometryWriter(*self._frames)
        self._read_target = PlanarReader()
        # The chased cart's stamps are passed on as they are: judged by what they say only.
        self._target_guard = InputGuard('target odometry', ordered=False)
        self._last_tick = None       # ns of the previous /clock tick
        self._published_ahead = None  # ns of the reference published a step ahead
        self._publisher = self.create_control_publisher(Odometry, 'reference')
        self._path_publisher = self.create_publisher(Path, 'reference_path', LATCHED_QOS)
        self.diagnostics = Diagnostics(self)
        self._publish_path()
        self.start_when_matched([(self._publisher, get('reference_subscribers').value)],
                                self._subscribe)

    def on_configuration(self, configuration: ReferenceConfiguration) -> None:
        """Redraw the path of a motion changed at run time."""
        self._publish_path()

    def _subscribe(self) -> None:
        self.diagnostics.report(Diagnostics.OK, 'publishing')
        if self.configuration.trajectory is None:
            self.create_control_subscription(
                Odometry, self.get_parameter('target_topic').value, self._on_target)
        elif self.get_parameter('mode').value == 'realtime':
            self._started_ns = self.get_clock().now().nanoseconds
            self.create_wall_timer(1.0 / self.get_parameter('publish_rate').value, self._on_timer)
        else:
            self.create_control_subscription(Clock, '/clock', self._on_clock)

    def _on_target(self, data: bytes) -> None:
        target = self.diagnostics.take('target odometry', data, self._read_target,
                                       self._target_guard.check)
        if target is not None:
            self._publisher.publish(self._message.pack(*target))

    def _on_timer(self) -> None:
        """Realtime: the reference at the time since this node started, stamped now."""
        now = self.get_clock().now().nanoseconds
        self._publish_at(now, (now - self._started_ns) * 1e-9)

    def _on_clock(self, data: bytes) -> None:
        tick = self.diagnostics.take('/clock', data, read_stamp)
        if tick is None:
            return
        if tick != self._published_ahead:
            self._publish_at(tick, tick * 1e-9)
        ahead = None if self._last_tick is None else 2 * tick - self._last_tick
        if ahead is not None and tick < ahead <= MAX_STAMP_NS:
            self._publish_at(ahead, ahead * 1e-9)
            self._published_ahead = ahead
        self._last_tick = tick

    def _publish_at(self, stamp: int, t: float) -> None:
        sample = self.configuration.trajectory.sample(t)
        self._publisher.publish(self._message.pack(stamp, sample.pose, sample.twist))

    def _publish_path(self) -> None:
        config = self.configuration
        if config.trajectory is None:
            return
        frame = self._frames[0]
        path = Path()
        path.header.frame_id = frame
        for i in range(self.PATH_POINTS + 1):
            t = config.path_duration * i / self.PATH_POINTS
            x, y, theta = config.trajectory.sample(t).pose
            pose = PoseStamped()
            pose.header.frame_id = frame
            pose.header.stamp = time_from_ns(int(round(t * 1e9)))
            pose.pose.position.x, pose.pose.position.y = x, y
            orientation = pose.pose.orientation
            orientation.z, orientation.w = math.sin(theta / 2), math.cos(theta / 2)
            path.poses.append(pose)
        self._path_publisher.publish(path)


def main(argv: Optional[List[str]] = None) -> int:
    """Run the reference node with ``argv`` (sys.argv[1:] if None); return the exit code."""
    return run(ReferenceNode, argv)


if __name__ == '__main__':
    sys.exit(main())
