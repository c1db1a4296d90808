"""
The flood of the recorder benchmark: a publisher process, and the benchmark's handle on it.

The publisher (``recorder_bench --publish SCENARIO``, :func:`publish`) waits for a
subscriber, prints ``matched``, and once its stdin says ``go`` sends as fast as it can for
its duration, or at a steady rate in the ``paced`` scenario; then it prints one JSON line of
what it sent. :class:`FloodPublisher` starts it and reads what it prints.
"""

import json
import queue
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Dict, Optional

# rclpy is imported by the publisher process only: the benchmark's own process, with the
# recorder as a process of its own, does without it.
SCENARIOS = {
    'odometry': 'nav_msgs/msg/Odometry',
    'blob64k': 'std_msgs/msg/UInt8MultiArray',
    'paced': 'nav_msgs/msg/Odometry',
}
# Messages per second of the 'paced' scenario: a fast control loop, not a flood.
PACED_RATE = 10000.0
BLOB_BYTES = 64 * 1024
PUBLISHER_DEPTH = 1000
# How long each wait may take, in seconds of wall time.
MATCH_TIMEOUT = 30.0
ACK_TIMEOUT = 10.0
RUN_TIMEOUT = 120.0


def flood_qos() -> Any:
    """Return the QoS of the flood, on both sides: reliable, volatile, keep-last 1000."""
    from tiny_decoupling.nodes.qos import control_qos
    return control_qos(depth=PUBLISHER_DEPTH)


def payload(scenario: str) -> bytes:
    """Return the serialized message the publisher sends, over and over."""
    from rclpy.serialization import serialize_message
    if scenario in ('odometry', 'paced'):
        from nav_msgs.msg import Odometry
        message = Odometry()
        message.header.frame_id = 'odom'
        message.child_frame_id = 'base_link'
        message.pose.pose.position.x = 1.0
        message.twist.twist.linear.x = 2.5
        return serialize_message(message)
    from std_msgs.msg import UInt8MultiArray
    return serialize_message(UInt8MultiArray(data=bytes(BLOB_BYTES)))


def _send(publisher: Any, data: bytes, scenario: str, start: float, duration: float,
          rate: float) -> int:
    """Send ``data`` for ``duration`` s from ``start``: a flood, or ``rate`` a second if paced."""
    published = 0
    end = start + duration
    if scenario == 'paced':
        # In bursts of what is due every half millisecond.
        while (now := time.monotonic()) < end:
            while published < (now - start) * rate:
                publisher.publish(data)
                published += 1
            time.sleep(0.0005)
        return published
    while time.monotonic() < end:
        for _ in range(32):
            publisher.publish(data)
        published += 32
    return published


def publish(scenario: str, topic: str, duration: float, rate: float = PACED_RATE) -> int:
    """
    Flood ``topic`` for ``duration`` s once a subscriber is matched and stdin says 'go'.

    Prints 'matched', then one JSON line: published count, bytes, seconds, acked. Returns
    the exit code.
    """
    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor

    from tiny_decoupling.nodes.session import ros_session
    from tiny_decoupling.tools.recorder import message_class

    with ros_session(executor=SingleThreadedExecutor) as session:
        node = session.add(rclpy.create_node('bench_publisher', context=session.context))
        publisher = node.create_publisher(message_class(SCENARIOS[scenario]), topic,
                                          flood_qos())
        deadline = time.monotonic() + MATCH_TIMEOUT
        while publisher.get_subscription_count() < 1:
            if time.monotonic() > deadline:
                print(json.dumps({'error': 'no subscriber matched'}), flush=True)
                return 1
            session.executor.spin_once(timeout_sec=0.05)
        print('matched', flush=True)
        if sys.stdin.readline().strip() != 'go':
            return 1
        data = payload(scenario)
        start = time.monotonic()
        published = _send(publisher, data, scenario, start, duration, rate)
        seconds = time.monotonic() - start
        acked = publisher.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT))
        print(json.dumps({
            'published': published, 'bytes': published * len(data), 'seconds': seconds,
            'acked': bool(acked)}), flush=True)
        return 0


class FloodPublisher:
    """The publisher process and the lines it prints, read by a thread."""

    def __init__(self, scenario: str, topic: str, duration: float,
                 environment: Dict[str, str], rate: float = PACED_RATE):
        self.process = subprocess.Popen(
            [sys.executable, '-m', 'tiny_decoupling.bench.recorder', '--publish', scenario,
             '--topic', topic, '--duration', repr(duration), '--paced-rate', repr(rate)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
            text=True, env=environment)
        self.duration = duration
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.matched = False
        self.result: Optional[Dict[str, Any]] = None

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.put(line.strip())
        self.lines.put(None)

    def poll(self) -> None:
        """Take the lines printed so far; raise RuntimeError if the process failed."""
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                return
            if line is None:
                if self.result is None:
                    raise RuntimeError('the publisher exited without a result')
                return
            if line == 'matched':
                self.matched = True
            elif line.startswith('{'):
                result = json.loads(line)
                if 'error' in result:
                    raise RuntimeError(f'publisher: {result["error"]}')
                self.result = result

    def wait_until(self, condition: Callable[[], bool], wait: Callable[[], Any],
                   failure: str) -> None:
        """Call ``wait`` until ``condition()``; raise RuntimeError(``failure``) if it is late."""
        deadline = time.monotonic() + MATCH_TIMEOUT
        while not condition():
            if time.monotonic() > deadline:
                raise RuntimeError(failure)
            wait()
            self.poll()

    def wait_until_idle(self, progress: Callable[[], Any], idle: float,
                        wait: Callable[[], Any]) -> None:
        """
        Call ``wait`` until the flood is over and ``progress()`` unchanged for ``idle`` s.

        ``progress`` says what the subscriber has so far (a count, a bag's size).
        """
        deadline = time.monotonic() + self.duration + RUN_TIMEOUT
        seen, changed = progress(), time.monotonic()
        while self.result is None or time.monotonic() - changed < idle:
            if time.monotonic() > deadline:
                raise RuntimeError('the run did not end in time')
            wait()
            self.poll()
            if progress() != seen:
                seen, changed = progress(), time.monotonic()

    def go(self) -> None:
        """Start the flood."""
        self.process.stdin.write('go\n')
        self.process.stdin.flush()

    def stop(self) -> None:
        """Wait for the process to end (SIGTERM first if the run was cut short)."""
        if self.process.poll() is None:
            try:
                if self.result is None:  # a run cut short: no point flooding on
                    self.process.send_signal(signal.SIGTERM)
                self.process.stdin.close()
                self.process.wait(timeout=ACK_TIMEOUT + 5.0)
            except (OSError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait()
