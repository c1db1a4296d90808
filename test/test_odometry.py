"""
Wheel odometry: the math against exact wheel angles, and the node on the plugin's fixtures.

The core is fed the wheel angles of known motions, phi_r,l(t) = (s(t) +/- R theta(t)) / rho,
sampled at 100 Hz for 20 s: a circle and a straight line (constant curvature, which the arc
integration follows exactly), and a figure-eight-like path of varying speed and curvature,
whose pose is the quadrature of v (cos theta, sin theta). The node is fed JointState
messages from the test's node and heard by a probe, in-process.
"""

import math

from nav_msgs.msg import Odometry
import numpy as np
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from tiny_decoupling.core.frames import point_c_from_axle
from tiny_decoupling.core.odometry import WheelOdometry
from tiny_decoupling.nodes.messages import planar_from_odometry, time_from_ns
from tiny_decoupling.nodes.odometry import OdometryNode
from tiny_decoupling.nodes.qos import CONTROL_QOS
from tiny_decoupling.nodes.runtime import ConfigurationError

RHO, R = 0.05, 0.5  # the package's cart: wheel radius, half track (m)
RATE, DURATION = 100.0, 20.0  # Hz, s
TAU = 2.0 * math.pi


class Motion:
    """A cart's motion: arc length s(t), heading theta(t) and their rates, vectorised."""

    def __init__(self, s, v, theta, w):
        self.s, self.v, self.theta, self.w = s, v, theta, w

    def wheel_angles(self, t):
        """Return (phi_r, phi_l) in rad at times ``t``."""
        return ((self.s(t) + R * self.theta(t)) / RHO, (self.s(t) - R * self.theta(t)) / RHO)

    def wheel_rates(self, t):
        """Return (phi_r dot, phi_l dot) in rad/s at times ``t``."""
        return ((self.v(t) + R * self.w(t)) / RHO, (self.v(t) - R * self.w(t)) / RHO)

    def pose(self, end, points=400001):
        """Return (x, y, theta) of the axle at ``end``: Simpson's rule on 400000 intervals."""
        t = np.linspace(0.0, end, points)
        speed, heading = self.v(t), self.theta(t)
        weights = np.ones(points)
        weights[1:-1:2], weights[2:-1:2] = 4.0, 2.0
        h = (t[1] - t[0]) / 3.0
        return (h * weights @ (speed * np.cos(heading)), h * weights @ (speed * np.sin(heading)),
                float(self.theta(end)))


def constant(value):
    return lambda t: value * np.ones_like(t)


CIRCLE = Motion(lambda t: 2.5 * t, constant(2.5), lambda t: 1.0 * t, constant(1.0))
STRAIGHT = Motion(lambda t: 1.5 * t, constant(1.5), constant(0.0), constant(0.0))
# Speed 1 +/- 0.5 m/s (period 7 s), turn rate 1.5 sin(2 pi t / 10 s): the heading swings
# between 0 and 4.8 rad and back, a looping path of ever-changing curvature.
FIGURE_EIGHT = Motion(
    lambda t: t + 0.5 * 7.0 / TAU * (1.0 - np.cos(TAU * t / 7.0)),
    lambda t: 1.0 + 0.5 * np.sin(TAU * t / 7.0),
    lambda t: 1.5 * 10.0 / TAU * (1.0 - np.cos(TAU * t / 10.0)),
    lambda t: 1.5 * np.sin(TAU * t / 10.0))


def dead_reckon(motion, rate=RATE, ticks=None, rate_noise=0.0, rates=False, window=1,
                seed=0, duration=DURATION):
    """
    Run WheelOdometry on ``motion``'s wheels; return it, the times and the twist errors.

    ``ticks`` quantizes the angles to that many counts a revolution (floor, as an encoder
    counts), ``rate_noise`` adds Gaussian noise (rad/s) to the rates given when ``rates``.
    """
    t = np.arange(int(round(duration * rate)) + 1) / rate
    right, left = motion.wheel_angles(t)
    if ticks:
        count = TAU / ticks
        right, left = np.floor(right / count) * count, np.floor(left / count) * count
    noise = np.random.default_rng(seed).normal(0.0, rate_noise, (2, len(t)))
    right_rate, left_rate = np.array(motion.wheel_rates(t)) + noise
    odometry = WheelOdometry(RHO, R, window=window)
    states = []
    for k, stamp in enumerate(t):
        given = (float(right_rate[k]), float(left_rate[k])) if rates else (None, None)
        odometry.update(round(stamp * 1e9), float(right[k]), float(left[k]), *given)
        states.append(odometry.pose + odometry.twist)
    _, _, heading, v, _, w = np.array(states).T
    twist_errors = np.stack((v - motion.v(t), w - motion.w(t)), axis=1)[1:]
    return odometry, twist_errors, np.remainder(heading - motion.theta(t) + math.pi, TAU) - math.pi


def pose_error(odometry, motion):
    x, y, theta = motion.pose(DURATION)
    return (math.dist(odometry.pose[:2], (x, y)),
            abs(math.remainder(odometry.pose[2] - theta, TAU)))


@pytest.mark.parametrize('motion', [CIRCLE, STRAIGHT], ids=['circle', 'straight'])
def test_constant_curvature_is_integrated_exactly(motion):
    odometry, twist_errors, _ = dead_reckon(motion)
    position, heading = pose_error(odometry, motion)
    # After 20 s at 100 Hz (50 m on the circle): rounding only.
    assert position < 1e-11 and heading < 1e-12
    assert np.abs(twist_errors).max() < 1e-9


def test_varying_curvature_converges_at_second_order():
    coarse, _, _ = dead_reckon(FIGURE_EIGHT)
    fine, _, _ = dead_reckon(FIGURE_EIGHT, rate=10 * RATE)
    (coarse_position, coarse_heading), (fine_position, _) = (
        pose_error(coarse, FIGURE_EIGHT), pose_error(fine, FIGURE_EIGHT))
    # The heading is the wheel angles' difference, exact at every sample; the position
    # error after 20 s is 8.0e-5 m at 100 Hz and 8.0e-7 m at 1 kHz.
    assert coarse_heading < 1e-12
    assert coarse_position < 1.5e-4
    assert 80.0 < coarse_position / fine_position < 120.0


def test_quantized_angles_and_noisy_rates_do_not_drift():
    odometry, twist_errors, headings = dead_reckon(FIGURE_EIGHT, ticks=4096, rate_noise=0.5,
                                                   rates=True)
    position, _ = pose_error(odometry, FIGURE_EIGHT)
    # The pose is of the angles alone: a count's error in each wheel, never summed up.
    count = TAU / 4096
    assert np.abs(headings).max() <= RHO * count / R + 1e-12
    assert position < 5e-4  # 1.5e-4 m measured after the 20 s and 23 m of the path
    # The twist is the rates': their noise, rho sigma / sqrt(2) on v, and no more.
    assert np.sqrt(np.mean(twist_errors[:, 0] ** 2)) == pytest.approx(
        RHO * 0.5 / math.sqrt(2.0), rel=0.1)


def test_a_rolling_window_trades_quantization_noise_for_lag():
    # 4096 counts a revolution read at 1 kHz: a count is 7.7 cm/s of one interval's speed.
    rms = {window: np.sqrt(np.mean(dead_reckon(FIGURE_EIGHT, rate=1000.0, ticks=4096,
                                               window=window, duration=5.0)[1][10:, 0] ** 2))
           for window in (1, 10)}
    assert rms[1] > 5 * rms[10]
    # At 100 Hz the same encoder needs no mean: the window's lag costs more than it saves.
    slow = {window: np.sqrt(np.mean(dead_reckon(FIGURE_EIGHT, ticks=4096,
                                                window=window)[1][10:, 0] ** 2))
            for window in (1, 10)}
    assert slow[10] > 3 * slow[1]


def test_the_window_is_the_motion_over_its_duration_whatever_the_spacing():
    odometry = WheelOdometry(RHO, R, window=3)
    for stamp, angle in ((0, 0.0), (10, 1.0), (40, 2.0), (50, 4.0), (60, 6.0)):
        odometry.update(stamp * 1_000_000, angle, angle)
    # The last three intervals: 5 rad of both wheels in 50 ms.
    assert odometry.twist == pytest.approx((RHO * 5.0 / 0.05, 0.0, 0.0))


def test_twist_from_rates_when_given_and_finite_else_from_positions():
    odometry = WheelOdometry(RHO, R)
    assert not odometry.update(0, 0.0, 0.0, 10.0, 10.0)  # the start: the rates' twist
    assert odometry.twist == pytest.approx((RHO * 10.0, 0.0, 0.0))
    odometry.update(10_000_000, 0.3, 0.1, 40.0, 20.0)
    assert odometry.twist == pytest.approx((RHO * 30.0, 0.0, RHO * 20.0 / (2 * R)))
    odometry.update(20_000_000, 0.6, 0.2, math.nan, 20.0)
    assert odometry.twist == pytest.approx((RHO * 20.0, 0.0, RHO * 20.0 / (2 * R)))


def test_a_tiny_turn_is_the_straight_line_at_the_mid_heading():
    odometry = WheelOdometry(RHO, R, pose=(0.0, 0.0, 0.5))
    odometry.update(0, 0.0, 0.0)
    d_theta = 4e-7  # below the threshold
    odometry.update(500_000_000, (1.0 + R * d_theta) / RHO, (1.0 - R * d_theta) / RHO)
    x, y, theta = odometry.pose
    assert (x, y) == pytest.approx((math.cos(0.5 + 2e-7), math.sin(0.5 + 2e-7)), abs=1e-15)
    assert theta == pytest.approx(0.5 + d_theta, abs=1e-15)


def test_point_c_is_com_offset_ahead_and_moves_sideways_when_turning():
    axle = WheelOdometry(RHO, R)
    c = WheelOdometry(RHO, R, com_offset=1.0, point='c', pose=(1.0, 0.0, 0.0))
    assert c.reported() == ((1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert c.axle_pose == (0.0, 0.0, 0.0)
    for odometry in (axle, c):
        odometry.update(0, 0.0, 0.0)
        odometry.update(100_000_000, 6.0, 2.0)
    pose, twist = point_c_from_axle(*axle.reported(), 1.0)
    assert c.pose == pytest.approx(pose) and c.twist == pytest.approx(twist)
    v, _, w = axle.twist
    assert c.twist == pytest.approx((v, 1.0 * w, w))


def test_reset_puts_the_point_back_and_goes_on_from_the_newest_angles():
    odometry = WheelOdometry(RHO, R, com_offset=1.0, point='c', pose=(2.0, 1.0, 0.5))
    odometry.update(0, 0.0, 0.0)
    odometry.update(10_000_000, 3.0, 1.0)
    odometry.reset()
    assert odometry.reported() == (pytest.approx((2.0, 1.0, 0.5)), (0.0, 0.0, 0.0))
    assert odometry.update(20_000_000, 3.0 + 0.2, 1.0 + 0.2)  # straight on from the reset
    x, y, theta = odometry.pose
    assert theta == pytest.approx(0.5)
    assert (x, y) == pytest.approx((2.0 + 0.01 * math.cos(0.5), 1.0 + 0.01 * math.sin(0.5)))
    # After a reset, time going back (a simulation started over) starts afresh.
    odometry.reset((0.0, 0.0, 0.0))
    assert not odometry.update(0, 0.0, 0.0)
    assert odometry.update(10_000_000, 1.0, 1.0)


@pytest.mark.parametrize('stamp, right, what', [
    (10, math.nan, 'not finite'), (10, math.inf, 'not finite'),
    (5, 1.0, 'repeats'), (4, 1.0, 'older')])
def test_bad_samples_are_refused_and_change_nothing(stamp, right, what):
    odometry = WheelOdometry(RHO, R)
    odometry.update(0, 0.0, 0.0)
    odometry.update(5_000_000, 0.1, 0.1)
    before = (odometry.stamp_ns, odometry.reported())
    with pytest.raises(ValueError, match=what):
        odometry.update(stamp * 1_000_000, right, 0.1)
    assert (odometry.stamp_ns, odometry.reported()) == before
    assert odometry.update(6_000_000, 0.2, 0.2)


def test_wheels_no_cart_can_turn_are_refused_and_the_odometry_goes_on_from_them():
    odometry = WheelOdometry(RHO, R)
    odometry.update(0, 0.0, 0.0)
    with pytest.raises(ValueError, match='beyond max_speed'):
        odometry.update(1_000_000, 1e300, -1e300)  # an encoder reset, or a corrupted count
    assert odometry.reported() == ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match='if 1 more follows it'):
        odometry.update(2_000_000, 1e300 + 0.0, -1e300)
    # Three in a row that follow each other: the stream goes on from them.
    assert odometry.update(3_000_000, 1e300 + 0.0, -1e300)
    assert all(map(math.isfinite, odometry.pose + odometry.twist))


def test_a_lone_sample_far_ahead_is_refused_and_a_true_gap_is_taken_when_confirmed():
    """A stamp 100 s ahead, alone, would lock out every true sample after it as older."""
    odometry = WheelOdometry(RHO, R)
    odometry.update(0, 0.0, 0.0)
    odometry.update(10_000_000, 0.2, 0.2)
    with pytest.raises(ValueError, match='100 s after the newest one.*if 2 more follow it'):
        odometry.update(100_000_000_000, 5.0, 5.0)
    assert odometry.update(20_000_000, 0.4, 0.4)  # the true stream goes on
    assert odometry.axle_pose[0] == pytest.approx(RHO * 0.4)
    # A true pause of 5 s: its first samples are candidates, the third in a row confirms it.
    for stamp, angle in ((5_020_000_000, 0.5), (5_030_000_000, 0.6)):
        with pytest.raises(ValueError):
            odometry.update(stamp, angle, angle)
    assert odometry.update(5_040_000_000, 0.7, 0.7)
    # The pause is not integrated; the intervals after it are.
    assert odometry.axle_pose[0] == pytest.approx(RHO * (0.4 + 0.2))
    assert odometry.axle_twist[0] == pytest.approx(RHO * 0.1 / 0.01)


@pytest.mark.parametrize('arguments, what', [
    ((0.0, R), 'wheel_radius'), ((RHO, math.nan), 'half_track'),
    ((RHO, R, -1.0), 'com_offset'), ((RHO, R, 0.0, 'front'), 'point'),
    ((RHO, R, 0.0, 'axle', (0.0, 0.0)), 'pose'), ((RHO, R, 0.0, 'axle', (0, 0, 0), 0), 'window'),
    ((RHO, R, 0.0, 'axle', (0, 0, 0), 1, 0.0), 'max_speed'),
    ((RHO, R, 0.0, 'axle', (0, 0, 0), 1, math.nan), 'max_speed'),
    ((RHO, R, 0.0, 'axle', (0, 0, 0), 1, 5.0, -1.0), 'max_turn_rate'),
    ((RHO, R, 0.0, 'axle', (0, 0, 0), 1, 5.0, 1e4), 'max_turn_rate')])
def test_bad_settings_are_refused_by_name(arguments, what):
    with pytest.raises(ValueError, match=what):
        WheelOdometry(*arguments)


# The node, in-process.

WHEELS = ('right_wheel_joint', 'left_wheel_joint')


def joint_state(stamp_ns, positions, velocities=None):
    """Return a JointState of {name: position} (and {name: velocity}) at ``stamp_ns``."""
    msg = JointState(name=list(positions), position=[float(p) for p in positions.values()])
    msg.header.stamp = time_from_ns(stamp_ns)
    if velocities is not None:
        msg.velocity = [float(velocities[name]) for name in positions]
    return msg


def node_factory(ros_context, executor, topic_probe, spin_until):
    """Return a factory: (node, odom probe, send(msg) that waits until the node took it)."""
    def make(**parameters):
        node = OdometryNode(context=ros_context, parameter_overrides=[
            Parameter(name, value=value) for name, value in parameters.items()])
        executor.add_node(node)
        odom = topic_probe('odom', Odometry)
        joints = topic_probe.node.create_publisher(JointState, 'joint_states', CONTROL_QOS)
        spin_until(lambda: joints.get_subscription_count() == 1
                   and node.count_subscribers('odom') >= 1, what='the node matched')

        def send(msg):
            # One message at a time: taken (answered, dropped, or the start) and, if
            # answered, heard.
            def taken(seen=(node.published, sum(node.diagnostics.drops.counts.values()),
                            node.odometry.stamp_ns)):
                return (node.published, sum(node.diagnostics.drops.counts.values()),
                        node.odometry.stamp_ns) != seen and len(odom) == node.published
            joints.publish(msg)
            spin_until(taken, what='the joint state taken')
        return node, odom, send
    return make


@pytest.fixture
def odometry_node(ros_context, executor, topic_probe, spin_until):
    """Return :func:`node_factory`'s factory of odometry nodes on the plugin's fixtures."""
    return node_factory(ros_context, executor, topic_probe, spin_until)


def test_wheels_are_found_by_name_among_other_joints(odometry_node):
    node, odom, send = odometry_node()
    send(joint_state(0, {'caster': 5.0, 'left_wheel_joint': 1.0, 'right_wheel_joint': 2.0}))
    # The first sets the start: answered with the initial pose, at rest.
    assert planar_from_odometry(odom.last) == (0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    send(joint_state(100_000_000, {'left_wheel_joint': 3.0, 'arm': -1.0,
                                   'right_wheel_joint': 4.0, 'caster': 0.0}))
    stamp, pose, twist = planar_from_odometry(odom.last)
    expected = WheelOdometry(RHO, R)
    expected.update(0, 2.0, 1.0)
    expected.update(100_000_000, 4.0, 3.0)
    assert stamp == 100_000_000
    assert pose == pytest.approx(expected.pose, abs=1e-15)
    assert twist == pytest.approx((RHO * 20.0, 0.0, 0.0))
    assert odom.last.header.frame_id == 'odom' and odom.last.child_frame_id == 'base_link'
    assert node.diagnostics.drops.counts == {}


@pytest.mark.parametrize('point', ['axle', 'c'])
def test_odom_point_axle_or_c(odometry_node, point):
    _, odom, send = odometry_node(odom_point=point, com_offset=0.8,
                                  initial_pose=[1.0, 2.0, 0.3])
    send(joint_state(0, dict(zip(WHEELS, (0.0, 0.0)))))
    send(joint_state(50_000_000, dict(zip(WHEELS, (2.0, 1.0)))))
    _, pose, twist = planar_from_odometry(odom.last)
    expected = WheelOdometry(RHO, R, 0.8, point, (1.0, 2.0, 0.3))
    expected.update(0, 0.0, 0.0)
    expected.update(50_000_000, 2.0, 1.0)
    assert pose == pytest.approx(expected.pose, abs=1e-12)
    w = RHO * 1.0 / (2 * R) / 0.05
    assert twist == pytest.approx((RHO * 1.5 / 0.05, 0.8 * w if point == 'c' else 0.0, w))


def test_covariance_diagonals_are_written_into_the_message(odometry_node):
    pose_diagonal = [0.001, 0.002, 0.0, 0.0, 0.0, 0.01]
    twist_diagonal = [0.003, 0.0, 0.0, 0.0, 0.0, 0.02]
    _, odom, send = odometry_node(pose_covariance_diagonal=pose_diagonal,
                                  twist_covariance_diagonal=twist_diagonal)
    send(joint_state(0, dict(zip(WHEELS, (0.0, 0.0)))))
    send(joint_state(10_000_000, dict(zip(WHEELS, (0.2, 0.2)))))
    msg = odom.last
    np.testing.assert_array_equal(msg.pose.covariance, np.diag(pose_diagonal).ravel())
    np.testing.assert_array_equal(msg.twist.covariance, np.diag(twist_diagonal).ravel())
    _, pose, twist = planar_from_odometry(msg)
    assert pose == pytest.approx((0.01, 0.0, 0.0)) and twist == pytest.approx((1.0, 0.0, 0.0))


def test_twist_from_the_velocity_fields_without_position_feedback(odometry_node):
    _, odom, send = odometry_node(position_feedback=False)
    send(joint_state(0, dict(zip(WHEELS, (0.0, 0.0)))))
    send(joint_state(10_000_000, dict(zip(WHEELS, (0.2, 0.2))), dict(zip(WHEELS, (30.0, 10.0)))))
    assert planar_from_odometry(odom.last)[2] == pytest.approx((1.0, 0.0, 1.0))
    send(joint_state(20_000_000, dict(zip(WHEELS, (0.4, 0.4)))))  # none: the positions'
    assert planar_from_odometry(odom.last)[2] == pytest.approx((1.0, 0.0, 0.0))


def test_bad_joint_states_are_dropped_counted_and_the_next_good_one_answered(odometry_node):
    node, odom, send = odometry_node()
    send(joint_state(0, dict(zip(WHEELS, (0.0, 0.0)))))
    send(joint_state(10_000_000, dict(zip(WHEELS, (0.1, 0.1)))))
    no_position = joint_state(30_000_000, dict(zip(WHEELS, (0.3, 0.3))))
    no_position.position = [0.3]
    bad = [joint_state(20_000_000, {'right_wheel_joint': 0.2, 'caster': 0.0}),
           joint_state(20_000_000, {'left_wheel_joint': 0.2}),
           no_position,
           joint_state(20_000_000, dict(zip(WHEELS, (math.nan, 0.2)))),
           joint_state(20_000_000, dict(zip(WHEELS, (0.2, -math.inf)))),
           joint_state(10_000_000, dict(zip(WHEELS, (0.2, 0.2)))),  # the same stamp again
           joint_state(5_000_000, dict(zip(WHEELS, (0.2, 0.2))))]   # back in time
    for count, msg in enumerate(bad, 1):
        send(msg)
        assert node.diagnostics.drops.counts == {'joint_states': count}
        assert len(odom) == 2
    send(joint_state(20_000_000, dict(zip(WHEELS, (0.3, 0.3)))))
    stamp, pose, twist = planar_from_odometry(odom.last)
    assert len(odom) == 3 and stamp == 20_000_000
    assert pose == pytest.approx((RHO * 0.3, 0.0, 0.0)) and twist == pytest.approx((1.0, 0, 0))


def test_the_same_joint_state_again_gets_the_same_answer(odometry_node):
    """A lockstep plant sends a step again when its torque does not come."""
    node, odom, send = odometry_node()
    send(joint_state(0, dict(zip(WHEELS, (0.0, 0.0)))))
    step = joint_state(10_000_000, dict(zip(WHEELS, (0.2, 0.1))))
    send(step)
    send(step)
    assert len(odom) == 3 and odom.messages[1] == odom.messages[2]
    assert node.diagnostics.drops.counts == {}
    send(joint_state(10_000_000, dict(zip(WHEELS, (0.3, 0.1)))))  # same stamp, other angles
    assert node.diagnostics.drops.counts == {'joint_states': 1} and len(odom) == 3


def test_reset_service_puts_the_odometry_back_at_initial_pose(odometry_node, topic_probe,
                                                              spin_until):
    node, odom, send = odometry_node(initial_pose=[0.5, -0.5, 1.0])
    send(joint_state(0, dict(zip(WHEELS, (0.0, 0.0)))))
    send(joint_state(100_000_000, dict(zip(WHEELS, (4.0, 2.0)))))
    assert planar_from_odometry(odom.last)[1] != pytest.approx((0.5, -0.5, 1.0))
    client = topic_probe.node.create_client(Trigger, 'odometry/reset')
    spin_until(client.service_is_ready, what='~/reset')
    answer = client.call_async(Trigger.Request())
    spin_until(answer.done, what='the answer of ~/reset')
    assert answer.result().success
    assert 'initial_pose [0.5, -0.5, 1]' in answer.result().message
    send(joint_state(200_000_000, dict(zip(WHEELS, (4.0, 2.0)))))  # at rest since
    _, pose, twist = planar_from_odometry(odom.last)
    assert pose == pytest.approx((0.5, -0.5, 1.0)) and twist == (0.0, 0.0, 0.0)


@pytest.mark.parametrize('name, value, what', [
    ('joints', ['right_wheel_joint'], 'joints'),
    ('joints', ['wheel', 'wheel'], 'joints'),
    ('initial_pose', [0.0, 0.0], 'initial_pose'),
    ('pose_covariance_diagonal', [0.0] * 5, 'pose_covariance_diagonal'),
    ('twist_covariance_diagonal', [0.0] * 5 + [-1.0], 'twist_covariance_diagonal'),
    ('odom_point', 'front', 'odom_point'),
    ('wheel_radius', 0.0, 'wheel_radius'),
    ('max_speed', 0.0, 'max_speed'),
    ('max_turn_rate', -1.0, 'max_turn_rate')])
def test_a_configuration_it_cannot_run_with_is_refused_by_name(ros_context, name, value, what):
    with pytest.raises(ConfigurationError, match=what):
        OdometryNode(context=ros_context, parameter_overrides=[Parameter(name, value=value)])


def test_run_time_changes_are_validated(ros_context, executor):
    node = OdometryNode(context=ros_context)
    executor.add_node(node)
    (refused,) = node.set_parameters([Parameter('pose_covariance_diagonal', value=[1.0])])
    assert not refused.successful and 'pose_covariance_diagonal' in refused.reason
    (accepted,) = node.set_parameters([Parameter('wheel_radius', value=0.1)])
    assert accepted.successful and node.odometry.wheel_radius == 0.1


def test_follows_the_lockstep_plant(cart_loop, executor, ros_context, topic_probe, spin_until):
    """On the plant's joint states, point c's odometry is the plant's own within microns."""
    # Its odom beside the plant's, which the controller takes.
    node = OdometryNode(context=ros_context, cli_args=['--ros-args', '-r', 'odom:=wheel_odom'],
                        parameter_overrides=[Parameter('odom_point', value='c'),
                                             Parameter('initial_pose', value=[0.1, 1.0, 0.0])])
    executor.add_node(node)
    odom, plant = topic_probe('wheel_odom', Odometry), topic_probe('odom', Odometry)
    # The plant waits for the odometry node to hear its joint states before step 0: a
    # publisher known to a subscription in the same process may not yet know it back.
    loop = cart_loop(duration=1.0, overrides={'plant': {'joint_state_subscribers': 1}})
    assert node.count_publishers('joint_states') == 1
    loop.run(1.0)

    # Steps 0 to 999, each answered: the first at the initial pose. A step the plant sends
    # again (no torque within its stall period) is answered again, alike.
    def stamps(probe):
        return {(msg.header.stamp.sec, msg.header.stamp.nanosec) for msg in probe.messages}

    spin_until(lambda: len(stamps(odom)) == 1000 and stamps(odom) == stamps(plant),
               what='an odom for each step')
    assert node.diagnostics.drops.counts == {}
    answers = {}
    for msg in odom.messages:
        assert answers.setdefault(planar_from_odometry(msg)[0], msg) == msg
    truth = {stamp: (pose, twist)
             for stamp, pose, twist in map(planar_from_odometry, plant.messages)}
    position, heading, speed = [], [], []
    stamp, pose, twist = planar_from_odometry(answers[0])
    assert (stamp, twist) == (0, (0.0, 0.0, 0.0)) and pose == pytest.approx((0.1, 1.0, 0.0))
    for stamp, pose, twist in map(planar_from_odometry, list(answers.values())[1:]):
        true_pose, true_twist = truth[stamp]
        position.append(math.dist(pose[:2], true_pose[:2]))
        heading.append(abs(pose[2] - true_pose[2]))
        # The plant's twist changes linearly over a step (the torque is held): the mean of an
        # interval, which the positions give, is that of its two ends.
        mean = [0.5 * (a + b) for a, b in zip(truth[stamp - 1_000_000][1], true_twist)]
        speed.append(max(abs(a - b) for a, b in zip(twist, mean)))
    # The plant's wheel angles are its rates' trapezoid, its pose the RK4 of the dynamics:
    # 6.7e-6 m apart at most, from the arcs of the first steps, where the turn rate changes
    # fastest.
    assert max(position) < 1e-5 and max(heading) < 1e-6
    assert max(speed) < 1e-6
