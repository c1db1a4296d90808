"""
The command lines of the tools that run a node (recorder, replay): arguments and topics.

A tool's own arguments are parsed once its ROS arguments (after ``--ros-args``) are checked
and taken out; the whole command line then goes to :func:`tiny_decoupling.nodes.session.run`.
"""

from argparse import ArgumentTypeError, Namespace
import sys
from typing import Any, Callable, List, Optional, Sequence, Tuple

from rclpy.node import Node

from tiny_decoupling.nodes.runtime import check_topic_name, ConfigurationError
from tiny_decoupling.nodes.session import parse_ros_arguments


def parse_command_line(argv: Optional[Sequence[str]],
                       parse: Callable[[List[str]], Namespace]) -> Tuple[Optional[Namespace],
                                                                         List[str]]:
    """
    Parse the command line of a tool: its ROS arguments checked, then its own with ``parse``.

    ``argv`` is without the program name (None: ``sys.argv[1:]``). Returns what ``parse``
    returned (None when a ROS argument was refused, as said on stderr) and the command line,
    the program name first, for :func:`tiny_decoupling.nodes.session.run`.
    """
    command_line = [sys.argv[0], *(sys.argv[1:] if argv is None else argv)]
    try:
        others, _ = parse_ros_arguments(command_line)
    except ConfigurationError as error:
        print(f'error: {error}', file=sys.stderr)
        return None, command_line
    return parse(others[1:]), command_line


def topic_argument(text: str) -> Tuple[str, Optional[str]]:
    """Split a ``--topics`` item, ``TOPIC`` or ``TOPIC:TYPE``, into (topic, type or None)."""
    name, colon, type_name = text.partition(':')
    if not name or (colon and not type_name):
        raise ArgumentTypeError(
            f'{text!r} is not TOPIC or TOPIC:TYPE (e.g. /odom:nav_msgs/msg/Odometry)')
    try:
        check_topic_name('TOPIC', name)
    except ValueError as error:
        raise ArgumentTypeError(str(error)) from None
    return name, type_name or None


def absolute_topic(name: str) -> str:
    """Return a topic name as the bag stores it, with its leading '/'."""
    return name if name.startswith('/') else '/' + name


def parse_remap(rule: str) -> Tuple[str, str]:
    """Split a 'FROM:=TO' remapping rule, or raise ValueError."""
    source, separator, target = rule.partition(':=')
    if not separator or not source or not target:
        raise ValueError(f'a remapping is FROM:=TO, not {rule!r}')
    check_topic_name('FROM', source)
    check_topic_name('TO', target)
    return source, target


def node_factory(node_class: Callable[..., Node], *args: Any,
                 **kwargs: Any) -> Callable[[], Node]:
    """
    Return what :func:`~tiny_decoupling.nodes.session.run` makes the tool's node with.

    The node is ``node_class(*args, **kwargs)``; what it refuses (ValueError, LookupError,
    OSError) is a ConfigurationError, which run() says in one line.
    """
    def make() -> Node:
        try:
            return node_class(*args, **kwargs)
        except (ValueError, LookupError, OSError) as error:
            raise ConfigurationError(str(error)) from None

    return make


def say(node: Node, text: str) -> None:
    """Log ``text``, or print it to stderr once the context is down (no /rosout then)."""
    if node.context.ok():
        node.get_logger().info(text)
    else:
        print(f'[{node.get_name()}] {text}', file=sys.stderr)
