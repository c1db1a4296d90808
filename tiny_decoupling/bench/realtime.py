"""
Measure real-time wake-up jitter against the kernel's floor, in the same run on the same machine.

    bench --realtime [--period 0.001] [--duration 10] [--slice 2] [--repeat 3]
                     [--priority 0] [--lock-memory] [--cpus 0 ...] [--out realtime.json]
                     [--figure realtime.png]

Three timers at the same period, each for the same time, taking turns in slices:

- ``cyclictest``: rt-tests' measure of the kernel's timer floor, one thread on
  clock_nanosleep (``make rt-tests`` installs it; bench says when it is absent);
- ``rclpy_timer``: a bare rclpy node whose wall timer does nothing, on the executor the
  package's nodes spin (EventsExecutor), in a process of its own;
- ``package``: the package's real-time loop, plant, reference and controller in processes of
  their own with config/physical.yaml in ``mode: realtime``; the controller's timer is the
  one measured, by the statistics it reports on /diagnostics.

They take turns in slices of ``--slice`` seconds, in an order that rotates each round, until
each has been measured for ``--duration``: each slice a fresh run (the rclpy timer and the
package started, warmed up, counted for the slice, stopped), so that a machine whose floor
drifts over the minutes of a run (a VM's host) weighs on the three alike.

Each is measured idle and then under a fixed synthetic load: a process that streams through
32 MB of memory without pause on the last CPU. The three timers run on the other CPUs
(``--cpus``, by default every CPU but the load's); the package's plant and reference, which
stand for the cart's hardware, on the rest (with the load). The wake-up latency of a period
is the time its callback started minus the time it was due (cyclictest's measure of its own
thread); the rclpy timer and the package skip a warm-up (the package's start-up) before
they count. The priority settings are the same for all three: ``--priority`` SCHED_FIFO
(cyclictest ``-p``, the nodes' ``realtime_priority``), ``--lock-memory`` (``-m``,
``lock_memory``), ``--cpus`` (``-a``, ``cpu_affinity``). Medians of ``--repeat`` runs; a
ratio is the median of each run's ratio to the floors of the same slices' rounds. While the
rclpy timer or the package is measured, cyclictest runs alongside at SCHED_FIFO 99 as a
witness: a slice in which it, too, was later than the gains' delay margin is one in which
the machine itself stalled (a VM's host taking its CPUs), and the timers' worst latency is
also given over the other slices. Asserts nothing. SIGINT, SIGTERM or SIGHUP stop it: its
processes are stopped, nothing is written, exit 0.
"""

import argparse
import json
import math
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from tiny_decoupling.core.wake_statistics import bin_of, BINS, LatencySummary
from tiny_decoupling.nodes.composition import (
    config_path, create_node, NodeSpec, run_nodes, stop_processes)
from tiny_decoupling.nodes.lifetime import isolated_environment, StopSignals

WHICH = ('cyclictest', 'rclpy_timer', 'package')
LOADS = ('realtime', 'realtime_loaded')  # the JSON's sections: idle, then under load
STATISTICS = ('p50_us', 'p99_us', 'p999_us', 'max_us')
CONFIG = 'physical.yaml'
# The load: a process streaming through 32 MB (more than the caches hold) on one CPU.
LOAD = ('import os, sys\n'
        'import numpy as np\n'
        'os.sched_setaffinity(0, {int(sys.argv[1])})\n'
        'block = np.ones(4_000_000)\n'
        'while True:\n'
        '    np.multiply(block, 1.0000001, out=block)\n')
CYCLICTEST_HISTOGRAM_US = 100_000  # its histogram's range; beyond it only the maximum is known
START_TIMEOUT = 120.0  # s a measuring process may take beyond its warm-up and duration
HARVEST = signal.SIGUSR1  # to a measuring process: write the slice's latencies, stop yourself
COUNT = signal.SIGUSR2  # to a measuring process: count from now
WITNESS_PRIORITY = 99  # cyclictest alongside a slice: above all the bench starts


def scheduling_parameters(options: argparse.Namespace) -> Dict[str, Any]:
    """Return the controller's scheduling parameters of the bench's priority settings."""
    return {'realtime_priority': options.priority, 'lock_memory': options.lock_memory,
            **({'cpu_affinity': options.cpus} if options.cpus else {})}


def bench_cpus() -> List[int]:
    """Return the CPUs bench may use, in order."""
    return sorted(os.sched_getaffinity(0))


def load_cpu() -> int:
    """Return the CPU the synthetic load runs on: the last one bench may use."""
    return bench_cpus()[-1]


def other_cpus(taken: Optional[List[int]]) -> List[int]:
    """Return the CPUs bench may use but ``taken``; all of them if that leaves none."""
    return [cpu for cpu in bench_cpus() if cpu not in (taken or [])] or bench_cpus()


def hardware_cpus(timer_cpus: Optional[List[int]]) -> List[int]:
    """Return the CPUs of the plant and the reference: those the timers do not use, if any."""
    return other_cpus(timer_cpus)


def timer_cpus() -> List[int]:
    """Return the CPUs the timers run on by default: every one but the load's, if any."""
    return other_cpus([load_cpu()])


def cyclictest_command(options: argparse.Namespace, duration: float,
                       every_cpu: bool = False) -> Optional[List[str]]:
    """
    Return cyclictest's command for ``duration`` s at the bench's settings; None if absent.

    One thread, on the CPUs of ``--cpus``; with ``every_cpu``, one thread pinned to each CPU
    the bench may use.
    """
    binary = shutil.which('cyclictest')
    if binary is None:
        return None
    interval_us = max(1, round(options.period * 1e6))
    cpus = bench_cpus() if every_cpu else options.cpus
    command = [binary, '-t', str(len(cpus) if every_cpu else 1), '-q', '-i', str(interval_us),
               '-l', str(max(1, round(duration / options.period))),
               '-h', str(CYCLICTEST_HISTOGRAM_US)]
    if options.priority:
        command += ['-p', str(options.priority)]
    if options.lock_memory:
        command.append('-m')
    if cpus:
        command += ['-a', ','.join(map(str, cpus))]
    return command


def cyclictest(options: argparse.Namespace,
               duration: Optional[float] = None) -> Optional[Dict[str, Any]]:
    """Run cyclictest for ``duration`` s (``options.duration``); its latencies, None if absent."""
    duration = options.duration if duration is None else duration
    command = cyclictest_command(options, duration)
    if command is None:
        return None
    done = subprocess.run(command, capture_output=True, text=True,
                          timeout=duration + START_TIMEOUT)
    if done.returncode != 0:
        raise RuntimeError(f'cyclictest failed: {done.stderr.strip()[-500:]}')
    return parse_cyclictest(done.stdout)


class Witness:
    """
    cyclictest alongside a timer's slice: how late the machine itself was meanwhile.

    A VM's host takes its CPUs away now and then (here about every 30 s, for some 100 ms):
    whatever timer runs then is that late, the kernel's own included. The witness runs at
    SCHED_FIFO 99, above anything the bench starts, so that only the machine itself can hold
    it up: it tells such a slice from one in which the timer itself was late. It has a
    thread on each CPU bench may use, since the host may take one virtual CPU and leave the
    other. Nothing is started if cyclictest is absent, and ``max_us`` is None then,
    or if the OS refused it that priority.
    """

    def __init__(self, options: argparse.Namespace, seconds: float):
        command = cyclictest_command(
            argparse.Namespace(**dict(vars(options), priority=WITNESS_PRIORITY)), seconds,
            every_cpu=True)
        self._process = None if command is None else subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._seconds = seconds

    def max_us(self) -> Optional[float]:
        """Wait for the witness to end; return its worst latency (µs), None if none ran."""
        if self._process is None:
            return None
        output, _ = self._process.communicate(timeout=self._seconds + START_TIMEOUT)
        if self._process.returncode != 0:
            return None  # no real-time priority for it here: no account of the machine
        return parse_cyclictest(output)['max_us']

    def stop(self) -> None:
        """End the witness if it still runs."""
        if self._process is not None and self._process.poll() is None:
            self._process.kill()
            self._process.communicate()


def parse_cyclictest(output: str) -> Dict[str, Any]:
    """
    Return cyclictest's histogram output (``-q -h N``) as the package's latency summary.

    Its bins are 1 µs wide; each is counted in the package's bin of its middle, and the
    periods beyond its range at its maximum, which it reports exactly. With several threads
    (a column each), their periods are pooled and the maximum is the worst of theirs.
    """
    counts = np.zeros(BINS, dtype=np.int64)
    max_us, overflows = None, 0
    for line in output.splitlines():
        if line.startswith('# Max Latencies:'):
            max_us = max(int(field) for field in line.split(':')[1].split())
        elif line.startswith('# Histogram Overflows:'):
            overflows = sum(int(field) for field in line.split(':')[1].split())
        elif line and line[0].isdigit():
            latency_us, *columns = (int(field) for field in line.split())
            periods = sum(columns)
            if periods:
                counts[bin_of(latency_us * 1000 + 500)] += periods
    if max_us is None:
        raise RuntimeError(f'cyclictest printed no maximum: {output[-300:]!r}')
    if overflows:
        counts[bin_of(max_us * 1000)] += overflows
    return measured(LatencySummary.of(counts, 0, max_us * 1000), counts)


def measured(summary: LatencySummary, counts: np.ndarray) -> Dict[str, Any]:
    """Return a run's summary with its histogram's non-empty bins (bin index: periods)."""
    filled = np.flatnonzero(counts)
    histogram = {int(index): int(counts[index]) for index in filled}
    return dict(summary.as_dict(), histogram=histogram)


def pooled(slices: List[Dict[str, Any]], margin_ms: Optional[float] = None) -> Dict[str, Any]:
    """
    Return the latencies of a timer's slices as those of one run (histograms summed).

    When every slice had a witness (``host_max_us``, see :class:`Witness`) and ``margin_ms``
    is given, also the machine's worst latency over them (``host_max_us``), the slices in
    which it was later than the margin (``host_stalled_slices`` of ``slices``), and the
    timer's worst latency in the other slices (``max_us_host_clear``; None if none).
    """
    counts = np.zeros(BINS, dtype=np.int64)
    for result in slices:
        for index, periods in result['histogram'].items():
            counts[int(index)] += periods
    maxima = [result['max_us'] for result in slices if result['max_us'] is not None]
    max_ns = round(max(maxima) * 1e3) if maxima else None
    run = measured(LatencySummary.of(
        counts, sum(result['missed_periods'] for result in slices), max_ns), counts)
    if margin_ms is None or not slices or any(
            result.get('host_max_us') is None for result in slices):
        return run
    clear = [result for result in slices if result['host_max_us'] <= margin_ms * 1e3]
    clear_maxima = [result['max_us'] for result in clear if result['max_us'] is not None]
    run.update(slices=len(slices), host_stalled_slices=len(slices) - len(clear),
               host_max_us=max(result['host_max_us'] for result in slices),
               max_us_host_clear=max(clear_maxima) if clear_maxima else None)
    return run


class Measured:
    """
    A timer of ``bench --realtime`` in processes of its own, for one slice.

    ``processes`` are (Popen, log) pairs, the measuring one (the bare timer, or the
    controller) last. It writes a line to ``slices_path`` once warmed up, and one with the
    latencies counted when HARVEST asks.
    """

    def __init__(self, processes: List[tuple], slices_path: str):
        self.processes, self.slices_path = processes, slices_path
        self.measuring = processes[-1][0]
        self._lines = 0

    def wait_line(self, timeout: float) -> None:
        """Wait for the measuring process's next line."""
        deadline = time.monotonic() + timeout
        while _count_lines(self.slices_path) <= self._lines:
            if self.measuring.poll() is not None or time.monotonic() > deadline:
                log = self.processes[-1][1]
                log.seek(0)
                raise RuntimeError(f'a measuring process did not answer (exit code '
                                   f'{self.measuring.poll()}): {log.read()[-800:]}')
            time.sleep(0.001)  # polling its file: it writes, bench reads
        self._lines += 1

    def measure_slice(self, seconds: float) -> None:
        """Count the periods due in the next ``seconds``."""
        self.measuring.send_signal(COUNT)
        time.sleep(seconds)  # the slice being measured
        self.measuring.send_signal(HARVEST)
        self.wait_line(START_TIMEOUT)

    def slices(self) -> List[Dict[str, Any]]:
        """Return the latencies of every slice measured."""
        with open(self.slices_path) as stream:
            lines = [json.loads(line) for line in stream if line.strip()]
        return [line for line in lines if 'histogram' in line]

    def stop(self) -> None:
        """End every process."""
        stop_processes(self.processes, signal.SIGTERM, timeout=20)


def _count_lines(path: str) -> int:
    """Return how many whole lines the file at ``path`` has (0 before it exists)."""
    try:
        with open(path, 'rb') as stream:
            return stream.read().count(b'\n')
    except FileNotFoundError:
        return 0


def start_measured(which: str, options: argparse.Namespace, environment: Dict[str, str],
                   directory: str) -> Measured:
    """
    Start the bare rclpy timer or the package's loop; return it once warmed up.

    For the package, with a priority, the plant and the reference run one below the
    controller and on the CPUs the timers do not use: the plant stands for the cart's
    hardware, which on a real cart is not on the controller's CPUs, and the controller is
    the loop that ros2_control would give the priority and the CPUs.
    """
    os.makedirs(directory, exist_ok=True)
    slices_path = os.path.join(directory, f'{which}.jsonl')
    if which == 'rclpy_timer':
        commands = [['--bare-timer']]
    else:
        specs = run_nodes(1, mode='realtime', control_period=options.period,
                          **scheduling_parameters(options))
        hardware = {'realtime_priority': max(0, options.priority - 1),
                    'lock_memory': options.lock_memory,
                    'cpu_affinity': hardware_cpus(options.cpus)}
        specs = [NodeSpec(spec.kind, spec.namespace, dict(spec.parameters) if
                          spec.kind == 'controller' else dict(spec.parameters, **hardware),
                          spec.remaps)
                 for spec in specs]
        # The controller, which is measured, last.
        specs.sort(key=lambda spec: spec.kind == 'controller')
        commands = [['--node', spec.to_json()] for spec in specs]
    processes = []
    try:
        for command in commands:
            log = tempfile.TemporaryFile('w+')
            processes.append((subprocess.Popen(
                [sys.executable, '-m', 'tiny_decoupling.bench.realtime', *command,
                 *common_arguments(options), '--slices-out', slices_path], env=environment,
                stdout=log, stderr=subprocess.STDOUT), log))
        measured_timer = Measured(processes, slices_path)
        measured_timer.wait_line(options.warmup + START_TIMEOUT)
    except BaseException:
        if processes:
            Measured(processes, slices_path).stop()
        raise
    return measured_timer


def common_arguments(options: argparse.Namespace) -> List[str]:
    """Return the arguments that pass the bench's settings on to a measuring process."""
    arguments = ['--period', repr(options.period), '--warmup', repr(options.warmup),
                 '--priority', str(options.priority)]
    if options.lock_memory:
        arguments.append('--lock-memory')
    if options.cpus:
        arguments += ['--cpus', *map(str, options.cpus)]
    return arguments


def node_process(options: argparse.Namespace) -> int:
    """
    Run one process of a measured timer: a node of the package's loop, or the bare timer.

    The controller and the bare timer warm up, say so in ``--slices-out``, and from then on
    answer bench: COUNT resets their statistics (counting the periods due from then on),
    HARVEST appends the latencies counted since to the file as one JSON line. They run
    until SIGTERM, like the plant and the reference; bench stops and resumes them all.
    """
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node
    from rclpy.task import Future

    from tiny_decoupling.core.wake_statistics import WakeStatistics
    from tiny_decoupling.nodes.runtime import first_due_ns
    from tiny_decoupling.nodes.scheduling import apply_scheduling
    from tiny_decoupling.nodes.session import ros_session
    with ros_session(['bench', '--ros-args', '--log-level', 'error']) as session:
        if options.node:
            spec = NodeSpec.from_json(options.node)
            node = session.add(create_node(spec, config_path(CONFIG), session.context))
            if spec.kind != 'controller':
                session.spin_until_done(Future(), timeout=3600.0, slice_sec=0.5)
                return 0
            # The controller's timer starts once the plant has subscribed to its torques.
            deadline = time.monotonic() + START_TIMEOUT
            while not node.loop_timers and time.monotonic() < deadline:
                session.spin_until_done(Future(), timeout=0.05, slice_sec=0.05)
            if not node.loop_timers:
                raise RuntimeError('the controller did not start its loop')
            wake = node.loop_timers[0].statistics
        else:
            node = session.add(Node('rclpy_timer', context=session.context))
            apply_scheduling(options.priority, options.cpus or [], options.lock_memory)
            wake = WakeStatistics(options.period)
            timer = node.create_timer(options.period, lambda: wake.tick(time.monotonic_ns()),
                                      clock=Clock(clock_type=ClockType.STEADY_TIME))
            wake.start(first_due_ns(timer))
        session.spin_until_done(Future(), timeout=options.warmup, slice_sec=0.5)
        slices = open(options.slices_out, 'a')

        def harvest(*_: Any) -> None:
            slices.write(json.dumps(measured(wake.run_summary(), wake.run_counts())) + '\n')
            slices.flush()

        signal.signal(COUNT, lambda *_: wake.reset(time.monotonic_ns()))
        signal.signal(HARVEST, harvest)
        slices.write(json.dumps({'warmed_up': True}) + '\n')  # bench stops it now
        slices.flush()
        session.spin_until_done(Future(), timeout=3600.0, slice_sec=0.5)
    return 0


def load_process(environment: Dict[str, str]) -> subprocess.Popen:
    """Start the synthetic load on the last CPU this process may use."""
    return subprocess.Popen([sys.executable, '-c', LOAD, str(load_cpu())], env=environment,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def measure(options: argparse.Namespace, environment: Dict[str, str],
            margin_ms: Optional[float] = None) -> Dict[str, Any]:
    """Take every measurement, ``options.repeat`` times; return the raw runs."""
    runs: Dict[str, Dict[str, list]] = {load: {which: [] for which in WHICH} for load in LOADS}
    rounds = max(1, math.ceil(options.duration / options.slice - 1e-9))
    seconds = options.duration / rounds
    for repeat in range(options.repeat):
        for load in LOADS:
            with tempfile.TemporaryDirectory() as directory:
                results = measure_turns(
                    options, environment, directory, load, rounds, seconds, margin_ms)
            for which in WHICH:
                result = results[which]
                runs[load][which].append(result)
                said = ('not installed (make rt-tests)' if result is None else
                        ', '.join(f'{key} {result[key]:.0f}' for key in STATISTICS))
                if result is not None and which != 'cyclictest' and 'slices' in result:
                    said += (f'; the machine later than the margin in '
                             f'{result["host_stalled_slices"]} of {result["slices"]} slices')
                print(f'  run {repeat + 1} {load:15} {which:11} {said}', file=sys.stderr,
                      flush=True)
    return runs


def measure_turns(options: argparse.Namespace, environment: Dict[str, str], directory: str,
                  load: str, rounds: int, seconds: float,
                  margin_ms: Optional[float] = None) -> Dict[str, Any]:
    """
    Measure the three timers in turns, ``rounds`` slices of ``seconds`` each; pooled.

    While the rclpy timer or the package is measured, cyclictest runs alongside as the
    witness of the machine's own stalls (:class:`Witness`), judged against ``margin_ms``.
    """
    loader = load_process(environment) if load == 'realtime_loaded' else None
    slices: Dict[str, List[Dict[str, Any]]] = {which: [] for which in WHICH}
    try:
        for turn in range(rounds):
            for which in WHICH[turn % 3:] + WHICH[:turn % 3]:
                if which == 'cyclictest':
                    result = cyclictest(options, seconds)
                    if result is not None:  # its own witness
                        slices[which].append(dict(result, host_max_us=result['max_us']))
                    continue
                timer = start_measured(which, options, environment,
                                       os.path.join(directory, str(turn)))
                witness = None
                try:
                    witness = Witness(options, seconds)
                    timer.measure_slice(seconds)
                    host_max_us = witness.max_us()
                    slices[which] += [dict(result, host_max_us=host_max_us)
                                      for result in timer.slices()]
                finally:
                    if witness is not None:
                        witness.stop()
                    timer.stop()
        return {which: pooled(results, margin_ms) if results else None
                for which, results in slices.items()}
    finally:
        if loader is not None:
            loader.kill()
            loader.wait()


def medians(runs: Dict[str, Dict[str, list]]) -> Dict[str, Any]:
    """Return the medians of each statistic, and the medians of the package's ratios."""
    table: Dict[str, Any] = {}
    for load, by_which in runs.items():
        section = table[load] = {}
        for which, results in by_which.items():
            results = [result for result in results if result is not None]
            if results:
                row = section[which] = {
                    key: statistics.median(result[key] for result in results)
                    for key in STATISTICS + ('missed_periods',)}
                if all('host_stalled_slices' in result for result in results):
                    row.update(_host_medians(results))
        # Each run's package against the floors measured in the same minutes, then the
        # median of those ratios: the machine's own state drifts more between runs.
        for floor in ('rclpy_timer', 'cyclictest'):
            runs_of = zip(by_which['package'], by_which[floor])
            pairs = [(package, other) for package, other in runs_of
                     if package is not None and other is not None]
            for key in ('p99_us', 'max_us') if pairs else ():
                section.setdefault('ratios', {})[f'package_vs_{floor}_{key[:-3]}'] = (
                    statistics.median(package[key] / other[key] for package, other in pairs))
    return table


def _host_medians(results: List[Dict[str, Any]]) -> Dict[str, Any]:
    """Return the witness's account over runs: slices summed, latencies their medians."""
    clear = [result['max_us_host_clear'] for result in results
             if result['max_us_host_clear'] is not None]
    return {'slices': sum(result['slices'] for result in results),
            'host_stalled_slices': sum(result['host_stalled_slices'] for result in results),
            'host_max_us': statistics.median(result['host_max_us'] for result in results),
            'max_us_host_clear': statistics.median(clear) if clear else None}


def print_report(table: Dict[str, Any], options: argparse.Namespace, margin_ms: float) -> None:
    """Print the medians as a table, then the ratios and the gains' delay margin."""
    print(f'wake-up latency at {options.period * 1e3:g} ms, {options.duration:g} s each, '
          f'priority {options.priority or "none (SCHED_OTHER)"}'
          f'{", memory locked" if options.lock_memory else ""}'
          f'{f", CPUs {options.cpus}" if options.cpus else ""}; medians of {options.repeat}')
    print(f'{"load":8} {"which":12} {"p50 us":>9} {"p99 us":>9} {"p99.9 us":>9} '
          f'{"max us":>9} {"missed":>7}')
    for load, section in table.items():
        for which in WHICH:
            if which not in section:
                print(f'{_load_name(load):8} {which:12} not installed (make rt-tests)')
                continue
            row = section[which]
            print(f'{_load_name(load):8} {which:12} {row["p50_us"]:9.0f} {row["p99_us"]:9.0f} '
                  f'{row["p999_us"]:9.0f} {row["max_us"]:9.0f} {row["missed_periods"]:7.0f}')
        for name, ratio in section.get('ratios', {}).items():
            print(f'  {_load_name(load)}: {name.replace("_", " ")} {ratio:.2f}x')
        package = section.get('package', {})
        if 'host_stalled_slices' in package:
            clear = package['max_us_host_clear']
            print(f'  {_load_name(load)}: the machine itself (cyclictest alongside) later than '
                  f'the margin in {package["host_stalled_slices"]} of {package["slices"]} of '
                  f"the package's slices (median of runs' worst "
                  f'{package["host_max_us"] / 1e3:.1f} ms); package max in the others '
                  + ('n/a' if clear is None else f'{clear / 1e3:.1f} ms'))
    print(f"the gains' delay margin (config/{CONFIG}): {margin_ms:.1f} ms")


def _load_name(load: str) -> str:
    return 'loaded' if load == 'realtime_loaded' else 'idle'


def draw(runs: Dict[str, Dict[str, list]], options: argparse.Namespace, path: str) -> None:
    """Draw the latencies' histograms, idle and loaded, every repeat pooled, as a PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from tiny_decoupling.core.wake_statistics import bin_value_ns
    figure = Figure(figsize=(11.0, 4.2), dpi=100, layout='constrained')
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, 2, sharey=True)
    for panel, load in zip(axes, LOADS):
        for which in WHICH:
            counts = np.zeros(BINS)
            for result in runs[load][which]:
                for index, periods in (result or {}).get('histogram', {}).items():
                    counts[int(index)] += periods
            if counts.sum() == 0:
                continue
            filled = np.flatnonzero(counts)
            edges = np.arange(filled[0], filled[-1] + 2)
            panel.stairs(counts[filled[0]:filled[-1] + 1] / counts.sum(),
                         [bin_value_ns(edge - 0.5) * 1e-3 for edge in edges], label=which)
        panel.set_xscale('log')
        panel.set_yscale('log')
        panel.set_xlabel('wake-up latency [µs]')
        panel.set_title(f'{_load_name(load)}: {options.period * 1e3:g} ms period')
        panel.grid(True, alpha=0.4)
        panel.legend()
    axes[0].set_ylabel('fraction of periods (bins of 2.3 %)')
    figure.savefig(path)


def delay_margin_ms() -> float:
    """Return the delay margin (ms) of the gains of config/physical.yaml's controller."""
    from tiny_decoupling.core.control import delay_margin
    from tiny_decoupling.nodes.composition import node_parameters
    values = node_parameters(config_path(CONFIG), '/controller')
    return delay_margin(values['k0'], values['k1']) * 1e3


def parser() -> argparse.ArgumentParser:
    """Return the parser of ``bench --realtime``'s arguments."""
    parser = argparse.ArgumentParser(prog='bench --realtime',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('--period', type=float, default=0.001, help='timer period (s)')
    parser.add_argument('--duration', type=float, default=10.0,
                        help='time each timer is measured (s)')
    parser.add_argument('--slice', type=float, default=2.0,
                        help='time each timer is measured in one turn (s)')
    parser.add_argument('--warmup', type=float, default=2.0,
                        help='time the rclpy timer and the package run before they count (s)')
    parser.add_argument('--repeat', type=int, default=3, help='runs of each measurement')
    parser.add_argument('--priority', type=int, default=0,
                        help='SCHED_FIFO priority of all three (0: none)')
    parser.add_argument('--lock-memory', action='store_true', help='mlockall in all three')
    parser.add_argument('--cpus', type=int, nargs='+',
                        help="CPUs the three timers run on (default: all but the load's)")
    parser.add_argument('--out', help='write the results as JSON here')
    parser.add_argument('--figure', help='draw the histograms into this PNG')
    parser.add_argument('--node', help=argparse.SUPPRESS)  # a node of the package's loop
    parser.add_argument('--bare-timer', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--slices-out', help=argparse.SUPPRESS)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``bench --realtime`` on ``argv`` (no program name, no --realtime); return 0 or 2."""
    options = parser().parse_args(argv)
    # A stop signal raises KeyboardInterrupt; the finally blocks stop the processes.
    signals = StopSignals(interrupt=True)
    if options.node or options.bare_timer:
        return node_process(options)
    if not (options.period > 0 and options.duration > 0 and options.slice > 0
            and options.warmup >= 0
            and options.repeat >= 1 and 0 <= options.priority <= 99):
        print('bench --realtime: --period, --duration, --slice and --repeat must be positive, '
              '--warmup not negative, --priority from 0 to 99', file=sys.stderr)
        return 2
    if options.cpus is None:
        options.cpus = timer_cpus()
    elif not set(options.cpus) <= set(bench_cpus()):
        print(f'bench --realtime: --cpus {" ".join(map(str, options.cpus))} is not among the '
              f'CPUs this process may use ({" ".join(map(str, bench_cpus()))})',
              file=sys.stderr)
        return 2
    environment = isolated_environment(210 + os.getpid() % 10)  # DDS domains end at 232
    margin = delay_margin_ms()
    try:
        runs = measure(options, environment, margin)
    except KeyboardInterrupt:
        print(f'bench: stopped by {signals.requested}; nothing written', file=sys.stderr)
        return 0
    table = medians(runs)
    print_report(table, options, margin)
    if options.figure:
        draw(runs, options, options.figure)
        print(f'wrote {options.figure}')
    if options.out:
        with open(options.out, 'w') as stream:
            json.dump({'period_s': options.period, 'duration_s': options.duration,
                       'slice_s': options.duration / math.ceil(
                           options.duration / options.slice - 1e-9),
                       'warmup_s': options.warmup, 'repeat': options.repeat,
                       'priority': options.priority, 'lock_memory': options.lock_memory,
                       'cpus': options.cpus, 'delay_margin_ms': margin, **table,
                       'runs': runs}, stream, indent=2)
    return 0


if __name__ == '__main__':
    sys.exit(main())
