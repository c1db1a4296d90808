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
  (``Rosbag2QoS::adapt_offer_to_recorded_offers``): if all offered profiles agree on
  reliability, durability, deadline and liveliness, that profile with history keep-last 10;
  else (or with none recorded) the rosbag2 default, reliable, volatile, keep-last 10.
- ``/clock`` (rosgraph_msgs/Clock, the bag's time) is published at a steady rate with
  ``clock_frequency`` and right before each message of ``clock_topics``. It is reliable,
  volatile, keep-last 10, so best-effort (rclpy's TimeSource) and reliable subscribers both
  match. A ``/clock`` topic in the bag is not replayed then.
- Playback starts once every publisher is matched with ``wait_for_subscribers``
  subscriptions (default 0: at once, as ``ros2 bag play``). A replay cannot know who is
  listening; with 0, messages published before a subscriber has matched are lost to it.
- Every message of the bag's files is replayed, in log-time order across them: the bag's
  start, span, counts and topics are what the files hold (``bag.checked_metadata``), and
  where ``metadata.yaml`` says otherwise that is a warning naming both. A type named the old
  way (``pkg/Type``) is read as ``pkg/msg/Type``, as rosbag2 reads it.
- The window is read ahead: a window that fits in the buffer is read before playback starts
  and kept for every lap of a loop; a longer one is read on a thread of its own into a
  bounded buffer.
"""

import argparse
from array import array
import collections
import math
import sys
import threading
import time
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration, Infinite
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy)
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMessage
import yaml

from tiny_decoupling.bags.consistency import checked_metadata
from tiny_decoupling.bags.reader import read_messages
from tiny_decoupling.nodes.messages import time_from_ns
from tiny_decoupling.nodes.runtime import ConfigurationError, StartGate
from tiny_decoupling.nodes.session import parse_ros_arguments, run
from tiny_decoupling.tools.recorder import message_class

# rosbag2 play offers keep-last with rmw_qos_profile_default's depth on every topic.
PLAYBACK_DEPTH = 10
CLOCK_TOPIC = '/clock'
CLOCK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=PLAYBACK_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE)
# Default rate of /clock with --clock and no value (Hz).
CLOCK_FREQUENCY = 100.0
# The deadline timer fires this early; the rest of the wait is a busy wait (ns).
WAKE_EARLY = 500_000
# The longest a replay sleeps before it looks at the clock again, in ns.
LONGEST_WAIT = 1_000_000_000
# Retry period when the read-ahead thread has fallen behind playback (ns).
UNDERRUN_RETRY = 1_000_000
# Bounds of the read-ahead buffer: a window within both is held in memory whole.
BUFFER_MESSAGES = 200_000
BUFFER_BYTES = 256 * 1024 * 1024
# Time given to reliable subscribers to acknowledge the last messages at the end (s).
ACK_TIMEOUT = 0.5
# A loop over messages that all have the same time repeats at this period (ns).
MINIMUM_LAP = 1_000_000

_NANOSECONDS_PER_SECOND = 1_000_000_000
# What RMW implementations wrote for an infinite duration before RMW_DURATION_INFINITE
# (bags from Foxy); rosbag2 reads them as infinite.
_FOXY_INFINITIES = frozenset({
    (0x7FFFFFFF, 0xFFFFFFFF), (0x7FFFFFFF, 0x7FFFFFFF), (9223372036, 854775807)})
_POLICY_ENUMS = {
    'history': HistoryPolicy,
    'reliability': ReliabilityPolicy,
    'durability': DurabilityPolicy,
    'liveliness': LivelinessPolicy,
}
_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')


# ----------------------------------------------------------------------------------------------
# QoS

def _policy(key: str, value: Any):
    """
    Read one policy, written as a name (metadata version 9) or an rmw integer (up to 8).
    """
    enum = _POLICY_ENUMS[key]
    try:
        if isinstance(value, str):
            return enum[value.strip().upper()]
        return enum(int(value))
    except (KeyError, ValueError, TypeError):
        return enum.UNKNOWN


def _duration(value: Any) -> Duration:
    """
    Read a ``{sec, nsec}`` duration; the infinities of every RMW and ROS release are infinite.
    """
    if not isinstance(value, Mapping):
        return Infinite
    seconds, nanoseconds = int(value.get('sec', 0)), int(value.get('nsec', 0))
    if (seconds, nanoseconds) in _FOXY_INFINITIES:
        return Infinite
    total = seconds * _NANOSECONDS_PER_SECOND + nanoseconds
    if total < 0 or total >= Infinite.nanoseconds:
        return Infinite
    return Duration(nanoseconds=total)


def parse_qos_profiles(offered) -> List[Dict[str, Any]]:
    """
    Parse a topic's ``offered_qos_profiles`` into dicts of rclpy policy values.

    Parameters
    ----------
    offered : str or list of dict
        As rosbag2 keeps them: a YAML string (channel metadata; ``metadata.yaml`` before
        version 9, with rmw integers) or a list of dicts (``metadata.yaml`` version 9, with
        policy names). Empty or None means no profile was recorded.

    """
    if isinstance(offered, str):
        try:
            offered = yaml.safe_load(offered) if offered.strip() else []
        except yaml.YAMLError:
            offered = []
    profiles = []
    for item in offered or []:
        if not isinstance(item, Mapping):
            continue
        profile = {key: _policy(key, item.get(key)) for key in _POLICY_ENUMS}
        profile.update({key: _duration(item.get(key)) for key in _DURATIONS})
        profile['depth'] = int(item.get('depth', 0) or 0)
        profile['avoid_ros_namespace_conventions'] = bool(
            item.get('avoid_ros_namespace_conventions', False))
        profiles.append(profile)
    return profiles


def _compatibility(profile: Mapping[str, Any]) -> Tuple:
    """
    Return the policies that decide whether endpoints match (not history, depth, lifespan).
    """
    return (profile['reliability'], profile['durability'], profile['deadline'].nanoseconds,
            profile['liveliness'], profile['liveliness_lease_duration'].nanoseconds)


def _known(value, enum):
    return enum.SYSTEM_DEFAULT if value == enum.UNKNOWN else value


def playback_qos(offered, depth: int = PLAYBACK_DEPTH) -> Tuple[QoSProfile, Optional[str]]:
    """
    Choose the QoS to replay a topic with from its recorded offers, as rosbag2 play does.

    Returns the profile (keep-last ``depth``) and, when the offers disagree, why the default
    was used instead. A policy recorded as unknown is offered as the system default.
    """
    profiles = parse_qos_profiles(offered)
    default = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    if not profiles:
        return default, None
    if len({_compatibility(p) for p in profiles}) > 1:
        return default, ('the recorded publishers offered different QoS profiles; replayed '
                         'with the rosbag2 default (reliable, volatile, keep-last 10)')
    first = profiles[0]
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=_known(first['reliability'], ReliabilityPolicy),
        durability=_known(first['durability'], DurabilityPolicy),
        deadline=first['deadline'], lifespan=first['lifespan'],
        liveliness=_known(first['liveliness'], LivelinessPolicy),
        liveliness_lease_duration=first['liveliness_lease_duration'],
        avoid_ros_namespace_conventions=first['avoid_ros_namespace_conventions'],
    ), None


# ----------------------------------------------------------------------------------------------
# Timing

def percentile(values: Sequence[float], fraction: float) -> float:
    """
    Return the nearest-rank percentile of ``values`` (``fraction`` in [0, 1]); NaN if empty.
    """
    if not values:
        return math.nan
    ordered = sorted(values)
    rank = max(1, math.ceil(fraction * len(ordered)))
    return ordered[min(rank, len(ordered)) - 1]


def spacing_errors(intended: Sequence[int], actual: Sequence[int]) -> List[int]:
    """
    List |actual - intended| of each spacing between successive messages, in ns.
    """
    return [abs((actual[i] - actual[i - 1]) - (intended[i] - intended[i - 1]))
            for i in range(1, min(len(intended), len(actual)))]


def timing_summary(intended: Sequence[int], actual: Sequence[int]) -> Dict[str, float]:
    """
    Summarise how well publish times (ns) kept their deadlines (ns), in seconds.

    ``spacing_error_*`` are of |actual - intended| inter-message spacing, ``lateness_*`` of
    actual - intended publish time.
    """
    spacing = spacing_errors(intended, actual)
    lateness = [a - i for i, a in zip(intended, actual)]
    return {
        'messages': min(len(intended), len(actual)),
        'spacing_error_median_s': percentile(spacing, 0.5) * 1e-9,
        'spacing_error_p99_s': percentile(spacing, 0.99) * 1e-9,
        'spacing_error_max_s': (max(spacing) if spacing else math.nan) * 1e-9,
        'lateness_median_s': percentile(lateness, 0.5) * 1e-9,
        'lateness_p99_s': percentile(lateness, 0.99) * 1e-9,
        'lateness_max_s': (max(lateness) if lateness else math.nan) * 1e-9,
    }


# ----------------------------------------------------------------------------------------------
# Reading ahead

class _MessageSource:
    """
    The messages of the replay window, as ``(lap, log_time_ns, topic, data)``, read ahead.

    The first ``max_messages`` / ``max_bytes`` are read when it is made. If that is the whole
    window, it is kept and replayed from memory on every lap; otherwise a thread reads on
    into a buffer of that size, re-reading the bag for each lap of a loop.
    """

    def __init__(self, read, loop: bool, max_messages: int, max_bytes: int):
        self._read = read
        self._loop = loop
        self._max_messages = max_messages
        self._max_bytes = max_bytes
        self._condition = threading.Condition()
        self._buffer = collections.deque()
        self._bytes = 0
        self._stopped = False
        self._thread = None
        self.error: Optional[BaseException] = None
        iterator = iter(read())
        window = []
        size = 0
        complete = True
        for item in iterator:
            window.append(item)
            size += len(item[2])
            if len(window) >= max_messages or size >= max_bytes:
                complete = False
                break
        self.empty = not window
        self._window = window if complete else None
        self._index = 0
        self._lap = 0
        # Bag time from the window start to its last message; known once a lap was read.
        self.span: Optional[int] = None
        if complete:
            self._finished = True
            if window:
                self.span = window[-1][0]
        else:
            self._finished = False
            self._buffer.extend((0,) + item for item in window)
            self._bytes = size
            self._thread = threading.Thread(
                target=self._produce, args=(iterator, window[-1][0]), name='replay-reader',
                daemon=True)
            self._thread.start()

    @property
    def streamed(self) -> bool:
        """True when the window did not fit in memory and is read during playback."""
        return self._window is None

    def peek(self) -> Optional[Tuple[int, int, str, bytes]]:
        """
        Return the next message without taking it; None if none is there (yet).
        """
        if self._window is not None:
            if self._index >= len(self._window):
                if not (self._loop and self._window):
                    return None
                self._index = 0
                self._lap += 1
            return (self._lap,) + self._window[self._index]
        with self._condition:
            return self._buffer[0] if self._buffer else None

    def pop(self) -> None:
        """
        Take the message :meth:`peek` returned.
        """
        if self._window is not None:
            self._index += 1
            return
        with self._condition:
            item = self._buffer.popleft()
            self._bytes -= len(item[3])
            if len(self._buffer) < self._max_messages // 2:
                self._condition.notify_all()

    @property
    def exhausted(self) -> bool:
        """True when every message has been taken and no more will come."""
        if self._window is not None:
            return self.peek() is None
        with self._condition:
            return self._finished and not self._buffer

    def stop(self) -> None:
        """
        Stop the read-ahead thread, if there is one.
        """
        with self._condition:
            self._stopped = True
            self._condition.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    def _produce(self, iterator, last_time: int) -> None:
        lap = 0
        try:
            while True:
                for log_time, topic, data in iterator:
                    last_time = log_time
                    with self._condition:
                        while not self._stopped and (
                                len(self._buffer) >= self._max_messages
                                or self._bytes >= self._max_bytes):
                            self._condition.wait()
                        if self._stopped:
                            return
                        self._buffer.append((lap, log_time, topic, data))
                        self._bytes += len(data)
                if lap == 0:
                    self.span = last_time
                if not self._loop:
                    break
                lap += 1
                iterator = iter(self._read())
        except Exception as error:  # a bag cut short or unreadable: end the replay there
            self.error = error
        finally:
            with self._condition:
                self._finished = True


def _window(bag, topics: Iterable[str], first: int, last: Optional[int]):
    """
    Yield ``(log_time - first, topic, data)`` of the messages in [first, last] (ns, bag time).
    """
    for topic, _, log_time, data in read_messages(bag, topics):
        if log_time < first:
            continue
        if last is not None and log_time > last:
            return
        yield log_time - first, topic, data


# ----------------------------------------------------------------------------------------------
# The node

def absolute_topic(name: str) -> str:
    """
    Return a topic name as the bag stores it, with its leading '/'.
    """
    return name if name.startswith('/') else '/' + name


def parse_remap(rule: str) -> Tuple[str, str]:
    """
    Split a 'FROM:=TO' remapping rule, or raise ValueError.
    """
    source, separator, target = rule.partition(':=')
    if not separator or not source or not target:
        raise ValueError(f'a remapping is FROM:=TO, not {rule!r}')
    return source, target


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
        rules = [parse_remap(rule) for rule in remap]
        cli_args = list(kwargs.pop('cli_args', None) or [])
        if rules:
            cli_args += ['--ros-args'] + [
                item for source, target in rules for item in ('-r', f'{source}:={target}')]
        super().__init__('replay', cli_args=cli_args or None, **kwargs)
        self._rate = float(rate)
        self._loop = bool(loop)
        self._clock_topics = {absolute_topic(t) for t in clock_topics}
        publishes_clock = clock_frequency is not None or bool(self._clock_topics)
        try:
            # The files, not metadata.yaml, say what the bag holds and when it starts: a
            # metadata.yaml that under-states the span would cut the replay short, one that
            # over-states it would delay the first message.
            metadata, disagreements = checked_metadata(bag)
            for disagreement in disagreements:
                self.get_logger().warning(f'{disagreement}: replaying what the files hold')
            self._replayed = self._create_publishers(
                metadata, topics, publishes_clock, self._clock_topics, int(qos_depth))
            start = int(metadata.get('starting_time', {}).get('nanoseconds_since_epoch', 0))
            self._origin = start + int(round(start_offset * _NANOSECONDS_PER_SECOND))
            last = (None if duration is None
                    else self._origin + int(round(duration * _NANOSECONDS_PER_SECOND)))
            self._source = _MessageSource(
                lambda: _window(bag, list(self._replayed), self._origin, last), loop,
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
        self._counts = {topic: 0 for topic in self._replayed}
        self._clock_count = 0
        self._last_clock = (-1, 0)  # (lap, bag time) of the last /clock published
        self._underruns = 0
        self._closed = False
        self.done = Future()
        self.exit_code = 0
        gated = [(publisher, int(wait_for_subscribers))
                 for publisher, _ in self._replayed.values()]
        if self._clock_publisher is not None:
            gated.append((self._clock_publisher, int(wait_for_subscribers)))
        self._gate = StartGate(self, gated, self._begin)

    # -- set-up -----------------------------------------------------------------------------

    def _create_publishers(self, metadata, topics, publishes_clock, clock_topics, depth):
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
        missing = sorted(clock_topics - set(wanted))
        if missing:
            raise ValueError(f'--clock-topics names topics not replayed: {", ".join(missing)}')
        publishers = {}
        logger = self.get_logger()
        for name in wanted:
            info = entries[name]
            if publishes_clock and name == CLOCK_TOPIC:
                logger.warning(f'not replaying {CLOCK_TOPIC} of the bag: the replay publishes '
                               'its own')
                continue
            serialization = info.get('serialization_format', 'cdr') or 'cdr'
            if serialization != 'cdr':
                logger.warning(f'not replaying {name}: serialization {serialization!r}')
                continue
            try:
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
        """
        Create a timer on the steady clock (what StartGate polls with).
        """
        return self.create_timer(period, callback, clock=self._steady)

    # -- state --------------------------------------------------------------------------------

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
        """True once playback has begun (the subscribers were matched)."""
        return self._start_time is not None

    def timing(self) -> Dict[str, float]:
        """
        Return how well the publish times kept their deadlines (see :func:`timing_summary`).
        """
        summary = timing_summary(self._intended, self._actual)
        summary['underruns'] = self._underruns
        return summary

    # -- playback ---------------------------------------------------------------------------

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
        """
        Return the lap and the bag time playback has reached at steady time ``now``.
        """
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
        """
        Call :meth:`_on_timer` once, ``delay`` ns from now (at most LONGEST_WAIT: it looks
        again then), from a new one-shot timer.
        """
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
        self._log(report)

    def _log(self, text: str) -> None:
        if self.context.ok():
            self.get_logger().info(text)
        else:
            print(f'[replay] {text}', file=sys.stderr)

    # -- shutdown ---------------------------------------------------------------------------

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
    """
    Refuse option values a replay cannot run with, naming the option.
    """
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
    """
    Parse the command line of ``replay`` (ROS arguments removed).
    """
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


def main(args=None) -> int:
    """
    Replay a bag until its end (or, with --loop, SIGINT, SIGTERM or SIGHUP).
    """
    argv = sys.argv if args is None else args
    try:
        others, _ = parse_ros_arguments(argv)
    except ConfigurationError as error:
        print(f'error: {error}', file=sys.stderr)
        return 2
    options = parse_arguments(others[1:])

    def make_replayer():
        try:
            return Replayer(
                options.bag, rate=options.rate, loop=options.loop, clock_frequency=options.clock,
                clock_topics=options.clock_topics, topics=options.topics, remap=options.remap,
                start_offset=options.start_offset, duration=options.duration,
                wait_for_subscribers=options.wait_for_subscribers, qos_depth=options.qos_depth)
        except (ValueError, LookupError, OSError) as error:
            raise ConfigurationError(str(error)) from None

    # The read-ahead thread of a long bag holds the GIL in bursts; switch more often than the
    # default 5 ms so that a deadline waits for it at most this long.
    previous = sys.getswitchinterval()
    sys.setswitchinterval(5e-4)
    try:
        return run(make_replayer, argv)
    finally:
        sys.setswitchinterval(previous)


if __name__ == '__main__':
    sys.exit(main())
