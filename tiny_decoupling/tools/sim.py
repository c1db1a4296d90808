"""
Run a whole experiment: plant, reference and controller in lockstep, recorded.

    sim --params-file config/paper.yaml --duration 20 --out runs/paper [--in-process]

writes into --out: ``bag/`` (a rosbag2 MCAP bag of every topic of the run), ``summary.json``,
the figures, and ``logs/`` with each node's output. The nodes run as separate processes, or
with --in-process composed with the recorder in this process on one executor. The recorder
runs in this process and the nodes start only once it is matched to each of their topics,
so nothing is lost.

SIGINT, SIGTERM or SIGHUP, to sim alone or to its whole process group (Ctrl-C), stop the run:
sim stops its nodes, closes the bag and writes the summary of what was run, without figures,
and exits with 0; a further signal while it stops is ignored. Its nodes end by themselves if
sim is killed outright (the parent-death signal, see :mod:`.lifetime`).
"""

import argparse
import json
import math
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.task import Future
from std_msgs.msg import Empty

from tiny_decoupling.bags.bag_file import BagWriteError, cannot_write_in
from tiny_decoupling.bags.layout import METADATA_FILE, RECOVERING_SUFFIX, RESERVE_FILE
from tiny_decoupling.core.frames import from_point_c, point_c_from_axle
from tiny_decoupling.core.guards import MAX_PLAUSIBLE_SPEED, MAX_PLAUSIBLE_TURN_RATE
from tiny_decoupling.nodes.composition import (
    closest_name, command, create_node, node_parameters, NodeSpec, read_params_file, run_nodes,
    section_matches, STEP_TOPICS, stop_processes)
from tiny_decoupling.nodes.controller import PARAMETERS as CONTROLLER_PARAMETERS
from tiny_decoupling.nodes.lifetime import child_environment, stop_signals_blocked, StopSignals
from tiny_decoupling.nodes.odometry import PARAMETERS as ODOMETRY_PARAMETERS
from tiny_decoupling.nodes.plant import PARAMETERS as PLANT_PARAMETERS
from tiny_decoupling.nodes.reference import PARAMETERS as REFERENCE_PARAMETERS
from tiny_decoupling.nodes.runtime import ConfigurationError
from tiny_decoupling.nodes.session import parse_ros_arguments, ros_session, Session
from tiny_decoupling.tools.recorder import QUEUE_DEPTH, Recorder

TOPICS = {
    '/clock': 'rosgraph_msgs/msg/Clock',
    '/odom': 'nav_msgs/msg/Odometry',
    '/joint_states': 'sensor_msgs/msg/JointState',
    '/reference': 'nav_msgs/msg/Odometry',
    '/reference_path': 'nav_msgs/msg/Path',
    '/wheel_torques': 'std_msgs/msg/Float64MultiArray',
}
# In a run with an odometry node, the plant's exact odometry: the cart as it is.
GROUND_TRUTH = '/ground_truth'
# Exit code of a plant that stopped a run because it diverged.
PLANT_DIVERGED = 3
# The parameters each node of a run declares (and rclpy's own).
DECLARED = {kind: {spec.name for spec in table} | {'use_sim_time'} for kind, table in (
    ('plant', PLANT_PARAMETERS), ('reference', REFERENCE_PARAMETERS),
    ('controller', CONTROLLER_PARAMETERS), ('odometry', ODOMETRY_PARAMETERS))}


class StopSpinning(Exception):
    """Raised from a callback to take the executor out of its spin at once."""


class RunFailed(Exception):
    """The experiment could not be run; the message is the one-line reason."""


class Experiment:
    """The nodes and the recorder of one run, and the bookkeeping to end it cleanly."""

    PROGRESS_PERIOD = 0.5  # s
    STALL_TIMEOUT = 15.0  # s of wall time without a torque after which a run has failed

    def __init__(self, params_file: str, duration: float, out_dir: Path, context: Context,
                 realtime: bool = False, in_process: bool = False):
        self.params_file = str(params_file)
        self.duration = duration
        self.out_dir = Path(out_dir)
        self.period = step_period(params_file)
        self.steps = int(round(duration / self.period))
        # A plant's sensors sensor_delay late send as many fewer measurements in a run.
        self.measurements = self.steps - (0 if realtime else math.ceil(
            plant_value(params_file, 'sensor_delay') / self.period - 1e-9))
        self.odometry = has_odometry(params_file)
        self.context = context
        self.realtime = realtime
        self.in_process = in_process
        topics = dict(TOPICS, **{GROUND_TRUTH: TOPICS['/odom']} if self.odometry else {})
        self.recorder = Recorder(self.out_dir / 'bag', topics, context=context)
        # A bag that cannot be written (disk full) ends the run, with the recorder's one line.
        self.recorder.done.add_done_callback(lambda _: self._fail(str(self.recorder.failure)))
        self.processes = {}  # kind: (Popen, log file)
        self.nodes = {}      # kind: node, when composed
        self.finished = Future()
        self._plant_done_at = None
        self.divergence = None  # the plant's reason, if it stopped the run as diverged
        self._interactive = sys.stderr.isatty()

    def start(self, session: Session) -> None:
        """Start the three nodes, each waiting for the recorder before it talks."""
        logs = self.out_dir / 'logs'
        logs.mkdir(parents=True, exist_ok=True)
        # Publishers as deep as the recorder's queues: a recorder that falls behind for a
        # moment loses nothing (reliable KEEP_LAST repairs only what is still in history).
        specs = run_nodes(1, duration=self.duration, odometry=self.odometry,
                          wait_for_recorder=True,
                          qos_depth=QUEUE_DEPTH, mode='realtime' if self.realtime else 'lockstep')
        specs = [odometry_start(spec, self.params_file) for spec in specs]
        for spec in specs:
            if self.in_process:
                try:
                    node = create_node(spec, self.params_file, self.context)
                except ConfigurationError as error:
                    raise RunFailed(f'{spec.kind}: {error}') from None
                self.nodes[spec.kind] = session.add(node)
                continue
            log = open(logs / f'{spec.kind}.log', 'w')
            # The nodes stay in sim's process group (Ctrl-C reaches them too) and end with it.
            with stop_signals_blocked():  # until each handles them
                self.processes[spec.kind] = (subprocess.Popen(
                    command(spec, self.params_file), stdout=log, stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL, env=child_environment()), log)
        self.started = time.monotonic()
        self._torques, self._stepped_at = 0, time.monotonic()
        self.recorder.create_timer(self.PROGRESS_PERIOD, self._poll)

    def stop_on(self, signals: StopSignals) -> None:
        """End the run as interrupted once ``signals`` (a StopSignals) has had a signal."""
        self._signals = signals
        # The signal's handler sends this process a message whose callback ends the run: in a
        # composed run the executor never runs out of work, its timers (_poll) wait until the
        # run is over and it does not look at the future it spins for; and rclpy's
        # EventsExecutor takes no guard condition. Publishing takes no lock that Python code
        # holds, which the handler could find taken.
        topic = f'/_sim_{os.getpid()}/stop'
        wake = self.recorder.create_publisher(Empty, topic, 1)
        self.recorder.create_subscription(Empty, topic, self._on_stop_message, 1)
        signals.on_signal = lambda: wake.publish(Empty())
        if signals.requested is not None:  # before the run was ready to hear it
            signals.on_signal()

    def _on_stop_message(self, _: Empty) -> None:
        # The progress timer may have seen the signal first and ended the run: the message
        # then comes while stop() takes the nodes' last words, and has nothing left to end.
        if not self.finished.done() and self.poll_signals():
            raise StopSpinning  # out of the executor, between two callbacks

    def poll_signals(self) -> bool:
        """Settle the run as interrupted if a stop signal came; return True if one did."""
        signals = getattr(self, '_signals', None)
        if signals is None or signals.requested is None:
            return False
        self._settle('interrupted')
        return True

    def _plant_exit_code(self) -> Optional[int]:
        """Return the plant's exit code once it has stopped, else None."""
        if self.in_process:
            plant = self.nodes['plant']
            return plant.exit_code if plant.done.done() else None
        return self.processes['plant'][0].poll()

    def _poll(self) -> None:
        """Show progress; finish when the plant is done and every step is recorded."""
        # A signal to sim's process group also stops the nodes: that is no failure of theirs.
        if self.poll_signals():
            return
        counts = self.recorder.message_counts
        # One torque a step in lockstep; on wall time the clock tells.
        torques = counts.get('/wheel_torques', 0)
        self._show_progress(time.monotonic() - self.started if self.realtime
                            else torques * self.period)
        if torques != self._torques:
            self._torques, self._stepped_at = torques, time.monotonic()
        elif time.monotonic() - self._stepped_at > self.STALL_TIMEOUT and (
                self._plant_exit_code() is None):
            self._fail(f'no step for {self.STALL_TIMEOUT:g} s (no wheel torque recorded): '
                       + self._why_stalled())
            return
        for name, (process, _) in self.processes.items():
            code = process.poll()
            if code is not None and not (name == 'plant' and code in (0, PLANT_DIVERGED)):
                self._fail(f'{name} exited with code {code}: {self._last_log_line(name)}')
                return
        code = self._plant_exit_code()
        if code is None:
            return
        if code == PLANT_DIVERGED and self.divergence is None:
            self.divergence = (self.nodes['plant'].stop_reason if self.in_process
                               else self._last_log_line('plant'))
        if self._plant_done_at is None:
            self._plant_done_at = time.monotonic()
        # The plant has stopped; wait for its last messages to reach the bag. What is still
        # missing after a grace period is reported by the summary.
        recorded = min(counts.get(topic, 0) for topic in STEP_TOPICS)
        if recorded >= self.measurements or time.monotonic() - self._plant_done_at > 2.0:
            self._settle('finished')

    def _why_stalled(self) -> str:
        """Say what each node refused, which is what a run that does not step has to go on."""
        if self.in_process:
            refused = {name: node.diagnostics.drops.counts for name, node in self.nodes.items()
                       if node.diagnostics.drops.counts}
            return (f'the nodes dropped {refused}' if refused else
                    "no node dropped anything: see the nodes' output")
        return '; '.join(f'{name}: {self._last_log_line(name)}' for name in self.processes)

    def _show_progress(self, sim_time: float) -> None:
        wall = time.monotonic() - self.started
        fraction = min(1.0, sim_time / self.duration)
        line = (f'sim {sim_time:7.2f} / {self.duration:.2f} s  [{fraction:6.1%}]  '
                f'wall {wall:6.1f} s')
        if self._interactive:
            print('\r' + line, end='', file=sys.stderr, flush=True)
        elif int(wall / self.PROGRESS_PERIOD) % 10 == 0:
            print(line, file=sys.stderr, flush=True)

    def _last_log_line(self, name: str) -> str:
        """Return the node's last log line, without rclpy's severity, time and name prefix."""
        path = self.out_dir / 'logs' / f'{name}.log'
        lines = [line for line in path.read_text(errors='replace').splitlines() if line.strip()]
        return lines[-1].split(']: ', 1)[-1] if lines else 'no output'

    def _fail(self, reason: str) -> None:
        if not self.finished.done():
            self.finished.set_result(RunFailed(reason))

    def _settle(self, outcome: str) -> None:
        if not self.finished.done():
            self.finished.set_result(outcome)

    def stop(self, executor: Optional[Executor] = None) -> None:
        """
        End every node (processes: SIGTERM, then SIGKILL if it hangs) and close the bag.

        ``executor``, if given, is spun meanwhile: the recorder takes the nodes' last words.
        """
        for node in self.nodes.values():
            if hasattr(node, 'on_exit'):
                node.on_exit()
        # SIGTERM, not SIGINT: a node keeps ignoring a signal ignored when it started, and
        # the shells start a script's background jobs (sim &) with SIGINT ignored.
        stop_processes(self.processes.values(), signal.SIGTERM, timeout=10, spin=None if (
            executor is None) else lambda: executor.spin_once(timeout_sec=0.05))
        if executor is not None:
            # What the nodes sent before they ended may still wait in the recorder's queues:
            # take it until nothing more comes.
            never, deadline, counts = Future(), time.monotonic() + 5.0, None
            while counts != self.recorder.message_counts and time.monotonic() < deadline:
                counts = dict(self.recorder.message_counts)
                executor.spin_until_future_complete(never, timeout_sec=0.2)
        self.recorder.close()
        if self._interactive:
            print(file=sys.stderr)


def declared_value(params_file: str, node: str, name: str) -> Any:
    """Return ``node``'s parameter ``name`` in ``params_file``, or its default (ValueError)."""
    table = {'plant': PLANT_PARAMETERS, 'controller': CONTROLLER_PARAMETERS,
             'odometry': ODOMETRY_PARAMETERS}[node]
    spec = next(spec for spec in table if spec.name == name)
    return spec.coerce(node_parameters(params_file, f'/{node}').get(spec.name, spec.default))


def plant_value(params_file: str, name: str) -> Any:
    """Return the plant's parameter ``name`` in ``params_file``, or its default (ValueError)."""
    return declared_value(params_file, 'plant', name)


def odometry_consistency(params_file: str) -> List[str]:
    """
    Refuse an odometry the controller would misread; return warnings of one that will drift.

    Raises ConfigurationError when the odometry node reports one point and the controller
    reads odom as the other. The odometry's geometry differing from the plant's is a
    calibration error a run may mean to show: a warning.
    """
    if not has_odometry(params_file):
        return []
    reported = declared_value(params_file, 'odometry', 'odom_point')
    read = declared_value(params_file, 'controller', 'odom_point')
    if reported != read:
        raise ConfigurationError(
            f'params file {params_file}: odometry reports odom of {reported} (odom_point) but '
            f'the controller reads it as {read}: give both the same odom_point')
    names = ('wheel_radius', 'half_track') + (('com_offset',) if reported == 'c' else ())
    warnings = []
    for name in names:
        theirs, truth = (declared_value(params_file, 'odometry', name),
                         plant_value(params_file, name))
        if theirs != truth:
            warnings.append(f"params file {params_file}: odometry's {name} {theirs:g} is not "
                            f"the plant's {truth:g}: its odometry will drift")
    return warnings


def control_period(params_file: str) -> float:
    """Return the plant's control_period in ``params_file``, or its default (ValueError)."""
    return plant_value(params_file, 'control_period')


def step_period(params_file: str) -> float:
    """
    Return the sim time between two lockstep steps (ValueError).

    The plant publishes its sensors and waits for a torque every N control periods,
    N = round(1 / (publish_rate * control_period)), at least 1.
    """
    period = control_period(params_file)
    return period * max(1, round(1.0 / (plant_value(params_file, 'publish_rate') * period)))


def odometry_start(spec: NodeSpec, params_file: str) -> NodeSpec:
    """
    Give a simulated cart's odometry the plant's start and limits, unless the file says.

    The plant's ``initial_pose`` is its point c's, d = the plant's ``com_offset`` ahead of
    its axle; the odometry node's is that of the point it reports (``odom_point``: the axle,
    or its own idea of point c), in the plant's frame. Its ``max_speed`` and
    ``max_turn_rate`` are the plant's divergence limits: the plant's joint states are true
    to the last, and its own divergence check is what ends a run that runs away, where a
    real cart's limits in the odometry would stall the lockstep loop at the first step
    beyond them.
    """
    if spec.kind != 'odometry':
        return spec
    declared = node_parameters(params_file, '/odometry')
    parameters = {name: limit for name, limit in (('max_speed', MAX_PLAUSIBLE_SPEED),
                                                  ('max_turn_rate', MAX_PLAUSIBLE_TURN_RATE))
                  if name not in declared}
    if 'initial_pose' not in declared:
        axle, _ = from_point_c('axle', plant_value(params_file, 'initial_pose'),
                               (0.0, 0.0, 0.0), plant_value(params_file, 'com_offset'))
        values = odometry_values(params_file)
        pose = (point_c_from_axle(axle, (0.0, 0.0, 0.0), values['com_offset'])[0]
                if values['odom_point'] == 'c' else axle)
        parameters['initial_pose'] = list(pose)
    return NodeSpec(spec.kind, spec.namespace, dict(spec.parameters, **parameters),
                    spec.remaps)


def odometry_values(params_file: str) -> Dict[str, Any]:
    """Return the odometry node's parameters in ``params_file``, its defaults for the rest."""
    defaults = {parameter.name: parameter.default for parameter in ODOMETRY_PARAMETERS}
    return dict(defaults, **node_parameters(params_file, '/odometry'))


def point_c_run(run: Any, point: str, com_offset: float) -> Any:
    """Return ``run`` with its odom arrays of point c, from odometry of ``point``."""
    import numpy as np

    if point == 'axle':
        run.odom_x = run.odom_x + com_offset * np.cos(run.odom_theta)
        run.odom_y = run.odom_y + com_offset * np.sin(run.odom_theta)
    return run


def has_odometry(params_file: str) -> bool:
    """
    Say whether ``params_file`` has an ``odometry`` section: the run has an odometry node.

    The section must name the node: a wildcard (``/**``) applies to one if it is there.
    """
    return any(key == '/odometry' for key, _ in read_params_file(params_file))


def check_configuration(params_file: str, duration: float, out_dir: str) -> List[str]:
    """
    Refuse a run that could not start or end, before any node starts.

    Raises ConfigurationError with one line that names the file, the option or the
    parameter. Returns the warnings of what the run would ignore: params file sections that
    apply to none of its nodes, and parameters a node does not declare.
    """
    # The file as the nodes' rcl will read it: sim gives its values to them with -p.
    parse_ros_arguments(['sim', '--ros-args', '--params-file', str(params_file)])
    if not (duration > 0 and math.isfinite(duration)):
        raise ConfigurationError('--duration must be a positive number of seconds')
    longest = next(spec.high for spec in PLANT_PARAMETERS if spec.name == 'duration')
    if duration > longest:
        raise ConfigurationError(f'--duration must be at most {longest:g} s (the longest run '
                                 f'a plant takes), got {duration:g}')
    try:
        period = control_period(params_file)
    except ValueError as error:
        raise ConfigurationError(f'params file {params_file}: plant: {error}') from None
    if duration < period:
        # Its plant would stop before its first step, and the run wait for it for ever.
        raise ConfigurationError(
            f'--duration {duration:g} s is shorter than one control period of the plant '
            f'({period:g} s): the run would have no step')
    if not str(out_dir):
        raise ConfigurationError('--out must name a directory (an empty one writes here)')
    out_dir = Path(out_dir)
    why = cannot_write_in(out_dir)
    if why is not None:
        raise ConfigurationError(f'--out {out_dir}: {why}')
    # Its bag/ is replaced: only when it holds a bag, not a user's files.
    bag = out_dir / 'bag'
    strangers = sorted(path.name for path in (bag.iterdir() if bag.is_dir() else ()) if not (
        path.is_file() and (path.suffix == '.mcap' or path.name.endswith(RECOVERING_SUFFIX)
                            or path.name in (METADATA_FILE, RESERVE_FILE))))
    if strangers or (bag.exists() and not bag.is_dir()):
        raise ConfigurationError(
            f'--out {out_dir}: {bag} holds what is no bag ({", ".join(strangers[:3]) or "a file"}'
            f'{", ..." if len(strangers) > 3 else ""}): not replaced; give another --out')
    out_dir.mkdir(parents=True, exist_ok=True)
    return configuration_warnings(params_file) + odometry_consistency(params_file)


def configuration_warnings(params_file: str) -> List[str]:
    """
    Return one line for each thing of ``params_file`` that the run ignores.

    That is each section that applies to no node of the run, and each parameter it gives a
    node that the node does not declare.
    """
    nodes = {spec.name: spec.kind for spec in run_nodes(1, odometry=has_odometry(params_file))}
    warnings = []
    for key, _ in read_params_file(params_file):
        if not any(section_matches(key, name) for name in nodes):
            match = closest_name(key.rsplit('/', 1)[-1], nodes.values())
            warnings.append(
                f'params file {params_file}: section {key!r} applies to none of the nodes of '
                f'the run ({", ".join(nodes)}; ignored)'
                + (f'; did you mean {match!r}?' if match else ''))
    for name, kind in nodes.items():
        for parameter in sorted(set(node_parameters(params_file, name)) - DECLARED[kind]):
            match = closest_name(parameter, DECLARED[kind])
            warnings.append(
                f'params file {params_file}: unknown parameter {parameter!r} for {name} '
                '(not declared; ignored)' + (f'; did you mean {match!r}?' if match else ''))
    return warnings


def run_experiment(params_file: str, duration: float, out_dir: Union[str, Path],
                   realtime: bool = False,
                   in_process: bool = False) -> Tuple[Dict[str, Any], List[Path]]:
    """Run, record, summarise and plot one experiment; return the summary and the figures."""
    from tiny_decoupling.tools.plot import make_figures
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if (out_dir / 'bag').exists():
        shutil.rmtree(out_dir / 'bag')
    # The signals are sim's own, not rclpy's: the context outlives them, so that the nodes
    # are stopped and the bag is closed.
    signals = StopSignals()
    # Once the bag is closed, what is left is letting go of rclpy, which can hang: the
    # session's teardown watchdog ends sim then.
    with ros_session() as session:
        try:
            experiment = Experiment(params_file, duration, out_dir, session.context, realtime,
                                    in_process)
        except BagWriteError as error:  # a disk full, or gone, before the first message
            raise RunFailed(str(error)) from None
        session.add(experiment.recorder)
        try:
            outcome = _run(experiment, session, signals)
        finally:
            signals.on_signal = None  # the run is over: what it would wake is going
            # A run cut short has its last steps in flight: the recorder takes them while the
            # nodes stop. A finished run has them all (see _poll), and what the nodes say as
            # they stop (the controller's zero torque) comes after its end.
            cut_short = experiment.finished.done() and (
                experiment.finished.result() == 'interrupted')
            # (A composed run's nodes would step on: there the nodes are stopped in place.)
            experiment.stop(session.executor if cut_short and not in_process else None)
    if experiment.recorder.failure is not None:
        raise RunFailed(str(experiment.recorder.failure))
    if isinstance(outcome, RunFailed):
        raise outcome
    summary, run = _summary(experiment, outcome, signals.requested)
    summary = _json_ready(summary)
    (out_dir / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n')
    # Figures take seconds: a run asked to stop goes without them.
    figures = [] if summary['interrupted'] else make_figures(run, out_dir)
    return summary, figures


def _json_ready(value: Any) -> Any:
    """Return ``value`` with every float that is not finite as None: NaN is no JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _json_ready(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(item) for item in value]
    return value


def _run(experiment: Experiment, session: Session,
         signals: StopSignals) -> Union[str, 'RunFailed']:
    """Start the run and spin until it is over; return its outcome."""
    experiment.stop_on(signals)
    experiment.start(session)
    while not experiment.finished.done():
        try:
            session.spin_until_done(experiment.finished)
        except StopSpinning:
            pass
    return experiment.finished.result()


def _summary(experiment: Experiment, outcome: str,
             signal_name: Optional[str]) -> Tuple[Dict[str, Any], Any]:
    """Return a run's summary and the run as read from its bag (RunFailed: steps missing)."""
    from tiny_decoupling.tools.analysis import load_run, summarize
    bag = experiment.out_dir / 'bag'
    run = point_c_run(load_run(bag, odom_topic=GROUND_TRUTH if experiment.odometry else 'odom'),
                      plant_value(experiment.params_file, 'odom_point'),
                      plant_value(experiment.params_file, 'com_offset'))
    summary = summarize(run)
    if experiment.odometry:
        summary.update(_drift(experiment.params_file, load_run(bag), run))
    summary.update(_timing(bag, experiment.steps, experiment.period, experiment.realtime,
                           controller_period(experiment.params_file)))
    summary['diverged'] = experiment.divergence is not None
    summary['divergence_reason'] = experiment.divergence
    # The signal that stopped the run before its end, if one did; how each node ended.
    summary['interrupted'] = signal_name if outcome == 'interrupted' else None
    summary['node_exit_codes'] = {name: process.returncode
                                  for name, (process, _) in experiment.processes.items()}
    if summary['interrupted'] is None and not (summary['diverged'] or experiment.realtime) and (
            summary['steps'] < experiment.measurements):
        raise RunFailed(f'only {summary["steps"]} of {experiment.measurements} steps were '
                        'recorded')
    return summary, run


def _drift(params_file: str, estimate: Any, truth: Any) -> Dict[str, Any]:
    """
    Return the odometry node's drift from the ground truth (``truth``: of point c).

    The estimate is taken to the plant's point c through the axle: the odometry node's own
    ``com_offset`` undoes its point c (odom_point c), the plant's goes to the true one.
    """
    from tiny_decoupling.tools.analysis import odometry_drift

    values = odometry_values(params_file)
    if values['odom_point'] == 'c':
        estimate = point_c_run(estimate, 'axle', -values['com_offset'])
    return odometry_drift(point_c_run(estimate, 'axle', plant_value(params_file, 'com_offset')),
                          truth)


def controller_period(params_file: str) -> float:
    """Return the controller's control_period in ``params_file``: its timer's in realtime."""
    spec = next(spec for spec in CONTROLLER_PARAMETERS if spec.name == 'control_period')
    return spec.coerce(node_parameters(params_file, '/controller').get(spec.name, spec.default))


def _timing(bag_dir: Path, steps: int, period: float, realtime: bool,
            command_period: float) -> Dict[str, Any]:
    """
    Return the wall time of the stepping, from the first step to the last torque received.

    In realtime also how regularly the controller's timer sent its commands, against its
    ``command_period``. One pass over the bag.
    """
    import numpy as np

    from tiny_decoupling.bags.reader import read_messages
    first = None
    torque_times = []
    # The first step: the first /clock in lockstep, the first odometry in realtime.
    for topic, _, log_time, _ in read_messages(
            bag_dir, topics=['/clock', '/odom', '/wheel_torques']):
        if topic == '/wheel_torques':
            torque_times.append(log_time)
        elif first is None:
            first = log_time
    # None (JSON's null) where nothing was stepped: NaN is no JSON.
    wall = ((torque_times[-1] - first) * 1e-9 if first is not None and torque_times
            else None)
    timing = {
        'expected_steps': steps,
        'control_period_s': period,
        'wall_time_s': wall,
        'real_time_factor': steps * period / wall if wall else None,
        'step_time_us': wall / steps * 1e6 if wall is not None and steps else None,
    }
    spacing = np.diff(np.array(torque_times, dtype=float) * 1e-9)
    if realtime and spacing.size:
        jitter = np.abs(spacing - command_period)
        timing.update({
            'command_spacing_median_ms': float(np.median(spacing) * 1e3),
            'command_jitter_median_ms': float(np.median(jitter) * 1e3),
            'command_jitter_p99_ms': float(np.percentile(jitter, 99) * 1e3),
            'command_jitter_max_ms': float(jitter.max() * 1e3),
        })
    return timing


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``sim`` on ``argv`` (no program name; None: ``sys.argv[1:]``); return the exit code."""
    parser = argparse.ArgumentParser(
        prog='sim', description='Run plant, reference and controller in lockstep, record the '
        'run to a rosbag2 MCAP bag, and write summary.json and the figures.')
    parser.add_argument('--params-file', required=True, help='ROS 2 params file (config/*.yaml)')
    parser.add_argument('--duration', type=float, default=20.0, help='sim time to run (s)')
    parser.add_argument('--out', required=True, help='output directory (its bag/ is replaced)')
    parser.add_argument('--realtime', action='store_true',
                        help='run every node in mode realtime, on wall time, instead of lockstep')
    parser.add_argument('--in-process', action='store_true',
                        help='compose the three nodes with the recorder in this process, on one '
                        'executor, instead of one process each')
    options = parser.parse_args(argv)
    try:
        warnings = check_configuration(options.params_file, options.duration, options.out)
    except ConfigurationError as error:
        print(f'sim: {error}', file=sys.stderr)
        return 2
    for warning in warnings:
        print(f'sim: warning: {warning}', file=sys.stderr)
    try:
        summary, figures = run_experiment(options.params_file, options.duration, options.out,
                                          options.realtime, options.in_process)
    except RunFailed as error:
        print(f'sim: run failed: {error}', file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=2))
    for path in figures:
        print(f'wrote {path}')
    if summary['interrupted']:
        print(f'sim: stopped by {summary["interrupted"]} after {summary["steps"]} of '
              f'{summary["expected_steps"]} steps; the bag is closed, summary.json is of the '
              'steps run, no figures', file=sys.stderr)
        return 0
    if summary['diverged']:
        print(f'sim: run stopped: {summary["divergence_reason"]}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
