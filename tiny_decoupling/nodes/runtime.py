"""
What the package's nodes share: declared parameters, diagnostics and a start gate.

Parameters are declared from a table with descriptions and ranges. Every node turns its
parameter values into one immutable configuration through a pure ``build`` function that
raises ValueError naming the parameter; the same function validates start-up values and run-
time changes, so a refused ``ros2 param set`` leaves the old configuration in place.
"""

from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException, ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter as RclpyParameter
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, QoSPolicyKind, QoSProfile, ReliabilityPolicy)

from tiny_decoupling.core.guards import DropCounter
from tiny_decoupling.core.model import CartParameters


@dataclass(frozen=True)
class Parameter:
    """One declared ROS parameter: its default (which fixes its type) and its constraints."""

    name: str
    default: object
    description: str
    low: float = None
    high: float = None
    choices: tuple = None
    read_only: bool = False

    def descriptor(self):
        """The ParameterDescriptor that ROS tools show and rclpy enforces."""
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

    def coerce(self, value):
        """The value as the parameter's type, or raise ValueError naming the parameter."""
        if isinstance(self.default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f'{self.name} must be a number, got {value!r}')
            value = float(value)
            if self.low is not None and not self.low <= value <= self.high:
                raise ValueError(f'{self.name} must be in [{self.low:g}, {self.high:g}], '
                                 f'got {value!r}')
        return value

    def check(self, value):
        """Raise ValueError when ``value`` breaks a rule rclpy does not check itself."""
        if self.choices and value not in self.choices:
            raise ValueError(f'{self.name} must be one of {", ".join(self.choices)}, '
                             f'got {value!r}')


# Parameters every node of the loop has.
WAIT_FOR_RECORDER = Parameter(
    'wait_for_recorder', False,
    'Start only once a recorder also subscribes to each of this node\'s topics', read_only=True)


# The QoS of the control topics (odom, reference, wheel_torques).
QOS_PARAMETERS = [
    Parameter('qos_reliability', 'reliable', 'Reliability of odom, reference and wheel_torques',
              choices=('reliable', 'best_effort'), read_only=True),
    Parameter('qos_depth', 10, 'History depth of odom, reference and wheel_torques', 1, 100000,
              read_only=True),
]

# The cart's model, as the plant simulates it and as the controller assumes it.
CART_PARAMETERS = [
    Parameter('mass', 10.0, 'Cart mass m (kg)', 1e-6, 1e6),
    Parameter('inertia', 5.0, 'Moment of inertia I about point c (kg m^2)', 1e-9, 1e9),
    Parameter('wheel_radius', 0.05, 'Wheel radius rho (m)', 1e-6, 1e3),
    Parameter('half_track', 0.5, 'Half the distance between the wheels, R (m)', 1e-6, 1e3),
    Parameter('com_offset', 1.0, 'Distance d of point c ahead of the wheel axle (m)', 0.0, 1e3),
]


def cart_parameters(values):
    """CartParameters from a node's parameter values (ValueError names the bad one)."""
    return CartParameters(**{spec.name: float(values[spec.name]) for spec in CART_PARAMETERS})


class ConfigurationError(ValueError):
    """A parameter value the node cannot run with; the message names the parameter."""


class ConfiguredNode(Node):
    """
    A node whose parameters are declared from a table and validated as one configuration.

    Subclasses pass ``parameters`` (a list of :class:`Parameter`) and ``build``, a function
    from {name: value} to a configuration object that raises ValueError for bad values, and
    may override :meth:`on_configuration` to apply a changed configuration.
    """

    def __init__(self, node_name, parameters, build, **kwargs):
        super().__init__(node_name, **kwargs)
        self._parameter_table = {spec.name: spec for spec in parameters}
        self._build = build
        # rclpy reads `-p k0:=1000` and `ros2 param set /controller k0 1000` as integers, and
        # a double declared with dynamic typing would become one: take them as the doubles
        # they mean, at start (the overrides) and at run time (before rclpy sets them).
        self._parameter_overrides.update(
            (parameter.name, parameter)
            for parameter in self._as_declared_types(self._parameter_overrides.values()))
        self.add_pre_set_parameters_callback(self._as_declared_types)
        try:
            for spec in parameters:
                # An empty list says nothing of its type: declare those as string arrays.
                default = spec.default if spec.default != [] else RclpyParameter.Type.STRING_ARRAY
                self.declare_parameter(spec.name, default, spec.descriptor())
        except ParameterException as error:
            raise ConfigurationError(str(error)) from None
        try:
            self.configuration = self._build_from(self._current_values())
        except ValueError as error:
            raise ConfigurationError(str(error)) from None
        self.add_on_set_parameters_callback(self._validate_change)
        self.add_post_set_parameters_callback(self._apply_change)
        self._steady_clock = Clock(clock_type=ClockType.STEADY_TIME)

    def _as_declared_types(self, parameters):
        """``parameters``, each integer given to a float parameter made a double."""
        converted = []
        for parameter in parameters:
            spec = self._parameter_table.get(parameter.name)
            if (spec is not None and isinstance(spec.default, float)
                    and parameter.type_ == RclpyParameter.Type.INTEGER):
                parameter = RclpyParameter(parameter.name, value=float(parameter.value))
            converted.append(parameter)
        return converted

    def parameter_value(self, name):
        """The value of a declared parameter (its default if it is an empty list left unset)."""
        try:
            return self.get_parameter(name).value
        except ParameterUninitializedException:
            return self._parameter_table[name].default

    def _current_values(self):
        return {name: self.parameter_value(name) for name in self._parameter_table}

    def _build_from(self, values):
        values = {name: self._parameter_table[name].coerce(value)
                  for name, value in values.items()}
        for name, value in values.items():
            self._parameter_table[name].check(value)
        return self._build(values)

    def _validate_change(self, changes):
        values = self._current_values()
        for parameter in changes:
            if parameter.name in values:
                values[parameter.name] = parameter.value
        try:
            self._build_from(values)
        except (ValueError, TypeError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_change(self, changes):
        if any(parameter.name in self._parameter_table for parameter in changes):
            self.configuration = self._build_from(self._current_values())
            self.on_configuration(self.configuration)

    def on_configuration(self, configuration):
        """Apply a configuration changed at run time (default: nothing more to do)."""

    def warn_once_if_not_physical(self, cart):
        """Say once, as a warning, that a cart with I < m d^2 has an indefinite mass matrix."""
        if cart.is_physical or getattr(self, '_warned_not_physical', False):
            return
        self._warned_not_physical = True
        self.get_logger().warning(
            f'inertia < mass*com_offset^2 ({cart.inertia:g} < {cart.mass * cart.com_offset**2:g}):'
            ' the mass matrix is indefinite, this is not a physical cart')

    def control_qos(self):
        """The QoS of the control topics, from qos_reliability and qos_depth."""
        reliability = {'reliable': ReliabilityPolicy.RELIABLE,
                       'best_effort': ReliabilityPolicy.BEST_EFFORT}[
                           self.get_parameter('qos_reliability').value]
        return QoSProfile(history=HistoryPolicy.KEEP_LAST,
                          depth=self.get_parameter('qos_depth').value, reliability=reliability,
                          durability=DurabilityPolicy.VOLATILE)

    def create_control_publisher(self, msg_type, topic):
        """A publisher of a control topic that logs subscribers asking for incompatible QoS."""
        return self.create_publisher(
            msg_type, topic, self.control_qos(), event_callbacks=PublisherEventCallbacks(
                incompatible_qos=lambda event: self._incompatible(topic, 'subscriber', event)))

    def create_control_subscription(self, msg_type, topic, callback, raw=True):
        """
        A subscription of a control topic that logs publishers offering incompatible QoS.

        The callback gets the serialized message (read it with :mod:`.cdr`) unless ``raw`` is
        false.
        """
        return self.create_subscription(
            msg_type, topic, callback, self.control_qos(), raw=raw,
            event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=lambda event: self._incompatible(topic, 'publisher', event)))

    def _incompatible(self, topic, peer, event):
        policy = QoSPolicyKind(event.last_policy_kind).name
        self.get_logger().warning(
            f'a {peer} of {topic} has an incompatible QoS ({policy}); no messages pass between '
            f'them ({event.total_count} such so far). Check qos_reliability on both sides.')

    def create_wall_timer(self, period, callback):
        """A timer on the steady clock, whatever ``use_sim_time`` says."""
        return self.create_timer(period, callback, clock=self._steady_clock)


class Diagnostics:
    """
    The node's state on /diagnostics (diagnostic_msgs/DiagnosticArray), as rqt and Foxglove
    show it: published at once when the level or message changes, and once a second.
    """

    OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR

    def __init__(self, node):
        self._node = node
        self._publisher = node.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._name, self._hardware_id = node.get_fully_qualified_name(), node.get_name()
        self._level, self._message, self._values = self.OK, 'starting', {}
        # What the node refused, per input stream; the counts go out with every status.
        self.drops = DropCounter(node.get_logger().warning)
        node.create_wall_timer(1.0, self._publish)

    def drop(self, stream, reason):
        """Drop one message of ``stream``: counted here, warned about (throttled) in the log."""
        self.drops.drop(stream, reason)

    def report(self, level, message, **values):
        """
        Set the node's state; publishes at once if level or message changed. Cheap enough
        for every control period: the message is built only when it is published.
        """
        changed = (level, message) != (self._level, self._message)
        self._level, self._message, self._values = level, message, values
        if changed:
            self._publish()

    def _publish(self):
        status = DiagnosticStatus(
            name=self._name, hardware_id=self._hardware_id, level=self._level,
            message=self._message,
            values=[KeyValue(key=key, value=str(value)) for key, value in
                    {**self._values, **self.drops.values()}.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self._node.get_clock().now().to_msg()
        self._publisher.publish(array)


class StartGate:
    """
    Call ``start`` once every listed publisher has enough matched subscriptions (and every
    listed subscription enough matched publishers).

    Matching is seen from the publisher's side, which is the side that decides whether a
    reliable, volatile message reaches a subscriber; a node that starts talking only after
    its own gate has opened therefore loses no message at start-up.

    A count does not say who is subscribed: a stranger (``ros2 topic echo``, a bridge that
    takes every topic) can stand in for a recorder that is not there yet. With ``recorder``
    the gate also waits until a node named ``recorder`` subscribes to each listed publisher's
    topic, so that a recorded run loses nothing of its start to a stranger.
    """

    POLL_PERIOD = 0.01  # s, wall time
    RECORDER = 'recorder'  # the node name the recorder runs under

    def __init__(self, node, requirements, start, recorder=False):
        self._node = node
        self._requirements = [(pub, count) for pub, count in requirements if count > 0]
        self._recorded = ([entity.topic_name for entity, _ in self._requirements
                           if hasattr(entity, 'get_subscription_count')] if recorder else [])
        self._start = start
        self._timer = node.create_wall_timer(self.POLL_PERIOD, self._poll)
        self._waited = 0

    @property
    def is_open(self):
        """True once ``start`` has been called."""
        return self._timer is None

    def _poll(self):
        if self._timer is None:  # a tick queued before the timer was destroyed
            return
        missing = []
        for entity, count in self._requirements:
            have = (entity.get_subscription_count() if hasattr(entity, 'get_subscription_count')
                    else entity.get_publisher_count())
            if have < count:
                missing.append(f'{entity.topic_name} {have}/{count}')
        for topic in self._recorded:
            if not any(info.node_name == self.RECORDER
                       for info in self._node.get_subscriptions_info_by_topic(topic)):
                missing.append(f'{topic} (no {self.RECORDER} yet)')
        if missing:
            self._waited += 1
            if self._waited % int(5.0 / self.POLL_PERIOD) == 0:
                self._node.get_logger().info('waiting for peers: ' + ', '.join(missing))
            return
        self._node.destroy_timer(self._timer)
        self._timer = None
        self._start()
