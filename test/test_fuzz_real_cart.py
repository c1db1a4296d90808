"""
The inputs a real cart's graph adds, fed what a stranger can send: joint_states, cmd_vel, path.

As in test_fuzz: each case goes straight into the subscription's callback, then a valid
input must be answered as it would have been, and nothing published may be non-finite.
"""

import math

from fuzz_cases import cases, MS, READ_PLANAR
from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Path
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
import test_fuzz as fuzzing

from tiny_decoupling.bags.cdr import ClockWriter
from tiny_decoupling.nodes.odometry import OdometryNode
from tiny_decoupling.nodes.reference import ReferenceNode

WHEELS = ['right_wheel_joint', 'left_wheel_joint']


def joint_state(stamp_ns, positions, velocities=(0.0, 0.0), names=WHEELS):
    msg = JointState(name=list(names), position=list(positions), velocity=list(velocities))
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return serialize_message(msg)


def joint_state_cases(valid):
    """Yield the cases of a joint state, and of one with a third joint before the wheels."""
    yield from cases(valid)
    other = joint_state(5 * MS, (1.0, 0.5, 0.25), names=['caster', *WHEELS])
    yield 'another joint first', other, None  # taken unless older than the newest
    yield from ((f'another joint first, {name}', data, refused)
                for name, data, refused in cases(other, seed=3))


class OdometryDriver:
    """An odometry node and valid rounds of its input: each must be answered as integrated."""

    def __init__(self, context):
        self.node = OdometryNode(context=context)
        self.capture = fuzzing.Capture(self.node)
        self.node._subscribe()
        self.on = fuzzing.callbacks(self.node)

    def valid_round(self):
        """Send the next joint state of both wheels turning 0.1 rad: odom of 0.1 rho ahead."""
        odometry = self.node.odometry
        stamp = (odometry.stamp_ns or 0) + 10 * MS  # after the newest stamp it took
        right, left = odometry._angles
        before = odometry.axle_pose
        start = len(self.capture.messages)
        self.on['/joint_states'](joint_state(stamp, (right + 0.1, left + 0.1)))
        published = [READ_PLANAR(data) for topic, data in self.capture.since(start)
                     if topic == '/odom']
        assert [entry[0] for entry in published] == [stamp], published
        _, pose, twist = published[0]
        step = 0.1 * odometry.wheel_radius if stamp > 10 * MS else 0.0  # the first: the start
        assert fuzzing.close(pose[:2], (before[0] + step * math.cos(before[2]),
                                        before[1] + step * math.sin(before[2])), abs_tol=1e-9)
        assert fuzzing.close(twist, (step / 0.01, 0.0, 0.0), abs_tol=1e-9)


def test_odometry_survives_any_joint_state(ros_context, request):
    driver = OdometryDriver(ros_context)
    try:
        fuzzing.fuzz(driver.node, driver.capture, '/joint_states', joint_state_cases,
                     joint_state(0, (0.0, 0.0)), driver.valid_round, request)
        assert driver.node.diagnostics.drops.counts['joint_states']
    finally:
        driver.node.destroy_node()


class DrivenReferenceDriver:
    """A reference driven by commands or a path, ticked by /clock: it must go on publishing."""

    def __init__(self, context, shape):
        overrides = {'shape': shape}
        if shape == 'path':
            overrides['path_waypoints'] = [0.0, 0.0, 1.0, 0.0, 2.0, 0.0]
        self.node = ReferenceNode(context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in overrides.items()])
        self.capture = fuzzing.Capture(self.node)
        self.node._subscribe()
        self.on = fuzzing.callbacks(self.node)
        self.tick = 0
        self.published = set()  # stamps of the references published

    def valid_round(self, command=None):
        """Tick /clock (after ``command``, if given): a reference of the tick comes, finite."""
        if command is not None:
            self.on['/cmd_vel'](command)
        self.tick += 10 * MS
        start = len(self.capture.messages)
        self.on['/clock'](ClockWriter().pack(self.tick))
        # The reference of a tick comes with it, or with the tick before, a step ahead.
        self.published.update(READ_PLANAR(data)[0] for topic, data in
                              self.capture.since(start) if topic == '/reference')
        assert self.tick in self.published, sorted(self.published)[-3:]
        fuzzing.check_published(self.capture.since(start))


def twist(v, w):
    msg = Twist()
    msg.linear.x, msg.angular.z = v, w
    return serialize_message(msg)


def twist_cases(valid):
    """Yield the cases of a Twist: any non-finite field is refused, a finite one clipped."""
    yield from cases(valid, tuple(range(4, 52, 8)), lambda offset, value: not math.isfinite(value),
                     stamped=False)


def path_message(points, frame_id='odom'):
    msg = Path()
    msg.header.frame_id = frame_id
    for x, y in points:
        pose = PoseStamped()
        pose.pose.position.x, pose.pose.position.y = x, y
        pose.pose.orientation.w = 1.0
        msg.poses.append(pose)
    return serialize_message(msg)


def path_cases(valid):
    yield from cases(valid, stamped=True, seed=4)
    yield 'another frame', path_message([(0.0, 0.0), (1.0, 1.0)], 'map'), True
    yield 'no poses', path_message([]), None
    yield 'one pose', path_message([(1.0, 1.0)]), None
    yield 'the same pose twice', path_message([(1.0, 1.0), (1.0, 1.0)]), None


@pytest.mark.parametrize('shape, topic', [('twist', '/cmd_vel'), ('twist', '/cmd_vel_stamped'),
                                          ('path', '/path')])
def test_a_driven_reference_survives_any_command_or_path(ros_context, request, shape, topic):
    driver = DrivenReferenceDriver(ros_context, shape)
    valid = {'/cmd_vel': twist(0.5, 0.2),
             '/cmd_vel_stamped': serialize_message(TwistStamped()),
             '/path': path_message([(0.0, 0.0), (1.0, 0.0), (2.0, 0.5)])}[topic]
    make_cases = {'/cmd_vel': twist_cases, '/cmd_vel_stamped': cases,
                  '/path': path_cases}[topic]
    try:
        fuzzing.fuzz(driver.node, driver.capture, topic, make_cases, valid,
                     driver.valid_round, request)
        assert driver.node.diagnostics.drops.counts[topic.lstrip('/')]
    finally:
        driver.node.destroy_node()
