"""
Faults survived, with real processes: kills, restarts, a silent reference, a stuck teardown.

The loop runs in real time (every node ``mode: realtime``) on the physical cart of
config/physical.yaml with friction, so that a cart left without torque coasts to a stop.
docs/faults.md tabulates what is tried here and what happens; test_signals.py the signals.
"""

import math
from pathlib import Path
import signal
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
import pytest
import rclpy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from tiny_decoupling import EXECUTABLES
from tiny_decoupling.bags.reader import read_messages
from tiny_decoupling.core.control import world_velocity
from tiny_decoupling.nodes.messages import ns_from_time, planar_from_odometry
from tiny_decoupling.nodes.qos import CONTROL_QOS
from tiny_decoupling.tools.recorder import Recorder

REPO = Path(__file__).resolve().parents[1]
PARAMS = str(REPO / 'config' / 'physical.yaml')
TORQUE_TIMEOUT = 0.1
CONTROLLER_PERIOD = 0.005
# Tracking, at these gains: the friction the controller does not model (20 N s/m against
# 2.5 m/s on 10 kg) holds the cart some 6 cm behind the reference; the faults put it metres
# off.
TRACKING = 0.1
NODE_ARGS = {
    'plant': ['-p', 'mode:=realtime', '-p', 'linear_friction:=20.0',
              '-p', 'angular_friction:=20.0', '-p', f'torque_timeout:={TORQUE_TIMEOUT}',
              '-p', 'publish_rate:=100.0', '-p', 'max_position_error:=0.0'],
    'reference': ['-p', 'mode:=realtime', '-p', 'publish_rate:=50.0'],
    # Gains for a loop over processes on a busy machine: k0 = 1000, k1 = 100 go unstable past
    # 14.6 ms of loop delay, which odometry at 100 Hz and a stall or two exceed; these take
    # 65 ms.
    'controller': ['-p', 'mode:=realtime', '-p', 'input_timeout:=0.1',
                   '-p', f'control_period:={CONTROLLER_PERIOD}',
                   '-p', 'k0:=100.0', '-p', 'k1:=20.0'],
}


def start(name, log_dir):
    log = open(log_dir / f'{name}.log', 'a')
    return subprocess.Popen(
        [sys.executable, '-m', EXECUTABLES[f'{name}_node'], '--ros-args',
         '--params-file', PARAMS, *NODE_ARGS[name]], stdout=log, stderr=subprocess.STDOUT)


class Observer:
    """The test's eyes on the loop: the newest odometry and reference, efforts, torques."""

    def __init__(self, context):
        self.node = rclpy.create_node('observer', context=context)
        self.odometry = self.reference = None
        self.torques, self.efforts, self.holding = [], [], []
        self.node.create_subscription(Odometry, 'odom', self._on_odometry, CONTROL_QOS)
        self.node.create_subscription(Odometry, 'reference', self._on_reference, CONTROL_QOS)
        self.node.create_subscription(
            Float64MultiArray, 'wheel_torques',
            lambda msg: self.torques.append((time.monotonic(), tuple(msg.data))), CONTROL_QOS)
        self.node.create_subscription(
            JointState, 'joint_states',
            lambda msg: self.efforts.append((ns_from_time(msg.header.stamp) * 1e-9,
                                             tuple(msg.effort))), CONTROL_QOS)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 10)

    def _on_odometry(self, msg):
        self.odometry = planar_from_odometry(msg)

    def _on_reference(self, msg):
        self.reference = planar_from_odometry(msg)

    def _on_diagnostics(self, msg):
        for status in msg.status:
            if status.name.endswith('controller') and status.level == DiagnosticStatus.WARN:
                self.holding.append(status.message)

    def error(self):
        """
        Return the distance of the cart from the reference at the odometry's stamp.

        The newest reference (50 Hz) is some 10 ms from the newest odometry (100 Hz), which at
        2.7 m/s is centimetres, so it is moved on to the odometry's time at its own velocity.
        """
        if self.odometry is None or self.reference is None:
            return math.inf
        (odometry_ns, pose, _), (reference_ns, target, twist) = self.odometry, self.reference
        dt = (odometry_ns - reference_ns) * 1e-9
        velocity = world_velocity(target, twist)
        return math.dist(pose[:2], (target[0] + velocity[0] * dt, target[1] + velocity[1] * dt))

    def speed(self):
        return math.inf if self.odometry is None else abs(self.odometry[2][0])


# The loop below spins conftest's plain_executor: with one EventsExecutor taking some 2,500
# messages a second here, a subscription now and then never saw a message; at these rates
# the plain one keeps up.


@pytest.fixture
def loop(ros_context, plain_executor, tmp_path):
    observer = Observer(ros_context)
    recorder = Recorder(tmp_path / 'bag', {
        '/odom': 'nav_msgs/msg/Odometry', '/reference': 'nav_msgs/msg/Odometry',
        '/wheel_torques': 'std_msgs/msg/Float64MultiArray',
        '/joint_states': 'sensor_msgs/msg/JointState'}, context=ros_context)
    plain_executor.add_node(observer.node)
    plain_executor.add_node(recorder)
    observer.start = lambda name: start(name, tmp_path)
    processes = {name: observer.start(name) for name in ('reference', 'controller', 'plant')}

    def spin_until(condition, timeout=60.0):
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, 'condition not met in time'
            for name, process in processes.items():
                assert process.poll() is None or process.returncode == -9, (
                    f'{name} died: {(tmp_path / (name + ".log")).read_text()}')
            plain_executor.spin_once(timeout_sec=0.01)

    observer.spin_until, observer.processes = spin_until, processes
    try:
        yield observer
    finally:
        # SIGTERM: a suite run as a background job starts these with SIGINT ignored, and a
        # node keeps an ignored signal ignored.
        for process in processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        for process in processes.values():
            process.wait(timeout=20)
        recorder.destroy_node()
        observer.node.destroy_node()
    # Nothing anybody published, through every fault, was ever NaN.
    for topic, type_name, _, data in read_messages(tmp_path / 'bag'):
        msg = deserialize_message(data, {'/odom': Odometry, '/reference': Odometry,
                                         '/wheel_torques': Float64MultiArray,
                                         '/joint_states': JointState}[topic])
        values = (list(msg.data) if topic == '/wheel_torques' else
                  list(msg.effort) + list(msg.velocity) if topic == '/joint_states' else
                  [msg.pose.pose.position.x, msg.pose.pose.position.y,
                   msg.twist.twist.linear.x])
        assert all(math.isfinite(value) for value in values), topic


def test_faults_are_survived(loop):
    loop.spin_until(lambda: loop.error() < TRACKING)

    # The controller is killed: the plant applies zero torque within torque_timeout and the
    # cart coasts to a stop.
    loop.processes['controller'].kill()
    loop.processes['controller'].wait()
    loop.spin_until(lambda: loop.efforts and loop.efforts[-1][1] == (0.0, 0.0))
    # The plant's effort (the torque it applies) changes with each torque it receives: the
    # last change before the zero is the last torque, stamped by the plant's clock.
    stamps, efforts = zip(*loop.efforts)
    first_zero = len(efforts) - 1
    while efforts[first_zero - 1] == (0.0, 0.0):
        first_zero -= 1
    last_torque = first_zero - 1
    while efforts[last_torque - 1] == efforts[first_zero - 1]:
        last_torque -= 1
    # Counted on the plant's own ticks: torque_timeout, give or take a publish period
    # (10 ms), and any stall of the plant's timer (a loaded 2-core machine has them). The
    # last torque came some time in the tick gap before it was first published, and the
    # zero is published at most a tick gap after torque_timeout has passed. The controller's
    # last command may repeat the one before it (a period with no new odometry gives the
    # same torque): it came up to a controller period after its value first shows.
    latency = stamps[first_zero] - stamps[last_torque]
    arrived_within = stamps[last_torque] - stamps[last_torque - 1]
    stall = max(b - a for a, b in zip(stamps[last_torque:first_zero],
                                      stamps[last_torque + 1:first_zero + 1]))
    publish_period = 1.0 / 100.0
    print(f'zero torque {latency:.3f} s after the last command (tick gaps: '
          f'{arrived_within:.3f} s before it, up to {stall:.3f} s after)')
    assert TORQUE_TIMEOUT - max(publish_period, arrived_within) <= latency
    assert latency <= TORQUE_TIMEOUT + CONTROLLER_PERIOD + max(publish_period, stall)
    loop.spin_until(lambda: loop.speed() < 0.05)

    # The controller is restarted: tracking resumes by itself.
    loop.processes['controller'] = loop.start('controller')
    restarted = time.monotonic()
    # The controller's zero on a hold is one volatile message: the observer sees it only once
    # it is matched with the new controller, which on a loaded machine can take seconds after
    # the controller has started. Its torques coming in say it is.
    loop.spin_until(lambda: loop.error() < TRACKING and loop.torques
                    and loop.torques[-1][0] > restarted)

    # The plant is killed and restarted: the controller holds, then resumes.
    loop.processes['plant'].kill()
    loop.processes['plant'].wait()
    loop.holding.clear()
    loop.spin_until(lambda: any('odom' in message for message in loop.holding)
                    and loop.torques and loop.torques[-1][1] == (0.0, 0.0))
    loop.processes['plant'] = loop.start('plant')
    loop.odometry = None
    loop.spin_until(lambda: loop.error() < TRACKING)

    # The reference falls silent: the controller holds with zero torque.
    loop.processes['reference'].kill()
    loop.processes['reference'].wait()
    loop.holding.clear()
    loop.spin_until(lambda: any('reference' in message for message in loop.holding)
                    and loop.torques and loop.torques[-1][1] == (0.0, 0.0))


STUCK_AT_TEARDOWN = """
import sys
from rclpy.node import Node
from rclpy.task import Future
from tiny_decoupling.nodes import session

session.TEARDOWN_TIMEOUT = 1.0


class StuckAtTeardown(Node):
    def __init__(self):
        super().__init__('stuck')
        self.done = Future()
        self.create_timer(0.05, lambda: self.done.done() or self.done.set_result('done'))

    def destroy_node(self):
        while True:  # as rclpy's C++ once spun, waiting for a node to be out of use
            pass


sys.exit(session.run(StuckAtTeardown))
"""


def test_an_executable_stuck_in_its_teardown_is_ended():
    """The teardown watchdog ends the process with exit code 1 and says where it was stuck."""
    result = subprocess.run([sys.executable, '-c', STUCK_AT_TEARDOWN], capture_output=True,
                            text=True, timeout=30)
    assert result.returncode == 1, result.stderr
    assert 'Timeout (0:00:01)!' in result.stderr
    assert 'in destroy_node' in result.stderr
