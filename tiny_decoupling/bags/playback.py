"""
What a replay plays back, without ROS: the window of a bag, read ahead, and its timing.

The window is read ahead: one that fits in the buffer is read before playback starts and
kept for every lap of a loop; a longer one is read on a thread of its own into a bounded
buffer. How well the publish times kept their deadlines is summarised in seconds.
"""

import collections
import math
import threading
from typing import Callable, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

from tiny_decoupling.bags.reader import read_messages

# Bounds of the read-ahead buffer: a window within both is held in memory whole.
BUFFER_MESSAGES = 200_000
BUFFER_BYTES = 256 * 1024 * 1024

# (offset from the window start in ns, topic, data) of one message of the window.
WindowMessage = Tuple[int, str, bytes]


def window(bag, topics: Iterable[str], first: int,
           last: Optional[int]) -> Iterator[WindowMessage]:
    """Yield ``(log_time - first, topic, data)`` of the messages in [first, last] (ns)."""
    for topic, _, log_time, data in read_messages(bag, topics):
        if log_time < first:
            continue
        if last is not None and log_time > last:
            return
        yield log_time - first, topic, data


class ReadAhead:
    """
    The messages of the replay window, as ``(lap, offset_ns, topic, data)``, read ahead.

    The first ``max_messages`` / ``max_bytes`` are read when it is made. If that is the whole
    window, it is kept and replayed from memory on every lap; otherwise a thread reads on
    into a buffer of that size, re-reading the bag for each lap of a loop.

    ``read`` returns a new iterator over the window (:func:`window`), once per lap.
    """

    def __init__(self, read: Callable[[], Iterable[WindowMessage]], loop: bool,
                 max_messages: int, max_bytes: int):
        self._read = read
        self._loop = loop
        self._max_messages = max_messages
        self._max_bytes = max_bytes
        self._condition = threading.Condition()
        self._buffer = collections.deque()
        self._stopped = False
        self._thread = None
        self.error: Optional[BaseException] = None
        self._index = 0
        self._lap = 0
        # Bag time from the window start to its last message; known once a lap was read.
        self.span: Optional[int] = None
        iterator = iter(read())
        first, self._bytes, complete = self._read_first(iterator)
        self.empty = not first
        self._window = first if complete else None
        self._finished = complete
        if complete:
            if first:
                self.span = first[-1][0]
        else:
            self._buffer.extend((0,) + item for item in first)
            self._thread = threading.Thread(
                target=self._produce, args=(iterator, first[-1][0]), name='replay-reader',
                daemon=True)
            self._thread.start()

    def _read_first(self, iterator) -> Tuple[List[WindowMessage], int, bool]:
        """Read up to the buffer's bounds: (messages, their bytes, whether that is all)."""
        first = []
        size = 0
        for item in iterator:
            first.append(item)
            size += len(item[2])
            if len(first) >= self._max_messages or size >= self._max_bytes:
                return first, size, False
        return first, size, True

    @property
    def streamed(self) -> bool:
        """Tell whether the window did not fit in memory and is read during playback."""
        return self._window is None

    def peek(self) -> Optional[Tuple[int, int, str, bytes]]:
        """Return the next message without taking it; None if none is there (yet)."""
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
        """Take the message :meth:`peek` returned."""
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
        """Tell whether every message has been taken and no more will come."""
        if self._window is not None:
            return self.peek() is None
        with self._condition:
            return self._finished and not self._buffer

    def stop(self) -> None:
        """Stop the read-ahead thread, if there is one."""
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


def percentile(values: Sequence[float], fraction: float) -> float:
    """Return the nearest-rank percentile of ``values`` (``fraction`` in [0, 1]); NaN if empty."""
    if not values:
        return math.nan
    ordered = sorted(values)
    rank = max(1, math.ceil(fraction * len(ordered)))
    return ordered[min(rank, len(ordered)) - 1]


def spacing_errors(intended: Sequence[int], actual: Sequence[int]) -> List[int]:
    """List |actual - intended| of each spacing between successive messages, in ns."""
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
