"""
Signals, everywhere the same: SIGINT, SIGTERM and SIGHUP end every executable cleanly.

Each executable runs in a session of its own (start_new_session), so that a signal to its
process group reaches it and every process it started, as Ctrl-C or a closing terminal does,
and so that what is left of it afterwards can be looked for in /proc by its group. A second
signal is sent while it closes: it is ignored, and says so.
"""

import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from nav_msgs.msg import Odometry
import pytest
import rclpy
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader
from std_msgs.msg import Float64MultiArray

from tiny_decoupling import EXECUTABLES
from tiny_decoupling.bags.reader import read_messages
from tiny_decoupling.bags.writer import BagWriter
from tiny_decoupling.nodes.composition import STEP_TOPICS
from tiny_decoupling.nodes.lifetime import STOP_SIGNALS
from tiny_decoupling.nodes.qos import CONTROL_QOS

REPO = Path(__file__).resolve().parents[1]
PAPER = str(REPO / 'config' / 'paper.yaml')
IGNORED = 'ignored: stopping already'
# Messages the witness sends the recorder before it is signalled.
ODOMETRY_SENT = 20


def live_processes():
    """(pid, parent pid, process group) of every process that has not ended (no zombies)."""
    found = []
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            stat = Path('/proc', entry, 'stat').read_text()
        except OSError:
            continue  # ended while we looked
        # The command name, in parentheses, may hold spaces: the fields follow its last ')'.
        state, parent, group = stat[stat.rindex(')') + 2:].split()[:3]
        if state not in 'ZX':
            found.append((int(entry), int(parent), int(group)))
    return found


def group_members(group):
    """Return the PIDs of the live processes of process group ``group``."""
    return [pid for pid, _, member_of in live_processes() if member_of == group]


def children(pid):
    """Return the PIDs of the live children of ``pid``."""
    return [child for child, parent, _ in live_processes() if parent == pid]


_STARTED = []
# The executables keep ignoring a stop signal ignored when they start (nohup's SIGHUP, the
# SIGINT of a background job, which this test run may be): they start as from a terminal,
# with none ignored but those named.
SIGNALS_AT_START = ('import os, signal, sys\n'
                    'for number in (signal.SIGHUP, signal.SIGINT, signal.SIGTERM):\n'
                    '    ignored = str(int(number)) in sys.argv[1].split(",")\n'
                    '    signal.signal(number, signal.SIG_IGN if ignored else signal.SIG_DFL)\n'
                    'os.execv(sys.executable, [sys.executable, *sys.argv[2:]])\n')


def start(tmp_path, module, *arguments, ignored=()):
    """
    Start an executable in a session of its own, its output to a log.

    That is its entry point, as installed, the ``ignored`` signals ignored from the start.
    """
    log = tmp_path / f'{module}.log'
    with open(log, 'w') as stream:
        process = subprocess.Popen(
            [sys.executable, '-c', SIGNALS_AT_START, ','.join(str(int(n)) for n in ignored),
             '-m', 'tiny_decoupling.executables', module, *arguments], stdout=stream,
            stderr=subprocess.STDOUT, start_new_session=True)
    process.log = log
    _STARTED.append(process)
    return process


@pytest.fixture(autouse=True)
def _nothing_left_running():
    """Leave no process of a test that failed half-way to disturb the next ones."""
    yield
    while _STARTED:
        process = _STARTED.pop()
        if group_members(process.pid):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()


def wait_until(condition, process, timeout=60.0, executor=None):
    """Spin (or poll) until ``condition()``; fail if ``process`` ends or time runs out."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert process.poll() is None, f'ended early: {process.log.read_text()[-2000:]}'
        assert time.monotonic() < deadline, 'condition not met in time'
        if executor is not None:
            executor.spin_once(timeout_sec=0.02)
        else:
            time.sleep(0.01)  # polling /proc: nothing to spin


def ended_cleanly(process, timeout=60.0, orphans_end_within=0.0):
    """
    Wait for ``process``; assert exit code 0, no traceback and nothing of it left.

    Nothing is left at once or, for a child it had just started when signalled (and so
    could not stop), once the parent-death signal has ended it. Returns its output.
    """
    try:
        process.wait(timeout=timeout)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    output = process.log.read_text()
    assert process.returncode == 0, output[-3000:]
    assert 'Traceback' not in output, output[-3000:]
    deadline = time.monotonic() + orphans_end_within
    while group_members(process.pid) and time.monotonic() < deadline:
        time.sleep(0.01)  # polling /proc
    assert group_members(process.pid) == [], f'left behind: {group_members(process.pid)}'
    return output


def catches_sigterm(pid):
    """Whether process ``pid`` has a handler of its own for SIGTERM (Python has none)."""
    try:
        status = Path('/proc', str(pid), 'status').read_text()
    except OSError:
        return False  # ended
    caught = next(line for line in status.splitlines() if line.startswith('SigCgt:'))
    return bool(int(caught.split()[1], 16) >> (signal.SIGTERM - 1) & 1)


@pytest.mark.parametrize('executable', sorted(EXECUTABLES))
def test_a_stop_signal_while_an_executable_starts_ends_it_quietly(tmp_path, executable):
    """
    Ctrl-C, a closing terminal or a supervisor's SIGTERM in the second of its imports.

    The signal comes to the group as soon as the entry point handles it: before the module
    of the executable (rclpy, numpy) is imported.
    """
    signum = STOP_SIGNALS[sorted(EXECUTABLES).index(executable) % len(STOP_SIGNALS)]
    process = start(tmp_path, executable)
    deadline = time.monotonic() + 30.0
    while not catches_sigterm(process.pid):  # polled without a pause: the window is short
        assert process.poll() is None, process.log.read_text()
        assert time.monotonic() < deadline, 'the entry point never handled SIGTERM'
    os.killpg(process.pid, signum)
    assert ended_cleanly(process) == f'{executable}: stopped by {signum.name} while starting\n'


def send(process, signum, by_group):
    """Send ``signum`` to ``process`` alone or to its whole process group."""
    if by_group:
        os.killpg(process.pid, signum)
    else:
        os.kill(process.pid, signum)


@pytest.fixture
def witness(ros_context):
    """Make a node of the test's own, and a plain executor that spins it."""
    node = rclpy.create_node('witness', context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    yield node, executor
    executor.shutdown()
    node.destroy_node()


def bag_size(directory):
    """Bytes in the .mcap files of a bag directory so far."""
    return sum(path.stat().st_size for path in Path(directory).glob('*.mcap'))


def write_bag(directory):
    """Write a small bag for replay to loop over: 20 torque arrays, 10 ms apart."""
    with BagWriter(directory) as bag:
        bag.add_topic('/signals/torques', 'std_msgs/msg/Float64MultiArray', [CONTROL_QOS])
        for index in range(20):
            bag.write('/signals/torques', serialize_message(
                Float64MultiArray(data=[float(index), 0.0])), 10**9 + index * 10**7)
    return directory


# The first signal, and the one sent while the executable closes (None: none). SIGHUP goes
# to the process group, as a closing terminal sends it; the others to the process alone.
SIGNALS = {
    'INT': (signal.SIGINT, None),
    'TERM then INT': (signal.SIGTERM, signal.SIGINT),
    'HUP then TERM': (signal.SIGHUP, signal.SIGTERM),
}


@pytest.mark.parametrize('signals', SIGNALS.values(), ids=SIGNALS)
@pytest.mark.parametrize('executable', [
    'plant_node', 'reference_node', 'controller_node', 'odometry_node', 'recorder', 'replay'])
def test_signals_end_every_executable_cleanly(witness, tmp_path, executable, signals):
    node, executor = witness
    first, second = signals
    arguments = {
        'plant_node': ['--ros-args', '-p', 'mode:=realtime'],
        'reference_node': ['--ros-args', '-p', 'mode:=realtime'],
        'controller_node': [],
        'odometry_node': [],
        'recorder': ['--topics', '/odom', '--out', str(tmp_path / 'bag'), '--ros-args', '-p',
                     'flush_period:=0.1'],
        'replay': [str(write_bag(tmp_path / 'replayed')), '--loop'],
    }[executable]
    torques = []
    # Being subscribed to, the controller opens its start gate; the others are up once
    # their topics are in the graph.
    node.create_subscription(Float64MultiArray, 'wheel_torques',
                             lambda msg: torques.append(tuple(msg.data)), CONTROL_QOS)
    odometry = node.create_publisher(Odometry, 'odom', CONTROL_QOS)
    process = start(tmp_path, executable, *arguments)
    up = {'plant_node': lambda: node.count_publishers('/joint_states') > 0,
          'reference_node': lambda: node.count_publishers('/reference') > 0,
          'controller_node': lambda: node.count_subscribers('/reference') > 0,
          'odometry_node': lambda: node.count_subscribers('/joint_states') > 0,
          'recorder': lambda: odometry.get_subscription_count() > 0,
          'replay': lambda: node.count_publishers('/signals/torques') > 0}[executable]
    try:
        wait_until(up, process, executor=executor)
        if executable == 'recorder':
            size = bag_size(tmp_path / 'bag')
            for index in range(ODOMETRY_SENT):
                message = Odometry()
                message.pose.pose.position.x = float(index)
                odometry.publish(message)
            assert odometry.wait_for_all_acked(Duration(seconds=10.0))
            # Taken, not only received: the bag grows at the next flush (0.1 s).
            wait_until(lambda: bag_size(tmp_path / 'bag') > size, process, executor=executor)
        send(process, first, by_group=first == signal.SIGHUP)
        if second is not None:
            send(process, second, by_group=first == signal.SIGHUP)
        output = ended_cleanly(process, timeout=30)
        if executable == 'controller_node':
            # Its last word is zero torque.
            deadline = time.monotonic() + 5.0
            while not torques and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            assert torques and torques[-1] == (0.0, 0.0)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    if second is not None:
        assert IGNORED in output
    if executable == 'recorder':
        assert (tmp_path / 'bag' / 'metadata.yaml').is_file()
        with Reader(tmp_path / 'bag') as bag:
            assert {c.topic: c.msgcount for c in bag.connections} == {'/odom': ODOMETRY_SENT}


def test_a_signal_ignored_at_start_stays_ignored(witness, tmp_path):
    """Under nohup a closing terminal's SIGHUP leaves the node be; SIGTERM still stops it."""
    node, executor = witness
    process = start(tmp_path, 'reference_node', '--ros-args', '-p', 'mode:=realtime',
                    ignored=[signal.SIGHUP])
    wait_until(lambda: node.count_publishers('/reference') > 0, process, executor=executor)
    # Had SIGHUP stopped it, the SIGTERM would be the one ignored.
    os.kill(process.pid, signal.SIGHUP)
    os.kill(process.pid, signal.SIGTERM)
    assert IGNORED not in ended_cleanly(process)


def start_sim(tmp_path, *options, ignored=(), nodes=3):
    """Start sim on the paper's config for far longer than a test; return once it steps."""
    sim = start(tmp_path, 'sim', '--params-file', PAPER, '--duration', '600', '--out',
                str(tmp_path / 'run'), *options, ignored=ignored)
    bag = tmp_path / 'run' / 'bag' / 'bag_0.mcap'
    # Mid-run: hundreds of steps in the bag (its chunks are written once a second), each
    # node a process of its own. Watched from outside: a subscriber of the test's own to
    # /clock, say, would count in the plant's start gate and could start it too early.
    wait_until(lambda: bag.is_file() and bag.stat().st_size > 100_000
               and len(children(sim.pid)) == nodes, sim)
    return sim, children(sim.pid)


def assert_closed_partial_run(out, signal_names):
    """Check the bag of an interrupted run: closed, read by rosbags, every topic in step."""
    assert (out / 'bag' / 'metadata.yaml').is_file()
    with Reader(out / 'bag') as bag:
        counts = {c.topic: c.msgcount for c in bag.connections}
        total = bag.message_count
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['interrupted'] in signal_names
    assert summary['node_exit_codes'] in ({'reference': 0, 'controller': 0, 'plant': 0},
                                          {})  # composed: no processes
    steps = summary['steps']
    assert 0 < steps < summary['expected_steps']
    # Each step is a /clock, an odometry, a reference and a torque, give or take the steps
    # under way as the nodes stopped (each on a signal of its own when the group has one);
    # what they sent before is all there.
    for topic in STEP_TOPICS:
        assert abs(counts[topic] - steps) <= 3, (topic, counts)
    return counts, total, summary


def test_sim_signalled_alone_stops_its_nodes_and_closes_the_bag(tmp_path):
    """
    Stop sim with SIGTERM to its PID mid-run, as a supervisor sends it; SIGHUP while it stops.

    sim runs as a script's background job (sim &), SIGINT ignored, which its nodes inherit.
    """
    sim, nodes = start_sim(tmp_path, ignored=[signal.SIGINT])
    os.kill(sim.pid, signal.SIGTERM)
    started = time.monotonic()
    # The second signal once sim is stopping its nodes: the first of them has ended.
    wait_until(lambda: len(children(sim.pid)) < 3, sim, timeout=30)
    os.kill(sim.pid, signal.SIGHUP)
    output = ended_cleanly(sim)
    took = time.monotonic() - started
    assert IGNORED in output
    assert not any(pid in nodes for pid, _, _ in live_processes())
    counts, total, summary = assert_closed_partial_run(tmp_path / 'run', ['SIGTERM'])
    torques = [deserialize_message(data, Float64MultiArray).data for _, _, _, data in
               read_messages(tmp_path / 'run' / 'bag', topics=['/wheel_torques'])]
    assert tuple(torques[-1]) == (0.0, 0.0)
    for log in (tmp_path / 'run' / 'logs').iterdir():
        assert 'Traceback' not in log.read_text(), log
    print(f'sim SIGTERM by PID after {summary["steps"]} steps: exit {sim.returncode} in '
          f'{took:.1f} s, {total} messages in the bag ({counts}), nodes left: 0')


@pytest.mark.parametrize('first, second', [(signal.SIGINT, signal.SIGINT),
                                           (signal.SIGHUP, signal.SIGTERM)],
                         ids=['Ctrl-C twice', 'HUP then TERM'])
def test_sim_signalled_with_its_group_closes_the_bag(tmp_path, first, second):
    """Ctrl-C (or a closing terminal) reaches sim and its nodes at once."""
    sim, nodes = start_sim(tmp_path)
    os.killpg(sim.pid, first)
    if first == second:
        # The same signal twice in a row may be merged: the second once a node has ended.
        wait_until(lambda: len(children(sim.pid)) < 3, sim, timeout=30)
    os.killpg(sim.pid, second)
    output = ended_cleanly(sim)
    assert IGNORED in output
    # Two signals at once may be taken in either order.
    assert_closed_partial_run(tmp_path / 'run', [first.name, second.name])
    for log in (tmp_path / 'run' / 'logs').iterdir():
        assert 'Traceback' not in log.read_text(), log


def test_sim_signalled_with_its_group_as_its_nodes_start_closes_the_bag(tmp_path):
    """
    Ctrl-C to the group just as sim has started its nodes, each still importing rclpy.

    sim starts them with the stop signals blocked, so none is caught half-started: each
    ends with its one line and exit 0, and sim closes an empty bag.
    """
    sim = start(tmp_path, 'sim', '--params-file', PAPER, '--duration', '600', '--out',
                str(tmp_path / 'run'))
    wait_until(lambda: len(children(sim.pid)) == 3, sim)
    os.killpg(sim.pid, signal.SIGINT)
    ended_cleanly(sim)
    for log in (tmp_path / 'run' / 'logs').iterdir():
        assert log.read_text().endswith(' stopped by SIGINT while starting\n'), log
    # Strict JSON, as other languages read it: nothing stepped is null, not NaN.
    summary = json.loads((tmp_path / 'run' / 'summary.json').read_text(), parse_constant=(
        lambda name: pytest.fail(f'{name} in summary.json is not JSON')))
    assert summary['interrupted'] == 'SIGINT' and summary['steps'] == 0
    assert summary['wall_time_s'] is summary['real_time_factor'] is None
    assert summary['node_exit_codes'] == {'reference': 0, 'controller': 0, 'plant': 0}
    assert (tmp_path / 'run' / 'bag' / 'metadata.yaml').is_file()


def test_sim_stopping_takes_a_stop_message_the_progress_timer_beat(
        ros_context, executor, tmp_path):
    """
    A signal reaches the run twice: as a flag its progress timer polls, and as a message.

    When the timer ends the run first, the message comes while sim takes the nodes' last
    words, and must not break out of that.
    """
    from types import SimpleNamespace

    from tiny_decoupling.tools.sim import Experiment

    experiment = Experiment(PAPER, 1.0, tmp_path / 'run', ros_context)
    executor.add_node(experiment.recorder)
    signals = SimpleNamespace(requested=None, on_signal=None)
    experiment.stop_on(signals)
    topic = f'/_sim_{os.getpid()}/stop'
    deadline = time.monotonic() + 10.0
    while experiment.recorder.count_subscribers(topic) < 1:
        assert time.monotonic() < deadline, 'the stop message has no subscription'
        executor.spin_once(timeout_sec=0.01)
    signals.requested = 'SIGINT'
    assert experiment.poll_signals()  # the progress timer, first
    assert experiment.finished.result() == 'interrupted'
    signals.on_signal()  # the signal handler's message, after
    experiment.stop(executor)
    assert experiment.recorder.failure is None
    assert (tmp_path / 'run' / 'bag' / 'metadata.yaml').exists()


def test_sim_composed_signalled_stops_and_closes_the_bag(tmp_path):
    """A composed run's executor never runs out of work: the signal still stops it."""
    sim, _ = start_sim(tmp_path, '--in-process', nodes=0)
    os.kill(sim.pid, signal.SIGTERM)
    ended_cleanly(sim)
    assert_closed_partial_run(tmp_path / 'run', ['SIGTERM'])


def test_sim_killed_leaves_no_node(tmp_path):
    """SIGKILL cannot be handled: the nodes end by themselves, on the parent-death signal."""
    sim, nodes = start_sim(tmp_path)
    os.kill(sim.pid, signal.SIGKILL)
    sim.wait(timeout=10)
    started = time.monotonic()
    deadline = started + 10.0
    while any(pid in nodes for pid, _, _ in live_processes()):
        assert time.monotonic() < deadline, 'the nodes outlived sim'
        time.sleep(0.01)  # polling /proc
    print(f'nodes gone {time.monotonic() - started:.2f} s after sim was killed')
    for log in (tmp_path / 'run' / 'logs').iterdir():
        assert 'Traceback' not in log.read_text(), log


def opened(pid, directory):
    """Whether process ``pid`` has a file of ``directory`` open."""
    try:
        links = [os.readlink(path) for path in Path('/proc', str(pid), 'fd').iterdir()]
    except OSError:
        return False  # gone, or a descriptor closed while we looked
    return any(link.startswith(str(directory)) for link in links)


def test_plot_signalled_ends_cleanly(tmp_path):
    """Drawing the figures is stopped where it is: exit 0, a line, no traceback."""
    bag = tmp_path / 'bag'
    with BagWriter(bag) as writer:
        writer.add_topic('/wheel_torques', 'std_msgs/msg/Float64MultiArray', [CONTROL_QOS])
        for index in range(2000):
            writer.write('/wheel_torques', serialize_message(
                Float64MultiArray(data=[float(index), -float(index)])), 10**9 + index * 10**6)
    figures = tmp_path / 'figures'
    plot = start(tmp_path, 'plot', str(bag), '--out', str(figures))
    # Under way: reading the bag, or drawing (seconds) once it has.
    wait_until(lambda: opened(plot.pid, bag) or figures.is_dir(), plot)
    os.kill(plot.pid, signal.SIGTERM)
    assert 'plot: stopped by SIGTERM' in ended_cleanly(plot)


def test_compare_signalled_with_its_workers_ends_cleanly(tmp_path):
    """A signal to the group reaches compare's workers too: they leave it to compare."""
    out = tmp_path / 'compare'
    compare = start(tmp_path, 'compare', '--quick', '--jobs', '2', '--out', str(out))
    wait_until(lambda: len(children(compare.pid)) == 2, compare)
    os.killpg(compare.pid, signal.SIGTERM)
    assert 'compare: stopped by SIGTERM' in ended_cleanly(compare, orphans_end_within=5.0)
    assert not out.exists()


# A worker that gets a stop signal before its initializer has run: the signal is sent by the
# worker itself, first thing, so that the moment is the same every time.
_SIGNAL_BEFORE_THE_INITIALIZER = """
import os, signal, sys
from tiny_decoupling.nodes.lifetime import StopSignals
from tiny_decoupling.tools import comparison

start_worker = comparison._start_worker


def signalled_first(parent):
    os.kill(os.getpid(), signal.SIGTERM)
    start_worker(parent)


comparison._start_worker = signalled_first
StopSignals(interrupt=True)
configurations = comparison.default_configurations()[:2]
outcomes = comparison.run_comparison(configurations, comparison.Settings(duration=0.05), jobs=2)
print('outcomes', len(outcomes))
"""


def test_compare_worker_signalled_before_it_is_set_up_keeps_running():
    """A stop signal that reaches a worker as it starts cannot end it (it used to hang compare)."""
    done = subprocess.run([sys.executable, '-c', _SIGNAL_BEFORE_THE_INITIALIZER],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split() == ['outcomes', '2']


def test_compare_with_a_worker_killed_says_so_and_ends(tmp_path):
    """A worker killed outright (the OOM killer) ends compare with exit 1 and one line."""
    out = tmp_path / 'compare'
    compare = start(tmp_path, 'compare', '--quick', '--jobs', '2', '--out', str(out))
    wait_until(lambda: len(children(compare.pid)) == 2, compare)
    os.kill(children(compare.pid)[0], signal.SIGKILL)
    compare.wait(timeout=60)
    output = compare.log.read_text()
    assert compare.returncode == 1, output[-3000:]
    assert 'Traceback' not in output, output[-3000:]
    assert 'compare: a worker process ended abruptly' in output
    assert not out.exists()
    assert group_members(compare.pid) == [], 'a worker outlived compare'


@pytest.mark.parametrize('executable, arguments, started', [
    ('bench', ['--steps', '500', '--repeat', '1', '--carts', '1', '--no-paper'], 3),
    # cyclictest or the bare timer: the first slice's.
    ('bench', ['--realtime', '--duration', '5', '--repeat', '1'], 1),
    ('recorder_bench', ['--duration', '2', '--repeat', '1', '--scenarios', 'paced', '--modes',
                        'cli', '--lockstep-duration', '0'], 2),
])
def test_benchmarks_signalled_stop_their_processes(tmp_path, executable, arguments, started):
    """A benchmark signalled alone stops the processes it started, and writes nothing."""
    out = tmp_path / 'bench.json'
    process = start(tmp_path, executable, *arguments, '--out', str(out))
    wait_until(lambda: len(children(process.pid)) == started, process)
    os.kill(process.pid, signal.SIGHUP)
    output = ended_cleanly(process, orphans_end_within=5.0)
    assert f'{executable}: stopped by SIGHUP' in output
    assert not out.exists()


@pytest.mark.parametrize('arguments, started', [
    (['--steps', '500', '--repeat', '1', '--carts', '1', '--no-paper'], 3),
    # The bare timer first, then the package's plant, reference and controller.
    (['--realtime', '--duration', '5', '--repeat', '1'], 1),
])
def test_bench_killed_leaves_no_process(tmp_path, arguments, started):
    """Bench's processes end by themselves when bench is killed outright."""
    bench = start(tmp_path, 'bench', *arguments)
    wait_until(lambda: len(children(bench.pid)) == started, bench)
    started = children(bench.pid)
    os.kill(bench.pid, signal.SIGKILL)
    bench.wait(timeout=10)
    deadline = time.monotonic() + 10.0
    while any(pid in started for pid, _, _ in live_processes()):
        assert time.monotonic() < deadline, 'the processes outlived bench'
        time.sleep(0.01)  # polling /proc
