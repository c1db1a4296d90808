"""
The simulated cart: integrates the platform dynamics and publishes odometry.

In ``lockstep`` mode the plant owns time: it publishes /clock, odom and joint_states for
step k, waits for the wheel torques of step k, integrates N control periods with them held
(N = round(1 / (publish_rate * control_period)), 1 by default), and goes on with step k + 1.
Runs are deterministic and as fast as the loop allows. In ``realtime`` mode it integrates on
a wall-clock timer with the newest torque held.

The cart is ideal unless told otherwise; as a real cart under ros2_control it can have
lagging motors and Coulomb friction (core/model.py), encoders that count ticks, noisy wheel
rates and late sensors (core/sensors.py). Odom is the truth at its stamp (``odom_point``).
"""

from dataclasses import dataclass
import math
import sys
import time
from typing import Any, Dict, List, Optional, Tuple

from nav_msgs.msg import Odometry
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from tiny_decoupling.bags.cdr import (
    ClockWriter, JointStateWriter, OdometryWriter, read_float64_array, read_stamp)
from tiny_decoupling.core.closed_loop import state_fault
from tiny_decoupling.core.control import saturate
from tiny_decoupling.core.frames import POINTS
from tiny_decoupling.core.guards import implausible, InputGuard
from tiny_decoupling.core.model import CartIntegrator, CartParameters
from tiny_decoupling.core.sensors import (
    CartSensors, delay_in_periods, DelayLine, LockstepDelay, SimulatedCart)
from tiny_decoupling.nodes.messages import PlanarReader, wheel_torques
from tiny_decoupling.nodes.runtime import (
    CART_PARAMETERS, cart_parameters, check_topic_name, ConfiguredNode, Diagnostics,
    LOOP_PARAMETERS, Parameter, StartGate)
from tiny_decoupling.nodes.session import run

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
    Parameter('linear_friction', 0.0, 'Viscous friction b_v on the forward speed (N s/m)',
              0.0, 1e6),
    Parameter('angular_friction', 0.0, 'Viscous friction b_w on the yaw rate (N m s)', 0.0, 1e6),
    Parameter('max_torque', 0.0, 'Torque limit of each wheel (N m); 0: none', 0.0, 1e9),
    Parameter('max_position_error', 5.0,
              'Stop as diverged when point c is farther than this from the reference (m); '
              '0: no bound', 0.0, 1e9),
    Parameter('publish_rate', 1000.0, 'Rate of odom and joint_states (Hz); lockstep: a step '
              '(publish, wait for the torque, integrate with it held) is N = round(1 / (publish_'
              'rate * control_period)) >= 1 control periods', 1e-3, 1e6, read_only=True),
    Parameter('encoder_resolution', 0, 'Encoder ticks per wheel revolution: joint_states '
              'positions floored to a whole tick; 0: exact', 0, 1_000_000_000),
    Parameter('joint_velocity_noise', 0.0, 'Standard deviation of the Gaussian noise on '
              'joint_states velocities (rad/s)', 0.0, 1e6),
    Parameter('sensor_delay', 0.0, 'Publish odom and joint_states this late (s), stamped at '
              'their measurement; lockstep: whole control periods, and /clock ticks at each '
              'measurement too', 0.0, 60.0, read_only=True),
    Parameter('actuator_time_constant', 0.0, 'Lag T of the applied wheel torque behind the '
              'command (s), joint_states effort; 0: none', 0.0, 1e3),
    Parameter('coulomb_friction', 0.0, 'Coulomb friction torque at each wheel, against its '
              'rotation (N m); 0: none', 0.0, 1e6),
    Parameter('seed', 0, 'Seed of the joint velocity noise', 0, 2**31 - 1, read_only=True),
    Parameter('odom_point', 'c', "What odom describes: c, the paper's point c; axle, REP-105 "
              'base_link at the axle centre', choices=POINTS, read_only=True),
    Parameter('torque_timeout', 0.1, 'Realtime: apply zero torque when no torque came for '
              'this long (s)', 1e-4, 60.0),
    Parameter('publish_clock', True, 'Own sim time and publish /clock (lockstep); false: '
              "follow another plant's /clock, for several carts in one lockstep run",
              read_only=True),
    Parameter('follower_topics', [], "Odometry topics of plants that follow this one's "
              '/clock; each step waits for all of them', read_only=True),
    Parameter('odom_subscribers', 1, 'Subscribers of odom to wait for before the first step',
              0, 1000, read_only=True),
    Parameter('joint_state_subscribers', 0, 'Subscribers of joint_states to wait for before '
              'the first step (an odometry node the controller reads)', 0, 1000,
              read_only=True),
    Parameter('frame_id', 'odom', 'Frame of the published pose', read_only=True),
    Parameter('child_frame_id', 'base_link', 'Frame of the published twist', read_only=True),
    Parameter('joints', ['right_wheel_joint', 'left_wheel_joint'],
              'Names of the [right, left] wheel joints in joint_states', read_only=True),
] + LOOP_PARAMETERS


@dataclass(frozen=True)
class PlantConfiguration:
    """Everything the plant runs with, validated."""

    cart: CartParameters
    initial_state: Tuple[float, ...]
    control_period: float
    substeps: int
    mode: str
    steps: int  # 0: unbounded
    friction: Tuple[float, float]
    max_torque: float
    max_position_error: float
    publish_every: int  # N: control periods per published step
    sensor_delay: float
    delay_periods: int  # lockstep: sensor_delay in control periods
    encoder_resolution: int
    joint_velocity_noise: float
    actuator_time_constant: float
    coulomb_friction: float

    @staticmethod
    def build(values: Dict[str, Any]) -> 'PlantConfiguration':
        """Build and validate from parameter values (ValueError names a bad one)."""
        cart = cart_parameters(values)
        pose, velocity = list(values['initial_pose']), list(values['initial_velocity'])
        if len(pose) != 3 or not all(map(math.isfinite, pose)):
            raise ValueError('initial_pose must be 3 finite numbers [x, y, theta]')
        if len(velocity) != 2 or not all(map(math.isfinite, velocity)):
            raise ValueError('initial_velocity must be 2 finite numbers [v, w]')
        if len(values['joints']) != 2:
            raise ValueError('joints must name 2 joints [right, left]')
        for topic in values['follower_topics']:
            check_topic_name('follower_topics', topic)
        if values['follower_topics'] and not values['publish_clock']:
            raise ValueError('follower_topics needs publish_clock: only the clock owner waits')
        period = values['control_period']
        every = max(1, int(round(1.0 / (values['publish_rate'] * period))))
        delay, delay_periods = values['sensor_delay'], 0
        if delay > 0.0 and values['mode'] == 'lockstep':
            if not values['publish_clock'] or values['follower_topics']:  # paced by odom stamps
                raise ValueError('sensor_delay in lockstep needs publish_clock, no followers')
            delay_periods = delay_in_periods(delay, period)
        return PlantConfiguration(
            cart=cart, initial_state=tuple(pose + velocity), control_period=period,
            substeps=values['substeps'], mode=values['mode'],
            steps=int(round(values['duration'] / period)),
            friction=(values['linear_friction'], values['angular_friction']),
            max_torque=values['max_torque'], max_position_error=values['max_position_error'],
            publish_every=every, sensor_delay=delay, delay_periods=delay_periods,
            encoder_resolution=values['encoder_resolution'],
            joint_velocity_noise=values['joint_velocity_noise'],
            actuator_time_constant=values['actuator_time_constant'],
            coulomb_friction=values['coulomb_friction'])

    def integrator(self) -> CartIntegrator:
        """Return a CartIntegrator of this cart, its friction and its motors."""
        return CartIntegrator(self.cart, self.substeps, self.friction,
                              self.actuator_time_constant, self.coulomb_friction)


class PlantNode(ConfiguredNode):
    """
    The cart, simulated: wheel_torques in; /clock, odom and joint_states out.

    Lockstep, step k: publish /clock (if this plant owns time), odom and joint_states of t_k;
    on the torque of step k integrate N control periods and go on with k + 1. A plant with
    ``publish_clock: false`` publishes step k when /clock reaches t_k instead, and the clock
    owner publishes t_k + 1 only once every plant in ``follower_topics`` has published t_k,
    so several carts run in one deterministic lockstep.
    """

    MAX_CATCH_UP = 100  # realtime: control periods integrated at most in one late tick
    STALL_PERIOD = 1.0  # lockstep: s of wall time after which an unanswered step is sent again

    def __init__(self, **kwargs: Any):
        super().__init__('plant', PARAMETERS, PlantConfiguration.build, **kwargs)
        self._say_the_rate()
        self._set_initial_state()
        self.on_configuration(self.configuration)
        self._create_topics()
        self._gate = self._create_start_gate()

    def _say_the_rate(self) -> None:
        """Warn when publish_rate is not a whole number of control periods: it is rounded."""
        config, asked = self.configuration, self.get_parameter('publish_rate').value
        rate = 1.0 / (config.publish_every * config.control_period)
        if abs(rate - asked) > 0.01 * asked:
            self.get_logger().warning(
                f'publish_rate {asked:g} Hz is not a whole number of control periods '
                f'({config.control_period:g} s): publishing at {rate:g} Hz')

    def _set_initial_state(self) -> None:
        """Put the cart at its start, at step 0, with no torque yet and no reference."""
        config, get = self.configuration, self.get_parameter
        self.cart = SimulatedCart(config.initial_state, config.integrator(), CartSensors(
            config.cart, get('odom_point').value, seed=get('seed').value))
        self.step_index = 0
        self._realtime = config.mode == 'realtime'  # read-only
        self._period_ns = int(round(config.control_period * 1e9))
        self._step_ns = self._period_ns * config.publish_every  # sim time of a lockstep step
        self._torque = (0.0, 0.0)  # the command, held
        self._published = None  # odom and joint_states of the step published last (lockstep)
        # Measurements held back by sensor_delay: on steps (lockstep) or on wall time.
        self._delay = None if config.sensor_delay == 0.0 else (
            LockstepDelay(config.delay_periods, config.publish_every)
            if config.mode == 'lockstep'
            else DelayLine(round(config.sensor_delay * 1e9)))
        # A lockstep step is one control period, with nothing held back: the paper's loop.
        self._one_period = config.publish_every == 1 and self._delay is None
        self._awaiting_torque = False
        self._torque_received_at = None  # realtime: monotonic time of the last torque
        self._torque_refused = ''  # why the newest torque message was refused, if it was
        self._clock_step = -1          # follower: the newest step /clock has reached
        self._reference_position = None
        self._reference_subscription = None
        self._read_reference = PlanarReader().read
        # A reference that jumps by more than the divergence bound is not the cart diverging.
        # Any order: with a sensor delay the reference answers ticks on two grids, and an
        # older reference is as good a bound as the newest one.
        self._reference_guard = InputGuard(
            'reference', ordered=False, max_jump=config.max_position_error,
            max_lead=max(0.05, 2.0 * config.control_period * config.publish_every))
        self.done = Future()
        self.exit_code = 0
        self.stop_reason = None  # why the plant stopped a run early
        self.wall_time = None    # s from the first step to the last, once the run is over

    def _create_topics(self) -> None:
        """Create the publishers, the torque and follower subscriptions, and diagnostics."""
        get = self.get_parameter
        self._owns_clock = get('publish_clock').value
        self._followers = {topic: -1 for topic in self.parameter_value('follower_topics')}
        self._read_follower = {topic: PlanarReader().read for topic in self._followers}
        self._odometry = OdometryWriter(get('frame_id').value, get('child_frame_id').value)
        self._joint_state = JointStateWriter('', list(self.parameter_value('joints')))
        self._clock_message = ClockWriter()
        self._odometry_publisher = self.create_control_publisher(Odometry, 'odom')
        self._joint_publisher = self.create_control_publisher(JointState, 'joint_states')
        # Lockstep, owning time only.
        self._clock_publisher = (
            self.create_control_publisher(Clock, '/clock')
            if self._owns_clock and self.configuration.mode == 'lockstep' else None)
        self._torque_subscription = self.create_control_subscription(
            Float64MultiArray, 'wheel_torques', self._on_torque)
        self.diagnostics = Diagnostics(self)
        # The reference is judged at the plant's time: sim time in lockstep, the clock's else.
        now_ns, guard = self.now_ns, self._reference_guard
        self._take_reference = self.diagnostics.taker(
            'reference', self._read_reference,
            (lambda *fields: guard.check(*fields, now_ns())) if self._realtime
            else (lambda stamp, pose, twist: guard.check(
                stamp, pose, twist, self.step_index * self._period_ns)))
        for topic in self._followers:
            self.create_control_subscription(
                Odometry, topic, lambda data, topic=topic: self._on_follower(topic, data))

    def _create_start_gate(self) -> StartGate:
        """Wait for the peers of this plant's mode, then start the run."""
        odom_subscribers = self.get_parameter('odom_subscribers').value
        realtime = self.configuration.mode == 'realtime'
        # An odometry node's (and a recorder's, if one is waited for).
        needs = [(self._joint_publisher, self.get_parameter('joint_state_subscribers').value)]
        if realtime:
            # A simulated cart in real time starts moving once a controller is connected.
            needs += [(self._odometry_publisher, odom_subscribers), (self._torque_subscription, 1)]
        elif self._owns_clock:
            # The reference and every follower listen to /clock.
            needs += [(self._clock_publisher, 1 + len(self._followers)),
                      (self._odometry_publisher, odom_subscribers)]
        else:
            # The clock owner listens to this plant's odom too.
            needs.append((self._odometry_publisher, odom_subscribers + 1))
        return self.start_when_matched(
            needs, self._start_realtime if realtime else self._start_lockstep)

    def _watch_reference(self) -> None:
        """Subscribe to reference for max_position_error, once a torque has come."""
        # The reference node's start gate counts the readers of reference and must count
        # controllers only; a first torque means the reference has started.
        if self._reference_subscription is None and self.configuration.max_position_error > 0:
            self._reference_subscription = self.create_control_subscription(
                Odometry, 'reference', self._on_reference)

    def on_configuration(self, configuration: PlantConfiguration) -> None:
        """Model parameters changed at run time: integrate and measure the new cart from now on."""
        self.warn_once_if_not_physical(configuration.cart)
        self._torque_timeout = self.parameter_value('torque_timeout')
        self.cart.drive_with(configuration.integrator(), self._torque)
        self.cart.sensors.configure(configuration.cart, configuration.encoder_resolution,
                                    configuration.joint_velocity_noise)

    @property
    def state(self) -> Tuple[float, ...]:
        """Return the true (x, y, theta, v, w) of point c now."""
        return self.cart.state

    @property
    def sim_time_ns(self) -> int:
        """Return the time of the current step in nanoseconds."""
        return self.step_index * self._period_ns

    def _on_torque(self, data: bytes) -> None:
        if self._reference_subscription is None:
            self._watch_reference()
        realtime = self._realtime
        try:
            torque = wheel_torques(read_float64_array(data))
        except ValueError as error:
            # Real time: the wheels get zero at once, not the last torque. Lockstep: the step
            # waits for its torque, which a bad message is not.
            self._torque_refused = str(error)
            self.diagnostics.drop('wheel_torques', self._torque_refused + (
                '; applying zero torque' if realtime else '; waiting for a valid one'))
            if realtime:
                self._torque = (0.0, 0.0)
            elif self._awaiting_torque:
                self.diagnostics.report(Diagnostics.WARN,
                                        'wheel torques refused: waiting for a valid one')
            return
        self._torque_refused = ''
        max_torque = self.configuration.max_torque
        if max_torque:
            torque = saturate(torque, max_torque)
        if realtime:
            self._torque = torque
            self._torque_received_at = time.monotonic()
            return
        if not self._awaiting_torque:
            self.get_logger().warning('wheel torque arrived between steps; ignored',
                                      throttle_duration_sec=1.0)
            return
        self._awaiting_torque = False
        self._torque = torque
        self.diagnostics.report(Diagnostics.OK, 'running')
        if not (self._advance() if self._one_period else self._advance_step()):
            return
        if self._owns_clock:
            if self._followers:
                self._publish_step_when_followers_ready()
            else:
                self._publish_step()
        elif self._clock_step >= self.step_index:
            self._publish_step()

    def _on_reference(self, data: bytes) -> None:
        reference = self._take_reference(data)
        if reference is not None:
            self._reference_position = reference[1][:2]

    def _judge_follower(self, stamp: int, pose: Tuple[float, ...],
                        twist: Tuple[float, ...]) -> Optional[str]:
        """Say why a follower's odometry is refused, if it is."""
        # A follower steps on this plant's clock, never ahead of it.
        return implausible(pose, twist) or (
            'stamped ahead of the clock it follows' if stamp > self.sim_time_ns else None)

    def _on_follower(self, topic: str, data: bytes) -> None:
        odometry = self.diagnostics.take(topic, data, self._read_follower[topic],
                                         self._judge_follower)
        if odometry is None:
            return
        self._followers[topic] = odometry[0]
        if not self._awaiting_torque and not self.done.done() and self._gate.is_open:
            self._publish_step_when_followers_ready()

    def _on_clock(self, data: bytes) -> None:
        """Follower: step up to where /clock has got to (ticks may come bunched or skipped)."""
        stamp = self.diagnostics.take('/clock', data, read_stamp)
        if stamp is None or self.done.done():
            return
        self._clock_step = max(self._clock_step, stamp // self._period_ns)
        if not self._awaiting_torque and self._clock_step >= self.step_index:
            self._publish_step()

    def _advance_step(self) -> bool:
        """Integrate the N control periods of a lockstep step; return False if the run is over."""
        delay, periods = self._delay, self.configuration.publish_every
        if periods == 1 and delay is None:  # the paper's loop: as fast as it can be
            return self._advance()
        for _ in range(periods):
            if not self._advance():
                return False
            if delay is not None and delay.measures_at(self.step_index):
                self._take_measurement()
        return True

    def _take_measurement(self) -> None:
        """Lockstep, delayed: measure the cart now, for a later step to publish."""
        now = self.sim_time_ns
        self._delay.push(self._measure(now))
        if now % self._step_ns:  # a tick, for the reference the controller pairs it with
            self._clock_publisher.publish(self._clock_message.pack(now))

    def _advance(self) -> bool:
        """Integrate one control period with the held torque; return False if the run is over."""
        config = self.configuration
        period = config.control_period
        state = self.cart.advance(self._torque, period)
        self.step_index += 1
        steps = config.steps
        reason = state_fault(state, self._reference_position, config.max_position_error,
                             config.cart.com_offset)
        if reason:
            self.stop_reason = f'diverged at t={self.sim_time_ns * 1e-9:.3f} s: {reason}; stopped'
            self.get_logger().error(self.stop_reason)
            self.diagnostics.report(Diagnostics.ERROR, self.stop_reason)
            self.exit_code = 3
            self.done.set_result('diverged')
            return False
        if not steps or self.step_index < steps:
            return True
        x, y, theta, v, w = state
        wall = self.wall_time = time.monotonic() - self._started_at
        self.get_logger().info(
            f'ran {steps} steps in {wall:.3f} s wall time ({steps * period / wall:.2f}x '
            f'real time, {wall / steps * 1e6:.0f} us a step); final state x={x:.4f} '
            f'y={y:.4f} theta={theta:.4f} v={v:.4f} w={w:.4f}')
        self.diagnostics.report(Diagnostics.OK, f'finished: ran {steps} steps')
        self.done.set_result('finished')
        return False

    def _start_lockstep(self) -> None:
        """Publish step 0, or follow /clock (a plant that does not own time)."""
        self._started_at = time.monotonic()
        self._watch_for_stalls()
        if self._owns_clock:
            self.diagnostics.report(Diagnostics.OK, 'running')
            if self._delay is not None and self._delay.measures_at(0):
                self._delay.push(self._measure(0))
            self._publish_step()
        else:
            self.diagnostics.report(Diagnostics.OK, 'running, following /clock')
            self.create_control_subscription(Clock, '/clock', self._on_clock)

    def _watch_for_stalls(self) -> None:
        """
        Lockstep: send a step again that has waited a whole STALL_PERIOD for its torque.

        The start gate counts subscriptions, not who holds them: a stranger subscribed first
        (``ros2 topic echo /clock``, a bridge) opens it before the reference or the controller
        is matched, and they miss the first step. Sent again, it reaches them; a step that was
        not lost costs only duplicates (the controller answers each stamp once).
        """
        self._unanswered = None  # the step pending at the last tick of the watch
        self.create_wall_timer(self.STALL_PERIOD, self._publish_stalled_step)

    def _publish_stalled_step(self) -> None:
        if self.done.done() or not self._awaiting_torque:
            self._unanswered = None
            return
        if self._unanswered == self.step_index:
            self.get_logger().warning(
                f'no torque for step {self.step_index} within {self.STALL_PERIOD:g} s: '
                'publishing it again', throttle_duration_sec=10.0)
            self._publish_state(self._published, self.sim_time_ns)
        self._unanswered = self.step_index

    def _publish_step_when_followers_ready(self) -> None:
        followers = self._followers
        if followers:
            previous = self.sim_time_ns - self._step_ns
            if not all(stamp >= previous for stamp in followers.values()):
                return
        self._publish_step()

    def _publish_step(self) -> None:
        """Publish the current step (lockstep) and wait for its torque."""
        if self._delay is None:
            now = self.step_index * self._period_ns
            # _measure(now), written out.
            cart = self.cart
            motors = cart.integrator
            pose, twist, positions, rates = cart.sensors.measure(cart.state, cart.wheel_angles)
            measured = (self._odometry.pack(now, pose, twist), self._joint_state.pack(
                now, positions, rates,
                motors.applied if motors.actuator_time_constant > 0.0 else self._torque))
            self._awaiting_torque = True
            self._published = measured
            self._publish_state(measured, now)
            return
        measured = self._delay.publish()
        while measured is None:
            # The delay builds up (LockstepDelay): /clock only, and on with the torque.
            self._clock_publisher.publish(self._clock_message.pack(self.sim_time_ns))
            if not self._advance_step():
                return
            measured = self._delay.publish()
        self._awaiting_torque = True
        self._published = measured
        self._publish_state(measured, self.sim_time_ns)

    def _measure(self, stamp: int) -> Tuple[bytes, bytes]:
        """Return odom and joint_states of the cart as it is, stamped ``stamp`` (ns)."""
        cart, motors = self.cart, self.cart.integrator
        pose, twist, positions, rates = cart.sensors.measure(cart.state, cart.wheel_angles)
        efforts = motors.applied if motors.actuator_time_constant > 0.0 else self._torque
        return (self._odometry.pack(stamp, pose, twist),
                self._joint_state.pack(stamp, positions, rates, efforts))

    def _publish_state(self, measured: Tuple[bytes, bytes], clock_ns: int) -> None:
        """Publish odom, /clock at ``clock_ns`` (lockstep, owning time) and joint_states."""
        odometry, joint_state = measured
        # Odom first: the controller's answer to it is what the loop waits for.
        self._odometry_publisher.publish(odometry)
        if self._clock_publisher is not None:
            self._clock_publisher.publish(self._clock_message.pack(clock_ns))
        self._joint_publisher.publish(joint_state)

    def _publish_measurement(self) -> None:
        """Realtime: measure the cart, and publish what sensor_delay lets out now."""
        now = self.now_ns()
        measured = self._measure(now)
        if self._delay is not None:
            self._delay.push(now, measured)
            measured = self._delay.due(now)
        if measured is not None:
            self._publish_state(measured, now)

    def _start_realtime(self) -> None:
        self._started_at = time.monotonic()
        self._torque_timeout = self.parameter_value('torque_timeout')
        self._timed_out = False
        loop = self.create_loop_timer(self.configuration.control_period, self._realtime_tick)
        self.diagnostics.watch('timer', loop)
        self._last_tick = time.monotonic()
        self._publish_measurement()

    def _realtime_tick(self) -> None:
        """Integrate the wall time since the last tick, in control periods; publish."""
        if self.done.done():
            return
        self._watch_torques()
        # A late tick catches up.
        now = time.monotonic()
        period = self.configuration.control_period
        periods = min(self.MAX_CATCH_UP, max(1, round((now - self._last_tick) / period)))
        self._last_tick += periods * period
        if now - self._last_tick > period:
            self._last_tick = now  # too far behind: let that time go
        published = False
        for _ in range(periods):
            self._advance()
            if self.done.done():
                return
            published |= self.step_index % self.configuration.publish_every == 0
        if published:
            self._publish_measurement()

    def _watch_torques(self) -> None:
        """Real time: apply zero torque once the torques stop coming, and say so."""
        timeout = self._torque_timeout
        waited = (math.inf if self._torque_received_at is None
                  else time.monotonic() - self._torque_received_at)
        if waited > timeout:
            self._torque = (0.0, 0.0)
            if not self._timed_out and self._torque_received_at is not None:
                self.get_logger().warning(
                    f'no wheel torque for {waited:.3f} s (torque_timeout {timeout} s): '
                    'applying zero torque')
            self._timed_out = True
            self.diagnostics.report(Diagnostics.WARN, 'no wheel torques: zero torque applied')
        else:
            if self._timed_out:
                self._timed_out = False
                self.get_logger().info('wheel torques again')
            if self._torque_refused:
                self.diagnostics.report(Diagnostics.WARN,
                                        'wheel torques refused: zero torque applied',
                                        reason=self._torque_refused)
            else:
                self.diagnostics.report(Diagnostics.OK, 'running')


def main(argv: Optional[List[str]] = None) -> int:
    """Run the plant node with ``argv`` (sys.argv[1:] if None); return the exit code."""
    return run(PlantNode, argv)


if __name__ == '__main__':
    sys.exit(main())
