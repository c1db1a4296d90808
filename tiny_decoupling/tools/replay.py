"""
Replay a rosbag2 MCAP bag: republish its recorded messages as ``ros2 bag play`` does.

- The serialized (CDR) bytes are published as recorded, with their recorded spacing: message
  i is due at ``t0 + (log_time_i - window_start) / rate`` on the steady clock. Every deadline
  is computed from the same start ``t0``, so lateness never accumulates. A one-shot
  steady-clock timer, made for each wait, fires ``WAKE_EARLY`` before the deadline and the
  last stretch is a busy wait: that takes the executor's wake-up jitter (~0.1-0.5 ms) out of
  the spacing. (Re-arming one timer with a new period and ``reset()`` instead makes
  EventsExecutor in these wheels call it every ~10 us once other nodes keep it busy.)
- Each topic is published with the QoS it was recorded with, adapted as rosbag2 play does
  (:func:`tiny_decoupling.nodes.qos.playback_qos`).
- ``/clock`` (rosgraph_msgs/Clock, the bag's time) is published at a steady rate with
  ``clock_frequency`` and right before each message of ``clock_topics``, reliable so that
  best-effort and reliable subscribers both match. A ``/clock`` topic in the bag is not
  replayed then.
- Playback starts once every publisher is matched with ``wait_for_subscribers``
  subscriptions (default 0: at once, as ``ros2 bag play``). A replay cannot know who is
  listening; with 0, messages published before a subscriber has matched are lost to it.
- Every message of the bag's files is replayed, in log-time order across them: the bag's
  start, span, counts and topics are what the files hold
  (:func:`tiny_decoupling.bags.consistency.checked_metadata`), and where ``metadata.yaml``
  says otherwise that is a warning naming both. A type named the old way (``pkg/Type``) is
  read as ``pkg/msg/Type``, as rosbag2 reads it.
- The window is read ahead (:class:`tiny_decoupling.bags.playback.ReadAhead`).
"""

import argparse
from array import array
import math
import sys
import time
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMessage

from tiny_decoupling.bags.consistency import checked_metadata
from tiny_decoupling.bags.playback import (
    BUFFER_BYTES, BUFFER_MESSAGES, ReadAhead, timing_summary, window)
from tiny_decoupling.bags.qos import NANOSECONDS_PER_SECOND
from tiny_decoupling.bags.reader import check_mcap_bag
from tiny_decoupling.nodes.messages import time_from_ns
from tiny_decoupling.nodes.qos import CLOCK_QOS, PLAYBACK_DEPTH, playback_qos
from tiny_decoupling.nodes.runtime import StartGate
from tiny_decoupling.nodes.session import run
from tiny_decoupling.tools.command_line import (
    absolute_topic, node_factory, parse_command_line, parse_remap, say)
from tiny_decoupling.tools.recorder import message_class

CLOCK_TOPIC = '/clock'
# Default rate of /clock with --clock and no value (Hz).
CLOCK_FREQUENCY = 100.0
# The deadline timer fires this early; the rest of the wait is a busy wait (ns).
WAKE_EARLY = 500_000
# The longest a replay sleeps before it looks at the clock again, in ns.
LONGEST_WAIT = 1_000_000_000
# Retry period when the read-ahead thread has fallen behind playback (ns).
UNDERRUN_RETRY = 1_000_000
# Time given to reliable subscribers to acknowledge the last messages at the end (s).
ACK_TIMEOUT = 0.5
# A loop over messages that all have the same time repeats at this period (ns).
MINIMUM_LAP = 1_000_000


def _remap_arguments(remap: Iterable[str],
                     cli_args: Optional[Sequence[str]]) -> Optional[List[str]]:
    """Return the node's ``cli_args`` with the remapping rules of ``remap`` added."""
    rules = [parse_remap(rule) for rule in remap]
    arguments = list(cli_args or [])
    if rules:
        arguments += ['--ros-args'] + [
            item for source, target in rules for item in ('-r', f'{source}:={target}')]
    return arguments or None


class Replayer(Node):
    """
    A node that republishes the messages of a rosbag2 MCAP bag with their recorded timing.

    Parameters
    ----------
    bag : str or Path
        A bag directory or one ``.mcap`` file.
    rate : float
        Playback speed: spacing is divided by it.
    loop : bool
        Start again after the last message, indefinitely.
    clock_frequency : float, optional
        Publish /clock (the bag's time) at this rate (Hz) during playback.
    clock_topics : iterable of str
        Publish /clock with a message's time right before each message of these topics.
    topics : iterable of str, optional
        Replay only these topics (bag names); all when None.
    remap : iterable of str
        'FROM:=TO' rules (ROS remapping syntax), applied to the replayed topics and /clock.
    start_offset : float
        Start this many seconds of bag time after the bag's start.
    duration : float, optional
        Replay this many seconds of bag time (messages at the very end included).
    wait_for_subscribers : int
        Start only once every publisher is matched with this many subscriptions.
    qos_depth : int
        History depth of every replayed topic (rosbag2 play's is 10). A reliable keep-last
        publisher drops what its subscribers have not acknowledged beyond this depth.
    buffer_messages, buffer_bytes : int
        Bounds of the read-ahead buffer.
    **kwargs
        Passed to ``rclpy.node.Node`` (``context=``, ...).

    """

    def __init__(self, bag, *, rate: float = 1.0, loop: bool = False,
                 clock_frequency: Optional[float] = None, clock_topics: Iterable[str] = (),
                 topics: Optional[Iterable[str]] = None, remap: Iterable[str] = (),
                 start_offset: float = 0.0, duration: Optional[float] = None,
                 wait_for_subscribers: int = 0, qos_depth: int = PLAYBACK_DEPTH,
                 buffer_messages: int = BUFFER_MESSAGES,
                 buffer_bytes: int = BUFFER_BYTES, **kwargs):
        _check_options(rate, clock_frequency, start_offset, duration, wait_for_subscribers,
                       qos_depth)
        super().__init__(
            'replay', cli_args=_remap_arguments(remap, kwargs.pop('cli_args', None)), **kwargs)
        self._rate = float(rate)
        self._loop = bool(loop)
        self._clock_topics = {absolute_topic(t) for t in clock_topics}
        publishes_clock = clock_frequency is not None or bool(self._clock_topics)
        try:
            self._open(bag, topics, publishes_clock, int(qos_depth), start_offset, duration,
                       max(1, int(buffer_messages)), max(1, int(buffer_bytes)))
        except Exception:
            super().destroy_node()
            raise
        self._clock_publisher = (
            self.create_publisher(ClockMessage, CLOCK_TOPIC, CLOCK_QOS)
            if publishes_clock else None)
        self._clock_message = ClockMessage()
        self._clock_frequency = clock_frequency
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = None
        self._clock_timer = None
        self._start_time = None
        self._intended = array('q')
        self._actual = array('q')
        self._counts = dict.fromkeys(self._replayed, 0)
        self._clock_count = 0
        self._last_clock = (-1, 0)  # (lap, bag time) of the last /clock published
        self._underruns = 0
        self._closed = False
        self.done = Future()
        self.exit_code = 0
        gated = [publisher for publisher, _ in self._replayed.values()]
        if self._clock_publisher is not None:
            gated.append(self._clock_publisher)
        self._gate = StartGate(
            self, [(publisher, int(wait_for_subscribers)) for publisher in gated], self._begin)

    def _open(self, bag, topics: Optional[Iterable[str]], publishes_clock: bool, depth: int,
              start_offset: float, duration: Optional[float], buffer_messages: int,
              buffer_bytes: int) -> None:
        """Create the publishers of the replayed topics and start reading the window."""
        # The files, not metadata.yaml, say what the bag holds and when it starts: a
        # metadata.yaml that under-states the span would cut the replay short, one that
        # over-states it would delay the first message.
        check_mcap_bag(bag)  # a sqlite3 bag, or files of another format: refused by name
        metadata, disagreements = checked_metadata(bag)
        for disagreement in disagreements:
            self.get_logger().warning(f'{disagreement}: replaying what the files hold')
        self._replayed = self._create_publishers(metadata, topics, publishes_clock, depth)
        start = int(metadata.get('starting_time', {}).get('nanoseconds_since_epoch', 0))
        self._origin = start + int(round(start_offset * NANOSECONDS_PER_SECOND))
        last = (None if duration is None
                else self._origin + int(round(duration * NANOSECONDS_PER_SECOND)))
        replayed = list(self._replayed)
        self._source = ReadAhead(lambda: window(bag, replayed, self._origin, last), self._loop,
                                 buffer_messages, buffer_bytes)

    def _create_publishers(self, metadata, topics, publishes_clock, depth):
        """Map each topic to replay to its publisher and QoS; warn of those left out."""
        entries = {}
        for entry in metadata.get('topics_with_message_count') or []:
            info = entry.get('topic_metadata') or {}
            if info.get('name'):
                entries[info['name']] = info
        wanted = list(entries) if topics is None else [absolute_topic(t) for t in topics]
        missing = [t for t in wanted if t not in entries]
        if missing:
            raise ValueError(f'not in the bag: {", ".join(missing)} (it has '
                             f'{", ".join(sorted(entries)) or "no topics"})')
        missing = sorted(self._clock_topics - set(wanted))
        if missing:
            raise ValueError(f'--clock-topics names topics not replayed: {", ".join(missing)}')
        publishers = {}
        logger = self.get_logger()
        for name in wanted:
            if publishes_clock and name == CLOCK_TOPIC:
                logger.warning(f'not replaying {CLOCK_TOPIC} of the bag: the replay publishes '
                               'its own')
                continue
            info = entries[name]
            serialization = info.get('serialization_format', 'cdr') or 'cdr'
            try:
                if serialization != 'cdr':
                    raise LookupError(f'serialization {serialization!r}')
                msg_type = message_class(info.get('type', ''))
            except LookupError as error:
                logger.warning(f'not replaying {name}: {error}')
                continue
            qos, warning = playback_qos(info.get('offered_qos_profiles'), depth)
            if warning:
                logger.warning(f'{name}: {warning}')
            publishers[name] = (self.create_publisher(msg_type, name, qos), qos)
        if not publishers:
            raise ValueError('nothing to replay: no topic of the bag can be published')
        return publishers

    def create_wall_timer(self, period, callback):
        """Create a timer on the steady clock (what StartGate polls with)."""
        return self.create_timer(period, callback, clock=self._steady)

    @property
    def publishers(self) -> Dict[str, Any]:
        """Map each replayed bag topic to its publisher."""
        return {name: publisher for name, (publisher, _) in self._replayed.items()}

    @property
    def qos_profiles(self) -> Dict[str, QoSProfile]:
        """Map each replayed bag topic to the QoS it is published with."""
        return {name: qos for name, (_, qos) in self._replayed.items()}

    @property
    def message_counts(self) -> Dict[str, int]:
        """Count the messages published per bag topic."""
        return dict(self._counts)

    @property
    def clock_count(self) -> int:
        """Count the /clock messages published."""
        return self._clock_count

    @property
    def started(self) -> bool:
        """Tell whether playback has begun (the subscribers were matched)."""
        return self._start_time is not None

    def timing(self) -> Dict[str, float]:
        """Return how well the publish times kept their deadlines (see :func:`timing_summary`)."""
        summary = timing_summary(self._intended, self._actual)
        summary['underruns'] = self._underruns
        return summary

    def _begin(self) -> None:
        self._start_time = time.monotonic_ns()
        if self._source.empty:
            self.get_logger().warning('no message in the replay window')
            self._finish()
            return
        if self._clock_publisher is not None and self._clock_frequency is not None:
            self._publish_clock(0, self._origin)
            self._clock_timer = self.create_timer(
                1.0 / self._clock_frequency, self._on_clock_timer, clock=self._steady)
        self._on_timer()

    def _lap(self) -> int:
        span = self._source.span
        return max(span or 0, MINIMUM_LAP)

    def _deadline(self, lap: int, offset: int) -> int:
        if lap:
            offset += lap * self._lap()
        return self._start_time + int(round(offset / self._rate))

    def _bag_time(self, now: int) -> Tuple[int, int]:
        """Return the lap and the bag time playback has reached at steady time ``now``."""
        elapsed = int(round((now - self._start_time) * self._rate))
        lap = 0
        if self._source.span is not None:
            # Looping, bag time starts again with each lap; else it stops at the last message.
            if self._loop:
                lap, elapsed = divmod(elapsed, self._lap())
            else:
                elapsed = min(elapsed, self._source.span)
        return lap, self._origin + elapsed

    def _arm(self, delay: int) -> None:
        """Call :meth:`_on_timer` once, ``delay`` ns from now (at most LONGEST_WAIT) or so."""
        self._disarm()
        # A message logged centuries later (a log time near 2**63 ns) would overflow rcl's
        # timer arithmetic into a timer that is always ready, a busy loop deaf to signals.
        self._timer = self.create_timer(
            min(max(delay, 1_000), LONGEST_WAIT) * 1e-9, self._on_timer, clock=self._steady)

    def _disarm(self) -> None:
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None

    def _on_timer(self) -> None:
        self._disarm()
        if self.done.done():
            return
        source = self._source
        while True:
            item = source.peek()
            if item is None:
                if source.exhausted:
                    self._finish()
                else:
                    self._underruns += 1
                    self._arm(UNDERRUN_RETRY)
                return
            lap, offset, topic, data = item
            deadline = self._deadline(lap, offset)
            now = time.monotonic_ns()
            if deadline - now > WAKE_EARLY:
                self._arm(deadline - WAKE_EARLY - now)
                return
            while now < deadline:
                now = time.monotonic_ns()
            source.pop()
            publisher, _ = self._replayed[topic]
            if topic in self._clock_topics:
                self._publish_clock(lap, self._origin + offset)
            self._intended.append(deadline)
            self._actual.append(time.monotonic_ns())
            publisher.publish(data)
            self._counts[topic] += 1

    def _on_clock_timer(self) -> None:
        if not self.done.done():
            self._publish_clock(*self._bag_time(time.monotonic_ns()))

    def _publish_clock(self, lap: int, bag_time: int) -> None:
        """
        Publish /clock at ``bag_time``; within a lap it never goes back.

        A message published late carries a time that the periodic clock may have passed.
        """
        if (lap, bag_time) < self._last_clock:
            lap, bag_time = self._last_clock
        self._last_clock = (lap, bag_time)
        self._clock_message.clock = time_from_ns(bag_time)
        self._clock_publisher.publish(self._clock_message)
        self._clock_count += 1

    def _finish(self) -> None:
        self._disarm()
        if self._clock_timer is not None:
            self._clock_timer.cancel()
        if self._source.error is not None:
            self.get_logger().error(f'stopped reading the bag: {self._source.error}')
        self._report()
        if not self.done.done():
            self.done.set_result('finished')

    def _report(self) -> None:
        timing = self.timing()
        wall = (time.monotonic_ns() - (self._start_time or time.monotonic_ns())) * 1e-9
        report = (f'replayed {sum(self._counts.values())} messages on {len(self._counts)} topics '
                  f'in {wall:.3f} s')
        if timing['messages'] > 1:
            report += (f'; spacing error median {timing["spacing_error_median_s"] * 1e6:.0f} us, '
                       f'p99 {timing["spacing_error_p99_s"] * 1e6:.0f} us, '
                       f'late by at most {timing["lateness_max_s"] * 1e3:.1f} ms')
        if self._underruns:
            report += f'; the reader fell behind {self._underruns} times'
        say(self, report)

    def on_exit(self) -> None:
        """
        At the end of the bag, let reliable subscribers acknowledge the last messages.

        run() calls this. Fast DDS acknowledges across processes on its writer heartbeat, so
        the wait often lasts the whole ACK_TIMEOUT; after a stop signal there is none.
        """
        if not self.done.done():
            self._report()
            return
        deadline = time.monotonic() + ACK_TIMEOUT
        for publisher, _ in self._replayed.values():
            remaining = max(0.0, deadline - time.monotonic())
            publisher.wait_for_all_acked(Duration(nanoseconds=int(remaining * 1e9)))

    def destroy_node(self) -> None:
        if not self._closed:
            self._closed = True
            self._source.stop()
        super().destroy_node()


def _check_options(rate, clock_frequency, start_offset, duration, wait_for_subscribers,
                   qos_depth):
    """Refuse option values a replay cannot run with, naming the option."""
    if not (math.isfinite(rate) and rate > 0.0):
        raise ValueError(f'rate must be a positive number, got {rate!r}')
    if clock_frequency is not None and not (
            math.isfinite(clock_frequency) and clock_frequency > 0.0):
        raise ValueError(f'clock frequency must be positive (Hz), got {clock_frequency!r}')
    if not (math.isfinite(start_offset) and start_offset >= 0.0):
        raise ValueError(f'start offset must be >= 0 s, got {start_offset!r}')
    if duration is not None and not (math.isfinite(duration) and duration >= 0.0):
        raise ValueError(f'duration must be >= 0 s, got {duration!r}')
    if int(wait_for_subscribers) < 0:
        raise ValueError(f'wait for subscribers must be >= 0, got {wait_for_subscribers!r}')
    if int(qos_depth) < 1:
        raise ValueError(f'qos depth must be >= 1, got {qos_depth!r}')


def parse_arguments(argv) -> argparse.Namespace:
    """Parse the command line of ``replay`` (ROS arguments removed)."""
    parser = argparse.ArgumentParser(
        prog='replay',
        description='Republish the messages of a rosbag2 MCAP bag with their recorded spacing '
                    'and QoS, like ros2 bag play.')
    parser.add_argument('bag', help='bag directory or .mcap file')
    parser.add_argument('--rate', type=float, default=1.0,
                        help='playback speed factor (default 1)')
    parser.add_argument('--loop', action='store_true', help='start again at the end')
    parser.add_argument(
        '--clock', type=float, nargs='?', const=CLOCK_FREQUENCY, default=None, metavar='HZ',
        dest='clock_frequency',
        help=f'publish /clock with the time of the bag at HZ (default {CLOCK_FREQUENCY:g})')
    parser.add_argument(
        '--clock-topics', nargs='+', default=[], metavar='TOPIC',
        help='also publish /clock right before each message of these topics')
    parser.add_argument('--topics', nargs='+', default=None, metavar='TOPIC',
                        help='replay only these topics (default: all)')
    parser.add_argument('--remap', nargs='+', default=[], metavar='FROM:=TO',
                        help='rename topics, ROS remapping syntax')
    parser.add_argument('--start-offset', type=float, default=0.0, metavar='S',
                        help='start S seconds of bag time after the start of the bag')
    parser.add_argument('--duration', type=float, default=None, metavar='S',
                        help='replay S seconds of bag time')
    parser.add_argument(
        '--wait-for-subscribers', type=int, default=0, metavar='N',
        help='start once every replayed topic (and /clock) has N matched subscriptions '
             '(default 0: at once)')
    parser.add_argument(
        '--qos-depth', type=int, default=PLAYBACK_DEPTH, metavar='N',
        help=f'history depth of the replayed topics (default {PLAYBACK_DEPTH}, as ros2 bag '
             'play); deeper lets slow subscribers catch up without losing messages')
    return parser.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """
    Replay a bag until its end (or, with --loop, SIGINT, SIGTERM or SIGHUP).

    ``argv`` is the arguments without the program name (default: ``sys.argv[1:]``).
    """
    options, arguments = parse_command_line(argv, parse_arguments)
    if options is None:
        return 2

    make_replayer = node_factory(Replayer, **vars(options))

    # The read-ahead thread of a long bag holds the GIL in bursts; switch more often than the
    # default 5 ms so that a deadline waits for it at most this long.
    previous = sys.getswitchinterval()
    sys.setswitchinterval(5e-4)
    try:
        return run(make_replayer, arguments)
    finally:
        sys.setswitchinterval(previous)


if __name__ == '__main__':
    sys.exit(main())
