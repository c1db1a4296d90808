"""
The tracking controller: odometry and reference in, wheel torques out.

``lockstep``: it answers each odometry message with the torque for the reference of the same
stamp, exactly once. ``realtime``: it runs on its own timer at ``control_period`` with the
newest odometry and reference (the reference extrapolated to the odometry's stamp), and a
watchdog: when either input is older than ``input_timeout`` it sends zero torque once and
holds until fresh input comes. Late, out-of-order, far-future and jumping inputs are
refused; commands are saturated and rate limited; the command array is ordered by
``joints``, as ros2_control's effort forward-command controller expects. The controller has
its own model of the cart, which may differ from the plant's. The reference acceleration for
feed-forward is derived from successive reference twists, so any Odometry source can be the
reference (exact for constant twists).

The law is one of the package's (``law: paper``, ``io_linearization``, ``kanayama_pi`` or
``backstepping``), a class of the user's named ``module:Class`` and built as
``Class(cart, k0, k1, feedforward)``, or a law object handed to the node
(``ControllerNode(law=...)``): anything whose ``torque(q, q_dot, reference)`` returns
``(tau_right, tau_left)``. A law class that lists ``controller_parameters`` is also given
those parameters' values, as keywords; a law with an ``advance(dt)`` is told before each
torque the time since its previous one (0 at the first).
"""

from dataclasses import dataclass
import functools
import importlib
import math
import sys
from typing import Any, Callable, Dict, List, Optional, Tuple, Type

from nav_msgs.msg import Odometry
from std_msgs.msg import Float64MultiArray

from tiny_decoupling.bags.cdr import Float64PairWriter
from tiny_decoupling.core.control import (
    delay_margin, friction_torque, INNER_BANDWIDTH_RATIO, INTEGRAL_TORQUE_LIMIT, law_stepper,
    LAWS, MIN_REFERENCE_SPEED, reference_acceleration)
from tiny_decoupling.core.frames import POINTS, to_point_c
from tiny_decoupling.core.guards import extrapolate, InputGuard, Throttle, TorqueShaper
from tiny_decoupling.core.trajectory import new_sample, ReferenceSample
from tiny_decoupling.nodes.messages import PlanarReader
from tiny_decoupling.nodes.runtime import (
    CART_PARAMETERS, cart_parameters, ConfiguredNode, Diagnostics, LOOP_PARAMETERS, Parameter)
from tiny_decoupling.nodes.session import run

WHEELS = ['right_wheel_joint', 'left_wheel_joint']

PARAMETERS = [
    Parameter('law', 'paper', f'Tracking law: {", ".join(LAWS)}, or a class of yours as '
              'module:Class, built as Class(cart, k0, k1, feedforward)'),
    Parameter('k0', 1000.0, 'Position gain k0 of the outer loop (1/s^2)', 0.0, 1e9),
    Parameter('k1', 100.0, 'Velocity gain k1 of the outer loop (1/s)', 0.0, 1e6),
    Parameter('feedforward', False, 'Add the reference acceleration to the outer loop'),
    Parameter('inner_bandwidth_ratio', INNER_BANDWIDTH_RATIO, 'kanayama_pi, backstepping: '
              'bandwidth of the inner (wheel speed) loops over the closed-loop bandwidth of '
              '(k0, k1), the slowest pole of s^2 + k1 s + k0', 1.0, 1000.0),
    Parameter('min_reference_speed', MIN_REFERENCE_SPEED, 'kanayama_pi, backstepping: below '
              'this reference speed (m/s) the kinematic gains are those of this speed',
              1e-3, 100.0),
    Parameter('integral_torque_limit', INTEGRAL_TORQUE_LIMIT, 'kanayama_pi: the most torque '
              "a wheel's integrator supplies (N m); 0: no clamp", 0.0, 1e9),
    Parameter('mode', 'lockstep', 'lockstep: answer each odometry stamp; realtime: run on a '
              'timer at control_period', choices=('lockstep', 'realtime'), read_only=True),
    Parameter('control_period', 0.001, 'Timer period in realtime mode (s); kanayama_pi and '
              "backstepping check their inner loops against it (in lockstep: the plant's)",
              1e-5, 1.0, read_only=True),
    Parameter('input_timeout', 0.1, 'Realtime: hold with zero torque when odom or reference '
              'is older than this (s)', 1e-4, 60.0),
    Parameter('max_reference_jump', 1.0, 'Realtime: refuse a reference this far (m) from '
              'where the previous one was heading; 0: no check', 0.0, 1e6),
    Parameter('max_odometry_jump', 1.0, 'Realtime: refuse odometry this far (m) from where '
              'the previous one was heading; 0: no check', 0.0, 1e6),
    Parameter('max_clock_skew', 0.05, 'Realtime: refuse inputs stamped more than this (s) '
              "ahead of this node's clock", 0.0, 10.0),
    Parameter('max_torque', 0.0, 'Saturation of each wheel torque command (N m); 0: none',
              0.0, 1e9),
    Parameter('max_torque_rate', 0.0, 'Rate limit of each wheel torque command (N m/s); '
              '0: none', 0.0, 1e12),
    Parameter('reference_buffer', 64, 'Lockstep: references kept for odometry that lags behind',
              1, 1000000, read_only=True),
    Parameter('wheel_joints', WHEELS, 'Names of the [right, left] wheel joints',
              read_only=True),
    Parameter('joints', WHEELS, 'Joint order of the command array (as the effort controller '
              'lists them)', read_only=True),
    Parameter('odom_point', 'c', "What odom's pose describes: c, the paper's point c; axle, "
              'REP-105 base_link at the axle centre (diff_drive_controller, odometry_node)',
              choices=POINTS, read_only=True),
    Parameter('reference_point', 'c', "What reference's pose describes: c or axle",
              choices=POINTS, read_only=True),
    Parameter('linear_friction', 0.0, "The model's viscous friction b_v on the forward speed "
              '(N s/m), compensated for at the reference speed', 0.0, 1e6),
    Parameter('angular_friction', 0.0, "The model's viscous friction b_w on the yaw rate "
              '(N m s), compensated for at the reference yaw rate', 0.0, 1e6),
    Parameter('coulomb_friction', 0.0, "The model's Coulomb friction at each wheel (N m), "
              "compensated for at the reference's wheel rates", 0.0, 1e6),
] + CART_PARAMETERS + LOOP_PARAMETERS


@dataclass(frozen=True)
class ControllerConfiguration:
    """The law the controller runs and the limits of its commands."""

    law: Any  # torque(q, q_dot, reference) -> (tau_right, tau_left)
    cart: Any  # the controller's model of the cart (CartParameters)
    gains: Tuple[float, float]  # k0, k1
    max_torque: float
    max_torque_rate: float
    input_timeout: float
    max_reference_jump: float
    max_odometry_jump: float
    max_clock_skew: float
    order: Tuple[int, int]  # command index -> 0 (right) or 1 (left)
    viscous_friction: Tuple[float, float] = (0.0, 0.0)  # b_v, b_w of the model
    coulomb_friction: float = 0.0
    step: Any = None  # law_stepper(law): step(dt, q, q_dot, reference) -> torque

    @staticmethod
    def build(values: Dict[str, Any], law: Any = None) -> 'ControllerConfiguration':
        """
        Build and validate from parameter values (ValueError names a bad one).

        ``law``, a law object, is used instead of the one the ``law`` parameter names.
        """
        cart = cart_parameters(values)
        if law is None:
            chosen = law_class(values['law'])
            wanted = getattr(chosen, 'controller_parameters', ())
            unknown = [name for name in wanted if name not in values]
            if unknown:
                raise ValueError(f'law {values["law"]} asks for controller parameters '
                                 f'{", ".join(unknown)}, which the controller does not have')
            try:
                law = chosen(cart, values['k0'], values['k1'], values['feedforward'],
                             **{name: values[name] for name in wanted})
            except Exception as error:  # a class of the user's: whatever it raises, refused
                raise ValueError(f'law {values["law"]} cannot be made: '
                                 f'{type(error).__name__}: {error}') from None
        wheels, joints = list(values['wheel_joints']), list(values['joints'])
        if len(wheels) != 2 or wheels[0] == wheels[1]:
            raise ValueError('wheel_joints must name 2 different joints [right, left]')
        if sorted(joints) != sorted(wheels):
            raise ValueError(f'joints must be an ordering of wheel_joints {wheels}, got {joints}')
        return ControllerConfiguration(
            law, cart, (values['k0'], values['k1']), values['max_torque'],
            values['max_torque_rate'], values['input_timeout'], values['max_reference_jump'],
            values['max_odometry_jump'], values['max_clock_skew'],
            tuple(wheels.index(name) for name in joints),
            (values['linear_friction'], values['angular_friction']), values['coulomb_friction'],
            law_stepper(law))


def law_class(name: str) -> Type:
    """Return the law class ``name`` says: a key of LAWS or ``module:Class``."""
    if name in LAWS:
        return LAWS[name]
    module, colon, attribute = name.partition(':')
    if not (colon and module and attribute):
        raise ValueError(f'law must be one of {", ".join(LAWS)}, or a class as module:Class, '
                         f'got {name!r}')
    try:
        chosen = getattr(importlib.import_module(module), attribute)
    except (ImportError, AttributeError) as error:
        raise ValueError(f'law {name!r} cannot be imported: {error}') from None
    # Only a law is made: not any callable a name can reach (os:system).
    if not (isinstance(chosen, type) and callable(getattr(chosen, 'torque', None))):
        raise ValueError(f'law {name!r} is not a law: a class with a torque() method')
    return chosen


class ControllerNode(ConfiguredNode):
    """
    The two-loop tracking controller as a node.

    ``law``: a law object to run instead of the one the ``law`` parameter names.
    """

    def __init__(self, law: Any = None, **kwargs: Any):
        super().__init__('controller', PARAMETERS,
                         functools.partial(ControllerConfiguration.build, law=law), **kwargs)
        self._realtime = self.get_parameter('mode').value == 'realtime'
        self._period = self.get_parameter('control_period').value  # read-only
        config = self.configuration
        # Lockstep inputs are judged by what they say only: the loop waits for every answer,
        # and the stamps are sim time, which no clock of this node reads.
        self._odometry_guard = InputGuard('odom', ordered=self._realtime)
        self._reference_guard = InputGuard('reference', ordered=self._realtime)
        self._points = {'odom': self.get_parameter('odom_point').value,
                        'reference': self.get_parameter('reference_point').value}
        self._shaper = TorqueShaper()
        self.on_configuration(config)
        self._odometry = None    # (stamp_ns, pose, twist)
        # References by stamp, newest last: a reference may run a step ahead of the odometry.
        self._references = {}
        self._kept_references = self.get_parameter('reference_buffer').value
        self._latest_reference = None  # (stamp_ns, ReferenceSample)
        self._answered_ns = None
        self._holding = False
        self._loop_delay = None  # realtime: s from an odometry's stamp to its use, smoothed
        # The warnings of a slow loop [False: a late period, True: a slow loop], 5 s apart.
        self._slow_warning = (Throttle(5.0), Throttle(5.0))
        self._law_warning = Throttle(1.0)
        self._command = Float64PairWriter()
        self._publisher = self.create_control_publisher(Float64MultiArray, 'wheel_torques')
        self.diagnostics = Diagnostics(self)
        self._parse_odometry = self._parser(self._odometry_guard)
        self._parse_reference = self._parser(self._reference_guard)
        self._gate = self.start_when_matched([(self._publisher, 1)], self._subscribe)

    def _parser(self, guard: InputGuard) -> Callable[[bytes], Optional[Tuple[int, Any, Any]]]:
        """
        Return ``parse(data)`` of ``guard``'s stream: (stamp, pose, twist) or None (dropped).

        Taken through Diagnostics.take, judged by ``guard``; odometry of the axle centre is
        converted to point c with the controller's com_offset.
        """
        if self._realtime:
            now_ns = self.now_ns
            take = self.diagnostics.taker(
                guard.name, PlanarReader().read, lambda *fields: guard.check(*fields, now_ns()))
        else:
            # Lockstep inputs are judged by what they say only (see the guards above).
            take = self.diagnostics.taker(guard.name, PlanarReader().read, guard.check)
        point = self._points[guard.name]
        if point == 'c':
            return take

        def parse(data: bytes) -> Optional[Tuple[int, Any, Any]]:
            parsed = take(data)
            if parsed is None:
                return None
            stamp, pose, twist = parsed
            return (stamp, *to_point_c(point, pose, twist, self.configuration.cart.com_offset))
        return parse

    def on_configuration(self, configuration: ControllerConfiguration) -> None:
        """Apply changed limits; warn once if the model is not a physical cart."""
        self.warn_once_if_not_physical(configuration.cart)
        self._shaper.max_torque = configuration.max_torque
        self._shaper.max_torque_rate = configuration.max_torque_rate
        self._delay_margin = delay_margin(*configuration.gains)
        self._friction = bool(configuration.coulomb_friction
                              or any(configuration.viscous_friction))
        if self._realtime:
            for guard, max_jump in ((self._odometry_guard, configuration.max_odometry_jump),
                                    (self._reference_guard, configuration.max_reference_jump)):
                guard.max_jump = max_jump
                guard.horizon = configuration.input_timeout
                guard.max_lead = configuration.max_clock_skew

    def _subscribe(self) -> None:
        self.create_control_subscription(Odometry, 'odom', self._on_odometry)
        self.create_control_subscription(Odometry, 'reference', self._on_reference)
        if self._realtime:
            self._loop = self.create_loop_timer(self._period, self._on_timer)
            self.diagnostics.watch('timer', self._loop)
        self.diagnostics.report(Diagnostics.OK, 'waiting for odom and reference')

    def _on_odometry(self, data: bytes) -> None:
        parsed = self._parse_odometry(data)
        if parsed is not None:
            self._odometry = parsed
            if not self._realtime:
                self._answer_lockstep()

    def _on_reference(self, data: bytes) -> None:
        parsed = self._parse_reference(data)
        if parsed is None:
            return
        stamp, pose, twist = parsed
        previous_stamp, previous = self._latest_reference or (stamp, None)
        dt = (stamp - previous_stamp) * 1e-9
        if not 0.0 < dt <= self.configuration.input_timeout:
            previous = None  # no earlier twist of this motion to differentiate against
        acceleration = reference_acceleration(pose, twist, previous and previous.twist, dt)
        sample = new_sample((pose, twist, acceleration))
        self._latest_reference = (stamp, sample)
        if self._realtime:
            return
        references = self._references
        references[stamp] = sample
        if len(references) > self._kept_references:
            del references[next(iter(references))]
        # Only the odometry of this stamp can be waiting for it: one that found its
        # reference was answered when it came.
        odometry = self._odometry
        if odometry is not None and odometry[0] == stamp:
            self._answer_lockstep()

    def _answer_lockstep(self) -> None:
        """Publish the torque for the odometry once the reference of its stamp is there."""
        if self._odometry is None:
            return
        stamp = self._odometry[0]
        reference = self._references.get(stamp)
        if reference is None or stamp == self._answered_ns:
            return
        dt = 0.0 if self._answered_ns is None else (stamp - self._answered_ns) * 1e-9
        self._answered_ns = stamp
        # What is older than the answered stamp will not be asked for again.
        if min(self._references) < stamp:
            for old in [key for key in self._references if key < stamp]:
                del self._references[old]
        if self._send_law_torque(reference, dt):
            self.diagnostics.report(Diagnostics.OK, 'tracking')

    def _on_timer(self) -> None:
        """Realtime: run one control period with the newest inputs, or hold if stale."""
        now = self.now_ns()
        timeout = self.configuration.input_timeout
        odometry_age, reference_age = self._odometry_guard.age(now), self._reference_guard.age(now)
        if odometry_age > timeout or reference_age > timeout:
            ages = {'odom': odometry_age, 'reference': reference_age}
            stale = [f'{name} {age:.3f} s old' for name, age in ages.items() if age > timeout]
            if not self._holding and self._odometry is not None:
                self._holding = True
                self._publish(self._shaper.stop())
                self.get_logger().warning(
                    f'holding with zero torque: {", ".join(stale)} (input_timeout {timeout} s)')
            self.diagnostics.report(
                Diagnostics.WARN, 'holding with zero torque: stale ' + ' and '.join(
                    name for name, age in ages.items() if age > timeout),
                **{f'{name}_age_s': f'{age:.3f}' for name, age in ages.items()})
            return
        if self._holding:
            self._holding = False
            self.get_logger().info('fresh input: tracking again')
        odometry_stamp = self._odometry[0]
        reference_stamp, sample = self._latest_reference
        reference = extrapolate(sample, (odometry_stamp - reference_stamp) * 1e-9)
        if self._send_law_torque(reference, self._period):
            self._report_tracking((now - odometry_stamp) * 1e-9 + 0.5 * self._period)

    def _report_tracking(self, delay: float) -> None:
        """
        Report a realtime period, with a warning when the loop is slower than the gains allow.

        ``delay`` is the odometry's age at use plus half a period of holding the command, a
        lower bound of the loop's delay; it is smoothed over some 20 periods. Also warned
        about: a period of the last second (the timer's window) that ran later than the
        gains tolerate.
        """
        smoothed = self._loop_delay = (delay if self._loop_delay is None
                                       else self._loop_delay + 0.05 * (delay - self._loop_delay))
        margin = self._delay_margin
        late = self._loop.statistics.window_max_ns * 1e-9
        if smoothed <= margin and late <= margin:
            self.diagnostics.report(Diagnostics.OK, 'tracking', self._tracking_values)
            return
        (k0, k1), slow = self.configuration.gains, smoothed > margin
        if self._slow_warning[slow]():
            self.get_logger().warning(
                f'loop delay {smoothed * 1e3:.1f} ms is more than the {margin * 1e3:.1f} ms that '
                f'k0 = {k0:g} and k1 = {k1:g} tolerate: the loop is unstable. Lower the gains, '
                'or publish odometry more often' if slow else
                f'a control period ran {late * 1e3:.1f} ms late, more than the '
                f'{margin * 1e3:.1f} ms that k0 = {k0:g} and k1 = {k1:g} tolerate: the cart '
                'felt a kick. Give the loop a real-time priority (realtime_priority), or lower '
                'the gains')
        self.diagnostics.report(
            Diagnostics.WARN, 'tracking, loop slower than the gains allow' if slow else
            'tracking, a period ran later than the gains allow', self._tracking_values)

    def _tracking_values(self) -> Dict[str, str]:
        """Return the diagnostic values of a realtime period, formatted when published."""
        law, late = self.configuration.law, self._loop.statistics.window_max_ns * 1e-9
        values = {'law': getattr(law, 'name', type(law).__name__),
                  'loop_delay_ms': f'{self._loop_delay * 1e3:.1f}',
                  'delay_margin_ms': f'{self._delay_margin * 1e3:.1f}'}
        if late > self._delay_margin:
            values['late_period_ms'] = f'{late * 1e3:.1f}'
        return values

    def _send_law_torque(self, reference: ReferenceSample, dt: float) -> bool:
        """
        Send the law's torque for the newest odometry, plus the friction's at the reference.

        If the law's torque is not finite, say so and send zero.
        """
        _, pose, twist = self._odometry
        config = self.configuration
        c, s = math.cos(pose[2]), math.sin(pose[2])  # world_velocity(pose, twist), inlined
        q_dot = (twist[0] * c - twist[1] * s, twist[0] * s + twist[1] * c, twist[2])
        try:
            torque = config.step(dt, pose, q_dot, reference)
            finite = (len(torque) == 2 and math.isfinite(torque[0])
                      and math.isfinite(torque[1]))
            if finite and self._friction:
                friction = friction_torque(config.cart, reference.twist[0], reference.twist[2],
                                           config.viscous_friction, config.coulomb_friction)
                torque = (torque[0] + friction[0], torque[1] + friction[1])
            fault = 'a non-finite torque'
        except Exception as error:  # a law of the user's: the cart gets zero, the node lives
            finite, fault = False, f'an error: {type(error).__name__}: {error}'
        if not finite:
            if self._law_warning():
                self.get_logger().error(f'the law gave {fault}; sending zero')
            self.diagnostics.report(Diagnostics.ERROR, f'the law gave {fault}: sending zero')
        command = self._shaper.shape(torque if finite else (0.0, 0.0), dt)
        first, second = config.order  # _publish(command), inlined
        self._publisher.publish(self._command.pack(command[first], command[second]))
        return finite

    def _publish(self, torque: Tuple[float, float]) -> None:
        first, second = self.configuration.order
        self._publisher.publish(self._command.pack(torque[first], torque[second]))

    def on_exit(self) -> None:
        """Say the last word on the wheels: zero torque."""
        self._publish(self._shaper.stop())


def main(argv: Optional[List[str]] = None) -> int:
    """Run the controller node with ``argv`` (sys.argv[1:] if None); return the exit code."""
    return run(ControllerNode, argv)


if __name__ == '__main__':
    sys.exit(main())
