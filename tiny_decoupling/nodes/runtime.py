"""
What the package's nodes share: declared parameters, a start gate, and the executable's main.

Parameters are declared from a table with descriptions and ranges. Every node turns its
parameter values into one immutable configuration through a pure ``build`` function that
raises ValueError naming the parameter; the same function validates start-up values and run-
time changes, so a refused ``ros2 param set`` leaves the old configuration in place.
"""

from dataclasses import dataclass
import faulthandler
import os
import re
import sys
import tempfile
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult)
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException, ParameterUninitializedException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter as RclpyParameter
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, QoSPolicyKind, QoSProfile, ReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from rclpy.utilities import remove_ros_args

from tiny_decoupling.nodes.composition import (
    closest_name, NODE_NAMES, ParamsFileError, read_params_file, section_matches)
from tiny_decoupling.core.guards import DropCounter
from tiny_decoupling.nodes.lifetime import end_with_parent, StopSignals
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


def make_executor(context=None):
    """EventsExecutor, or SingleThreadedExecutor if TINY_DECOUPLING_EXECUTOR=single."""
    if os.environ.get('TINY_DECOUPLING_EXECUTOR', 'events') == 'single':
        return SingleThreadedExecutor(context=context)
    from rclpy.experimental import EventsExecutor
    return EventsExecutor(context=context)


def _ros_arguments(argv):
    """The ROS arguments of ``argv``: those after each ``--ros-args``, up to a ``--``."""
    arguments, inside = [], False
    for argument in argv:
        if argument == '--ros-args':
            inside = True
        elif argument == '--':
            inside = False
        elif inside:
            arguments.append(argument)
    return arguments


def _rcl_reason(error):
    """The one-line reason of rcl's refusal of ROS arguments, without its source locations."""
    text = re.sub(r', at \S+:\d+', '', str(error))
    text = text.removeprefix('Failed to parse ROS arguments: ')
    said_twice = re.fullmatch(r"Couldn't parse params file: '--params-file (.*)'\. Error: (.*)",
                              text)
    return f'params file {said_twice[1]}: {said_twice[2]}' if said_twice else text


def parse_ros_arguments(argv):
    """
    Check the ROS arguments of ``argv``; return the other arguments and the params files.

    rcl refuses a bad ROS argument with an RCLError that rclpy.init raises as a traceback
    (after logging a line of its own), and some of its reasons say little ("error not set" for
    ``-p mass:=``). This checks the params files and ``-p`` rules first, then lets rcl parse
    the rest; raises ConfigurationError with one line that names the argument or the file.
    """
    ros = _ros_arguments(argv)
    params_files = []
    for flag, rule in zip(ros, ros[1:] + [None]):
        if flag in ('-p', '--param'):
            if rule is None:
                raise ConfigurationError(f'{flag} needs NAME:=VALUE after it')
            name, assign, value = rule.partition(':=')
            if not (name and assign):
                raise ConfigurationError(f'{flag} {rule}: not NAME:=VALUE')
            if not value:
                raise ConfigurationError(
                    f"{flag} {rule}: no value after ':=' (an empty string is {name}:='')")
        elif flag == '--params-file':
            if rule is None:
                raise ConfigurationError('--params-file needs a file after it')
            try:
                read_params_file(rule)
            except ParamsFileError as error:
                raise ConfigurationError(str(error)) from None
            params_files.append(rule)
    try:
        others = remove_ros_args(args=argv)
    except _rclpy.RCLInvalidROSArgsError as error:
        raise ConfigurationError(_rcl_reason(error)) from None
    return others, params_files


def undeclared_parameters(node):
    """
    The parameter names given to ``node`` (params files, ``-p``, ``parameter_overrides``)
    that it does not declare, which rclpy ignores without a word.
    """
    return sorted(name for name in node._parameter_overrides if not node.has_parameter(name))


def configuration_warnings(node, params_files):
    """
    One line for each thing given to ``node`` that it ignores: a parameter it does not
    declare, and a section of ``params_files`` that names no node of the package.

    A params file is often shared by every node of a system, so a section for another node of
    the package (``reference`` while this is ``plant``, ``/cart2/plant`` while this is
    ``/cart1/plant``) is no mistake, nor is a wildcard. A section with this node's name in
    another namespace is warned about when no section names this node itself (``plant`` for
    a node started with ``-r __ns:=/cart1``).
    """
    name, full_name = node.get_name(), node.get_fully_qualified_name()
    warnings = []
    for parameter in undeclared_parameters(node):
        warning = f'unknown parameter {parameter!r} for {full_name} (not declared; ignored)'
        match = closest_name(parameter, node.list_parameters([], 0).names)
        warnings.append(warning + (f'; did you mean {match!r}?' if match else ''))
    sections = [(path, key) for path in params_files for key, _ in read_params_file(path)]
    named = any(section_matches(key, full_name) and '*' not in key for _, key in sections)
    for path, key in sections:
        base = key.rsplit('/', 1)[-1]
        if section_matches(key, full_name) or '*' in base:
            continue
        if base == name:
            if not named:
                warnings.append(f'params file {path}: section {key!r} is not for this node, '
                                f'{full_name} (ignored)')
        elif base not in NODE_NAMES:
            match = closest_name(base, {*NODE_NAMES, name})
            warnings.append(f'params file {path}: section {key!r} names no node of '
                            'tiny_decoupling (ignored)'
                            + (f'; did you mean {match!r}?' if match else ''))
    return warnings


def ensure_log_directory():
    """
    Give rcl a log directory when the environment names none.

    rcl logs under $ROS_LOG_DIR, else $ROS_HOME/log, else $HOME/.ros/log, and refuses to
    start without any of the three (``env -i``, a bare service unit): ROS_HOME is then the
    user's ~/.ros, with the home directory found as Python finds it without $HOME.
    """
    if any(os.environ.get(name) for name in ('ROS_LOG_DIR', 'ROS_HOME', 'HOME')):
        return
    home = os.path.expanduser('~')
    os.environ['ROS_HOME'] = os.path.join(home if home != '~' else tempfile.gettempdir(),
                                          '.ros')


TEARDOWN_TIMEOUT = 20.0  # s an executable may take to let go of its node and its context
# s a stopping node waits, at most, for its reliable subscribers to have what it published.
LAST_MESSAGES_TIMEOUT = 0.5


def deliver_last_messages(node):
    """
    Wait, up to LAST_MESSAGES_TIMEOUT in all, until every subscriber of the node's reliable
    publishers has acknowledged what they published.

    The middleware sends from a thread of its own, and a publisher destroyed drops what it
    has not sent: a plant's last steps, the controller's zero torque. Fast DDS acknowledges
    across processes on its writer heartbeat, so the wait often lasts the whole timeout.
    """
    deadline = time.monotonic() + LAST_MESSAGES_TIMEOUT
    # Node's own list of every publisher: a subclass may give ``publishers`` a meaning of its
    # own (the replayer's topic map).
    for publisher in list(Node.publishers.fget(node)):
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            break
        publisher.wait_for_all_acked(Duration(nanoseconds=int(remaining * 1e9)))


def arm_teardown_watchdog():
    """End the process in TEARDOWN_TIMEOUT s unless cancelled; False if there is no stderr."""
    try:
        faulthandler.dump_traceback_later(TEARDOWN_TIMEOUT, exit=True, file=sys.__stderr__)
    except (AttributeError, TypeError, ValueError):
        return False  # no file descriptor to write the stack to (inside a test harness)
    return True


def run(node_class, args=None):
    """
    Run one node as an executable until it is done, SIGINT, SIGTERM or SIGHUP; return the
    exit code.

    A node may expose ``done``, an rclpy Future it completes when its work is over (a plant
    that has run its ``duration``), and ``on_exit()``, called while the context is still up
    (a controller's last zero torque, a recorder closing its bag). A configuration error
    prints one line naming the parameter and exits with 2. A stop signal ends the run with
    exit code 0; a further one while it closes is ignored (see :mod:`.lifetime`), and the
    process ends with its parent if that parent said so.
    """
    ensure_log_directory()
    try:
        _, params_files = parse_ros_arguments(sys.argv if args is None else args)
    except ConfigurationError as error:
        print(f'error: {error}', file=sys.stderr)
        return 2
    # The signals are handled here rather than by rclpy, so that the context outlives them
    # and a node can still publish its last word.
    signals = StopSignals()
    end_with_parent()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = Future()

    def poll_signals():
        if signals.requested is not None and not stop.done():
            stop.set_result(signals.requested)

    node = executor = None
    try:
        try:
            node = node_class()
        except ConfigurationError as error:
            print(f'error: {error}', file=sys.stderr)
            return 2
        for warning in configuration_warnings(node, params_files):
            node.get_logger().warning(warning)
        # Python runs signal handlers only between bytecodes of the main thread, and the
        # executor waits in C++: this timer lets a pending handler run within 0.1 s, and
        # passes on what it asked for.
        node.create_timer(0.1, poll_signals, clock=Clock(clock_type=ClockType.STEADY_TIME))
        done = getattr(node, 'done', None)
        if done is not None:
            done.add_done_callback(lambda _: stop.done() or stop.set_result('done'))
        executor = make_executor()
        executor.add_node(node)
        while not stop.done():
            # EventsExecutor processes nothing when this is called without a timeout.
            executor.spin_until_future_complete(stop, timeout_sec=3600.0)
        if hasattr(node, 'on_exit'):
            node.on_exit()
        deliver_last_messages(node)
    except ExternalShutdownException:
        pass
    finally:
        # The executor lets go of the node before the node is destroyed: a node destroyed
        # while an EventsExecutor still holds it can leave the process spinning at exit.
        # Rarely it spins anyway, in rclpy's C++ (Node.destroy_node waiting for the node to be
        # out of use, holding the GIL): a watchdog outside Python ends the process then, with
        # exit code 1 and the stack on stderr, rather than leave it busy for good.
        watched = arm_teardown_watchdog()
        if executor is not None:
            executor.remove_node(node)
            executor.shutdown(timeout_sec=5.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        if watched:
            faulthandler.cancel_dump_traceback_later()
    return getattr(node, 'exit_code', 0)
