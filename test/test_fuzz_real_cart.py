"""
The inputs a real cart's graph adds, fed what a stranger can send: joint_states, cmd_vel, path.

As in test_fuzz: each case goes straight into the subscription's callback, then a valid
input must be answered as it would have been, and nothing published may be non-finite. The
odometry is also fed strays two in a row (another clock, a glitching encoder), which must
leave no trace.
"""

import itertools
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


def stray_pairs(stamp, right, left):
    """
    Yield (name, two joint states 10 ms apart) that do not follow the newest one taken.

    What a second publisher with another clock, a corrupt stamp or a glitching encoder sends:
    stamps more than 1 s ahead or behind the newest (``stamp``), or wheels (``right``,
    ``left`` newest) that moved as no cart moves.
    """
    offsets = {'1.5 s ahead': 1500 * MS, '1000 s ahead': 1000 * 10**9,
               'at the end of time': (2**31 - 1) * 10**9 - stamp - 20 * MS,
               '0.3 s behind': -300 * MS, '5 s behind': -5000 * MS, 'at 0': -stamp,
               '10 ms ahead': 10 * MS}
    wheels = {'as the newest': (right, left), 'at 0': (0.0, 0.0), 'one wheel 100 rad on':
              (right + 100.0, left), 'at 1e300': (1e300, -1e300), 'at 1e6': (1e6, 1e6)}
    for (when, offset), (what, (first, second)) in itertools.product(offsets.items(),
                                                                     wheels.items()):
        start = max(0, stamp + offset)
        if 0 < offset <= 10**9 and what == 'as the newest':
            continue  # it follows: taken, no stray
        yield (f'two {when}, wheels {what}',
               [joint_state(start, (first, second)),
                joint_state(start + 10 * MS, (first + 0.1, second + 0.1))])


def test_odometry_outvotes_any_two_strays_in_a_row(ros_context):
    """Two strays that follow each other once confirmed each other, locking the stream out."""
    driver = OdometryDriver(ros_context)
    odometry, callback = driver.node.odometry, driver.on['/joint_states']
    try:
        driver.valid_round()
        driver.valid_round()
        pairs = 0
        for name, strays in stray_pairs(odometry.stamp_ns, *odometry._angles):
            before = (odometry.stamp_ns, odometry.reported())
            start, dropped = len(driver.capture.messages), driver.node.diagnostics.drops.counts
            dropped = sum(dropped.values())
            for data in strays:
                callback(data)
            fuzzing.check_published(driver.capture.since(start))
            assert not [topic for topic, _ in driver.capture.since(start)
                        if topic == '/odom'], name  # nothing answered
            assert sum(driver.node.diagnostics.drops.counts.values()) - dropped == 2, name
            assert (odometry.stamp_ns, odometry.reported()) == before, name
            try:
                driver.valid_round()
            except AssertionError as error:
                raise AssertionError(f'after {name}: {error}') from None
            pairs += 1
        assert pairs == 34 and odometry.restarts == 0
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
