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
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional, Sequence, TextIO

from tiny_decoupling.bags.reader import read_metadata
from tiny_decoupling.bench.flood import (
    flood_qos, FloodPublisher, PACED_RATE, publish, PUBLISHER_DEPTH, RUN_TIMEOUT, SCENARIOS)
from tiny_decoupling.bench.sim_run import run_sim
from tiny_decoupling.nodes.composition import config_path, STEP_TOPICS
from tiny_decoupling.nodes.lifetime import isolated_environment, StopSignals

# rclpy is imported where a subscriber runs in this process, not above (see .flood).
MODES = ('floor', 'inprocess', 'cli')
SIM_TIMEOUT = 300.0
# A subscriber is done once nothing new arrived for this long after the publisher finished.
IDLE_SECONDS = 1.0
# The CLI recorder's flush period: its bag file grows at least this often while it records.
CLI_FLUSH_PERIOD = 0.5
_REPORT_LINE = re.compile(r'(/\S+): (\d+) recorded, (?:(\d+) dropped|drops not known)')
_NANOSECONDS = 1e9


def _reported_drops(text: str) -> Dict[str, Optional[int]]:
    """Return the drop count of each topic in the recorder's report lines (None: not known)."""
    return {match[1]: None if match[3] is None else int(match[3])
            for match in _REPORT_LINE.finditer(text)}


def _floor_node(bag_dir: Path, topics: Dict[str, str], context: Any) -> Any:
    """
    Return a node with a raw subscription that only counts what arrives, and when.

    It answers as the Recorder node does (``matched_publishers()``, ``message_counts``),
    writing nothing; ``numbers`` says what it received.
    """
    import rclpy.node

    from tiny_decoupling.tools.recorder import message_class
    (topic, type_name), = topics.items()

    class FloorNode(rclpy.node.Node):
        def __init__(self) -> None:
            super().__init__('bench_floor', context=context)
            self.message_counts = {topic: 0}
            self.numbers = {'recorded': 0, 'bytes_received': 0, 'first_ns': None,
                            'last_ns': None}
            self.subscription = self.create_subscription(
                message_class(type_name), topic, self._receive, flood_qos(), raw=True)

        def _receive(self, data: bytes) -> None:
            numbers, now = self.numbers, time.time_ns()
            numbers['first_ns'] = now if numbers['first_ns'] is None else numbers['first_ns']
            numbers['last_ns'] = now
            numbers['recorded'] = self.message_counts[topic] = numbers['recorded'] + 1
            numbers['bytes_received'] += len(data)

        def matched_publishers(self) -> Dict[str, int]:
            return {topic: self.subscription.get_publisher_count()}

    return FloorNode()


def _bag_numbers(bag_dir: Path, topic: str) -> Dict[str, Any]:
    """Return count, bytes, receive span and sequence numbers of a bag's ``topic``."""
    from mcap.reader import make_reader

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


# One run

def _run_in_process(mode: str, scenario: str, topic: str, duration: float,
                    environment: Dict[str, str], work_dir: str, rate: float) -> Dict[str, Any]:
    """Run once with the floor or the Recorder node as the subscriber in this process."""
    from tiny_decoupling.nodes.session import ros_session
    from tiny_decoupling.tools.recorder import Recorder
    bag_dir = Path(work_dir) / f'{mode}_{scenario}'
    try:
        with ros_session() as session:
            node = session.add((_floor_node if mode == 'floor' else Recorder)(
                bag_dir, {topic: SCENARIOS[scenario]}, context=session.context))
            publisher = FloodPublisher(scenario, topic, duration, environment, rate)
            try:
                publisher.wait_until(
                    lambda: publisher.matched and node.matched_publishers()[topic] >= 1,
                    lambda: session.executor.spin_once(timeout_sec=0.05),
                    'publisher and subscriber did not match')
                publisher.go()
                publisher.wait_until_idle(lambda: node.message_counts[topic], IDLE_SECONDS,
                                          _spinning(session))
                if mode == 'floor':
                    return dict(publisher.result, **node.numbers)
                dropped = node.drop_counts[topic]
                node.close()
                return dict(publisher.result, **_bag_numbers(bag_dir, topic),
                            reported_dropped=dropped)
            finally:
                publisher.stop()
    finally:
        shutil.rmtree(bag_dir, ignore_errors=True)


def _spinning(session: Any) -> Any:
    """Return a wait that lets the executor run its own loop for a while, as `recorder` does."""
    from rclpy.task import Future
    never = Future()
    return lambda: session.executor.spin_until_future_complete(never, timeout_sec=0.1)


def _bag_size(bag_dir: Path) -> int:
    return sum(p.stat().st_size for p in Path(bag_dir).glob('*.mcap'))


def _run_cli(scenario: str, topic: str, duration: float, environment: Dict[str, str],
             work_dir: str, rate: float) -> Dict[str, Any]:
    """Run once with the ``recorder`` executable as the subscriber."""
    bag_dir = Path(work_dir) / f'cli_{scenario}'
    recorder = subprocess.Popen(
        [sys.executable, '-m', 'tiny_decoupling.tools.recorder', '--topics', topic, '--out',
         str(bag_dir), '--ros-args', '-p', f'flush_period:={CLI_FLUSH_PERIOD}'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=environment)
    publisher = None

    def matched() -> bool:
        if recorder.poll() is not None:
            raise RuntimeError('the recorder did not match the publisher')
        return publisher.matched

    try:
        publisher = FloodPublisher(scenario, topic, duration, environment, rate)
        publisher.wait_until(matched, lambda: time.sleep(0.05),
                             'the recorder did not match the publisher')
        publisher.go()
        # The recorder hands its chunk to the OS at least every flush period: once the files
        # stop growing for a few periods after the publisher is done, it has it all.
        publisher.wait_until_idle(lambda: _bag_size(bag_dir), 3 * CLI_FLUSH_PERIOD,
                                  lambda: time.sleep(0.1))
        recorder.send_signal(signal.SIGTERM)  # SIGINT is ignored in a background job
        output, _ = recorder.communicate(timeout=RUN_TIMEOUT)
        if recorder.returncode != 0:
            raise RuntimeError(f'recorder exited with {recorder.returncode}: {output[-500:]}')
        return dict(publisher.result, **_bag_numbers(bag_dir, topic),
                    reported_dropped=_reported_drops(output).get(topic))
    finally:
        if publisher is not None:
            publisher.stop()
        if recorder.poll() is None:
            recorder.kill()
            recorder.communicate()
        shutil.rmtree(bag_dir, ignore_errors=True)


def _summarise(mode: str, result: Dict[str, Any]) -> Dict[str, Any]:
    """Add the loss split and the sustained rates to one run's numbers; return them."""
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


# The lockstep run

def lockstep(params_file: str, duration: float, environment: Dict[str, str],
             work_dir: str) -> Dict[str, Any]:
    """Run ``sim`` and count what its recorder recorded on each step topic."""
    out = Path(work_dir) / 'lockstep'
    started = time.monotonic()
    run = run_sim(params_file, duration, out, environment, timeout=SIM_TIMEOUT)
    result = {'exit_code': run.exit_code, 'wall_s': time.monotonic() - started,
              'expected_steps': int(round(duration / 0.001))}
    if run.summary is not None:
        result['sim_summary'] = {key: run.summary.get(key) for key in (
            'steps', 'expected_steps', 'wall_time_s', 'real_time_factor', 'step_time_us',
            'final_position_error_m')}
        result['expected_steps'] = run.summary.get('expected_steps', result['expected_steps'])
    if (out / 'bag').is_dir():
        counts = {t['topic_metadata']['name']: t['message_count']
                  for t in read_metadata(out / 'bag')['topics_with_message_count']}
        result['recorded'] = {topic: counts.get(topic, 0) for topic in STEP_TOPICS}
    drops = _reported_drops(run.errors)
    result['reported_dropped'] = {topic: drops[topic] for topic in STEP_TOPICS if topic in drops}
    # The reference runs a step ahead: it has also sent the step after the last.
    result['every_step_recorded'] = bool(result.get('recorded')) and all(
        count == result['expected_steps'] + (topic == '/reference')
        for topic, count in result['recorded'].items())
    if run.exit_code != 0:
        result['error'] = [run.last_error]
    shutil.rmtree(out, ignore_errors=True)
    return result


# Report

def _median(chosen: List[Dict[str, Any]], key: str) -> float:
    """Return the median of ``key`` over the runs that have it (not None, not NaN)."""
    values = [r[key] for r in chosen if r.get(key) is not None and r[key] == r[key]]
    return statistics.median(values) if values else float('nan')


# The numbers of a run whose medians the table shows.
MEDIANS = ('published', 'published_per_second', 'recorded', 'recorded_fraction', 'lost', 'gaps',
           'reported_dropped', 'messages_per_second', 'mb_per_second')


def summarise_runs(runs: List[Dict[str, Any]]) -> Dict[tuple, Dict[str, Any]]:
    """Return medians per scenario and mode, and the ratio of each recorder to the floor."""
    table = {}
    for scenario in SCENARIOS:
        for mode in MODES:
            chosen = [dict(r, recorded_fraction=r['recorded'] / r['published'])
                      for r in runs if r['scenario'] == scenario and r['mode'] == mode]
            if chosen:
                rates = [r['messages_per_second'] for r in chosen]
                table[(scenario, mode)] = dict(
                    runs=len(chosen), **{key: _median(chosen, key) for key in MEDIANS},
                    messages_per_second_range=[min(rates), max(rates)])
        floor = table.get((scenario, 'floor'))
        for mode in ('inprocess', 'cli'):
            entry = table.get((scenario, mode))
            if floor and entry:
                entry['rate_vs_floor'] = (
                    entry['messages_per_second'] / floor['messages_per_second'])
    return table


def _format(value: Optional[float], digits: int = 0) -> str:
    if value is None or value != value:
        return '—'
    return f'{value:,.{digits}f}'


def print_table(table: Dict[tuple, Dict[str, Any]], lockstep_result: Optional[Dict[str, Any]],
                stream: TextIO = sys.stdout) -> None:
    """Print the medians as a table, then the lockstep run."""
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


def _paper_params_file() -> Optional[str]:
    """Return config/paper.yaml of the package, or None where there is none."""
    try:
        return config_path('paper.yaml')
    except (LookupError, OSError):  # not in the source tree, share/ or the ament index
        return None


def _measure(options: argparse.Namespace, environment: Dict[str, str],
             work_dir: str) -> List[Dict[str, Any]]:
    """Run every scenario in every mode, ``options.repeat`` times; return the runs."""
    runs = []
    for repetition in range(options.repeat):
        for scenario in options.scenarios:
            topic = f'/bench/{scenario}'
            for mode in options.modes:
                if mode == 'cli':
                    result = _run_cli(scenario, topic, options.duration, environment,
                                      work_dir, options.paced_rate)
                else:
                    result = _run_in_process(mode, scenario, topic, options.duration,
                                             environment, work_dir, options.paced_rate)
                result = _summarise(mode, result)
                result.update({'scenario': scenario, 'mode': mode, 'repetition': repetition})
                runs.append(result)
                print(f'[{repetition + 1}/{options.repeat}] {scenario:8s} {mode:9s} '
                      f'published {result["published"]:7d}  recorded {result["recorded"]:7d}'
                      f'  {result["messages_per_second"]:9.0f} msg/s '
                      f'{result["mb_per_second"]:7.1f} MB/s', file=sys.stderr, flush=True)
    return runs


def run_benchmark(options: argparse.Namespace) -> Dict[str, Any]:
    """Run the floods and the lockstep run, print the table; return the report."""
    environment = isolated_environment(options.domain_id)
    load_before = os.getloadavg()
    work_dir = tempfile.mkdtemp(prefix='recorder_bench_')
    lockstep_result = None
    try:
        runs = _measure(options, environment, work_dir)
        if options.lockstep_duration > 0:
            params_file = options.params_file or _paper_params_file()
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


def parse_arguments(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    """Return the options of ``recorder_bench``'s command line (without the program name)."""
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


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``recorder_bench`` on ``argv`` (no program name; None: ``sys.argv[1:]``)."""
    options = parse_arguments(argv)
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
