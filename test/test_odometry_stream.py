"""
Which joint states the odometry takes: strays, glitches, encoder resets, restarts and resets.

A sample is taken when it follows the newest one taken (in order, within MAX_INTERVAL, the
wheels moved within max_speed and max_turn_rate); any other is a candidate, and CONFIRM
candidates in a row, each following the one before, are taken as the stream moving on. The
core is fed streams of a cart driving straight at 1 m/s; the node is fed joint states from
the test's node, in-process (test_odometry's fixture).
"""

import math

import pytest
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger
from test_odometry import joint_state, node_factory, R, RHO, WHEELS

from tiny_decoupling.core.odometry import CONFIRM, MAX_INTERVAL, WheelOdometry
from tiny_decoupling.nodes.messages import planar_from_odometry

MS = 1_000_000
SPEED = 1.0  # m/s, straight ahead: each wheel at SPEED / RHO rad/s


def wheel_angle(stamp_ns, start_ns=0, start_angle=0.0):
    """Return the wheels' angle (rad) at ``stamp_ns`` of a cart at SPEED since ``start_ns``."""
    return start_angle + SPEED / RHO * (stamp_ns - start_ns) * 1e-9


def driven(until_ns, period_ns=10 * MS, **settings):
    """Return a WheelOdometry that took a straight drive at SPEED from 0 to ``until_ns``."""
    odometry = WheelOdometry(RHO, R, **settings)
    for stamp in range(0, until_ns + 1, period_ns):
        odometry.update(stamp, wheel_angle(stamp), wheel_angle(stamp))
    return odometry


def refused(odometry, stamp_ns, right, left, match=None):
    """Feed a sample that must be refused, the pose and twist unchanged."""
    before = (odometry.stamp_ns, odometry.reported())
    with pytest.raises(ValueError, match=match):
        odometry.update(stamp_ns, right, left)
    assert (odometry.stamp_ns, odometry.reported()) == before


def test_two_strays_far_ahead_are_outvoted_by_the_true_stream():
    """A second publisher's clock 1000 s ahead: two of its samples once locked out the rest."""
    odometry = driven(100 * MS)
    for stray in (1000 * 10**9, 1000 * 10**9 + 10 * MS):
        refused(odometry, stray, 0.0, 0.0, 'after the newest one')
    for stamp in range(110 * MS, 200 * MS, 10 * MS):
        assert odometry.update(stamp, wheel_angle(stamp), wheel_angle(stamp))
    assert odometry.axle_pose == pytest.approx((SPEED * 0.19, 0.0, 0.0), abs=1e-12)
    assert odometry.axle_twist == pytest.approx((SPEED, 0.0, 0.0))
    assert odometry.restarts == 0


@pytest.mark.parametrize('back_ns', [10**9, 100 * MS], ids=['restarted at 0', 'bag looped'])
def test_a_stream_whose_stamps_jump_back_is_taken_after_confirm_samples(back_ns):
    """A simulation restarted (stamps and wheels from 0), or a bag played again from 0.9 s."""
    odometry = driven(10**9)
    start_ns = 10**9 - back_ns
    stamps = [start_ns + k * 10 * MS for k in range(CONFIRM + 2)]
    wheels = [wheel_angle(stamp, start_ns) for stamp in stamps]  # the driver's count from 0 again
    refused(odometry, stamps[0], wheels[0], wheels[0],
            r'older than the newest one.*restart of the stream if 2 more follow it, or after '
            '~/reset')
    refused(odometry, stamps[1], wheels[1], wheels[1], 'if 1 more follows it, or after ~/reset')
    assert odometry.update(stamps[2], wheels[2], wheels[2])  # the third: a restart
    assert odometry.restarts == 1 and f'at stamp {stamps[0]} ns' in odometry.restart_note
    # The pose is kept and the chain's own intervals are integrated: only the interval
    # across the jump back is lost.
    assert odometry.axle_pose == pytest.approx((SPEED * (1.0 + 0.02), 0.0, 0.0), abs=1e-12)
    assert odometry.axle_twist == pytest.approx((SPEED, 0.0, 0.0))
    for stamp, wheel in zip(stamps[3:], wheels[3:]):
        assert odometry.update(stamp, wheel, wheel)
    assert odometry.stamp_ns == stamps[-1] and odometry.restarts == 1


def test_an_encoder_that_restarts_its_count_is_not_motion():
    """After 5 m, the driver counts from 0 again with the stamps going on."""
    odometry = driven(5 * 10**9)
    assert odometry.axle_pose[0] == pytest.approx(5.0)
    start_ns = 5 * 10**9 + 10 * MS
    for k in range(CONFIRM - 1):
        stamp = start_ns + k * 10 * MS
        refused(odometry, stamp, wheel_angle(stamp, start_ns), wheel_angle(stamp, start_ns),
                'beyond max_speed 10 m/s')
    stamp = start_ns + (CONFIRM - 1) * 10 * MS
    assert odometry.update(stamp, wheel_angle(stamp, start_ns), wheel_angle(stamp, start_ns))
    # x never went back: the chain's 2 intervals are on top of the 5 m, the one across the
    # reset is lost.
    assert odometry.axle_pose[0] == pytest.approx(5.0 + 0.02)
    assert odometry.axle_twist == pytest.approx((SPEED, 0.0, 0.0))


def test_one_sample_of_both_wheels_at_zero_costs_only_itself():
    """0.1 m at 200 Hz, then one glitch: once x went back 0.1 m at -20 m/s and on again."""
    odometry = driven(100 * MS, period_ns=5 * MS)
    refused(odometry, 105 * MS, 0.0, 0.0, r'\(-20 m/s, 0 rad/s\): beyond max_speed')
    for stamp in (110 * MS, 115 * MS):
        assert odometry.update(stamp, wheel_angle(stamp), wheel_angle(stamp))
        assert odometry.axle_twist == pytest.approx((SPEED, 0.0, 0.0))
    assert odometry.axle_pose[0] == pytest.approx(SPEED * 0.115)
    assert odometry.restarts == 0


def test_one_wheel_glitching_alone_is_refused_by_the_turn_rate():
    # The right wheel two revolutions on in 10 ms: 31 m/s, within this max_speed, and
    # 63 rad/s.
    odometry = driven(10 * MS, max_speed=100.0)
    refused(odometry, 20 * MS, wheel_angle(20 * MS) + 4.0 * math.pi, wheel_angle(20 * MS),
            r'62.8 rad/s\): beyond max_speed 100 m/s or max_turn_rate 30 rad/s')
    assert odometry.update(30 * MS, wheel_angle(30 * MS), wheel_angle(30 * MS))


def test_the_limits_are_judged_over_each_interval():
    """Within the limits is taken, beyond them refused, whatever the interval's length."""
    for period_ns in (MS, 10 * MS, 500 * MS):
        dt = period_ns * 1e-9
        odometry = WheelOdometry(RHO, R, max_speed=2.0, max_turn_rate=4.0)
        odometry.update(0, 0.0, 0.0)
        fast = 1.9 * dt / RHO  # each wheel's turn at 1.9 m/s
        assert odometry.update(period_ns, fast, fast)
        refused(odometry, 2 * period_ns, 2 * fast + 0.2 * dt / RHO, 2 * fast + 0.2 * dt / RHO,
                'beyond max_speed 2 m/s')
        # A turn on the spot at 3.9 rad/s is taken, at 4.1 rad/s refused.
        spin = 3.9 * R * dt / RHO
        assert odometry.update(2 * period_ns, fast + spin, fast - spin)
        assert odometry.axle_twist[2] == pytest.approx(3.9)
        spin_too_fast = 4.1 * R * dt / RHO
        refused(odometry, 3 * period_ns, fast + spin + spin_too_fast,
                fast - spin - spin_too_fast, r'4.1 rad/s\).*max_turn_rate 4 rad/s')


def test_wheel_rates_beyond_the_limits_give_way_to_the_positions():
    odometry = WheelOdometry(RHO, R, max_speed=2.0)
    odometry.update(0, 0.0, 0.0, 10.0, 10.0)
    assert odometry.twist == pytest.approx((RHO * 10.0, 0.0, 0.0))
    odometry.update(10 * MS, 0.2, 0.2, 1e4, 1e4)  # a glitch of the velocity fields alone
    assert odometry.twist == pytest.approx((RHO * 0.2 / 0.01, 0.0, 0.0))


def test_a_stray_less_than_a_second_ahead_costs_confirm_samples():
    """Taken (it follows), it once made every true sample for 0.5 s older than the newest."""
    odometry = driven(1000 * MS)
    assert odometry.update(1500 * MS, wheel_angle(1000 * MS), wheel_angle(1000 * MS))
    refusals = 0
    for stamp in range(1010 * MS, 1500 * MS, 10 * MS):
        try:
            odometry.update(stamp, wheel_angle(stamp), wheel_angle(stamp))
        except ValueError:
            refusals += 1
    assert refusals == CONFIRM - 1 and odometry.restarts == 1
    assert odometry.stamp_ns == 1490 * MS
    # Lost: the interval into the stray (it says the cart stood) and the one out of it.
    assert odometry.axle_pose[0] == pytest.approx(SPEED * (1.49 - 0.01))


def test_candidates_that_do_not_follow_each_other_never_take_over():
    odometry = driven(100 * MS)
    for k in range(10):  # strays each far from the one before
        refused(odometry, (1000 + 10 * k) * 10**9, 0.0, 0.0)
    # The very same candidate again (a lockstep plant sends a step again) is no new one.
    for _ in range(CONFIRM):
        refused(odometry, 50 * MS, 0.0, 0.0, 'if 2 more follow it')
    assert odometry.restarts == 0
    assert odometry.update(110 * MS, wheel_angle(110 * MS), wheel_angle(110 * MS))


def test_a_true_stream_breaks_a_chain_of_strays():
    odometry = driven(100 * MS)
    for k in range(5):  # two strays, one true sample, two strays, ...
        base = 110 * MS + 10 * MS * k
        for stray in range(CONFIRM - 1):
            refused(odometry, 10**12 + (k * CONFIRM + stray) * 10 * MS, 0.0, 0.0)
        assert odometry.update(base, wheel_angle(base), wheel_angle(base))
    assert odometry.restarts == 0 and odometry.stamp_ns == 150 * MS


def test_after_a_reset_the_next_sample_is_taken_and_the_checks_apply_again():
    odometry = driven(1000 * MS)
    odometry.reset()
    assert odometry.update(1010 * MS, wheel_angle(1010 * MS), wheel_angle(1010 * MS))  # in order
    assert odometry.axle_pose[0] == pytest.approx(SPEED * 0.01)
    stale = 710 * MS  # 0.3 s before the newest
    refused(odometry, stale, wheel_angle(stale), wheel_angle(stale), 'older')
    # A reset, then time back (a simulation started over): the intervals start there, and
    # a stale sample after it is refused again.
    odometry.reset()
    assert not odometry.update(500 * MS, 0.0, 0.0)
    assert odometry.axle_pose == (0.0, 0.0, 0.0)
    refused(odometry, 200 * MS, 0.0, 0.0, 'older')
    refused(odometry, 500 * MS + int(1.5 * MAX_INTERVAL * 1e9), 0.0, 0.0, 'after the newest')
    assert odometry.update(510 * MS, wheel_angle(10 * MS), wheel_angle(10 * MS))
    assert odometry.axle_pose[0] == pytest.approx(SPEED * 0.01)


# The node.

@pytest.fixture
def odometry_node(ros_context, executor, topic_probe, spin_until):
    """Return test_odometry's factory of odometry nodes on the plugin's fixtures."""
    return node_factory(ros_context, executor, topic_probe, spin_until)


class Log:
    """The node's log lines by level, instead of rcutils' output."""

    def __init__(self, node):
        self.lines = {'info': [], 'warning': []}
        node.get_logger = lambda: self
        node.diagnostics.drops._warn = self.warning

    def info(self, line):
        self.lines['info'].append(line)

    def warning(self, line):
        self.lines['warning'].append(line)


def straight(stamp_ns, start_ns=0):
    return joint_state(stamp_ns, dict.fromkeys(WHEELS, wheel_angle(stamp_ns, start_ns)))


def test_a_restarted_stream_is_refused_saying_what_comes_next_then_taken_said_once(
        odometry_node):
    node, odom, send = odometry_node()
    log = Log(node)
    for stamp in range(0, 1000 * MS + 1, 10 * MS):
        send(straight(stamp))
    answered = len(odom)
    for stamp in range(0, 100 * MS, 10 * MS):  # the plant started over
        send(straight(stamp))
    assert node.diagnostics.drops.counts == {'joint_states': CONFIRM - 1}
    assert len(odom) == answered + 10 - (CONFIRM - 1)
    (warning,) = log.lines['warning']
    assert 'older than the newest one' in warning and 'if 2 more follow it' in warning
    assert 'or after ~/reset' in warning
    (info,) = log.lines['info']
    assert 'restarted at stamp 0 ns' in info and 'the pose kept' in info
    stamp, pose, twist = planar_from_odometry(odom.last)
    assert stamp == 90 * MS
    # The pose kept; lost is only the interval across the jump back.
    assert pose == pytest.approx((SPEED * (1.0 + 0.09), 0.0, 0.0), abs=1e-9)
    assert twist == pytest.approx((SPEED, 0.0, 0.0))
    assert node.odometry.restarts == 1


def test_two_strays_and_a_glitch_cost_the_node_nothing_but_themselves(odometry_node):
    node, odom, send = odometry_node()
    for stamp in range(0, 100 * MS + 1, 10 * MS):
        send(straight(stamp))
    send(straight(1000 * 10**9))  # a second publisher, another clock
    send(straight(1000 * 10**9 + 10 * MS))
    send(joint_state(105 * MS, dict.fromkeys(WHEELS, 0.0)))  # both wheels read 0
    for stamp in range(110 * MS, 200 * MS, 10 * MS):
        send(straight(stamp))
    assert node.diagnostics.drops.counts == {'joint_states': 3}
    stamps = [planar_from_odometry(msg)[0] for msg in odom.messages]
    assert stamps == list(range(0, 200 * MS, 10 * MS))
    assert planar_from_odometry(odom.last)[1] == pytest.approx((SPEED * 0.19, 0.0, 0.0))


def test_after_reset_a_stale_joint_state_is_refused_and_odom_goes_on_in_order(
        odometry_node, topic_probe, spin_until):
    node, odom, send = odometry_node()
    for stamp in range(0, 1000 * MS + 1, 10 * MS):
        send(straight(stamp))
    client = topic_probe.node.create_client(Trigger, 'odometry/reset')
    spin_until(client.service_is_ready, what='~/reset')
    answer = client.call_async(Trigger.Request())
    spin_until(answer.done, what='the answer of ~/reset')
    send(straight(1010 * MS))
    send(straight(710 * MS))  # 0.3 s stale
    send(straight(1020 * MS))
    assert node.diagnostics.drops.counts == {'joint_states': 1}
    stamps = [planar_from_odometry(msg)[0] for msg in odom.messages]
    assert stamps[-2:] == [1010 * MS, 1020 * MS] and stamps == sorted(stamps)
    assert planar_from_odometry(odom.last)[1] == pytest.approx((SPEED * 0.02, 0.0, 0.0))


def test_the_limits_are_parameters_changed_at_run_time(odometry_node):
    node, odom, send = odometry_node(max_speed=2.0, max_turn_rate=4.0)
    assert (node.odometry.max_speed, node.odometry.max_turn_rate) == (2.0, 4.0)
    send(straight(0))
    fast = joint_state(10 * MS, dict.fromkeys(WHEELS, 3.0 * 0.01 / RHO))  # 3 m/s
    send(fast)
    assert node.diagnostics.drops.counts == {'joint_states': 1}
    (accepted,) = node.set_parameters([Parameter('max_speed', value=5.0)])
    assert accepted.successful and node.odometry.max_speed == 5.0
    send(fast)
    assert planar_from_odometry(odom.last)[2] == pytest.approx((3.0, 0.0, 0.0))
    (refused_change,) = node.set_parameters([Parameter('max_turn_rate', value=0.0)])
    assert not refused_change.successful and 'max_turn_rate' in refused_change.reason
    assert node.odometry.max_turn_rate == 4.0
    assert len(odom) == 2 and odom.last.header.stamp.nanosec == 10 * MS
