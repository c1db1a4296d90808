"""
The reference cart: publishes the target's pose and twist for every tick of /clock.

In lockstep the plant publishes /clock once a step; the reference answers each tick with the
target at that time, stamped with it, so the controller can pair it with the odometry of the
same step. The whole path is published once, latched, on ``reference_path`` for RViz and
Foxglove.
"""

from dataclasses import dataclass
import math

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry, Path
from rosgraph_msgs.msg import Clock

from .messages import (
    CONTROL_QOS, fill_odometry, LATCHED_QOS, make_odometry, ns_from_time, time_from_ns)
from .node_runtime import ConfiguredNode, Parameter, run, StartGate, WAIT_FOR_RECORDER
from .trajectory import Circle

PARAMETERS = [
    Parameter('shape', 'circle', 'Reference motion', choices=('circle',)),
    Parameter('linear_velocity', 2.5, 'Forward speed v_r of the reference cart (m/s)',
              -100.0, 100.0),
    Parameter('angular_velocity', 1.0, 'Yaw rate w_r of the reference cart (rad/s)',
              -100.0, 100.0),
    Parameter('initial_pose', [0.0, 0.0, 0.0],
              'Start pose of the reference cart\'s point c [x (m), y (m), theta (rad)]'),
    Parameter('com_offset', 1.0, 'Distance d of the reference\'s point c ahead of its axle (m)',
              0.0, 1e3),
    Parameter('path_duration', 0.0,
              'Time span drawn on reference_path (s); 0 draws one lap (or 10 s if straight)',
              0.0, 1e5),
    Parameter('frame_id', 'odom', 'Frame of the published pose', read_only=True),
    Parameter('child_frame_id', 'reference', 'Frame of the reference cart', read_only=True),
    WAIT_FOR_RECORDER,
]


@dataclass(frozen=True)
class ReferenceConfiguration:
    """The reference motion and how much of it to draw."""

    trajectory: Circle
    path_duration: float

    @staticmethod
    def build(values):
        """Build and validate from parameter values."""
        pose = list(values['initial_pose'])
        if len(pose) != 3 or not all(map(math.isfinite, pose)):
            raise ValueError('initial_pose must be 3 finite numbers [x, y, theta]')
        trajectory = Circle(values['linear_velocity'], values['angular_velocity'], tuple(pose),
                            values['com_offset'])
        span = values['path_duration']
        if span == 0.0:
            w = abs(values['angular_velocity'])
            span = 2.0 * math.pi / w if w > 1e-9 else 10.0
        return ReferenceConfiguration(trajectory, span)


class ReferenceNode(ConfiguredNode):
    """The target cart: /clock in; reference and reference_path out."""

    PATH_POINTS = 400

    def __init__(self, **kwargs):
        super().__init__('reference', PARAMETERS, ReferenceConfiguration.build, **kwargs)
        get = self.get_parameter
        self._message = make_odometry(get('frame_id').value, get('child_frame_id').value)
        self._publisher = self.create_publisher(Odometry, 'reference', CONTROL_QOS)
        self._path_publisher = self.create_publisher(Path, 'reference_path', LATCHED_QOS)
        self._publish_path()
        recorder = 1 if get('wait_for_recorder').value else 0
        StartGate(self, [(self._publisher, 1 + recorder)], self._subscribe_clock)

    def on_configuration(self, configuration):
        """The motion changed at run time: redraw the path."""
        self._publish_path()

    def _subscribe_clock(self):
        self.create_subscription(Clock, '/clock', self._on_clock, CONTROL_QOS)

    def _on_clock(self, msg):
        sample = self.configuration.trajectory.sample(ns_from_time(msg.clock) * 1e-9)
        self._publisher.publish(fill_odometry(self._message, msg.clock, sample.pose, sample.twist))

    def _publish_path(self):
        config = self.configuration
        frame = self._message.header.frame_id
        path = Path()
        path.header.frame_id = frame
        for i in range(self.PATH_POINTS + 1):
            t = config.path_duration * i / self.PATH_POINTS
            x, y, theta = config.trajectory.sample(t).pose
            pose = PoseStamped()
            pose.header.frame_id = frame
            pose.header.stamp = time_from_ns(int(round(t * 1e9)))
            pose.pose.position.x, pose.pose.position.y = x, y
            pose.pose.orientation.z, pose.pose.orientation.w = math.sin(theta / 2), math.cos(theta / 2)
            path.poses.append(pose)
        self._path_publisher.publish(path)


def main(args=None):
    """Run the reference node."""
    return run(ReferenceNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
