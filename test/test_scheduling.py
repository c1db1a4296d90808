"""
Scheduling a cart can trust: SCHED_FIFO, CPUs and locked memory, and collections at safe points.

A node given ``realtime_priority``, ``cpu_affinity`` or ``lock_memory`` sets them for every
thread of its process, or refuses to start, naming the parameter and what the OS needs. The
process-level settings are checked in node processes of their own (this test run's process
must not become SCHED_FIFO); refusals that change nothing are checked in process.
"""

import gc
import os
from pathlib import Path
import signal
import subprocess
import sys
import time
import weakref

import pytest
from rclpy.parameter import Parameter

from tiny_decoupling.nodes.controller import ControllerNode
from tiny_decoupling.nodes.runtime import ConfigurationError
from tiny_decoupling.nodes.scheduling import allowed_cpus, SafePointCollector

# Runs a command without the capabilities that lift the rtprio and memlock limits (a user's
# process, as far as scheduling goes), even when this test run is root's.
WITHOUT_RIGHTS = ('import ctypes, os, sys\n'
                  'libc = ctypes.CDLL(None, use_errno=True)\n'
                  'for capability in (14, 23):  # CAP_IPC_LOCK, CAP_SYS_NICE\n'
                  '    libc.prctl(24, capability, 0, 0, 0)  # PR_CAPBSET_DROP\n'
                  'os.execv(sys.executable, [sys.executable, *sys.argv[1:]])\n')


def fifo_allowed():
    """Whether this process may give a thread SCHED_FIFO (root with CAP_SYS_NICE, say)."""
    code = ('import os\n'
            'os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))\n')
    return subprocess.run([sys.executable, '-c', code], capture_output=True).returncode == 0


def node_command(*parameters, rights=True):
    """Return the command line of a controller_node process with ``-p`` ``parameters``."""
    command = [sys.executable, *(() if rights else ('-c', WITHOUT_RIGHTS)),
               '-m', 'tiny_decoupling.nodes.controller', '--ros-args']
    for parameter in parameters:
        command += ['-p', parameter]
    return command


def log_environment(tmp_path):
    """Return an environment whose ROS logs go to ``tmp_path``."""
    return dict(os.environ, ROS_LOG_DIR=str(tmp_path))


def limits_apply():
    """Whether a process without those capabilities is held to an rtprio of 0 and a memlock."""
    import resource
    return (resource.getrlimit(resource.RLIMIT_RTPRIO)[0] == 0
            and resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] < 64 * 2**20)


@pytest.mark.parametrize('parameter, reason', [
    ('realtime_priority:=50', 'realtime_priority 50 (SCHED_FIFO) refused by the OS: '
                              'Operation not permitted. It needs CAP_SYS_NICE'),
    ('lock_memory:=true', 'lock_memory refused by the OS: Cannot allocate memory. It needs '
                          'CAP_IPC_LOCK'),
])
def test_what_the_os_does_not_allow_is_refused_with_the_reason(tmp_path, parameter, reason):
    """A process without the rights (rtprio 0, memlock 8 MiB) gets one line and exit 2."""
    if not limits_apply():
        pytest.skip('the limits here allow it: rtprio above 0 or memlock of 64 MiB or more')
    done = subprocess.run(node_command(parameter, rights=False), env=log_environment(tmp_path),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr[-2000:]
    assert f'error: {reason}' in done.stderr
    assert 'Traceback' not in done.stderr


def test_cpus_the_process_may_not_use_are_refused(ros_context):
    cpus = allowed_cpus()
    with pytest.raises(ConfigurationError, match=(
            rf'cpu_affinity \[{max(cpus) + 1}\]: this process may run on CPUs '
            rf'\[{", ".join(map(str, cpus))}\] only')):
        ControllerNode(context=ros_context, parameter_overrides=[
            Parameter('cpu_affinity', value=[max(cpus) + 1])])
    assert allowed_cpus() == cpus


def test_a_priority_out_of_range_is_refused_naming_it(ros_context):
    with pytest.raises(ConfigurationError, match='realtime_priority'):
        ControllerNode(context=ros_context, parameter_overrides=[
            Parameter('realtime_priority', value=100)])


def threads_of(pid):
    """Return the thread IDs of process ``pid``."""
    return [int(entry) for entry in os.listdir(f'/proc/{pid}/task')]


def test_every_thread_of_the_process_runs_as_asked(tmp_path):
    """SCHED_FIFO 20 on the first CPU with memory locked: the executor's and DDS's threads."""
    if not fifo_allowed():
        pytest.skip('SCHED_FIFO is not allowed here')
    cpu = allowed_cpus()[0]
    log = tmp_path / 'controller.log'
    with open(log, 'w') as stream:
        node = subprocess.Popen(
            node_command('realtime_priority:=20', f'cpu_affinity:=[{cpu}]', 'lock_memory:=true',
                         'mode:=realtime'),
            stdout=stream, stderr=subprocess.STDOUT, env=log_environment(tmp_path))
    try:
        deadline = time.monotonic() + 60.0
        while 'process scheduling:' not in log.read_text():
            assert node.poll() is None, log.read_text()[-2000:]
            assert time.monotonic() < deadline, 'the node did not say how it is scheduled'
            time.sleep(0.01)  # polling the node's log
        assert f'process scheduling: CPUs [{cpu}], SCHED_FIFO priority 20, memory locked' \
            in log.read_text()
        threads = threads_of(node.pid)
        assert len(threads) > 1  # the middleware's threads as well as the executor's
        for thread in threads:
            assert os.sched_getscheduler(thread) == os.SCHED_FIFO
            assert os.sched_getparam(thread).sched_priority == 20
            assert os.sched_getaffinity(thread) == {cpu}
        status = Path(f'/proc/{node.pid}/status').read_text()
        locked_kib = int(status.split('VmLck:')[1].split()[0])
        assert locked_kib > 10_000
        node.send_signal(signal.SIGTERM)
        assert node.wait(timeout=30) == 0, log.read_text()[-2000:]
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()


def test_the_collector_runs_only_at_safe_points_and_is_given_back():
    collector = SafePointCollector()
    enabled = gc.isenabled()
    collector.hold()
    collector.hold()  # a second loop of the same process
    try:
        assert not gc.isenabled() and gc.get_freeze_count() > 0

        class Cycle:
            pass

        cycle = Cycle()
        cycle.itself = cycle
        gone = weakref.ref(cycle)
        del cycle
        # Allocations alone collect nothing while the loop holds the collector.
        kept = [[] for _ in range(5 * gc.get_threshold()[0])]
        assert gone() is not None
        collector.at_safe_point()
        assert sum(collector.collections.values()) == 1
        # The cycle was young: the collection of the youngest generation has freed it.
        assert gone() is None
        del kept
        collector.release()
        assert not gc.isenabled()  # the other loop still holds it
    finally:
        collector.release()
    assert gc.isenabled() == enabled and gc.get_freeze_count() == 0
