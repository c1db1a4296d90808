"""
Record ROS 2 topics to a rosbag2-compatible MCAP bag without rosbag2.

The recorder behaves like ``ros2 bag record`` on Jazzy, as far as this package needs it:

- It subscribes to a topic once a publisher of it is in the graph (the graph is polled on a
  steady-clock timer), with the QoS rosbag2 adapts to the offers: reliable unless every
  publisher is best-effort, transient-local if every publisher is, and a deep queue so a
  burst is not dropped.
- Messages are taken raw and written as received (CDR); the log time is the node clock at
  receipt, so ``use_sim_time`` gives sim-time stamps like ``--use-sim-time``.
- The publishers' offered QoS profiles and type hash go into the bag for ``ros2 bag play``.

rosbag2 loses what is published before its subscriptions match (ros2/rosbag2#1430):
start publishing only once :meth:`Recorder.matched_publishers` shows every topic matched.
"""

import argparse
import importlib
import sys
from typing import Dict, Iterable, Mapping, Optional, Union

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args

from tiny_decoupling.bag import BagWriter
from tiny_decoupling.node_runtime import ConfigurationError, run

# Topics every ROS 2 process creates; recorded only when asked for by name.
EXCLUDED_TOPICS = frozenset({'/rosout', '/parameter_events'})
# Queue depth of each subscription: deep enough that a burst from a fast loop is not dropped.
QUEUE_DEPTH = 1000
# Period of the graph poll that finds new publishers, in seconds of steady time.
DISCOVERY_PERIOD = 0.1
# Default period at which the chunk in progress is handed to the OS, in seconds of steady
# time (parameter flush_period).
FLUSH_PERIOD = 1.0

TopicSpec = Union[Mapping[str, Optional[str]], Iterable[str], None]


def message_class(type_name: str):
    """
    Import the Python class of a message type such as 'nav_msgs/msg/Odometry'.

    Raises
    ------
    LookupError
        If the type's Python package is not installed.

    """
    parts = type_name.split('/')
    if len(parts) != 3:
        raise LookupError(f'not a message type name: {type_name!r}')
    package, namespace, name = parts
    try:
        return getattr(importlib.import_module(f'{package}.{namespace}'), name)
    except (ImportError, AttributeError):
        raise LookupError(f'the Python interface of {type_name} is not installed') from None


def is_hidden(topic: str) -> bool:
    """
    Tell whether a topic is hidden (a name token starts with '_'), as ros2 bag skips them.
    """
    return any(token.startswith('_') for token in topic.split('/'))


def adapted_qos(publishers) -> QoSProfile:
    """
    Choose a subscription QoS that matches every offer, as rosbag2's adapt_request_to_offers.
    """
    profiles = [info.qos_profile for info in publishers]
    reliable = bool(profiles) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in profiles)
    transient_local = bool(profiles) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=QUEUE_DEPTH,
        reliability=(
            ReliabilityPolicy.RELIABLE if reliable or not profiles
            else ReliabilityPolicy.BEST_EFFORT),
        durability=(
            DurabilityPolicy.TRANSIENT_LOCAL if transient_local else DurabilityPolicy.VOLATILE),
    )


class Recorder(Node):
    """
    A node that records topics to a rosbag2 MCAP bag.

    Parameters
    ----------
    out_dir : str or Path
        The bag directory to create (an existing non-empty one is refused).
    topics : dict of str to str, or iterable of str, or None
        Topics to record, each with its type, or with None to take the type from the graph.
        None records every topic that appears, except /rosout, /parameter_events and hidden
        topics. Names are resolved against the node's namespace and remappings.
    compression : {None, 'zstd'}
        MCAP chunk compression.
    **kwargs
        Passed to ``rclpy.node.Node`` (``context=``, ``parameter_overrides=``, ...).

    """

    def __init__(self, out_dir, topics: TopicSpec = None, *, compression: Optional[str] = None,
                 **kwargs):
        super().__init__('recorder', **kwargs)
        self._record_all = topics is None
        self._requested: Dict[str, Optional[str]] = {}
        if topics is not None:
            items = topics.items() if isinstance(topics, Mapping) else ((t, None) for t in topics)
            for name, type_name in items:
                self._requested[self.resolve_topic_name(name)] = type_name
        try:
            self._bag = BagWriter(out_dir, compression=compression)
        except (OSError, ValueError):
            super().destroy_node()
            raise
        self._subscriptions_by_topic = {}
        self._counts: Dict[str, int] = {name: 0 for name in self._requested}
        self._skipped = set()
        self._closed = False
        flush_period = self.declare_parameter(
            'flush_period', FLUSH_PERIOD, ParameterDescriptor(
                description='Seconds of wall time between hand-overs of the MCAP chunk in '
                            'progress to the OS (what a killed recorder can lose at most)',
                read_only=True,
                floating_point_range=[
                    FloatingPointRange(from_value=0.01, to_value=3600.0, step=0.0)],
            )).value
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._discovery_timer = self.create_timer(DISCOVERY_PERIOD, self._discover, clock=steady)
        self._flush_timer = self.create_timer(flush_period, self._flush, clock=steady)
        self._discover()

    @property
    def bag_directory(self):
        """The bag directory written to."""
        return self._bag.directory

    @property
    def message_counts(self) -> Dict[str, int]:
        """Count the messages recorded per topic (requested topics start at 0)."""
        return dict(self._counts)

    def matched_publishers(self) -> Dict[str, int]:
        """
        Count the publishers each recorded topic's subscription is matched with.

        Requested topics not subscribed yet (no publisher seen) count 0.
        """
        matched = {name: 0 for name in self._requested}
        for name, subscription in self._subscriptions_by_topic.items():
            matched[name] = subscription.get_publisher_count()
        return matched

    def close(self) -> None:
        """
        Stop recording and close the bag (``metadata.yaml`` written). Safe to call twice.
        """
        if self._closed:
            return
        self._closed = True
        for timer in (self._discovery_timer, self._flush_timer):
            timer.cancel()
        self._bag.close()
        report = (
            f'closed bag {self._bag.directory} '
            f'({sum(self._counts.values())} messages on {len(self._counts)} topics)')
        if self.context.ok():
            self.get_logger().info(report)
        else:
            # After shutdown the logger would fail to publish to /rosout.
            print(f'[recorder] {report}', file=sys.stderr)

    def on_exit(self) -> None:
        """
        Close the bag when the executable stops (node_runtime.run calls this).
        """
        self.close()

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()

    def _wanted(self, name: str) -> bool:
        if name in self._requested:
            return True
        return self._record_all and name not in EXCLUDED_TOPICS and not is_hidden(name)

    def _discover(self) -> None:
        """
        Subscribe to every wanted topic that has publishers and no subscription yet.
        """
        if self._closed:
            return
        for name, types in self.get_topic_names_and_types():
            if name in self._subscriptions_by_topic or name in self._skipped:
                continue
            if not self._wanted(name):
                continue
            publishers = self.get_publishers_info_by_topic(name)
            if not publishers:
                continue
            self._subscribe(name, types, publishers)

    def _skip(self, name: str, reason: str) -> None:
        self._skipped.add(name)
        self.get_logger().error(f'not recording {name}: {reason}')

    def _subscribe(self, name: str, types, publishers) -> None:
        expected = self._requested.get(name)
        offered = sorted({info.topic_type for info in publishers})
        if len(offered) != 1:
            self._skip(name, f'publishers offer several types {offered}')
            return
        type_name = offered[0]
        if expected is not None and expected != type_name:
            self._skip(name, f'publishers offer {type_name}, not the requested {expected}')
            return
        try:
            msg_type = message_class(type_name)
        except LookupError as error:
            self._skip(name, str(error))
            return
        hashes = {str(info.topic_type_hash) for info in publishers}
        self._bag.add_topic(
            name, type_name, [info.qos_profile for info in publishers],
            type_description_hash=hashes.pop() if len(hashes) == 1 else None)
        self._counts.setdefault(name, 0)
        self._subscriptions_by_topic[name] = self.create_subscription(
            msg_type, name, lambda data, topic=name: self._on_message(topic, data),
            adapted_qos(publishers), raw=True)
        self.get_logger().info(f'recording {name} ({type_name})')

    def _on_message(self, topic: str, data: bytes) -> None:
        if self._closed:
            return
        self._bag.write(topic, data, self.get_clock().now().nanoseconds)
        self._counts[topic] += 1

    def _flush(self) -> None:
        if not self._closed:
            self._bag.flush()


def parse_arguments(argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog='recorder',
        description='Record ROS 2 topics to a rosbag2-compatible MCAP bag directory.')
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument(
        '--topics', nargs='+', metavar='TOPIC',
        help='topics to record (types are taken from the graph)')
    which.add_argument(
        '--all', action='store_true',
        help='record every topic that appears, except /rosout and /parameter_events')
    parser.add_argument('--out', required=True, help='bag directory to create')
    parser.add_argument(
        '--compression', choices=['zstd'], default=None, help='MCAP chunk compression')
    return parser.parse_args(argv)


def main(args=None) -> int:
    """
    Run the recorder until SIGINT or SIGTERM, then close the bag.
    """
    argv = sys.argv if args is None else args
    options = parse_arguments(remove_ros_args(args=argv)[1:])

    def make_recorder():
        try:
            return Recorder(options.out, None if options.all else options.topics,
                            compression=options.compression)
        except (FileExistsError, ValueError) as error:
            raise ConfigurationError(str(error)) from None

    return run(make_recorder, argv)


if __name__ == '__main__':
    sys.exit(main())
