"""
The simulated cart: integrates the platform dynamics and publishes odometry.

In ``lockstep`` mode the plant owns time: it publishes /clock, odom and joint_states for
step k, waits for the wheel torques of step k, integrates one control period with them held,
and goes on with step k + 1. Runs are deterministic and as fast as the loop allows. In
``realtime`` mode it integrates on a wall-clock timer with the newest torque held.
"""

from dataclasses import dataclass
import math
import time

from nav_msgs.msg import Odometry
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from .messages import (
    CONTROL_QOS, fill_odometry, make_odometry, time_from_ns, torque_from_message)
from .model import CartIntegrator, CartParameters
from .node_runtime import (
    CART_PARAMETERS, cart_parameters, ConfiguredNode, Parameter, run, StartGate,
    WAIT_FOR_RECORDER)

PARAMETERS = CART_PARAMETERS + [
    Parameter('initial_pose', [0.1, 1.0, 0.0], 'Start pose [x (m), y (m), theta (rad)]',
              read_only=True),
    Parameter('initial_velocity', [0.0, 0.0], 'Start velocity [v (m/s), w (rad/s)]',
              read_only=True),
    Parameter('control_period', 0.001, 'Integration step with the torque held (s)', 1e-6, 1.0,
              read_only=True),
    Parameter('substeps', 1, 'RK4 steps per control period', 1, 1000, read_only=True),
    Parameter('mode', 'lockstep', 'lockstep: step on each torque, publish /clock; '
              'realtime: step on wall time', choices=('lockstep', 'realtime'), read_only=True),
    Parameter('duration', 0.0, 'Stop after this much sim time (s); 0 runs until stopped',
              0.0, 1e9, read_only=True),
    Parameter('frame_id', 'odom', 'Frame of the published pose', read_only=True),
    Parameter('child_frame_id', 'base_link', 'Frame of the published twist', read_only=True),
    Parameter('joints', ['right_wheel_joint', 'left_wheel_joint'],
              'Names of the [right, left] wheel joints in joint_states', read_only=True),
    WAIT_FOR_RECORDER,
]


@dataclass(frozen=True)
class PlantConfiguration:
    """Everything the plant runs with, validated."""

    cart: CartParameters
    initial_state: tuple
    control_period: float
    substeps: int
    mode: str
    steps: int  # 0: unbounded

    @staticmethod
    def build(values):
        """Build and validate from parameter values."""
        cart = cart_parameters(values)
        pose, velocity = list(values['initial_pose']), list(values['initial_velocity'])
        if len(pose) != 3 or not all(map(math.isfinite, pose)):
            raise ValueError('initial_pose must be 3 finite numbers [x, y, theta]')
        if len(velocity) != 2 or not all(map(math.isfinite, velocity)):
            raise ValueError('initial_velocity must be 2 finite numbers [v, w]')
        if len(values['joints']) != 2:
            raise ValueError('joints must name 2 joints [right, left]')
        period = values['control_period']
        return PlantConfiguration(
            cart=cart, initial_state=tuple(pose + velocity), control_period=period,
            substeps=values['substeps'], mode=values['mode'],
            steps=int(round(values['duration'] / period)))


class PlantNode(ConfiguredNode):
    """The cart, simulated: wheel_torques in; /clock, odom and joint_states out."""

    def __init__(self, **kwargs):
        super().__init__('plant', PARAMETERS, PlantConfiguration.build, **kwargs)
        config = self.configuration
        if not config.cart.is_physical:
            self.get_logger().warning(
                f'inertia < mass*com_offset^2 ({config.cart.inertia} < '
                f'{config.cart.mass * config.cart.com_offset ** 2}): the mass matrix is '
                'indefinite, this is not a physical cart')
        self._integrator = CartIntegrator(config.cart, config.substeps)
        self.state = config.initial_state
        self.step_index = 0
        self._wheel_angles = [0.0, 0.0]
        self._torque = (0.0, 0.0)
        self._awaiting_torque = False
        self.done = Future()

        get = self.get_parameter
        self._odometry = make_odometry(get('frame_id').value, get('child_frame_id').value)
        self._joint_state = JointState(name=list(get('joints').value))
        self._clock_message = Clock()
        self._clock_publisher = self.create_publisher(Clock, '/clock', CONTROL_QOS)
        self._odometry_publisher = self.create_publisher(Odometry, 'odom', CONTROL_QOS)
        self._joint_publisher = self.create_publisher(JointState, 'joint_states', CONTROL_QOS)
        self.create_subscription(Float64MultiArray, 'wheel_torques', self._on_torque, CONTROL_QOS)

        recorder = 1 if get('wait_for_recorder').value else 0
        if config.mode == 'lockstep':
            needs = [(self._clock_publisher, 1 + recorder), (self._odometry_publisher, 1 + recorder),
                     (self._joint_publisher, recorder)]
            self._gate = StartGate(self, needs, self._start_lockstep)
        else:
            needs = [(self._odometry_publisher, recorder), (self._joint_publisher, recorder)]
            self._gate = StartGate(self, needs, self._start_realtime)

    def on_configuration(self, configuration):
        """Model parameters changed at run time: integrate with the new cart from now on."""
        self._integrator = CartIntegrator(configuration.cart, configuration.substeps)

    @property
    def sim_time_ns(self):
        """Time of the current step in nanoseconds."""
        return self.step_index * int(round(self.configuration.control_period * 1e9))

    def _on_torque(self, msg):
        try:
            torque = torque_from_message(msg)
        except ValueError as error:
            self.get_logger().warning(f'dropped wheel torque: {error}; applying zero',
                                      throttle_duration_sec=1.0)
            torque = (0.0, 0.0)
        if self.configuration.mode == 'realtime':
            self._torque = torque
            return
        if not self._awaiting_torque:
            self.get_logger().warning('wheel torque arrived between steps; ignored',
                                      throttle_duration_sec=1.0)
            return
        self._awaiting_torque = False
        self._torque = torque
        self._advance()
        if not self.done.done():
            self._publish_step()

    def _advance(self):
        """Integrate one control period with the held torque."""
        period = self.configuration.control_period
        before = self.state
        self.state = self._integrator.step(self.state, self._torque, period)
        rho, half_track = self.configuration.cart.wheel_radius, self.configuration.cart.half_track
        # Wheel angles: trapezoid on the wheel rates (v +/- R w) / rho, exact under a held torque.
        v_mean, w_mean = 0.5 * (before[3] + self.state[3]), 0.5 * (before[4] + self.state[4])
        self._wheel_angles[0] += period * (v_mean + half_track * w_mean) / rho
        self._wheel_angles[1] += period * (v_mean - half_track * w_mean) / rho
        self.step_index += 1
        steps = self.configuration.steps
        if not all(map(math.isfinite, self.state)):
            self.get_logger().error(f'the state is no longer finite at step {self.step_index}')
            self.done.set_result('diverged')
        elif steps and self.step_index >= steps:
            x, y, theta, v, w = self.state
            wall = time.monotonic() - self._started_at
            self.get_logger().info(
                f'ran {steps} steps in {wall:.3f} s wall time ({steps * period / wall:.2f}x '
                f'real time, {wall / steps * 1e6:.0f} us a step); final state x={x:.4f} '
                f'y={y:.4f} theta={theta:.4f} v={v:.4f} w={w:.4f}')
            self.done.set_result('finished')

    def _start_lockstep(self):
        self._started_at = time.monotonic()
        self._publish_step()

    def _publish_step(self):
        """Publish the current step (lockstep) and wait for its torque."""
        stamp = time_from_ns(self.sim_time_ns)
        self._clock_message.clock = stamp
        self._awaiting_torque = True
        self._clock_publisher.publish(self._clock_message)
        self._publish_state(stamp)

    def _publish_state(self, stamp):
        x, y, theta, v, w = self.state
        cart = self.configuration.cart
        self._odometry_publisher.publish(
            fill_odometry(self._odometry, stamp, (x, y, theta), (v, cart.com_offset * w, w)))
        joint = self._joint_state
        joint.header.stamp = stamp
        joint.position = list(self._wheel_angles)
        joint.velocity = [(v + cart.half_track * w) / cart.wheel_radius,
                          (v - cart.half_track * w) / cart.wheel_radius]
        joint.effort = list(self._torque)
        self._joint_publisher.publish(joint)

    def _start_realtime(self):
        self._started_at = time.monotonic()
        self._realtime_timer = self.create_wall_timer(
            self.configuration.control_period, self._realtime_tick)
        self._publish_state(self.get_clock().now().to_msg())

    def _realtime_tick(self):
        self._advance()
        self._publish_state(self.get_clock().now().to_msg())


def main(args=None):
    """Run the plant node."""
    return run(PlantNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
