"""
How an executable ends: alike on SIGINT, SIGTERM and SIGHUP, and never after its parent.

The first of the three stop signals asks the executable to stop and close what it holds (a
bag gets its ``metadata.yaml``, the controller says zero torque); a later one, while it
closes, is ignored with a line on stderr, so that Ctrl-C twice or a supervisor's SIGTERM
after a terminal's SIGHUP cannot cut the close short. ``session``'s teardown watchdog
bounds how long the close may take. A signal ignored when the process started stays ignored,
as Python leaves SIGINT and as the shells mean it: ``nohup``'s SIGHUP, the SIGINT of a
script's background job.

A process that starts processes of the package names itself in their environment
(:func:`child_environment`); each of them asks Linux for a SIGTERM when that parent dies
(:func:`end_with_parent`, the parent-death signal), so that a parent killed outright (SIGKILL,
the OOM killer) leaves no node behind. The kernel sends it when the *thread* that started the
child ends: start children from the main thread.
"""

import atexit
import contextlib
import ctypes
import os
from pathlib import Path
import signal
import sys
from typing import Callable, Dict, Iterator, Mapping, Optional

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
# The environment variable that gives a child its parent's PID.
PARENT_VARIABLE = 'TINY_DECOUPLING_PARENT_PID'
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class StopSignals:
    """
    The stop signals, handled from now on for the rest of the process.

    ``requested`` is the name of the first one received (None until then); a loop polls it,
    or ``on_signal``, if set, is called then (with no argument, from the handler: it should
    only wake the loop and take no lock Python code holds, as sim's message to itself).
    With ``interrupt`` the first one raises KeyboardInterrupt instead, as SIGINT does by
    default, for programs whose ``finally`` blocks do the cleaning up. Either way a later
    one is ignored. The handlers are not given back, and from the exit on the signals are
    ignored outright: Python's finalization would put back the default action, and a signal
    in its last moments would end the process with the signal's exit status, its close done.
    """

    def __init__(self, interrupt: bool = False):
        self.requested: Optional[str] = None
        self.on_signal: Optional[Callable[[], None]] = None
        self._interrupt = interrupt
        for number in STOP_SIGNALS:
            if signal.getsignal(number) != signal.SIG_IGN:
                signal.signal(number, self._handle)
        atexit.register(self.ignore)

    @staticmethod
    def ignore() -> None:
        """Ignore the stop signals from now on (the kernel drops them)."""
        for number in STOP_SIGNALS:
            signal.signal(number, signal.SIG_IGN)

    def _handle(self, signum: int, frame: object) -> None:
        # Only a flag is set here: the handler runs between any two bytecodes of the main
        # thread, which may hold a lock (an rclpy Future's) that a handler taking it would
        # wait for forever.
        name = signal.Signals(signum).name
        if self.requested is not None:
            _say(f'{name} ignored: stopping already ({self.requested})\n')
            return
        self.requested = name
        if self.on_signal is not None:
            self.on_signal()
        if self._interrupt:
            raise KeyboardInterrupt(name)


def stop_while_starting(program: str) -> None:
    """
    Until a :class:`StopSignals` takes them, have a stop signal end the process at once.

    For an executable's first second, while it imports rclpy and numpy: nothing is open yet,
    so the signal ends it with exit code 0 and one line, as a later one does once what it
    holds is closed, rather than with a KeyboardInterrupt's traceback or killed by the
    signal. A signal ignored at start stays ignored.
    """
    def stop(signum: int, frame: object) -> None:
        _say(f'{program}: stopped by {signal.Signals(signum).name} while starting\n')
        os._exit(0)

    for number in STOP_SIGNALS:
        if signal.getsignal(number) != signal.SIG_IGN:
            signal.signal(number, stop)
    # A process of the package starts them blocked (see stop_signals_blocked): one that came
    # since is taken now.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


@contextlib.contextmanager
def stop_signals_blocked() -> Iterator[None]:
    """
    Hold the stop signals back meanwhile; deliver those that came once it ends.

    Executables started in it start with them blocked, through the interpreter's own start,
    until :func:`stop_while_starting` handles them: a Ctrl-C to the group then cannot catch
    one half-started.
    """
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)


def _say(text: str) -> None:
    # os.write, not print: a handler that prints while the main thread is printing raises
    # "reentrant call"; and after a SIGHUP the terminal may be gone.
    try:
        os.write(sys.__stderr__.fileno(), text.encode())
    except (AttributeError, OSError, ValueError):
        pass


def child_environment(environment: Optional[Mapping[str, str]] = None) -> Dict[str, str]:
    """Return ``environment`` (default: this process's) naming this process as the parent."""
    return dict(os.environ if environment is None else environment,
                **{PARENT_VARIABLE: str(os.getpid())})


def isolated_environment(domain_id: int) -> Dict[str, str]:
    """
    Keep this process's DDS traffic on this machine, in ``domain_id``; return its children's.

    The children's environment names this process as their parent (see
    :func:`child_environment`) and imports the package from where this process did, source
    tree or installed.
    """
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(domain_id))
    environment = child_environment()
    root = str(Path(__file__).resolve().parents[2])
    paths = [path for path in environment.get('PYTHONPATH', '').split(os.pathsep) if path]
    if root not in paths:
        environment['PYTHONPATH'] = os.pathsep.join([root] + paths)
    return environment


def end_with_parent(parent: Optional[int] = None, signum: int = signal.SIGTERM) -> None:
    """
    Have Linux send ``signum`` to this process when its parent dies.

    ``parent`` is the parent's PID; None takes it from :data:`PARENT_VARIABLE` (removed from
    the environment, which this process's own children do not inherit) and does nothing
    without it. Call it once the stop signals are handled: a parent gone before the request
    was made sends no signal, so that case is checked, and answered with ``signum`` at once.
    """
    if parent is None:
        try:
            parent = int(os.environ.pop(PARENT_VARIABLE))
        except (KeyError, ValueError):
            return
    if not sys.platform.startswith('linux'):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) != 0:
        _say("cannot ask for a signal at the parent's death: "
             f'{os.strerror(ctypes.get_errno())}\n')
        return
    if os.getppid() != parent:
        os.kill(os.getpid(), signum)
