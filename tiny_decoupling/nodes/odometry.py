"""
Wheel odometry of a differential-drive cart: joint_states in, odom out.

Dead reckoning from the wheel encoders as ros2_control's diff_drive_controller does it
(:class:`tiny_decoupling.core.odometry.WheelOdometry`): the two wheel joints are found by
name in any sensor_msgs/JointState (in any order, other joints ignored), and each joint
state is answered with one nav_msgs/Odometry at its stamp: the first with the initial pose,
each other at the end of the interval it closes.
It runs alike on sim time (the plant's lockstep steps: each joint state is transformed as it
comes) and on wall time (a real cart's joint_state_broadcaster), with no start gate.

The pose is that of the axle centre (REP-105 ``base_link``, ``odom_point: axle``) or of the
paper's point c (``odom_point: c``); the twist is in the child frame, (v, 0, w) for the axle,
(v, d w, w) for point c. ``~/reset`` (std_srvs/Trigger) puts the reported point back at
``initial_pose``, and takes the next joint state whatever its stamp.

A joint state that does not follow the newest one taken (stamped before it or more than 1 s
after it, or with wheels that moved beyond ``max_speed`` or ``max_turn_rate``) is refused;
three in a row that follow each other are taken as the stream moving on (a driver restarted,
an encoder reset, a bag looped), said once in the log (:mod:`tiny_decoupling.core.odometry`).
"""

from dataclasses import dataclass
import math
import struct
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from tiny_decoupling.bags.cdr import OdometryWriter
from tiny_decoupling.core.frames import POINTS
from tiny_decoupling.core.guards import MAX_PLAUSIBLE_SPEED, MAX_PLAUSIBLE_TURN_RATE
from tiny_decoupling.core.odometry import (
    DEFAULT_MAX_SPEED, DEFAULT_MAX_TURN_RATE, WheelOdometry)
from tiny_decoupling.nodes.messages import deserialized
from tiny_decoupling.nodes.runtime import (
    CART_PARAMETERS, ConfiguredNode, Diagnostics, LOOP_PARAMETERS, Parameter)
from tiny_decoupling.nodes.session import run

WHEELS = ['right_wheel_joint', 'left_wheel_joint']
ZERO_COVARIANCE = [0.0] * 6

PARAMETERS = [spec for spec in CART_PARAMETERS
              if spec.name in ('wheel_radius', 'half_track', 'com_offset')] + [
    Parameter('joints', WHEELS, 'Names of the [right, left] wheel joints in joint_states',
              read_only=True),
    Parameter('odom_point', 'axle', "What odom's pose describes: axle, REP-105 base_link at "
              "the axle centre; c, the paper's point c, com_offset ahead of it",
              choices=POINTS, read_only=True),
    Parameter('initial_pose', [0.0, 0.0, 0.0], 'Pose [x (m), y (m), theta (rad)] of the '
              'reported point where the odometry starts, and where ~/reset puts it back'),
    Parameter('frame_id', 'odom', 'Frame of the published pose', read_only=True),
    Parameter('child_frame_id', 'base_link', 'Frame of the published twist', read_only=True),
    Parameter('position_feedback', True, 'Twist from the wheel positions; false: from the '
              "joints' velocity fields when present (the pose is always the positions')"),
    Parameter('pose_covariance_diagonal', ZERO_COVARIANCE,
              "Diagonal of the pose's covariance (x, y, z, roll, pitch, yaw)"),
    Parameter('twist_covariance_diagonal', ZERO_COVARIANCE,
              "Diagonal of the twist's covariance (v_x, v_y, v_z, w_x, w_y, w_z)"),
    Parameter('velocity_rolling_window_size', 1,
              'Joint states the twist is averaged over (1: the newest interval only; a mean '
              'of N lags by (N - 1)/2 intervals, worth it for coarse encoders read fast)',
              1, 100000, read_only=True),
    Parameter('max_speed', DEFAULT_MAX_SPEED, 'Fastest the axle centre moves (m/s), in '
              '(0, 1000], judged over each interval between joint states: wheels that moved '
              'faster (an encoder reset, a glitch) are refused. The default is above a ground '
              "robot's top speed and twice the paper cart's fastest (5.1 m/s)"),
    Parameter('max_turn_rate', DEFAULT_MAX_TURN_RATE, 'Fastest the cart turns (rad/s), in '
              "(0, 1000], judged like max_speed. The default is twice the paper cart's "
              'fastest (14.5 rad/s)'),
    Parameter('odom_subscribers', 0, 'Subscribers of odom to wait for before taking joint '
              'states (the controller of a lockstep run)', 0, 1000, read_only=True),
] + LOOP_PARAMETERS

# The bytes of an Odometry after its frame ids: pose.pose (7 doubles), pose.covariance (36),
# twist.twist (6), twist.covariance (36); the covariances' offsets in it.
_ODOMETRY_BODY = 8 * (7 + 36 + 6 + 36)
_POSE_COVARIANCE = 8 * 7
_TWIST_COVARIANCE = 8 * (7 + 36 + 6)
_COVARIANCE = 8 * 36


def _finite_list(values: Sequence[float], count: int, name: str, what: str) -> Tuple[float, ...]:
    values = tuple(values)
    if len(values) != count or not all(map(math.isfinite, values)):
        raise ValueError(f'{name} must be {count} finite numbers {what}, got {list(values)}')
    return values


@dataclass(frozen=True)
class OdometryConfiguration:
    """Everything the odometry node runs with, validated."""

    wheel_radius: float
    half_track: float
    com_offset: float
    joints: Tuple[str, str]
    point: str
    initial_pose: Tuple[float, float, float]
    position_feedback: bool
    pose_covariance: Tuple[float, ...]
    twist_covariance: Tuple[float, ...]
    window: int
    max_speed: float
    max_turn_rate: float

    @staticmethod
    def build(values: Dict[str, Any]) -> 'OdometryConfiguration':
        """Build and validate from parameter values (ValueError names a bad one)."""
        joints = tuple(values['joints'])
        if len(joints) != 2 or not all(joints) or joints[0] == joints[1]:
            raise ValueError(f'joints must name 2 different joints [right, left], got '
                             f'{list(joints)}')
        covariances = []
        for name in ('pose_covariance_diagonal', 'twist_covariance_diagonal'):
            diagonal = _finite_list(values[name], 6, name, '>= 0')
            if min(diagonal) < 0.0:
                raise ValueError(f'{name} must be 6 finite numbers >= 0, got {list(diagonal)}')
            covariances.append(diagonal)
        window = values['velocity_rolling_window_size']
        if not 1 <= window <= 100000:
            raise ValueError(f'velocity_rolling_window_size must be in [1, 100000], got '
                             f'{window}')
        for name, limit, unit in (('max_speed', MAX_PLAUSIBLE_SPEED, 'm/s'),
                                  ('max_turn_rate', MAX_PLAUSIBLE_TURN_RATE, 'rad/s')):
            if not 0.0 < values[name] <= limit:
                raise ValueError(f'{name} must be in (0, {limit:g}] {unit}, got '
                                 f'{values[name]!r}')
        return OdometryConfiguration(
            wheel_radius=values['wheel_radius'], half_track=values['half_track'],
            com_offset=values['com_offset'], joints=joints, point=values['odom_point'],
            initial_pose=_finite_list(values['initial_pose'], 3, 'initial_pose',
                                      '[x, y, theta]'),
            position_feedback=values['position_feedback'], pose_covariance=covariances[0],
            twist_covariance=covariances[1], window=window, max_speed=values['max_speed'],
            max_turn_rate=values['max_turn_rate'])


def covariance_bytes(diagonal: Sequence[float]) -> bytes:
    """Return the little-endian CDR of the 6x6 row-major covariance of this diagonal."""
    matrix = [0.0] * 36
    matrix[::7] = diagonal
    return struct.pack('<36d', *matrix)


def with_covariances(data: bytes, pose: bytes, twist: bytes) -> bytes:
    """Return serialized Odometry ``data`` with its two covariances replaced by these bytes."""
    body = len(data) - _ODOMETRY_BODY
    return b''.join((data[:body + _POSE_COVARIANCE], pose,
                     data[body + _POSE_COVARIANCE + _COVARIANCE:body + _TWIST_COVARIANCE],
                     twist))


class OdometryNode(ConfiguredNode):
    """
    Dead reckoning of the cart from its wheel joints: joint_states in, odom out.

    Each joint state is judged, integrated and answered with one odom at its stamp; the first
    sets where the intervals start, and is answered with the initial pose. The very same
    joint state again (a lockstep plant sending a step again) gets the same answer again.
    Refused, counted on /diagnostics and warned about (throttled): a joint state without
    both wheel joints, with fewer positions than names, with a non-finite wheel position,
    or one that does not follow the newest taken (:meth:`WheelOdometry.update`: stamped
    before it or more than 1 s after it, or with wheels that moved beyond the cart's
    limits), unless it completes a chain that shows the stream moved on, which is said in
    the log and counted as ``restarts``.
    """

    REFUSING_FOR = 1.0  # s of wall time the status says 'refusing' after the last refusal

    def __init__(self, **kwargs: Any):
        super().__init__('odometry', PARAMETERS, OdometryConfiguration.build, **kwargs)
        config = self.configuration
        self.odometry = WheelOdometry(config.wheel_radius, config.half_track, config.com_offset,
                                      config.point, config.initial_pose, config.window,
                                      config.max_speed, config.max_turn_rate)
        self.published = 0  # odometry messages sent
        self._names: Optional[List[str]] = None  # the joint names the indices are of
        self._indices = (0, 1)  # of the right and left wheel in those names
        self._refused_at = -math.inf  # monotonic time of the last refusal
        self._answered = (None, b'')  # the newest sample taken, and the odom it was answered
        self._writer = OdometryWriter(self.get_parameter('frame_id').value,
                                      self.get_parameter('child_frame_id').value)
        self.on_configuration(config)
        self._publisher = self.create_control_publisher(Odometry, 'odom')
        self.diagnostics = Diagnostics(self)
        self._reset_service = self.create_service(Trigger, '~/reset', self._on_reset)
        # Listening to joint_states only once odom is heard: in a lockstep run the plant
        # waits for this subscription, so that no step is answered into the void.
        self.start_when_matched(
            [(self._publisher, self.get_parameter('odom_subscribers').value)], self._subscribe)

    def _subscribe(self) -> None:
        self.diagnostics.report(Diagnostics.OK, 'waiting for joint_states')
        self._subscription = self.create_control_subscription(
            JointState, 'joint_states', self._on_joint_state)

    def on_configuration(self, configuration: OdometryConfiguration) -> None:
        """Take changed dimensions, limits, initial pose (for the next reset), covariances."""
        self.odometry.configure(configuration.wheel_radius, configuration.half_track,
                                configuration.com_offset, configuration.max_speed,
                                configuration.max_turn_rate)
        self.odometry.initial_pose = configuration.initial_pose
        diagonals = (configuration.pose_covariance, configuration.twist_covariance)
        # Zero covariances are what the writer packs already.
        self._covariances = (tuple(map(covariance_bytes, diagonals))
                             if any(map(any, diagonals)) else None)

    def _wheel_indices(self, names: Sequence[str]) -> Tuple[int, int]:
        """Return where the right and left wheel are in ``names``, or raise ValueError."""
        missing = [joint for joint in self.configuration.joints if joint not in names]
        if missing:
            raise ValueError(f'joint state has no {" and no ".join(missing)} joint')
        right, left = self.configuration.joints
        return names.index(right), names.index(left)

    def _wheel_sample(self, msg: JointState) -> Tuple[int, float, float, Any, Any]:
        """Return (stamp_ns, right, left angle, right, left rate or None), or raise ValueError."""
        names = msg.name
        if names != self._names:
            self._indices = self._wheel_indices(names)
            self._names = list(names)
        right, left = self._indices
        position = msg.position
        if len(position) < len(names):
            raise ValueError(f'joint state has {len(position)} positions for {len(names)} '
                             'joints')
        stamp = msg.header.stamp
        if stamp.sec < 0 or stamp.nanosec >= 1_000_000_000:
            raise ValueError(f'joint state stamp ({stamp.sec} s, {stamp.nanosec} ns) is not a '
                             'time')
        velocity = msg.velocity
        if self.configuration.position_feedback or len(velocity) < len(names):
            rates = (None, None)
        else:
            rates = (velocity[right], velocity[left])
        return (stamp.sec * 1_000_000_000 + stamp.nanosec, position[right], position[left],
                *rates)

    def _on_joint_state(self, data: bytes) -> None:
        restarts = self.odometry.restarts
        try:
            sample = self._wheel_sample(deserialized(data, JointState))
            if sample == self._answered[0]:
                # The same joint state again: a lockstep plant sends a step again when its
                # torque does not come, for the odom of it may not have reached the
                # controller. It gets the same answer.
                self._publisher.publish(self._answered[1])
                self.published += 1
                return
            self.odometry.update(*sample)
        except ValueError as error:
            self.diagnostics.drop('joint_states', str(error))
            self._refused_at = time.monotonic()
            self.diagnostics.report(Diagnostics.WARN, 'refusing joint states',
                                    restarts=restarts)
            return
        if self.odometry.restarts != restarts:
            self.get_logger().info(self.odometry.restart_note)
        pose, twist = self.odometry.reported()
        data = self._writer.pack(sample[0], pose, twist)
        if self._covariances is not None:
            data = with_covariances(data, *self._covariances)
        self._publisher.publish(data)
        self._answered = (sample, data)
        self.published += 1
        if time.monotonic() - self._refused_at >= self.REFUSING_FOR:
            self.diagnostics.report(Diagnostics.OK, 'running', restarts=self.odometry.restarts)

    def _on_reset(self, request: Trigger.Request,
                  response: Trigger.Response) -> Trigger.Response:
        self.odometry.reset()
        self._answered = (None, b'')
        x, y, theta = self.odometry.initial_pose
        response.success = True
        response.message = (f'odometry of the {self.configuration.point} reset to initial_pose '
                            f'[{x:g}, {y:g}, {theta:g}]')
        self.get_logger().info(response.message)
        return response


def main(argv: Optional[List[str]] = None) -> int:
    """Run the odometry node with ``argv`` (sys.argv[1:] if None); return the exit code."""
    return run(OdometryNode, argv)


if __name__ == '__main__':
    sys.exit(main())
