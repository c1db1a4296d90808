"""
How an executable runs its nodes: arguments, executor, signals, last messages and teardown.

:func:`run` is the ``main`` of every node executable; the tools that run nodes of their own
(sim, replay, the recorder, the benchmarks) use the same executor, argument checks and
teardown watchdog.
"""

import faulthandler
import os
import re
import sys
import tempfile
import time

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from rclpy.utilities import remove_ros_args

from tiny_decoupling.nodes.composition import (
    closest_name, NODE_NAMES, ParamsFileError, read_params_file, section_matches)
from tiny_decoupling.nodes.lifetime import end_with_parent, StopSignals
from tiny_decoupling.nodes.runtime import ConfigurationError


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
