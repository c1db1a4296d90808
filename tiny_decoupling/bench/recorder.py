"""
Flood benchmark of the recorder: what it holds, what it loses, and the middleware's floor.

    recorder_bench [--duration 3] [--repeat 3] [--out bench.json]

For each scenario (``odometry``: nav_msgs/Odometry, for messages per second; ``blob64k``: a
64 KiB std_msgs/UInt8MultiArray, for MB/s) a publisher process sends as fast as it can for
``--duration`` seconds, reliable QoS, KEEP_LAST 1000; in ``paced`` it sends Odometry at a
steady ``--paced-rate`` (10000/s), a fast control loop rather than a flood. One subscriber
takes it:

- ``floor``: a bare raw subscription in this process that only counts (no writing), on the
  same executor and QoS as the recorder: what rclpy and the middleware deliver at best;
- ``inprocess``: the :class:`~tiny_decoupling.tools.recorder.Recorder` node in this process;
- ``cli``: the ``recorder`` executable as its own process.

Each run prints the published count, the count recorded (read back from the bag), the loss
split into before the first message, gaps (what the recorder counts as drops, compared with
its own report) and after the last, and the rates the subscriber sustained while receiving
(messages and MB per second of its receive span). Then a lockstep run
(``sim --params-file config/paper.yaml --duration 5``) checks every step topic has its 5000
messages. Nothing is asserted on time: these are numbers to compare on one machine.

Everything runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` in a ROS domain of the
benchmark's own; every context is shut down and every wait has a deadline. SIGINT, SIGTERM or
SIGHUP stop it: its processes are stopped, nothing is written, exit code 0; they end by
themselves if it is killed outright.
"""

import argparse
import json
import os
from pathlib import Path
import queue
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time

from tiny_decoupling.nodes.lifetime import child_environment, end_with_parent, StopSignals

SCENARIOS = {
    'odometry': 'nav_msgs/msg/Odometry',
    'blob64k': 'std_msgs/msg/UInt8MultiArray',
    'paced': 'nav_msgs/msg/Odometry',
}
# Messages per second of the 'paced' scenario: a fast control loop, not a flood.
PACED_RATE = 10000.0
MODES = ('floor', 'inprocess', 'cli')
BLOB_BYTES = 64 * 1024
PUBLISHER_DEPTH = 1000
# How long each wait may take, in seconds of wall time.
MATCH_TIMEOUT = 30.0
ACK_TIMEOUT = 10.0
RUN_TIMEOUT = 120.0
SIM_TIMEOUT = 300.0
# A subscriber is done once nothing new arrived for this long after the publisher finished.
IDLE_SECONDS = 1.0
# The CLI recorder's flush period: its bag file grows at least this often while it records.
CLI_FLUSH_PERIOD = 0.5
STEP_TOPICS = ('/clock', '/odom', '/joint_states', '/reference', '/wheel_torques')
_REPORT_LINE = re.compile(r'(/\S+): (\d+) recorded, (?:(\d+) dropped|drops not known)')
_NANOSECONDS = 1e9


def _environment(domain_id):
    """
    Set and return the environment every process of the benchmark runs with.
    """
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['ROS_DOMAIN_ID'] = str(domain_id)
    environment = child_environment()
    source = str(Path(__file__).resolve().parents[1])
    paths = [p for p in environment.get('PYTHONPATH', '').split(os.pathsep) if p]
    if (Path(source) / 'tiny_decoupling').is_dir() and source not in paths:
        environment['PYTHONPATH'] = os.pathsep.join([source] + paths)
    return environment


def _payload(scenario):
    """
    Serialize the message the publisher sends, over and over.
    """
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


def _reliable_qos(depth):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE)


# ----------------------------------------------------------------------------------------------
# The publisher process

def publish(scenario, topic, duration, rate=PACED_RATE):
    """
    Flood ``topic`` for ``duration`` s once a subscriber is matched and stdin says 'go'.

    The 'paced' scenario sends ``rate`` messages per second instead, in bursts of what is
    due every half millisecond. Prints 'matched', then one JSON line: published count,
    bytes, seconds, acked.
    """
    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from tiny_decoupling.tools.recorder import message_class

    end_with_parent()
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = rclpy.create_node('bench_publisher', context=context)
        publisher = node.create_publisher(
            message_class(SCENARIOS[scenario]), topic, _reliable_qos(PUBLISHER_DEPTH))
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + MATCH_TIMEOUT
        while publisher.get_subscription_count() < 1:
            if time.monotonic() > deadline:
                print(json.dumps({'error': 'no subscriber matched'}), flush=True)
                return 1
            executor.spin_once(timeout_sec=0.05)
        print('matched', flush=True)
        if sys.stdin.readline().strip() != 'go':
            return 1
        data = _payload(scenario)
        published = 0
        start = time.monotonic()
        end = start + duration
        if scenario == 'paced':
            while (now := time.monotonic()) < end:
                while published < (now - start) * rate:
                    publisher.publish(data)
                    published += 1
                time.sleep(0.0005)
        else:
            while time.monotonic() < end:
                for _ in range(32):
                    publisher.publish(data)
                published += 32
        seconds = time.monotonic() - start
        acked = publisher.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT))
        print(json.dumps({
            'published': published, 'bytes': published * len(data), 'seconds': seconds,
            'acked': bool(acked)}), flush=True)
        executor.shutdown()
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        context.try_shutdown()


class _Publisher:
    """
    The publisher process and the lines it prints, read by a thread.
    """

    def __init__(self, scenario, topic, duration, environment, rate=PACED_RATE):
        self.process = subprocess.Popen(
            [sys.executable, '-m', 'tiny_decoupling.bench.recorder', '--publish', scenario,
             '--topic', topic, '--duration', repr(duration), '--paced-rate', repr(rate)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
            text=True, env=environment)
        self.lines = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.matched = False
        self.result = None

    def _read(self):
        for line in self.process.stdout:
            self.lines.put(line.strip())
        self.lines.put(None)

    def poll(self):
        """
        Take the lines printed so far; raise if the process failed.
        """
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

    def go(self):
        self.process.stdin.write('go\n')
        self.process.stdin.flush()

    def stop(self):
        if self.process.poll() is None:
            try:
                if self.result is None:  # a run cut short: no point flooding on
                    self.process.send_signal(signal.SIGTERM)
                self.process.stdin.close()
                self.process.wait(timeout=ACK_TIMEOUT + 5.0)
            except (OSError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait()


# ----------------------------------------------------------------------------------------------
# Subscribers

class _Floor:
    """
    A raw subscription that only counts what arrives and when.
    """

    def __init__(self, node, topic, message_type):
        self.count = 0
        self.bytes = 0
        self.first = None
        self.last = None
        self.subscription = node.create_subscription(
            message_type, topic, self._receive, _reliable_qos(PUBLISHER_DEPTH), raw=True)

    def _receive(self, data):
        now = time.time_ns()
        if self.first is None:
            self.first = now
        self.last = now
        self.count += 1
        self.bytes += len(data)

    def matched(self):
        return self.subscription.get_publisher_count() >= 1

    def received(self):
        return self.count


def _bag_numbers(bag_dir, topic):
    """
    Count, bytes, receive span and sequence numbers of what a bag holds on ``topic``.
    """
    from mcap.reader import make_reader
    from tiny_decoupling.bags.bag import read_metadata

    count = size = 0
    first = last = None
    sequences = []
    for path in sorted(Path(bag_dir).glob('*.mcap')):
        with open(path, 'rb') as stream:
            for _, channel, message in make_reader(stream).iter_messages(topics=[topic]):
                count += 1
                size += len(message.data)
                first = message.log_time if first is None else min(first, message.log_time)
                last = message.log_time if last is None else max(last, message.log_time)
                sequences.append(message.sequence)
    sequences.sort()
    gaps = sum(b - a - 1 for a, b in zip(sequences, sequences[1:]) if b > a + 1)
    return {
        'recorded': count, 'bytes_received': size, 'first_ns': first, 'last_ns': last,
        'first_sequence': sequences[0] if sequences else None,
        'last_sequence': sequences[-1] if sequences else None, 'gaps': gaps,
        'files': len(read_metadata(bag_dir)['relative_file_paths']),
    }


def _run_in_process(mode, scenario, topic, duration, environment, work_dir, rate):
    """
    One run with the floor or the Recorder node as the subscriber in this process.
    """
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future
    from tiny_decoupling.nodes.session import make_executor
    from tiny_decoupling.tools.recorder import message_class, Recorder

    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = executor = publisher = None
    bag_dir = Path(work_dir) / f'{mode}_{scenario}'
    try:
        if mode == 'floor':
            node = rclpy.create_node('bench_floor', context=context)
            subscriber = _Floor(node, topic, message_class(SCENARIOS[scenario]))
            matched = subscriber.matched
            received = subscriber.received
        else:
            node = Recorder(bag_dir, {topic: SCENARIOS[scenario]}, context=context)
            matched = lambda: node.matched_publishers()[topic] >= 1  # noqa: E731
            received = lambda: node.message_counts[topic]  # noqa: E731
        executor = make_executor(context)
        executor.add_node(node)
        publisher = _Publisher(scenario, topic, duration, environment, rate)
        deadline = time.monotonic() + MATCH_TIMEOUT
        while not (publisher.matched and matched()):
            if time.monotonic() > deadline:
                raise RuntimeError('publisher and subscriber did not match')
            executor.spin_once(timeout_sec=0.05)
            publisher.poll()
        publisher.go()
        deadline = time.monotonic() + duration + RUN_TIMEOUT
        seen, changed = received(), time.monotonic()
        never = Future()
        while publisher.result is None or time.monotonic() - changed < IDLE_SECONDS:
            if time.monotonic() > deadline:
                raise RuntimeError('the run did not end in time')
            # Let the executor run its own loop for a while, as `recorder` does, rather than
            # coming back to Python after every message.
            executor.spin_until_future_complete(never, timeout_sec=0.1)
            publisher.poll()
            if received() != seen:
                seen, changed = received(), time.monotonic()
        result = dict(publisher.result)
        if mode == 'floor':
            result.update({
                'recorded': subscriber.count, 'bytes_received': subscriber.bytes,
                'first_ns': subscriber.first, 'last_ns': subscriber.last})
        else:
            result['reported_dropped'] = node.drop_counts[topic]
            node.close()
            result.update(_bag_numbers(bag_dir, topic))
        return result
    finally:
        if publisher is not None:
            publisher.stop()
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        context.try_shutdown()
        shutil.rmtree(bag_dir, ignore_errors=True)


def _bag_size(bag_dir):
    return sum(p.stat().st_size for p in Path(bag_dir).glob('*.mcap'))


def _run_cli(scenario, topic, duration, environment, work_dir, rate):
    """
    One run with the ``recorder`` executable as the subscriber.
    """
    bag_dir = Path(work_dir) / f'cli_{scenario}'
    recorder = subprocess.Popen(
        [sys.executable, '-m', 'tiny_decoupling.tools.recorder', '--topics', topic, '--out',
         str(bag_dir), '--ros-args', '-p', f'flush_period:={CLI_FLUSH_PERIOD}'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=environment)
    publisher = None
    try:
        publisher = _Publisher(scenario, topic, duration, environment, rate)
        deadline = time.monotonic() + MATCH_TIMEOUT
        while not publisher.matched:
            if time.monotonic() > deadline or recorder.poll() is not None:
                raise RuntimeError('the recorder did not match the publisher')
            time.sleep(0.05)
            publisher.poll()
        publisher.go()
        # The recorder hands its chunk to the OS at least every flush period: once the files
        # stop growing for a few periods after the publisher is done, it has it all.
        deadline = time.monotonic() + duration + RUN_TIMEOUT
        size, changed = _bag_size(bag_dir), time.monotonic()
        while publisher.result is None or time.monotonic() - changed < 3 * CLI_FLUSH_PERIOD:
            if time.monotonic() > deadline:
                raise RuntimeError('the run did not end in time')
            time.sleep(0.1)
            publisher.poll()
            if _bag_size(bag_dir) != size:
                size, changed = _bag_size(bag_dir), time.monotonic()
        recorder.send_signal(signal.SIGTERM)  # SIGINT is ignored in a background job
        output, _ = recorder.communicate(timeout=RUN_TIMEOUT)
        if recorder.returncode != 0:
            raise RuntimeError(f'recorder exited with {recorder.returncode}: {output[-500:]}')
        result = dict(publisher.result)
        result.update(_bag_numbers(bag_dir, topic))
        report = {m.group(1): m.group(3) for m in _REPORT_LINE.finditer(output)}
        dropped = report.get(topic)
        result['reported_dropped'] = int(dropped) if dropped is not None else None
        return result
    finally:
        if publisher is not None:
            publisher.stop()
        if recorder.poll() is None:
            recorder.kill()
            recorder.communicate()
        shutil.rmtree(bag_dir, ignore_errors=True)


def _summarise(mode, result):
    """
    Add the loss split and the sustained rates to one run's numbers.
    """
    published = result['published']
    recorded = result['recorded']
    span = (result['last_ns'] - result['first_ns']) / _NANOSECONDS if recorded > 1 else 0.0
    result['lost'] = published - recorded
    if mode != 'floor' and result.get('first_sequence') is not None:
        result['lost_before_first'] = result['first_sequence'] - 1
        result['lost_after_last'] = published - result['last_sequence']
    result['published_per_second'] = published / result['seconds']
    result['published_mb_per_second'] = result['bytes'] / result['seconds'] / 1e6
    result['received_span_s'] = span
    result['messages_per_second'] = recorded / span if span > 0 else float('nan')
    result['mb_per_second'] = result['bytes_received'] / span / 1e6 if span > 0 else float('nan')
    return result


# ----------------------------------------------------------------------------------------------
# The lockstep run

def _default_params_file():
    """
    config/paper.yaml from the source tree, else from the installed share directory.
    """
    candidates = [Path(__file__).resolve().parents[1] / 'config' / 'paper.yaml']
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    for prefix in prefixes + [sys.prefix]:
        candidates.append(Path(prefix) / 'share' / 'tiny_decoupling' / 'config' / 'paper.yaml')
    return next((c for c in candidates if c.is_file()), None)


def lockstep(params_file, duration, environment, work_dir):
    """
    Run ``sim`` and count what its recorder recorded on each step topic.
    """
    from tiny_decoupling.bags.bag import read_metadata

    out = Path(work_dir) / 'lockstep'
    started = time.monotonic()
    process = subprocess.Popen(
        [sys.executable, '-m', 'tiny_decoupling.tools.sim', '--params-file', str(params_file),
         '--duration', repr(duration), '--out', str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=environment)
    try:
        stdout, stderr = process.communicate(timeout=SIM_TIMEOUT)
    except (KeyboardInterrupt, subprocess.TimeoutExpired):
        # Asked to stop, sim stops its nodes and closes its bag (SIGKILL would leave both).
        process.terminate()
        try:
            process.communicate(timeout=60.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()
        raise
    finished = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
    wall = time.monotonic() - started
    expected = int(round(duration / 0.001))
    result = {'exit_code': finished.returncode, 'wall_s': wall, 'expected_steps': expected}
    text = finished.stdout
    if '{' in text:
        try:
            summary, _ = json.JSONDecoder().raw_decode(text[text.index('{'):])
            result['sim_summary'] = {
                key: summary.get(key) for key in (
                    'steps', 'expected_steps', 'wall_time_s', 'real_time_factor',
                    'step_time_us', 'final_position_error_m')}
            result['expected_steps'] = summary.get('expected_steps', expected)
        except ValueError:
            pass
    if (out / 'bag').is_dir():
        info = read_metadata(out / 'bag')
        counts = {t['topic_metadata']['name']: t['message_count']
                  for t in info['topics_with_message_count']}
        result['recorded'] = {topic: counts.get(topic, 0) for topic in STEP_TOPICS}
    report = {m.group(1): m.group(3) for m in _REPORT_LINE.finditer(finished.stderr)}
    result['reported_dropped'] = {
        topic: (int(report[topic]) if report.get(topic) is not None else None)
        for topic in STEP_TOPICS if topic in report}
    result['every_step_recorded'] = bool(result.get('recorded')) and all(
        count == result['expected_steps'] for count in result['recorded'].values())
    if finished.returncode != 0:
        result['error'] = finished.stderr.strip().splitlines()[-1:] or ['']
    shutil.rmtree(out, ignore_errors=True)
    return result


# ----------------------------------------------------------------------------------------------
# Report

def _median(values):
    values = [v for v in values if v == v]
    return statistics.median(values) if values else float('nan')


def summarise_runs(runs):
    """
    Medians per scenario and mode, and the ratio of each recorder to the floor.
    """
    table = {}
    for scenario in SCENARIOS:
        for mode in MODES:
            chosen = [r for r in runs if r['scenario'] == scenario and r['mode'] == mode]
            if not chosen:
                continue
            table[(scenario, mode)] = {
                'runs': len(chosen),
                'published': _median([r['published'] for r in chosen]),
                'published_per_second': _median([r['published_per_second'] for r in chosen]),
                'recorded': _median([r['recorded'] for r in chosen]),
                'recorded_fraction': _median(
                    [r['recorded'] / r['published'] for r in chosen]),
                'lost': _median([r['lost'] for r in chosen]),
                'gaps': _median([r['gaps'] for r in chosen if 'gaps' in r]),
                'reported_dropped': _median([
                    r['reported_dropped'] for r in chosen
                    if r.get('reported_dropped') is not None]),
                'messages_per_second': _median([r['messages_per_second'] for r in chosen]),
                'messages_per_second_range': [
                    min(r['messages_per_second'] for r in chosen),
                    max(r['messages_per_second'] for r in chosen)],
                'mb_per_second': _median([r['mb_per_second'] for r in chosen]),
            }
        floor = table.get((scenario, 'floor'))
        for mode in ('inprocess', 'cli'):
            entry = table.get((scenario, mode))
            if floor and entry:
                entry['rate_vs_floor'] = (
                    entry['messages_per_second'] / floor['messages_per_second'])
    return table


def _format(value, digits=0):
    if value is None or value != value:
        return '—'
    return f'{value:,.{digits}f}'


def print_table(table, lockstep_result, stream=sys.stdout):
    header = ('scenario', 'mode', 'runs', 'published', 'pub/s', 'recorded', 'recorded %',
              'lost', 'gaps', 'reported', 'msg/s', 'MB/s', 'vs floor')
    rows = [header]
    for (scenario, mode), entry in table.items():
        rows.append((
            scenario, mode, str(entry['runs']), _format(entry['published']),
            _format(entry['published_per_second']), _format(entry['recorded']),
            _format(100 * entry['recorded_fraction'], 1), _format(entry['lost']),
            _format(entry['gaps']) if mode != 'floor' else '—',
            _format(entry['reported_dropped']) if mode != 'floor' else '—',
            _format(entry['messages_per_second']), _format(entry['mb_per_second'], 1),
            _format(entry.get('rate_vs_floor'), 2) if mode != 'floor' else '1'))
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    for index, row in enumerate(rows):
        print('  '.join(cell.rjust(width) for cell, width in zip(row, widths)), file=stream)
        if index == 0:
            print('  '.join('-' * width for width in widths), file=stream)
    print("(medians; msg/s and MB/s over each subscriber's receive span; gaps: missing "
          "sequence numbers in the bag; reported: the recorder's own drop count)", file=stream)
    if lockstep_result is not None:
        recorded = lockstep_result.get('recorded', {})
        print(f'\nlockstep (sim, paper.yaml): exit {lockstep_result["exit_code"]}, '
              f'{lockstep_result["wall_s"]:.1f} s wall; expected '
              f'{lockstep_result["expected_steps"]} per step topic; every one recorded: '
              f'{"yes" if lockstep_result["every_step_recorded"] else "NO"}', file=stream)
        for topic, count in recorded.items():
            dropped = lockstep_result['reported_dropped'].get(topic)
            print(f'  {topic}: {count} recorded, '
                  f'{dropped if dropped is not None else "?"} dropped', file=stream)


def run_benchmark(options):
    environment = _environment(options.domain_id)
    load_before = os.getloadavg()
    runs = []
    work_dir = tempfile.mkdtemp(prefix='recorder_bench_')
    try:
        for repetition in range(options.repeat):
            for scenario in options.scenarios:
                topic = f'/bench/{scenario}'
                for mode in options.modes:
                    if mode == 'cli':
                        result = _run_cli(scenario, topic, options.duration, environment,
                                          work_dir, options.paced_rate)
                    else:
                        result = _run_in_process(
                            mode, scenario, topic, options.duration, environment, work_dir,
                            options.paced_rate)
                    result = _summarise(mode, result)
                    result.update({'scenario': scenario, 'mode': mode, 'repetition': repetition})
                    runs.append(result)
                    print(f'[{repetition + 1}/{options.repeat}] {scenario:8s} {mode:9s} '
                          f'published {result["published"]:7d}  recorded {result["recorded"]:7d}'
                          f'  {result["messages_per_second"]:9.0f} msg/s '
                          f'{result["mb_per_second"]:7.1f} MB/s', file=sys.stderr, flush=True)
        lockstep_result = None
        if options.lockstep_duration > 0:
            params_file = options.params_file or _default_params_file()
            if params_file is None:
                print('no config/paper.yaml found: lockstep run skipped', file=sys.stderr)
            else:
                lockstep_result = lockstep(
                    params_file, options.lockstep_duration, environment, work_dir)
    finally:
        shutil.rmtree(work_dir, ignore_errors=True)
    table = summarise_runs(runs)
    print_table(table, lockstep_result)
    report = {
        'machine': {'cpus': os.cpu_count(), 'platform': sys.platform,
                    'python': sys.version.split()[0],
                    'executor': os.environ.get('TINY_DECOUPLING_EXECUTOR', 'events'),
                    'rmw': os.environ.get('RMW_IMPLEMENTATION', 'default'),
                    # Other work on the machine skews every number: say how busy it was.
                    'load_average_before': load_before, 'load_average_after': os.getloadavg()},
        'settings': {'duration_s': options.duration, 'repeat': options.repeat,
                     'publisher_qos': f'reliable, volatile, keep_last {PUBLISHER_DEPTH}',
                     'domain_id': options.domain_id},
        'summary': [dict(scenario=s, mode=m, **entry) for (s, m), entry in table.items()],
        'runs': runs,
        'lockstep': lockstep_result,
    }
    if options.out:
        Path(options.out).write_text(json.dumps(report, indent=2) + '\n')
        print(f'wrote {options.out}')
    return report


def parse_arguments(argv):
    parser = argparse.ArgumentParser(
        prog='recorder_bench',
        description='Flood the recorder with messages and report what it holds, against a '
                    'bare subscriber, plus a lockstep run of sim.')
    parser.add_argument('--duration', type=float, default=3.0,
                        help='seconds each publisher floods (default 3)')
    parser.add_argument('--repeat', type=int, default=3, help='repetitions (default 3)')
    parser.add_argument('--scenarios', nargs='+', choices=sorted(SCENARIOS),
                        default=list(SCENARIOS))
    parser.add_argument('--modes', nargs='+', choices=MODES, default=list(MODES))
    parser.add_argument('--paced-rate', type=float, default=PACED_RATE,
                        help=f'messages per second of the paced scenario (default '
                             f'{PACED_RATE:g})')
    parser.add_argument('--lockstep-duration', type=float, default=5.0,
                        help='sim time of the lockstep run, 0 to skip (default 5)')
    parser.add_argument('--params-file', help='params file of the lockstep run '
                        '(default config/paper.yaml)')
    parser.add_argument('--domain-id', type=int, default=170 + os.getpid() % 60,
                        help='ROS_DOMAIN_ID of the benchmark (default: one of its own)')
    parser.add_argument('--out', help='write the numbers as JSON to this file')
    # The publisher process (internal).
    parser.add_argument('--publish', choices=sorted(SCENARIOS), help=argparse.SUPPRESS)
    parser.add_argument('--topic', help=argparse.SUPPRESS)
    options = parser.parse_args(argv)
    if not (options.duration > 0 and options.repeat >= 1):
        parser.error('--duration must be positive and --repeat at least 1')
    return options


def main(args=None):
    """
    Command line of ``recorder_bench``.
    """
    options = parse_arguments(sys.argv[1:] if args is None else args)
    # A stop signal raises KeyboardInterrupt; the finally blocks stop the processes.
    signals = StopSignals(interrupt=True)
    try:
        if options.publish:
            return publish(
                options.publish, options.topic, options.duration, options.paced_rate)
        run_benchmark(options)
    except RuntimeError as error:
        print(f'recorder_bench: {error}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f'recorder_bench: stopped by {signals.requested}; nothing written',
              file=sys.stderr)
        return 0
    return 0


if __name__ == '__main__':
    sys.exit(main())
