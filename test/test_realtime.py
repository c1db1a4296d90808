"""Real-time mode: the controller's timer, its watchdog, bad input, and the plant's timeout."""

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
import pytest
import rclpy
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from tiny_decoupling.core.trajectory import Circle
from tiny_decoupling.nodes.controller import ControllerNode
from tiny_decoupling.nodes.messages import fill_odometry, make_odometry
from tiny_decoupling.nodes.odometry import OdometryNode
from tiny_decoupling.nodes.plant import PlantNode
from tiny_decoupling.nodes.qos import CONTROL_QOS
from tiny_decoupling.nodes.reference import ReferenceNode

REALTIME = [Parameter('mode', value='realtime'), Parameter('input_timeout', value=0.2)]


class Bench:
    """The node under test on the test's executor, fed and heard by the test's own node."""

    def __init__(self, executor, topic_probe, spin_until, node, heard):
        executor.add_node(node)
        self.node, self._spin_until = node, spin_until
        self.harness = topic_probe.node
        self.received = {topic: topic_probe(topic, msg_type).messages
                         for topic, msg_type in heard.items()}

    def publisher(self, msg_type, topic, qos=CONTROL_QOS):
        return self.harness.create_publisher(msg_type, topic, qos)

    def now(self):
        return self.harness.get_clock().now()

    def spin(self, condition, timeout=20.0):
        self._spin_until(condition, timeout)


@pytest.fixture
def bench(executor, topic_probe, spin_until):
    """Return a factory of benches, each of a node and the topics the test hears of it."""
    return lambda node, heard: Bench(executor, topic_probe, spin_until, node, heard)


@pytest.fixture
def controller_bench(ros_context, bench):
    controller = ControllerNode(context=ros_context, parameter_overrides=REALTIME + [
        Parameter('law', value='io_linearization'), Parameter('inertia', value=15.0)])
    bench = bench(controller, {'wheel_torques': Float64MultiArray,
                               '/diagnostics': DiagnosticArray})
    bench.odom = bench.publisher(Odometry, 'odom')
    bench.reference = bench.publisher(Odometry, 'reference')
    bench.spin(lambda: bench.odom.get_subscription_count() == 1
               and bench.reference.get_subscription_count() == 1)
    return bench


def publish_inputs(bench, stamp=None, cart_pose=(0.1, 1.0, 0.0), reference_offset=(0.0, 0.0)):
    stamp = stamp or bench.now().to_msg()
    sample = Circle().sample(0.0)
    pose = (sample.pose[0] + reference_offset[0], sample.pose[1] + reference_offset[1],
            sample.pose[2])
    bench.reference.publish(fill_odometry(make_odometry('odom', 'reference'), stamp, pose,
                                          sample.twist))
    bench.odom.publish(fill_odometry(make_odometry('odom', 'base_link'), stamp, cart_pose,
                                     (0.0, 0.0, 0.0)))


def torques(bench):
    return [tuple(msg.data) for msg in bench.received['wheel_torques']]


def test_controller_runs_on_its_timer_holds_when_inputs_go_stale_and_resumes(controller_bench):
    bench = controller_bench
    publish_inputs(bench)
    bench.spin(lambda: len(torques(bench)) >= 20)
    tracking = torques(bench)[0]
    assert tracking != (0.0, 0.0) and all(map(math.isfinite, tracking))
    # No more input: after input_timeout one zero torque, then silence.
    bench.spin(lambda: torques(bench)[-1] == (0.0, 0.0))
    count = len(torques(bench))
    bench.spin(lambda: any(status.level == DiagnosticStatus.WARN
                           for array in bench.received['/diagnostics']
                           for status in array.status))
    assert len(torques(bench)) == count
    # Fresh input: tracking again, by itself.
    publish_inputs(bench)
    bench.spin(lambda: len(torques(bench)) > count + 5)
    assert torques(bench)[-1] != (0.0, 0.0)


def controller_statuses(bench):
    return [status for array in bench.received['/diagnostics'] for status in array.status
            if status.name.endswith('controller')]


def test_controller_says_when_the_loop_is_slower_than_its_gains_allow(controller_bench):
    bench = controller_bench

    def status_with_inputs_aged(age, wanted):
        """Publish input pairs ``age`` s old every 5 ms until the controller says ``wanted``."""
        published = [0.0]

        def said():
            if time.monotonic() - published[0] > 0.005:
                published[0] = time.monotonic()
                stamp = bench.now() - rclpy.duration.Duration(seconds=age)
                publish_inputs(bench, stamp.to_msg())
            return any(status.message == wanted for status in controller_statuses(bench))
        bench.spin(said)
        status = [status for status in controller_statuses(bench) if status.message == wanted][-1]
        return status.level, {pair.key: pair.value for pair in status.values}

    # k0 = 1000, k1 = 100 tolerate 14.6 ms of delay.
    level, values = status_with_inputs_aged(0.0, 'tracking')
    assert level == DiagnosticStatus.OK and values['delay_margin_ms'] == '14.6'
    assert float(values['loop_delay_ms']) < 14.6
    level, values = status_with_inputs_aged(0.03, 'tracking, loop slower than the gains allow')
    # Said the moment the smoothed delay passes the margin, shown to 0.1 ms: 14.6 at least.
    assert level == DiagnosticStatus.WARN and float(values['loop_delay_ms']) >= 14.6


@pytest.mark.parametrize('case', [
    'odometry with NaN', 'non-unit quaternion', 'stamp in the past', 'stamp in the future',
    'reference jump'])
def test_bad_input_never_reaches_the_wheels(controller_bench, case):
    bench = controller_bench
    stamp = bench.now()
    publish_inputs(bench, stamp.to_msg())
    bench.spin(lambda: len(torques(bench)) >= 5)
    good = torques(bench)[-1]
    later = (stamp + rclpy.duration.Duration(seconds=0.01)).to_msg()
    if case == 'odometry with NaN':
        bench.odom.publish(fill_odometry(make_odometry('odom', 'base_link'), later,
                                         (math.nan, 1.0, 0.0), (0.0, 0.0, 0.0)))
    elif case == 'non-unit quaternion':
        msg = fill_odometry(make_odometry('odom', 'base_link'), later, (5.0, 5.0, 0.0),
                            (0.0, 0.0, 0.0))
        msg.pose.pose.orientation.w = 3.0
        bench.odom.publish(msg)
    elif case == 'stamp in the past':
        earlier = (stamp - rclpy.duration.Duration(seconds=0.05)).to_msg()
        publish_inputs(bench, earlier, cart_pose=(5.0, 5.0, 0.0))
    elif case == 'stamp in the future':
        future = (stamp + rclpy.duration.Duration(seconds=30.0)).to_msg()
        publish_inputs(bench, future, cart_pose=(5.0, 5.0, 0.0))
    else:
        bench.reference.publish(fill_odometry(make_odometry('odom', 'reference'), later,
                                              (4.0, 0.0, 0.0), (2.5, 1.0, 1.0)))
    count = len(torques(bench))
    bench.spin(lambda: len(torques(bench)) >= count + 20)
    # The bad message changed nothing: the same command until the watchdog stops it.
    after = [torque for torque in torques(bench)[count:] if torque != (0.0, 0.0)]
    assert after and all(torque == good for torque in after)


def test_commands_are_saturated_rate_limited_and_in_joint_order(ros_context, bench):
    controller = ControllerNode(context=ros_context, parameter_overrides=REALTIME + [
        Parameter('max_torque', value=50.0), Parameter('max_torque_rate', value=10000.0),
        Parameter('joints', value=['left_wheel_joint', 'right_wheel_joint'])])
    bench = bench(controller, {'wheel_torques': Float64MultiArray})
    bench.odom = bench.publisher(Odometry, 'odom')
    bench.reference = bench.publisher(Odometry, 'reference')
    bench.spin(lambda: bench.odom.get_subscription_count() == 1
               and bench.reference.get_subscription_count() == 1)
    publish_inputs(bench)
    bench.spin(lambda: len(torques(bench)) >= 10)
    sent = torques(bench)[:10]
    # Unlimited the paper law asks for (512.5, -387.5): [left, right] order, ramped at
    # 10 N m per 1 ms period, then held at the 50 N m limit.
    assert sent[0] == pytest.approx((-10.0, 10.0))
    assert sent[1] == pytest.approx((-20.0, 20.0))
    assert sent[9] == pytest.approx((-50.0, 50.0))


def test_incompatible_qos_is_reported(ros_context, bench, capfd):
    controller = ControllerNode(context=ros_context, parameter_overrides=REALTIME)
    bench = bench(controller, {'wheel_torques': Float64MultiArray})
    bench.publisher(Odometry, 'odom', QoSProfile(
        depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    bench.publisher(Odometry, 'reference')
    bench.spin(lambda: 'incompatible QoS (RELIABILITY)' in capfd.readouterr().err)


def test_plant_applies_zero_torque_when_the_torques_stop(ros_context, bench):
    plant = PlantNode(context=ros_context, parameter_overrides=[
        Parameter('mode', value='realtime'), Parameter('torque_timeout', value=0.2),
        Parameter('publish_rate', value=200.0)])
    bench = bench(plant, {'joint_states': JointState, 'odom': Odometry})
    torque = bench.publisher(Float64MultiArray, 'wheel_torques')
    bench.spin(lambda: torque.get_subscription_count() == 1
               and len(bench.received['joint_states']) > 0)
    torque.publish(Float64MultiArray(data=[1.0, 1.0]))
    bench.spin(lambda: any(list(msg.effort) == [1.0, 1.0]
                           for msg in bench.received['joint_states']))
    bench.spin(lambda: list(bench.received['joint_states'][-1].effort) == [0.0, 0.0])
    efforts = [tuple(msg.effort) for msg in bench.received['joint_states']]
    applied = [index for index, effort in enumerate(efforts) if effort == (1.0, 1.0)]
    # Held for about torque_timeout (0.2 s at 200 Hz: about 40 samples), then zero.
    assert 10 <= len(applied) <= 80
    assert all(effort == (0.0, 0.0) for effort in efforts[applied[-1] + 1:])


def status_values(status):
    return {pair.key: pair.value for pair in status.values}


def test_controller_reports_its_timer_latencies_every_second(controller_bench):
    bench = controller_bench
    publish_inputs(bench)
    bench.spin(lambda: any('timer_periods' in status_values(status)
                           and int(status_values(status)['timer_periods']) > 0
                           for status in controller_statuses(bench)))
    values = [status_values(status) for status in controller_statuses(bench)
              if int(status_values(status).get('timer_periods', 0)) > 0][-1]
    # A second of 1 ms periods: some are missed on a busy machine, never more than all.
    assert 1 <= int(values['timer_periods']) + int(values['timer_missed_periods']) <= 1100
    p50, p99, most = (float(values[f'timer_wake_latency_{key}_us'])
                      for key in ('p50', 'p99', 'max'))
    assert 0.0 <= p50 <= p99 <= most
    assert int(values['timer_missed_periods_total']) >= int(values['timer_missed_periods'])


def test_controller_warns_when_a_period_runs_later_than_the_gains_allow(controller_bench):
    """A 40 ms stall of the executor, past the 14.6 ms of k0 = 1000, k1 = 100: a WARN."""
    bench = controller_bench
    stalled = []

    def stall_once():
        if not stalled:
            stalled.append(time.monotonic())
            time.sleep(0.04)  # the fault: the executor's thread held 40 ms

    published = [0.0]

    def fed(condition):
        """Publish fresh inputs every 5 ms; return ``condition()``."""
        if time.monotonic() - published[0] > 0.005:
            published[0] = time.monotonic()
            publish_inputs(bench)
        return condition()

    def stalled_status():
        """Return the first status that tells of a period 35 ms late or more, or None."""
        return next((status for status in controller_statuses(bench)
                     if float(status_values(status).get('late_period_ms', 0.0)) >= 35.0), None)
    bench.spin(lambda: fed(lambda: any(status.message == 'tracking'
                                       for status in controller_statuses(bench))))
    bench.harness.create_timer(0.05, stall_once)
    bench.spin(lambda: fed(stalled_status))
    status = stalled_status()
    assert status.level == DiagnosticStatus.WARN
    assert status.message == 'tracking, a period ran later than the gains allow'
    # The periods the stall took are counted as missed once its window closes.
    bench.spin(lambda: any(int(status_values(status).get('timer_missed_periods_total', 0)) >= 30
                           for status in controller_statuses(bench)))


def test_the_nodes_clock_read_fast_is_the_nodes_clock(ros_context):
    """now_ns is the system clock, or /clock's time with use_sim_time, as now() is."""
    controller = ControllerNode(context=ros_context, parameter_overrides=REALTIME)
    simulated = ControllerNode(context=ros_context, parameter_overrides=[
        *REALTIME, Parameter('use_sim_time', value=True)])
    try:
        before = controller.get_clock().now().nanoseconds
        fast = controller.now_ns()
        after = controller.get_clock().now().nanoseconds
        assert before <= fast <= after
        # No /clock heard yet: sim time is zero, for now() and for now_ns alike.
        assert simulated.now_ns() == simulated.get_clock().now().nanoseconds == 0
    finally:
        controller.destroy_node()
        simulated.destroy_node()


@pytest.mark.parametrize('node_class', [ControllerNode, PlantNode, ReferenceNode, OdometryNode])
def test_use_sim_time_is_refused_at_run_time(ros_context, node_class):
    """
    A running node's stamps and input timeouts are of the clock it started on.

    Switched under it, every input would be stale by decades, or ahead by as much, and the
    controller's watchdog, which ages inputs on that clock, would not hold the torque at 0.
    """
    node = node_class(context=ros_context, parameter_overrides=REALTIME)
    try:
        result, = node.set_parameters([Parameter('use_sim_time', value=True)])
        assert not result.successful
        assert result.reason.startswith('use_sim_time is set at start only')
        assert node.get_parameter('use_sim_time').value is False
        assert node.now_ns() > 1e18 and node.get_clock().now().nanoseconds > 1e18
        result, = node.set_parameters([Parameter('use_sim_time', value=False)])
        assert result.successful  # what it is already
    finally:
        node.destroy_node()
