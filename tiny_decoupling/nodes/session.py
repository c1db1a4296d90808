"""
How an executable runs its nodes: arguments, executor, signals, last messages and teardown.

:func:`run` is the ``main`` of every node executable. The tools that run nodes of their own
(sim, the benchmarks) open a :func:`ros_session`, the same context, executor and teardown
under the watchdog, and check their arguments with :func:`parse_ros_arguments`.
"""

from contextlib import contextmanager
import faulthandler
import os
import re
import sys
import tempfile
import time
from typing import Callable, Iterator, List, Optional, Sequence, Tuple

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from rclpy.utilities import get_default_context, remove_ros_args

from tiny_decoupling.nodes.composition import (
    closest_name, NODE_NAMES, ParamsFileError, read_params_file, section_matches)
from tiny_decoupling.nodes.lifetime import end_with_parent, StopSignals
from tiny_decoupling.nodes.runtime import ConfigurationError

TEARDOWN_TIMEOUT = 20.0  # s an executable may take to let go of its node and its context
# s a stopping node waits, at most, for its reliable subscribers to have what it published.
LAST_MESSAGES_TIMEOUT = 0.5
# s of one spin: EventsExecutor processes nothing when spun without a timeout.
SPIN_SLICE = 3600.0


def make_executor(context: Optional[Context] = None) -> Executor:
    """Return an EventsExecutor, or a SingleThreadedExecutor if TINY_DECOUPLING_EXECUTOR=single."""
    if os.environ.get('TINY_DECOUPLING_EXECUTOR', 'events') == 'single':
        return SingleThreadedExecutor(context=context)
    from rclpy.experimental import EventsExecutor
    return EventsExecutor(context=context)


def _ros_arguments(argv: Sequence[str]) -> List[str]:
    """Return the ROS arguments of ``argv``: those after each ``--ros-args``, up to a ``--``."""
    arguments, inside = [], False
    for argument in argv:
        if argument == '--ros-args':
            inside = True
        elif argument == '--':
            inside = False
        elif inside:
            arguments.append(argument)
    return arguments


def _rcl_reason(error: Exception) -> str:
    """Return the one-line reason of rcl's refusal of ROS arguments, without source locations."""
    text = re.sub(r', at \S+:\d+', '', str(error))
    text = text.removeprefix('Failed to parse ROS arguments: ')
    said_twice = re.fullmatch(r"Couldn't parse params file: '--params-file (.*)'\. Error: (.*)",
                              text)
    return f'params file {said_twice[1]}: {said_twice[2]}' if said_twice else text


def parse_ros_arguments(argv: Sequence[str]) -> Tuple[List[str], List[str]]:
    """
    Check the ROS arguments of ``argv``; return the other arguments and the params files.

    ``argv`` is a command line with the program name first, as ``sys.argv``. rcl refuses a
    bad ROS argument with an RCLError that rclpy.init raises as a traceback (after logging a
    line of its own), and some of its reasons say little ("error not set" for ``-p mass:=``).
    This checks the params files and ``-p`` rules first, then lets rcl parse the rest;
    raises ConfigurationError with one line that names the argument or the file.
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


def undeclared_parameters(node: Node) -> List[str]:
    """
    Return the parameters given to ``node`` that it does not declare, which rclpy ignores.

    The names come from params files, ``-p`` and ``parameter_overrides``; sorted.
    """
    return sorted(name for name in node._parameter_overrides if not node.has_parameter(name))


def configuration_warnings(node: Node, params_files: Sequence[str]) -> List[str]:
    """
    Return one line for each thing given to ``node`` that it ignores.

    That is a parameter it does not declare, and a section of ``params_files`` that names no
    node of the package. A params file is often shared by every node of a system, so a
    section for another node of the package (``reference`` while this is ``plant``,
    ``/cart2/plant`` while this is ``/cart1/plant``) is no mistake, nor is a wildcard. A
    section with this node's name in another namespace is warned about when no section names
    this node itself (``plant`` for a node started with ``-r __ns:=/cart1``).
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


def ensure_log_directory() -> None:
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


def deliver_last_messages(node: Node) -> None:
    """
    Wait until every subscriber of the node's reliable publishers has what they published.

    The wait lasts LAST_MESSAGES_TIMEOUT in all, at most. The middleware sends from a thread
    of its own, and a publisher destroyed drops what it has not sent: a plant's last steps,
    the controller's zero torque. Fast DDS acknowledges across processes on its writer
    heartbeat, so the wait often lasts the whole timeout.
    """
    deadline = time.monotonic() + LAST_MESSAGES_TIMEOUT
    # Node's own list of every publisher: a subclass may give ``publishers`` a meaning of its
    # own (the replayer's topic map).
    for publisher in list(Node.publishers.fget(node)):
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            break
        publisher.wait_for_all_acked(Duration(nanoseconds=int(remaining * 1e9)))


def arm_teardown_watchdog() -> bool:
    """End the process in TEARDOWN_TIMEOUT s unless cancelled; return False without a stderr."""
    try:
        faulthandler.dump_traceback_later(TEARDOWN_TIMEOUT, exit=True, file=sys.__stderr__)
    except (AttributeError, TypeError, ValueError):
        return False  # no file descriptor to write the stack to (inside a test harness)
    return True


class Session:
    """An initialised rclpy context, the executor that spins its nodes, and their teardown."""

    def __init__(self, context: Context, executor: Executor):
        self.context = context
        self.executor = executor
        self.nodes: List[Node] = []

    def add(self, node: Node) -> Node:
        """Spin ``node`` on the session's executor until the session closes; return it."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_until_done(self, future: Future, timeout: Optional[float] = None,
                        slice_sec: float = SPIN_SLICE) -> bool:
        """
        Spin until ``future`` is done or ``timeout`` s have passed; return whether it is done.

        The executor waits in C++ for ``slice_sec`` at a time: Python runs a pending signal
        handler (a KeyboardInterrupt) only in between.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while not future.done():
            remaining = slice_sec if deadline is None else deadline - time.monotonic()
            if remaining <= 0.0:
                break
            self.executor.spin_until_future_complete(
                future, timeout_sec=min(slice_sec, remaining))
        return future.done()

    def close(self) -> None:
        """
        Let go of the nodes, destroy them (last added first) and shut the context down.

        The executor lets go of the nodes before they are destroyed: a node destroyed while
        an EventsExecutor still holds it can leave the process spinning at exit. Rarely it
        spins anyway, in rclpy's C++ (Node.destroy_node waiting for the node to be out of
        use, holding the GIL): a watchdog outside Python ends the process then, with exit
        code 1 and the stack on stderr, rather than leave it busy for good.
        """
        watched = arm_teardown_watchdog()
        try:
            for node in self.nodes:
                self.executor.remove_node(node)
            self.executor.shutdown(timeout_sec=5.0)
            for node in reversed(self.nodes):
                node.destroy_node()
            # rclpy's default context is replaced by a fresh one once shut down this way.
            rclpy.try_shutdown(
                context=None if self.context is get_default_context() else self.context)
        finally:
            if watched:
                faulthandler.cancel_dump_traceback_later()


@contextmanager
def ros_session(args: Optional[List[str]] = None, context: Optional[Context] = None,
                executor: Callable[..., Executor] = make_executor) -> Iterator[Session]:
    """
    Initialise ``context`` (a fresh one if None) without rclpy's signal handlers; yield it.

    rcl reads the ROS arguments of ``args`` (program name first), and ``executor`` makes the
    session's executor. The caller handles the stop signals (a StopSignals made before the
    session opens), so that the context outlives them and the nodes can still say their last
    word. The process ends with its parent if that parent said so. On exit the session
    closes (:meth:`Session.close`).
    """
    ensure_log_directory()
    end_with_parent()
    context = Context() if context is None else context
    rclpy.init(args=args, context=context, signal_handler_options=SignalHandlerOptions.NO)
    session = Session(context, executor(context=context))
    try:
        yield session
    finally:
        session.close()


def run(node_class: Callable[[], Node], args: Optional[List[str]] = None) -> int:
    """
    Run one node as an executable until it is done, SIGINT, SIGTERM or SIGHUP.

    ``node_class`` makes the node on rclpy's default context; rcl reads the ROS arguments of
    ``args`` (``sys.argv`` if None; the program name first or not, alike). A node may expose
    ``done``, an rclpy Future it completes when its work is over (a plant that has run its
    ``duration``), and ``on_exit()``, called while the context is still up (a controller's
    last zero torque, a recorder closing its bag). A configuration error prints one line
    naming the parameter and exits with 2. A stop signal ends the run with exit code 0; a
    further one while it closes is ignored (see :mod:`.lifetime`). Returns the node's
    ``exit_code`` if it has one, else 0.
    """
    try:
        _, params_files = parse_ros_arguments(sys.argv if args is None else args)
    except ConfigurationError as error:
        print(f'error: {error}', file=sys.stderr)
        return 2
    signals, stop, node = StopSignals(), Future(), None

    def poll_signals() -> None:
        if signals.requested is not None and not stop.done():
            stop.set_result(signals.requested)

    with ros_session(args, context=get_default_context()) as session:
        try:
            node = session.add(node_class())
        except ConfigurationError as error:
            print(f'error: {error}', file=sys.stderr)
            return 2
        for warning in configuration_warnings(node, params_files):
            node.get_logger().warning(warning)
        # Python runs signal handlers only between bytecodes of the main thread, and the
        # executor waits in C++: this timer lets a pending handler run within 0.1 s, and
        # passes on what it asked for.
        node.create_timer(0.1, poll_signals, clock=Clock(clock_type=ClockType.STEADY_TIME))
        if getattr(node, 'done', None) is not None:
            node.done.add_done_callback(lambda _: stop.done() or stop.set_result('done'))
        try:
            session.spin_until_done(stop)
            if hasattr(node, 'on_exit'):
                node.on_exit()
            deliver_last_messages(node)
        except ExternalShutdownException:
            pass
    return getattr(node, 'exit_code', 0)
