"""
Record ROS 2 topics to a rosbag2-compatible MCAP bag without rosbag2.

The recorder behaves like ``ros2 bag record`` on Jazzy, as far as this package needs it:

- It subscribes to a topic once a publisher of its type is in the graph (the graph is polled
  on a steady-clock timer), with the QoS rosbag2 adapts to the offers
  (:func:`tiny_decoupling.nodes.qos.adapted_qos`) and a deep queue so a burst is not dropped.
  The type is the one asked for (``--topics /odom:nav_msgs/msg/Odometry``) or else the first
  one offered; publishers of other types on the topic are warned about and left out of the
  QoS and the type hash, and never make the recorder give the topic up.
- Messages are taken raw and written as received (CDR); the log time is the node clock at
  receipt, so ``use_sim_time`` gives sim-time stamps like ``--use-sim-time``, the publish
  time the publisher's source timestamp, as rosbag2 Jazzy writes them.
- The publishers' offered QoS profiles and type hash go into the bag for ``ros2 bag play``.
- The bag is split into ``<name>_0.mcap``, ``<name>_1.mcap``, ... by size or duration, as
  ``--max-bag-size`` and ``--max-bag-duration`` of ``ros2 bag record`` do.
- The chunk in progress goes to the OS when it is full and at least every ``flush_period``
  seconds, so a recorder killed with SIGKILL loses at most that much; ``recorder --reindex``
  then repairs the bag (see docs/recording.md).

A write that fails (disk full, I/O error) stops the recording: the bag ends where it is on
disk, with ``metadata.yaml``, and the executable says so in one line and exits with 1.

A subscription whose queue overflows drops messages silently: the recorder counts these
drops from the publication sequence numbers (:mod:`tiny_decoupling.tools.drops`), writes the
numbers into the MCAP ``sequence`` field of each message, and logs the counts per topic
when it closes the bag.

rosbag2 loses what is published before its subscriptions match (ros2/rosbag2#1430):
start publishing only once :meth:`Recorder.matched_publishers` shows every topic matched.
"""

import argparse
import importlib
import inspect
from pathlib import Path
import sys
import time
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Set, Tuple, Union

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future

from tiny_decoupling.bags.bag_file import BagWriteError
from tiny_decoupling.bags.definitions import split_type_name
from tiny_decoupling.bags.layout import DEFAULT_CHUNK_SIZE
from tiny_decoupling.bags.reindex import reindex
from tiny_decoupling.bags.writer import BagWriter
from tiny_decoupling.nodes.qos import adapted_qos
from tiny_decoupling.nodes.session import run
from tiny_decoupling.tools.command_line import (
    node_factory, parse_command_line, say, topic_argument)
from tiny_decoupling.tools.drops import TopicStatistics

# Topics every ROS 2 process creates; recorded only when asked for by name.
EXCLUDED_TOPICS = frozenset({'/rosout', '/parameter_events'})
# Queue depth of each subscription: deep enough that a burst from a fast loop is not dropped.
QUEUE_DEPTH = 1000
# Period of the graph poll that finds new publishers, in seconds of steady time.
DISCOVERY_PERIOD = 0.1
# Default period (parameter flush_period) of the hand-overs of the chunk in progress to the OS.
FLUSH_PERIOD = 1.0
# The MCAP sequence field holds 32 bits of the 64-bit publication sequence number.
SEQUENCE_MASK = 0xFFFFFFFF

TopicSpec = Union[Mapping[str, Optional[str]], Iterable[str], None]


class _MessageCallback:
    """
    A raw subscription callback that also gets the message info, under every executor.

    rclpy calls a two-parameter callback with ``(message, message_info)``; the Jazzy
    EventsExecutor instead passes the pair as one argument, so a plain two-argument function
    fails there with ``SystemError: null argument to internal routine``. This callable
    declares two parameters, which makes rclpy take the message info, and accepts both forms.
    """

    __signature__ = inspect.Signature([
        inspect.Parameter('message', inspect.Parameter.POSITIONAL_ONLY),
        inspect.Parameter('message_info', inspect.Parameter.POSITIONAL_ONLY),
    ])

    def __init__(self, receive, topic: str):
        self._receive = receive
        self._topic = topic

    def __call__(self, *arguments) -> None:
        if len(arguments) == 1:
            arguments = arguments[0]
        data, info = arguments
        self._receive(self._topic, data, info)


def message_class(type_name: str):
    """Import the Python class of a message type ('nav_msgs/msg/Odometry'), or LookupError."""
    parts = type_name.split('/')
    if len(parts) != 3:
        raise LookupError(f'not a message type name: {type_name!r}')
    package, namespace, name = parts
    try:
        return getattr(importlib.import_module(f'{package}.{namespace}'), name)
    except (ImportError, AttributeError):
        raise LookupError(f'the Python interface of {type_name} is not installed') from None


def is_hidden(topic: str) -> bool:
    """Tell whether a topic is hidden (a name token starts with '_'), as ros2 bag skips them."""
    return any(token.startswith('_') for token in topic.split('/'))


class Recorder(Node):
    """
    A node that records topics to a rosbag2 MCAP bag.

    Parameters
    ----------
    out_dir : str or Path
        The bag directory to create (an existing non-empty one is refused).
    topics : dict of str to str, or iterable of str or (str, str) pairs, or None
        Topics to record, each with the type to record it as, or with None (or alone) to
        record it as the first type its publishers offer (a warning names any other type).
        A topic is subscribed once a publisher of its type appears, whatever else publishes
        on it.
        None records every topic that appears, except /rosout, /parameter_events and hidden
        topics. Names are resolved against the node's namespace and remappings.
    compression : {None, 'zstd'}
        MCAP chunk compression.
    max_bagfile_size : int
        Split the bag into a new file when the current one reaches this many bytes (0: never).
    max_bagfile_duration : float
        Split the bag when a message comes more than this many seconds after the first one of
        the current file (0: never).
    chunk_size : int
        Bytes of messages per MCAP chunk; a chunk is also ended every ``flush_period``.
    **kwargs
        Passed to ``rclpy.node.Node`` (``context=``, ``parameter_overrides=``, ...).

    """

    def __init__(self, out_dir, topics: TopicSpec = None, *, compression: Optional[str] = None,
                 max_bagfile_size: int = 0, max_bagfile_duration: float = 0.0,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, **kwargs):
        super().__init__('recorder', **kwargs)
        self._record_all = topics is None
        self._requested: Dict[str, Optional[str]] = {}
        try:
            if topics is not None:
                items = (topics.items() if isinstance(topics, Mapping) else (
                    (t, None) if isinstance(t, str) else t for t in topics))
                for name, type_name in items:
                    self._request(self.resolve_topic_name(name), type_name)
            self._bag = BagWriter(
                out_dir, compression=compression, chunk_size=chunk_size,
                max_bagfile_size=max_bagfile_size, max_bagfile_duration=max_bagfile_duration)
        except (OSError, ValueError):
            super().destroy_node()
            raise
        # The type recorded on each topic: the one asked for, else the first one offered.
        self._types: Dict[str, str] = {
            name: type_name for name, type_name in self._requested.items() if type_name}
        # Other types publishers offer on a recorded topic, as last seen (each is warned
        # about when it appears) and types whose Python interface is missing (warned once).
        self._other_types: Dict[str, Set[str]] = {}
        self._missing_types: Set[Tuple[str, str]] = set()
        self._subscriptions_by_topic = {}
        self._statistics: Dict[str, TopicStatistics] = {
            name: TopicStatistics() for name in self._requested}
        self._closed = False
        # Why recording stopped early: a write of the bag failed (disk full, I/O error). The
        # error is not raised out of the callback, where the EventsExecutor would log it with
        # its traceback: `done` completes instead, and on_exit raises it.
        self.failure: Optional[BagWriteError] = None
        self.done = Future()
        # `-p flush_period:=1` means the double it says, as on the package's nodes.
        given = self._parameter_overrides.get('flush_period')
        if given is not None and given.type_ == Parameter.Type.INTEGER:
            self._parameter_overrides['flush_period'] = Parameter(
                'flush_period', value=float(given.value))
        flush_period = self.declare_parameter(
            'flush_period', FLUSH_PERIOD, ParameterDescriptor(
                description='Seconds of wall time between hand-overs of the MCAP chunk in '
                            'progress to the OS (what a killed recorder can lose at most)',
                read_only=True,
                floating_point_range=[
                    FloatingPointRange(from_value=0.01, to_value=3600.0, step=0.0)],
            )).value
        # The log time is the node's clock at receipt: the wall clock (time.time_ns, what
        # rclpy's ROS clock reads then, for a fraction of its 2.4 us) unless use_sim_time.
        self._sim_time = self.get_parameter('use_sim_time').value
        self.add_post_set_parameters_callback(self._on_parameters)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._discovery_timer = self.create_timer(DISCOVERY_PERIOD, self._discover, clock=steady)
        self._flush_timer = self.create_timer(flush_period, self._flush, clock=steady)
        self._discover()

    @property
    def bag_directory(self) -> Path:
        """Return the bag directory written to."""
        return self._bag.directory

    @property
    def message_counts(self) -> Dict[str, int]:
        """Count the messages recorded per topic (requested topics start at 0)."""
        return {name: entry.recorded for name, entry in self._statistics.items()}

    @property
    def drop_counts(self) -> Dict[str, Optional[int]]:
        """
        Count the messages each topic's subscription is known to have lost since its first.

        None for a topic that had several publishers at once (their sequence numbers cannot
        be told apart) or a middleware that does not number its samples.
        """
        return {name: entry.dropped for name, entry in self._statistics.items()}

    @property
    def first_sequence_numbers(self) -> Dict[str, Optional[int]]:
        """Map each topic to the publication sequence number of its first message recorded."""
        return {name: entry.gaps.first for name, entry in self._statistics.items()}

    def report(self) -> List[str]:
        """Return one line per topic, messages recorded and dropped, as logged at close."""
        return [entry.report(name) for name, entry in self._statistics.items()]

    def matched_publishers(self) -> Dict[str, int]:
        """Count the publishers each recorded topic's subscription is matched with (or 0)."""
        matched = dict.fromkeys(self._requested, 0)
        for name, subscription in self._subscriptions_by_topic.items():
            matched[name] = subscription.get_publisher_count()
        return matched

    def close(self) -> None:
        """
        Stop recording and close the bag (``metadata.yaml`` written). Safe to call twice.

        A bag that cannot be closed (its disk is full) is ended as far as it can be, and the
        error kept in :attr:`failure`; :meth:`on_exit` raises it.
        """
        if self._closed:
            return
        self._stop()
        try:
            self._bag.close()
        except BagWriteError as error:
            self.failure = error
            return
        counts = self.message_counts
        lines = [
            f'closed bag {self._bag.directory} ({sum(counts.values())} messages on '
            f'{len(counts)} topics in {len(self._bag.paths)} files)', *self.report()]
        for line in lines:
            say(self, line)

    def on_exit(self) -> None:
        """Close the bag when the executable stops; raise the BagWriteError of a failed write."""
        self.close()
        if self.failure is not None:
            raise self.failure

    def _stop(self) -> None:
        self._closed = True
        for timer in (self._discovery_timer, self._flush_timer):
            timer.cancel()

    def _failed(self, error: BagWriteError) -> None:
        """Stop recording after a failed write (the bag has ended itself as far as it could)."""
        self._stop()
        self.failure = error
        self.done.set_result(str(error))

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()

    def _wanted(self, name: str) -> bool:
        if name in self._requested:
            return True
        return self._record_all and name not in EXCLUDED_TOPICS and not is_hidden(name)

    def _request(self, name: str, type_name: Optional[str]) -> None:
        """Note a topic to record and its type; refuse a type it cannot be recorded as."""
        if type_name is not None:
            try:
                type_name = '/'.join(split_type_name(type_name))
                message_class(type_name)
            except (LookupError, ValueError) as error:
                raise ValueError(f'cannot record {name} as {type_name}: {error}') from None
        asked = self._requested.get(name)
        if asked and type_name and asked != type_name:
            raise ValueError(f'{name} is asked for as {asked} and as {type_name}')
        self._requested[name] = type_name or asked

    def _discover(self) -> None:
        """
        Subscribe to every wanted topic once publishers of its recorded type are in the graph.

        A topic whose publishers offer several types is recorded as the type asked for, or
        else as the first type offered; publishers of other types are left out of the QoS and
        the type hash, and each other type is warned about when it appears. A topic is never
        given up: one whose only publishers offer another type is subscribed as soon as a
        publisher of its type appears.
        """
        if self._closed:
            return
        try:
            self._discover_topics()
        except BagWriteError as error:
            self._failed(error)

    def _discover_topics(self) -> None:
        for name, subscription in self._subscriptions_by_topic.items():
            if subscription.get_publisher_count() > 1:
                self._statistics[name].several_publishers = True
        for name, types in self.get_topic_names_and_types():
            if not self._wanted(name):
                continue
            recorded = self._types.get(name)
            if name in self._subscriptions_by_topic and (
                    set(types) == {recorded} and not self._other_types.get(name)):
                continue  # the usual case: subscribed, and no other type in sight
            publishers = self.get_publishers_info_by_topic(name)
            offered = {info.topic_type for info in publishers}
            if recorded is None:
                recorded = self._first_type(name, publishers)
                if recorded is None:
                    continue
                self._types[name] = recorded
            self._note_other_types(name, offered - {recorded})
            if name in self._subscriptions_by_topic:
                continue
            matching = [info for info in publishers if info.topic_type == recorded]
            if matching:
                self._subscribe(name, recorded, matching)

    def _first_type(self, name: str, publishers) -> Optional[str]:
        """
        Choose the type to record a topic as, from its first publishers whose type is installed.

        When several types come at once, the one most publishers offer (then by name).
        """
        offers: Dict[str, int] = {}
        for info in publishers:
            offers[info.topic_type] = offers.get(info.topic_type, 0) + 1
        installed = []
        for type_name in sorted(offers):
            try:
                message_class(type_name)
            except LookupError as error:
                if (name, type_name) not in self._missing_types:
                    self._missing_types.add((name, type_name))
                    self.get_logger().warning(f'not recording {name} as {type_name}: {error}')
                continue
            installed.append(type_name)
        # max() keeps the first of equals: by name among those most publishers offer.
        return max(installed, key=offers.__getitem__) if installed else None

    def _note_other_types(self, name: str, others: Set[str]) -> None:
        """Warn of each type other than the recorded one that publishers of a topic now offer."""
        recorded = self._types[name]
        why = ('the type asked for' if self._requested.get(name)
               else f'the first type seen; name the type with --topics {name}:TYPE')
        for type_name in sorted(others - self._other_types.get(name, set())):
            self.get_logger().warning(
                f'a publisher of {name} offers {type_name}: recording only the publishers '
                f'of {recorded} ({why})')
        self._other_types[name] = others

    def _subscribe(self, name: str, type_name: str, publishers) -> None:
        """Subscribe to a topic as ``type_name``; ``publishers`` are those offering that type."""
        msg_type = message_class(type_name)
        hashes = {str(info.topic_type_hash) for info in publishers}
        self._bag.add_topic(
            name, type_name, [info.qos_profile for info in publishers],
            type_description_hash=hashes.pop() if len(hashes) == 1 else None)
        statistics = self._statistics.setdefault(name, TopicStatistics())
        statistics.several_publishers = len(publishers) > 1
        self._subscriptions_by_topic[name] = self.create_subscription(
            msg_type, name, _MessageCallback(self._on_message, name),
            adapted_qos(publishers, QUEUE_DEPTH), raw=True)
        self.get_logger().info(f'recording {name} ({type_name})')

    def _on_parameters(self, parameters) -> None:
        for parameter in parameters:
            if parameter.name == 'use_sim_time':
                self._sim_time = parameter.value

    def _on_message(self, topic: str, data: bytes, info: Mapping) -> None:
        if self._closed:
            return
        log_time = self.get_clock().now().nanoseconds if self._sim_time else time.time_ns()
        sequence = info.get('publication_sequence_number')
        statistics = self._statistics[topic]
        statistics.gaps.add(sequence)
        try:
            self._bag.write(
                topic, data, log_time, info.get('source_timestamp') or None,
                sequence=(sequence or 0) & SEQUENCE_MASK)
        except BagWriteError as error:
            self._failed(error)
            return
        statistics.recorded += 1

    def _flush(self) -> None:
        if self._closed:
            return
        try:
            self._bag.flush()
        except BagWriteError as error:
            self._failed(error)


def parse_arguments(argv: Sequence[str]) -> argparse.Namespace:
    """Parse the command line of ``recorder`` (ROS arguments removed)."""
    parser = argparse.ArgumentParser(
        prog='recorder',
        description='Record ROS 2 topics to a rosbag2-compatible MCAP bag directory, or '
                    'repair a bag whose recorder was killed.')
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument(
        '--topics', nargs='+', metavar='TOPIC[:TYPE]', type=topic_argument,
        help='topics to record, each as the type given (e.g. /odom:nav_msgs/msg/Odometry) '
             'or, without one, as the first type its publishers offer')
    which.add_argument(
        '--all', action='store_true',
        help='record every topic that appears, except /rosout and /parameter_events')
    which.add_argument(
        '--reindex', metavar='BAG',
        help='repair the bag directory BAG of a killed recorder: complete its cut-short '
             '.mcap files and write metadata.yaml (what ros2 bag reindex does), then exit')
    parser.add_argument('--out', help='bag directory to create (required to record)')
    parser.add_argument(
        '--max-duration', type=float, default=0.0, metavar='S',
        help='split the bag into a new file after S seconds of messages (0: never)')
    parser.add_argument(
        '--max-size', type=int, default=0, metavar='BYTES',
        help='split the bag into a new file when the current one reaches BYTES (0: never, '
             'else at least 1024)')
    parser.add_argument(
        '--compression', choices=['none', 'zstd'], default='none',
        help='MCAP chunk compression (default: none)')
    options = parser.parse_args(argv)
    if options.reindex is None and options.out is None:
        parser.error('--out is required to record')
    return options


def reindex_main(bag_dir) -> int:
    """Repair a killed recorder's bag and say what it holds; return the exit code."""
    try:
        info = reindex(bag_dir)
    except (FileNotFoundError, NotADirectoryError, ValueError) as error:
        print(f'error: {error}', file=sys.stderr)
        return 2
    except OSError as error:
        print(f'recorder: {error}; no file is left half-written', file=sys.stderr)
        return 1
    print(f'reindexed {bag_dir}: {info["message_count"]} messages in '
          f'{len(info["relative_file_paths"])} files, metadata.yaml written')
    for entry in info['topics_with_message_count']:
        print(f'  {entry["topic_metadata"]["name"]}: {entry["message_count"]}')
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """
    Run the recorder until SIGINT, SIGTERM or SIGHUP, then close the bag (or reindex a bag).

    ``argv`` is the arguments without the program name (default: ``sys.argv[1:]``).
    """
    options, arguments = parse_command_line(argv, parse_arguments)
    if options is None:
        return 2
    if options.reindex is not None:
        return reindex_main(options.reindex)

    make_recorder = node_factory(
        Recorder, options.out, None if options.all else options.topics,
        compression=None if options.compression == 'none' else options.compression,
        max_bagfile_size=options.max_size, max_bagfile_duration=options.max_duration)
    try:
        return run(make_recorder, arguments)
    except BagWriteError as error:
        print(f'recorder: {error}', file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
