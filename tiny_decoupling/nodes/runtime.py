"""
What the package's nodes share: declared parameters, diagnostics and a start gate.

Parameters are declared from a table with descriptions and ranges. Every node turns its
parameter values into one immutable configuration through a pure ``build`` function that
raises ValueError naming the parameter; the same function validates start-up values and run-
time changes, so a refused ``ros2 param set`` leaves the old configuration in place.
"""

from dataclasses import dataclass
import time
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import (
    InvalidTopicNameException, ParameterException, ParameterUninitializedException)
from rclpy.node import Node
from rclpy.parameter import Parameter as RclpyParameter
from rclpy.publisher import Publisher
from rclpy.qos import QoSPolicyKind, QoSProfile
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from rclpy.validate_topic_name import validate_topic_name

from tiny_decoupling.core.guards import DropCounter
from tiny_decoupling.core.model import CartParameters
from tiny_decoupling.core.wake_statistics import WakeStatistics
from tiny_decoupling.nodes.qos import control_qos
from tiny_decoupling.nodes.scheduling import apply_scheduling, COLLECTOR, MAX_PRIORITY


@dataclass(frozen=True)
class Parameter:
    """One declared ROS parameter: its default (which fixes its type) and its constraints."""

    name: str
    default: Any
    description: str
    low: Optional[float] = None
    high: Optional[float] = None
    choices: Optional[Tuple[str, ...]] = None
    read_only: bool = False
    array_of: type = str  # the item type of an array parameter whose default is empty

    def descriptor(self) -> ParameterDescriptor:
        """Return the ParameterDescriptor that ROS tools show and rclpy enforces."""
        descriptor = ParameterDescriptor(
            name=self.name, description=self.description, read_only=self.read_only,
            # Dynamic typing lets any value reach coerce(), whose reason names the parameter;
            # an integer for a float (`-p duration:=20`) is made a double by ConfiguredNode.
            dynamic_typing=isinstance(self.default, float))
        if self.choices:
            descriptor.additional_constraints = 'one of: ' + ', '.join(self.choices)
        if self.low is not None and isinstance(self.default, float):
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=self.low, to_value=self.high, step=0.0)]
        elif self.low is not None and isinstance(self.default, int):
            descriptor.integer_range = [
                IntegerRange(from_value=int(self.low), to_value=int(self.high), step=1)]
        return descriptor

    def coerce(self, value: Any) -> Any:
        """Return ``value`` as the parameter's type, or raise ValueError naming the parameter."""
        if isinstance(self.default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f'{self.name} must be a number, got {value!r}')
            value = float(value)
            if self.low is not None and not self.low <= value <= self.high:
                raise ValueError(f'{self.name} must be in [{self.low:g}, {self.high:g}], '
                                 f'got {value!r}')
        if self.choices and value not in self.choices:
            raise ValueError(f'{self.name} must be one of {", ".join(self.choices)}, '
                             f'got {value!r}')
        return value


# How the node's process is scheduled (see nodes/scheduling.py); the process's, not the node's.
SCHEDULING_PARAMETERS = [
    Parameter('realtime_priority', 0, "Run the node's process at this SCHED_FIFO priority, as "
              "ros2_control's controller_manager (50); 0: the OS's default scheduling",
              0, MAX_PRIORITY, read_only=True),
    Parameter('cpu_affinity', [], "Run the node's process on these CPUs only; empty: any",
              read_only=True, array_of=int),
    Parameter('lock_memory', False, "Lock the node's process's memory into RAM (mlockall), so "
              'that no page fault stalls the loop', read_only=True),
]

# Parameters every node of the loop has: the QoS of its control topics (odom, reference,
# wheel_torques, and /clock and joint_states too), whether it waits for a recorder, and the
# scheduling of its process.
LOOP_PARAMETERS = [
    Parameter('qos_reliability', 'reliable', 'Reliability of odom, reference and wheel_torques',
              choices=('reliable', 'best_effort'), read_only=True),
    Parameter('qos_depth', 10, 'History depth of odom, reference and wheel_torques', 1, 100000,
              read_only=True),
    Parameter('wait_for_recorder', False,
              "Start only once a recorder also subscribes to each of this node's topics",
              read_only=True),
] + SCHEDULING_PARAMETERS

# The cart's model, as the plant simulates it and as the controller assumes it.
CART_PARAMETERS = [
    Parameter('mass', 10.0, 'Cart mass m (kg)', 1e-6, 1e6),
    Parameter('inertia', 5.0, 'Moment of inertia I about point c (kg m^2)', 1e-9, 1e9),
    Parameter('wheel_radius', 0.05, 'Wheel radius rho (m)', 1e-6, 1e3),
    Parameter('half_track', 0.5, 'Half the distance between the wheels, R (m)', 1e-6, 1e3),
    Parameter('com_offset', 1.0, 'Distance d of point c ahead of the wheel axle (m)', 0.0, 1e3),
]


def check_topic_name(parameter: str, name: Any) -> None:
    """Raise ValueError naming ``parameter`` unless ``name`` can be a ROS topic's name."""
    try:
        validate_topic_name(name)
    except (InvalidTopicNameException, TypeError) as error:
        # rclpy's message: 'Invalid topic name: <why>:', the name, a caret under the fault.
        why = str(error).splitlines()[0].removeprefix('Invalid topic name: ').rstrip(':')
        raise ValueError(f'{parameter} must be a ROS topic name, got {name!r}: {why}') from None


def cart_parameters(values: Dict[str, Any]) -> CartParameters:
    """Return the CartParameters of a node's parameter values (ValueError names a bad one)."""
    return CartParameters(**{spec.name: float(values[spec.name]) for spec in CART_PARAMETERS})


class ConfigurationError(ValueError):
    """A parameter value the node cannot run with; the message names the parameter."""


class ConfiguredNode(Node):
    """
    A node whose parameters are declared from a table and validated as one configuration.

    ``build`` makes ``self.configuration`` of {name: value}, raising ValueError for a bad value:
    a ConfigurationError at start, a refused change at run time (an accepted one goes to
    :meth:`on_configuration`). ``kwargs`` go on to :class:`rclpy.node.Node`.
    """

    def __init__(self, node_name: str, parameters: Sequence[Parameter],
                 build: Callable[[Dict[str, Any]], Any], **kwargs: Any):
        super().__init__(node_name, **kwargs)
        self._parameter_table = {spec.name: spec for spec in parameters}
        self._doubles = {spec.name for spec in parameters if isinstance(spec.default, float)}
        self._build = build
        self._warned_not_physical = False
        # rclpy reads `-p k0:=1000` and `ros2 param set /controller k0 1000` as integers, and
        # a double declared with dynamic typing would become one: take them as the doubles
        # they mean, at start (the overrides) and at run time (before rclpy sets them).
        self._parameter_overrides.update(
            (parameter.name, parameter)
            for parameter in self._as_declared_types(self._parameter_overrides.values()))
        self.add_pre_set_parameters_callback(self._as_declared_types)
        self._loop_timers: List['LoopTimer'] = []
        try:
            for spec in parameters:
                # An empty list says nothing of its type: declare it of its items' type.
                default = spec.default if spec.default != [] else _ARRAY_TYPES[spec.array_of]
                self.declare_parameter(spec.name, default, spec.descriptor())
            self.configuration = self._build_from(self._current_values())
            self._apply_scheduling()
        except (ParameterException, ValueError) as error:
            raise ConfigurationError(str(error)) from None
        self.add_on_set_parameters_callback(self._validate_change)
        self.add_post_set_parameters_callback(self._apply_change)
        self._steady_clock = Clock(clock_type=ClockType.STEADY_TIME)
        # The node's clock is the system clock unless use_sim_time gives it /clock's time.
        self._sim_time = self.get_parameter('use_sim_time').value

    def now_ns(self) -> int:
        """
        Return the node's clock's time now (ns), as ``get_clock().now().nanoseconds``.

        Without use_sim_time that clock is the system clock, read here directly: rclpy's
        ``now()`` takes some 5-15 µs for its Time object, a loop reads it every period.
        """
        if self._sim_time:
            return self.get_clock().now().nanoseconds
        return time.time_ns()

    def _apply_scheduling(self) -> None:
        """Schedule the process as the scheduling parameters ask, if the node has them."""
        if 'realtime_priority' not in self._parameter_table:
            return
        done = apply_scheduling(self.parameter_value('realtime_priority'),
                                self.parameter_value('cpu_affinity'),
                                self.parameter_value('lock_memory'))
        if done:
            self.get_logger().info(f'process scheduling: {done}')

    def create_loop_timer(self, period: float, callback: Callable[[], None]) -> 'LoopTimer':
        """Create the wall timer of a real-time loop, measured and collected after (LoopTimer)."""
        timer = LoopTimer(self, period, callback)
        self._loop_timers.append(timer)
        return timer

    @property
    def loop_timers(self) -> List['LoopTimer']:
        """Return the node's real-time loop timers (none in lockstep)."""
        return list(self._loop_timers)

    def destroy_node(self) -> None:
        """Destroy the node; its loops let go of the garbage collector."""
        while self._loop_timers:
            self._loop_timers.pop().release()
        super().destroy_node()

    def _as_declared_types(self, parameters: Iterable[RclpyParameter]) -> List[RclpyParameter]:
        """Return ``parameters``, each integer given to a float parameter made a double."""
        return [RclpyParameter(parameter.name, value=float(parameter.value))
                if parameter.name in self._doubles
                and parameter.type_ == RclpyParameter.Type.INTEGER else parameter
                for parameter in parameters]

    def parameter_value(self, name: str) -> Any:
        """Return a declared parameter's value (its default if an empty list left unset)."""
        try:
            return self.get_parameter(name).value
        except ParameterUninitializedException:
            return self._parameter_table[name].default

    def _current_values(self) -> Dict[str, Any]:
        return {name: self.parameter_value(name) for name in self._parameter_table}

    def _build_from(self, values: Dict[str, Any]) -> Any:
        return self._build({name: self._parameter_table[name].coerce(value)
                            for name, value in values.items()})

    def _validate_change(self, changes: List[RclpyParameter]) -> SetParametersResult:
        # Refused before rclpy's own callback (added earlier, so called later) switches the
        # clock: every stamp the node holds, and the age of its inputs, are of the old one.
        if any(parameter.name == 'use_sim_time' and parameter.value != self._sim_time
               for parameter in changes):
            return SetParametersResult(successful=False, reason=(
                'use_sim_time is set at start only: the stamps and input timeouts of a '
                'running node are of the clock it started on'))
        values = self._current_values()
        values.update((parameter.name, parameter.value) for parameter in changes
                      if parameter.name in values)
        try:
            self._build_from(values)
        except (ValueError, TypeError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_change(self, changes: List[RclpyParameter]) -> None:
        if any(parameter.name in self._parameter_table for parameter in changes):
            self.configuration = self._build_from(self._current_values())
            self.on_configuration(self.configuration)

    def on_configuration(self, configuration: Any) -> None:
        """Apply a configuration changed at run time (default: nothing more to do)."""

    def warn_once_if_not_physical(self, cart: CartParameters) -> None:
        """Say once, as a warning, that a cart with I < m d^2 has an indefinite mass matrix."""
        if cart.is_physical or self._warned_not_physical:
            return
        self._warned_not_physical = True
        self.get_logger().warning(
            f'inertia < mass*com_offset^2 ({cart.inertia:g} < {cart.mass * cart.com_offset**2:g}):'
            ' the mass matrix is indefinite, this is not a physical cart')

    def control_qos(self) -> QoSProfile:
        """Return the QoS of the control topics, from qos_reliability and qos_depth."""
        return control_qos(self.parameter_value('qos_reliability'),
                           self.parameter_value('qos_depth'))

    def create_control_publisher(self, msg_type: type, topic: str) -> Publisher:
        """Create a publisher of a control topic that logs subscribers of incompatible QoS."""
        return self.create_publisher(
            msg_type, topic, self.control_qos(), event_callbacks=PublisherEventCallbacks(
                incompatible_qos=lambda event: self._incompatible(topic, 'subscriber', event)))

    def create_control_subscription(self, msg_type: type, topic: str,
                                    callback: Callable[[bytes], None]) -> Subscription:
        """
        Subscribe to a control topic, serialized, logging incompatible QoS.

        Serialized: the node reads the bytes, and drops and counts what it cannot read, where
        a typed subscription's middleware would only print an error.
        """
        return self.create_subscription(
            msg_type, topic, callback, self.control_qos(), raw=True,
            event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=lambda event: self._incompatible(topic, 'publisher', event)))

    def _incompatible(self, topic: str, peer: str, event: Any) -> None:
        policy = QoSPolicyKind(event.last_policy_kind).name
        self.get_logger().warning(
            f'a {peer} of {topic} has an incompatible QoS ({policy}); no messages pass between '
            f'them ({event.total_count} such so far). Check qos_reliability on both sides.')

    def create_wall_timer(self, period: float, callback: Callable[[], None]) -> Timer:
        """Create a timer on the steady clock, whatever ``use_sim_time`` says."""
        return self.create_timer(period, callback, clock=self._steady_clock)

    def start_when_matched(self, requirements: Iterable[Tuple[Any, int]],
                           start: Callable[[], None]) -> 'StartGate':
        """Call ``start`` once matched (see :class:`StartGate`), by a recorder too if asked."""
        return StartGate(self, requirements, start, self.parameter_value('wait_for_recorder'))


_ARRAY_TYPES = {str: RclpyParameter.Type.STRING_ARRAY, int: RclpyParameter.Type.INTEGER_ARRAY,
                float: RclpyParameter.Type.DOUBLE_ARRAY}


def first_due_ns(timer: Timer) -> int:
    """
    Return when a steady-clock timer just created is first due, on ``time.monotonic_ns``.

    That is one period after rcl read its clock in create_timer; the timer says how far
    that is, asked between two readings of the same clock (CLOCK_MONOTONIC).
    """
    before = time.monotonic_ns()
    until = timer.time_until_next_call()
    after = time.monotonic_ns()
    return (before + after) // 2 + (until or 0)


class LoopTimer:
    """
    The wall timer of a node's real-time loop, with its wake-up latencies and safe points.

    Each period, first the latency is measured (:class:`WakeStatistics`, on the steady clock
    the timer runs on), then the callback runs, then Python may collect garbage: while a loop
    timer exists, automatic collection is off in the process (see
    :class:`~tiny_decoupling.nodes.scheduling.SafePointCollector`). ``window_values`` gives
    the latencies and the time the periods took since its last call, for /diagnostics, as
    controller_manager reports its loop's periodicity and execution time.
    """

    def __init__(self, node: 'ConfiguredNode', period: float, callback: Callable[[], None]):
        self.statistics = WakeStatistics(period)
        self._callback = callback
        self._released = False
        self._busy_ns = self._busy_max_ns = 0  # the window's time in callbacks, its longest
        COLLECTOR.hold()
        self.timer = node.create_wall_timer(period, self._fire)
        self.statistics.start(first_due_ns(self.timer))

    def _fire(self) -> None:
        started = time.monotonic_ns()
        self.statistics.tick(started)
        self._callback()
        COLLECTOR.at_safe_point()
        busy = time.monotonic_ns() - started
        self._busy_ns += busy
        if busy > self._busy_max_ns:
            self._busy_max_ns = busy

    def window_values(self) -> Dict[str, str]:
        """Return the window's latencies and execution times as diagnostic values; restart it."""
        window = self.statistics.close_window()
        busy, self._busy_ns = self._busy_ns, 0
        busy_max, self._busy_max_ns = self._busy_max_ns, 0
        if window.periods == 0:
            return {'periods': '0'}
        return {'periods': str(window.periods), 'wake_latency_p50_us': f'{window.p50_us:.0f}',
                'wake_latency_p99_us': f'{window.p99_us:.0f}',
                'wake_latency_max_us': f'{window.max_us:.0f}',
                'missed_periods': str(window.missed),
                'missed_periods_total': str(self.statistics.missed_periods),
                'execution_mean_us': f'{busy / window.periods * 1e-3:.1f}',
                'execution_max_us': f'{busy_max * 1e-3:.0f}'}

    def release(self) -> None:
        """Let go of the garbage collector (once)."""
        if not self._released:
            self._released = True
            COLLECTOR.release()


class Diagnostics:
    """Publish the node's state on /diagnostics: at once when it changes, and every second."""

    OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR

    def __init__(self, node: ConfiguredNode):
        self._node = node
        self._publisher = node.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._name, self._hardware_id = node.get_fully_qualified_name(), node.get_name()
        self._level, self._message, self._values = self.OK, 'starting', {}
        # What the node refused, per input stream; the counts go out with every status.
        self.drops = DropCounter(node.get_logger().warning)
        self._loops: List[Tuple[str, LoopTimer]] = []
        self._loop_values: Dict[str, str] = {}
        node.create_wall_timer(1.0, self._publish_every_second)

    def watch(self, name: str, loop: LoopTimer) -> None:
        """Report ``loop``'s wake-up latencies each second, its values prefixed ``name``."""
        self._loops.append((name, loop))

    def drop(self, stream: str, reason: str) -> None:
        """Drop one message of ``stream``: counted here, warned about (throttled) in the log."""
        self.drops.drop(stream, reason)

    def take(self, stream: str, data: bytes, read: Callable[[bytes], Any],
             judge: Optional[Callable[..., Optional[str]]] = None) -> Any:
        """
        Return ``read(data)``, or None for a message dropped as one of ``stream``.

        Dropped is what ``read`` raises ValueError for, or what ``judge(*read(data))`` refuses.
        """
        try:
            message = read(data)
        except ValueError as error:
            self.drop(stream, str(error))
            return None
        reason = judge(*message) if judge is not None else None
        if reason:
            self.drop(stream, reason)
            return None
        return message

    def taker(self, stream: str, read: Callable[[bytes], Any],
              judge: Optional[Callable[..., Optional[str]]] = None) -> Callable[[bytes], Any]:
        """Return ``take(data)``: :meth:`take` of ``stream``, bound once for every message."""
        drop = self.drop
        if judge is None:
            def take(data: bytes) -> Any:
                try:
                    return read(data)
                except ValueError as error:
                    drop(stream, str(error))
                    return None
            return take

        def take_judged(data: bytes) -> Any:
            try:
                message = read(data)
            except ValueError as error:
                drop(stream, str(error))
                return None
            reason = judge(*message)
            if reason:
                drop(stream, reason)
                return None
            return message
        return take_judged

    def report(self, level: int, message: str,
               values_of: Optional[Callable[[], Dict[str, Any]]] = None, **values: Any) -> None:
        """
        Set the node's state; publish it at once if the level or the message changed.

        Cheap enough for every control period: the message is built only when it is
        published, and so are the values of ``values_of`` (a function returning them), which
        a loop passes to format its numbers only then.
        """
        changed = level != self._level or message != self._message
        self._level, self._message = level, message
        self._values = values_of if values_of is not None else values
        if changed:
            self._publish()

    def _publish_every_second(self) -> None:
        # The loops' windows close here, once a second; a change's status repeats them.
        self._loop_values = {f'{name}_{key}': value for name, loop in self._loops
                             for key, value in loop.window_values().items()}
        self._publish()

    def _publish(self) -> None:
        status = DiagnosticStatus(
            name=self._name, hardware_id=self._hardware_id, level=self._level,
            message=self._message,
            values=[KeyValue(key=key, value=str(value)) for key, value in
                    {**(self._values() if callable(self._values) else self._values),
                     **self._loop_values, **self.drops.values()}.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self._node.get_clock().now().to_msg()
        self._publisher.publish(array)


class StartGate:
    """
    Call ``start`` once every listed publisher and subscription is matched enough times.

    Matching is seen from the publisher's side, which is the side that decides whether a
    reliable, volatile message reaches a subscriber; a node that starts talking only after
    its own gate has opened therefore loses no message at start-up.

    Parameters
    ----------
    node : Node
        The node whose ``create_wall_timer`` polls the counts.
    requirements : list of (Publisher or Subscription, int)
        Each entity, and how many subscriptions (of a publisher) or publishers (of a
        subscription) it waits for.
    recorder : bool
        Count a recorder among each publisher's subscriptions, and wait until a node named
        ``recorder`` is one of them: a stranger (``ros2 topic echo``, a bridge that takes
        every topic) could stand in for a recorder not there yet.

    """

    POLL_PERIOD = 0.01  # s, wall time
    RECORDER = 'recorder'  # the node name the recorder runs under

    def __init__(self, node: Node, requirements: Iterable[Tuple[Any, int]],
                 start: Callable[[], None], recorder: bool = False):
        self._node = node
        counts = [(entity, count + int(recorder and isinstance(entity, Publisher)))
                  for entity, count in requirements]
        self._requirements = [(entity, count) for entity, count in counts if count > 0]
        self._recorded = ([entity.topic_name for entity, _ in self._requirements
                           if isinstance(entity, Publisher)] if recorder else [])
        self._start = start
        self._timer = node.create_wall_timer(self.POLL_PERIOD, self._poll)
        self._waited = 0

    @property
    def is_open(self) -> bool:
        """Whether ``start`` has been called."""
        return self._timer is None

    def _missing(self) -> List[str]:
        """Say what the gate still waits for, one entry per topic."""
        missing = []
        for entity, count in self._requirements:
            have = (entity.get_subscription_count() if isinstance(entity, Publisher)
                    else entity.get_publisher_count())
            if have < count:
                missing.append(f'{entity.topic_name} {have}/{count}')
        for topic in self._recorded:
            if not any(info.node_name == self.RECORDER
                       for info in self._node.get_subscriptions_info_by_topic(topic)):
                missing.append(f'{topic} (no {self.RECORDER} yet)')
        return missing

    def _poll(self) -> None:
        if self._timer is None:  # a tick queued before the timer was destroyed
            return
        missing = self._missing()
        if missing:
            self._waited += 1
            if self._waited % int(5.0 / self.POLL_PERIOD) == 0:
                self._node.get_logger().info('waiting for peers: ' + ', '.join(missing))
            return
        self._node.destroy_timer(self._timer)
        self._timer = None
        self._start()
