"""The reference node driven from the ROS world: cmd_vel and nav_msgs/Path, in-process."""

import math

from geometry_msgs.msg import PoseStamped, Twist, TwistStamped, Vector3
from nav_msgs.msg import Odometry, Path
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from test_commanded import test_path

from tiny_decoupling.core.commanded import MotionLimits, TwistReference
from tiny_decoupling.core.path_following import PathReference
from tiny_decoupling.nodes.messages import planar_from_odometry, time_from_ns
from tiny_decoupling.nodes.qos import CONTROL_QOS, LATCHED_QOS
from tiny_decoupling.nodes.reference import ReferenceNode
from tiny_decoupling.nodes.runtime import ConfigurationError

STEP = 10_000_000  # ns between the ticks the tests send
D = 1.0
VOLATILE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def reference_node(ros_context, executor, **values):
    """Add a reference node with ``values`` to the executor and return it."""
    node = ReferenceNode(context=ros_context, parameter_overrides=[
        Parameter(name, value=value) for name, value in values.items()])
    executor.add_node(node)
    return node


class Ticks:
    """Drive the node's /clock: each tick is answered before the next one is sent."""

    def __init__(self, topic_probe, spin_until):
        self.reference = topic_probe('reference', Odometry)
        self.clock = topic_probe.node.create_publisher(Clock, '/clock', CONTROL_QOS)
        self._spin_until = spin_until
        self.count = 0
        spin_until(lambda: self.clock.get_subscription_count() == 1, what='the node on /clock')

    def tick(self, stamp):
        """Send /clock at ``stamp`` ns; wait for the reference of the step ahead."""
        self.clock.publish(Clock(clock=time_from_ns(stamp)))
        expected = stamp + STEP if self.count else stamp  # the first tick has no step yet
        self._spin_until(lambda: len(self.reference) and planar_from_odometry(
            self.reference.last)[0] == expected, what=f'the reference of tick {stamp}')
        self.count += 1

    def samples(self):
        """Return (stamp_ns, pose, twist) of every reference received."""
        return [planar_from_odometry(message) for message in self.reference.messages]


def path_message(points, frame='odom'):
    """Return a nav_msgs/Path of ``points``, stamped 0, in ``frame``."""
    path = Path()
    path.header.frame_id = frame
    for x, y in points:
        pose = PoseStamped()
        pose.header.frame_id = frame
        pose.pose.position.x, pose.pose.position.y = float(x), float(y)
        pose.pose.orientation.w = 1.0
        path.poses.append(pose)
    return path


def axle(pose):
    """Return the axle of a reference whose point c is at ``pose``."""
    return pose[0] - D * math.cos(pose[2]), pose[1] - D * math.sin(pose[2])


def test_cmd_vel_drives_the_reference_on_a_circle_and_it_stops_after_the_timeout(
        ros_context, executor, topic_probe, spin_until):
    node = reference_node(ros_context, executor, shape='twist')
    ticks = Ticks(topic_probe, spin_until)
    commands = topic_probe.node.create_publisher(Twist, 'cmd_vel', CONTROL_QOS)
    stamped = topic_probe.node.create_publisher(TwistStamped, 'cmd_vel_stamped', CONTROL_QOS)
    spin_until(lambda: commands.get_subscription_count() == 1
               and stamped.get_subscription_count() == 1, what='the node on cmd_vel')
    # What the node should do: the core reference, fed the same ticks and commands. The
    # node answers the first tick for itself, the second for itself and the step ahead,
    # every later one for the step ahead.
    expected = TwistReference(MotionLimits(), 0.5, (0.0, 0.0, 0.0), D)
    samples = []
    for k in range(801):
        stamp = k * STEP
        ticks.tick(stamp)
        answered = [stamp] if k == 0 else [stamp, stamp + STEP] if k == 1 else [stamp + STEP]
        samples += [expected.sample(t * 1e-9) for t in answered]
        if k % 5 == 0 and k < 600:  # a command every 50 ms for 6 s, stamped ones too
            rest = node.motion.rest_time
            message = Twist()
            message.linear.x, message.angular.z = 0.8, 0.4
            if k % 10:
                commands.publish(message)
            else:
                stamped.publish(TwistStamped(twist=message))
            spin_until(lambda: node.motion.rest_time != rest, what=f'command {k // 5}')
            expected.command(stamp * 1e-9, 0.8, 0.4)
        if k == 300:  # bad commands are dropped and counted
            commands.publish(Twist(linear=Vector3(x=math.nan)))
            stamped.publish(TwistStamped(twist=Twist(angular=Vector3(z=math.inf))))
            spin_until(lambda: sum(node.diagnostics.drops.counts.values()) == 2,
                       what='two bad commands dropped')
    assert node.diagnostics.drops.counts == {'cmd_vel': 1, 'cmd_vel_stamped': 1}
    received = ticks.samples()
    assert len(received) == len(samples) == 802
    for (stamp, pose, twist), sample in zip(received, samples):
        assert pose[:2] == sample.pose[:2] and twist == sample.twist
    stamps = np.array([stamp for stamp, _, _ in received]) * 1e-9
    axles = np.array([axle(pose) for _, pose, _ in received])
    speeds = np.array([twist[0] for _, _, twist in received])
    # The axle on the circle of radius v / w = 2 m about (-1, 2), from the start (v and w
    # ramp together); 0.8 m/s from 0.81 s on; held until 6.46 s (the last command, sent
    # after the tick of 5.95 s, takes effect at the tick ahead, 5.96 s, and cmd_vel_timeout
    # is 0.5 s), at rest at 7.26 s (0.8 s at 1 m/s^2).
    np.testing.assert_allclose(np.hypot(axles[:, 0] + 1.0, axles[:, 1] - 2.0), 2.0,
                               atol=1e-9)
    assert speeds[(stamps >= 0.81) & (stamps <= 6.46)] == pytest.approx(0.8, abs=1e-12)
    assert (speeds[stamps >= 7.26 - 1e-9] == 0.0).all() and speeds[stamps < 7.255][-1] > 0.0
    assert np.abs(np.diff(speeds) / np.diff(stamps)).max() <= 1.0 + 1e-6


def test_a_latched_path_and_a_volatile_one_are_both_followed(
        ros_context, executor, topic_probe, spin_until):
    # Nav2's planner server publishes transient-local; the path is out before the node is up.
    latched = topic_probe.node.create_publisher(Path, 'path', LATCHED_QOS)
    volatile = topic_probe.node.create_publisher(Path, 'path', VOLATILE)
    drawings = topic_probe('reference_path', Path, qos=VOLATILE)
    first = test_path()
    latched.publish(path_message(first))
    node = reference_node(ros_context, executor, shape='path',
                          max_angular_velocity=0.5)
    ticks = Ticks(topic_probe, spin_until)
    spin_until(lambda: math.isfinite(node.motion.rest_time), what='the latched path taken')
    limits = MotionLimits(1.0, 0.5, 1.0, 2.0)
    expected = PathReference(limits, 0.1, (0.0, 0.0, 0.0), D)
    expected.set_path(0.0, first)
    for k in range(301):
        ticks.tick(k * STEP)
    # A live path of the transient-local publisher reaches both subscriptions: taken once.
    drawn = len(drawings)
    along = np.arange(-0.05, 4.0, 0.05)
    second = np.column_stack((along, np.zeros_like(along)))
    latched.publish(path_message(second))
    spin_until(lambda: node.duplicate_paths == 1 and len(drawings) == drawn + 1,
               what='the second path taken once, heard twice')
    expected.set_path(301 * STEP * 1e-9, second)  # the tick ahead: the node's time
    for k in range(301, 451):
        ticks.tick(k * STEP)
    # And a volatile publisher's path.
    third = np.array([(x, 0.02 * x * x) for x in np.arange(0.0, 8.0, 0.05)])
    volatile.publish(path_message(third))
    spin_until(lambda: len(drawings) == drawn + 2, what='the volatile path taken')
    expected.set_path(451 * STEP * 1e-9, third)
    k = 451
    while k * STEP * 1e-9 < expected.rest_time + 0.1:
        ticks.tick(k * STEP)
        k += 1
    assert node.duplicate_paths == 1 and len(drawings) == drawn + 2
    received = ticks.samples()
    for stamp, pose, twist in received:
        # At the instant a new plan starts, the node had published the old one's (the same
        # to rounding: the join starts at the old plan's state); the same bits elsewhere.
        sample = expected.preview(stamp * 1e-9)
        assert pose[:2] == pytest.approx(sample.pose[:2], abs=1e-14)
        assert twist == pytest.approx(sample.twist, abs=1e-14)
    speeds = np.array([twist[0] for _, _, twist in received])
    assert speeds.max() <= 1.0 and np.abs([w for _, _, (_, _, w) in received]).max() <= 0.5
    stamp, pose, twist = received[-1]
    np.testing.assert_allclose(axle(pose), third[-1], atol=1e-9)
    assert twist == (0.0, 0.0, 0.0)
    # The drawing of the plan ends where the reference comes to rest.
    np.testing.assert_allclose(
        [drawings.last.poses[-1].pose.position.x, drawings.last.poses[-1].pose.position.y],
        pose[:2], atol=1e-9)


def test_a_route_sent_again_after_another_is_followed_again(
        ros_context, executor, topic_probe, spin_until):
    """
    An operator resends a stored route (the same bytes, `ros2 topic pub --once`) after another.

    The copy a transient-local publisher's message makes through the second subscription is
    dropped; the same bytes sent again later are a new message, followed again.
    """
    latched = topic_probe.node.create_publisher(Path, 'path', LATCHED_QOS)
    volatile = topic_probe.node.create_publisher(Path, 'path', VOLATILE)
    drawings = topic_probe('reference_path', Path, qos=VOLATILE)
    node = reference_node(ros_context, executor, shape='path')
    Ticks(topic_probe, spin_until)
    spin_until(lambda: latched.get_subscription_count() == 2
               and volatile.get_subscription_count() == 1
               and node.count_subscribers('reference_path') == 1, what='the node on path')
    north = test_path()
    south = north * np.array([1.0, -1.0])
    # (The path followed sent again is a planner's same plan: the motion goes on, undrawn.)
    for publisher, copies, routes in ((latched, 1, (north, south, north)),
                                      (volatile, 0, (south, north, south))):
        for points in routes:
            drawn, duplicates = len(drawings), node.duplicate_paths
            publisher.publish(path_message(points))
            spin_until(lambda: len(drawings) == drawn + 1
                       and node.duplicate_paths == duplicates + copies,
                       what='the path taken, its copy dropped')
            # The drawing ends where the reference cart's point C does: D past the path's end.
            end = drawings.last.poses[-1].pose.position
            assert math.dist((end.x, end.y), points[-1]) == pytest.approx(D)
    assert node.diagnostics.drops.counts == {}


def test_path_waypoints_are_driven_from_the_start_with_no_planner(
        ros_context, executor, topic_probe, spin_until):
    flat = [value for point in test_path() for value in point]
    node = reference_node(ros_context, executor, shape='path', path_waypoints=flat)
    drawing = topic_probe('reference_path', Path, qos=LATCHED_QOS)
    ticks = Ticks(topic_probe, spin_until)
    expected = PathReference(MotionLimits(), 0.1, com_offset=D, waypoints=test_path())
    for k in range(0, 1101):
        ticks.tick(k * STEP)
    received = ticks.samples()
    for stamp, pose, twist in received:
        sample = expected.preview(stamp * 1e-9)
        assert pose[:2] == sample.pose[:2] and twist == sample.twist
    distance = max(min(abs(y) if x <= 2.0 else 9.0, abs(x - 3.0) if y >= 1.0 else 9.0,
                       abs(math.hypot(x - 2.0, y - 1.0) - 1.0) if x >= 2.0 and y <= 1.0
                       else 9.0) for x, y in (axle(pose) for _, pose, _ in received))
    assert distance < 0.02
    np.testing.assert_allclose(axle(received[-1][1]), (3.0, 3.0), atol=1e-9)
    spin_until(lambda: len(drawing) >= 1, what='the planned path drawn')
    end = drawing.messages[0].poses[-1].pose.position
    np.testing.assert_allclose((end.x, end.y), (3.0, 3.0 + D), atol=1e-9)
    assert node.motion.rest_time == expected.rest_time


def test_bad_paths_are_dropped_and_counted(ros_context, executor, topic_probe, spin_until):
    node = reference_node(ros_context, executor, shape='path', reference_subscribers=0)
    paths = topic_probe.node.create_publisher(Path, 'path', VOLATILE)
    # Only the node's volatile subscription matches a volatile publisher.
    spin_until(lambda: paths.get_subscription_count() == 1, what='the node on path')
    paths.publish(path_message([(0.0, 0.0), (1.0, 0.0)], frame='map'))
    paths.publish(path_message([(0.0, 0.0), (math.nan, 0.0)]))
    paths.publish(path_message([(1.0, 1.0)]))
    paths.publish(path_message([]))
    spin_until(lambda: node.diagnostics.drops.counts.get('path') == 4, what='four drops')
    assert not math.isfinite(node.motion.rest_time)  # still at rest, no plan
    paths.publish(path_message([(0.0, 0.0), (1.0, 0.0)], frame=''))  # no frame: the node's
    spin_until(lambda: math.isfinite(node.motion.rest_time), what='a good path taken')


@pytest.mark.parametrize('name, value, words', [
    ('max_linear_velocity', 0.0, 'max_linear_velocity must be a finite number > 0'),
    ('max_angular_acceleration', -1.0, 'max_angular_acceleration out of range'),
    ('cmd_vel_timeout', 0.0, 'cmd_vel_timeout must be > 0'),
    ('path_smoothing', -0.1, 'path_smoothing out of range'),
    ('path_waypoints', [0.0, 0.0, 1.0], 'path_waypoints must be pairs'),
    ('path_waypoints', [1.0, 1.0, 1.0, 1.0], 'path_waypoints: path needs two distinct'),
    ('path_waypoints', ['a', 'b'], 'path_waypoints'),
    ('initial_pose', [0.0, math.nan, 0.0], 'initial_pose must be 3 finite numbers'),
    ('initial_pose', [0.0, 0.0], 'initial_pose must be 3 finite numbers'),
])
def test_bad_driven_parameters_are_refused_at_start(ros_context, name, value, words):
    with pytest.raises(ConfigurationError, match=words):
        ReferenceNode(context=ros_context, parameter_overrides=[
            Parameter('shape', value='path'), Parameter(name, value=value)])


def test_a_bad_initial_pose_is_refused_at_run_time_too(ros_context, executor):
    node = reference_node(ros_context, executor, shape='twist')
    result = node.set_parameters([Parameter('initial_pose', value=[0.0, math.inf, 0.0])])[0]
    assert not result.successful and 'initial_pose' in result.reason


def test_limits_changed_at_run_time_apply_from_the_current_time(ros_context, executor):
    node = reference_node(ros_context, executor, shape='twist', path_waypoints=[0, 0, 1, 0])
    node.motion.command(0.0, 2.0, 0.0)
    assert node.motion.target == (1.0, 0.0)
    result = node.set_parameters([Parameter('max_linear_velocity', value=0.5)])[0]
    assert result.successful
    assert node.motion.limits.max_linear_velocity == 0.5 and node.motion.target == (0.5, 0.0)
    result = node.set_parameters([Parameter('max_linear_acceleration', value=0.0)])[0]
    assert not result.successful and 'max_linear_acceleration' in result.reason
    assert node.motion.limits.max_linear_acceleration == 1.0


def test_realtime_cmd_vel_runs_on_wall_time(ros_context, executor, topic_probe, spin_until):
    node = reference_node(ros_context, executor, shape='twist', mode='realtime',
                          publish_rate=200.0, cmd_vel_timeout=0.2,
                          max_linear_acceleration=5.0)
    reference = topic_probe('reference', Odometry)
    commands = topic_probe.node.create_publisher(Twist, 'cmd_vel', CONTROL_QOS)
    spin_until(lambda: commands.get_subscription_count() == 1 and len(reference),
               what='the node publishing and on cmd_vel')
    message = Twist()
    message.linear.x = 0.5
    commands.publish(message)

    def speed():
        return planar_from_odometry(reference.last)[2][0]
    spin_until(lambda: speed() == 0.5, what='the commanded speed')
    moving = len(reference)
    # No more commands: 0.2 s later it brakes, at 5 m/s^2, to rest.
    spin_until(lambda: len(reference) > moving and speed() == 0.0, what='the stop')
    assert node.motion.target == (0.5, 0.0)


def test_the_same_plan_again_keeps_the_motion(ros_context, executor, topic_probe, spin_until):
    """A planner sends its plan again and again (Nav2 at its planner frequency): one motion."""
    volatile = topic_probe.node.create_publisher(Path, 'path', VOLATILE)
    drawings = topic_probe('reference_path', Path, qos=VOLATILE)
    node = reference_node(ros_context, executor, shape='path')
    ticks = Ticks(topic_probe, spin_until)
    spin_until(lambda: volatile.get_subscription_count() >= 1, what='the node on path')
    plan = path_message(test_path())
    volatile.publish(plan)
    spin_until(lambda: math.isfinite(node.motion.rest_time), what='the plan taken')
    for k in range(50):
        ticks.tick(k * STEP)
    rest_time, drawn = node.motion.rest_time, len(drawings)
    plan.header.stamp = time_from_ns(50 * STEP)  # the same poses, planned anew
    volatile.publish(plan)
    spin_until(lambda: node.duplicate_paths == 1, what='the plan heard again')
    ticks.tick(50 * STEP)
    assert node.motion.rest_time == rest_time and len(drawings) == drawn
