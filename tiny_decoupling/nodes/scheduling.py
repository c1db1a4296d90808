"""
Scheduling a real-time loop can trust: priority, CPUs, locked memory, collections at safe points.

The first three are the process's, as ros2_control's controller_manager asks of its loop
(``thread_priority`` 50, SCHED_FIFO; ``cpu_affinity``; ``lock_memory``). They are set for
every thread of the process at once: a timer's wake-up goes through the executor's thread,
and the odometry it needs through the middleware's receive threads, so a loop at real-time
priority whose messages wait on a thread at normal priority would gain nothing under load.
Threads started later (those of nodes created afterwards) inherit them from the thread that
starts them. The OS may refuse them; :func:`apply_scheduling` then raises ValueError naming
the parameter and what the OS needs.

:class:`SafePointCollector` moves Python's garbage collection out of the loop's periods: while
a real-time loop runs, the collector runs only when a loop calls ``at_safe_point`` (right after
it published its period's message), with the objects of the start-up frozen out of its scans.
"""

import ctypes
import ctypes.util
import gc
import os
from typing import Dict, List, Optional, Sequence

MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h>
MAX_PRIORITY = 99  # SCHED_FIFO's highest on Linux


def thread_ids() -> List[int]:
    """Return the IDs of this process's threads."""
    try:
        return [int(entry) for entry in os.listdir('/proc/self/task')]
    except OSError:  # no /proc: this thread only
        return [0]


def allowed_cpus() -> List[int]:
    """Return the CPUs this process may run on."""
    return sorted(os.sched_getaffinity(0))


def set_priority(priority: int) -> None:
    """Run every thread of this process at SCHED_FIFO ``priority`` (ValueError if refused)."""
    if not 1 <= priority <= MAX_PRIORITY:
        raise ValueError(f'realtime_priority must be 0 (off) or 1 to {MAX_PRIORITY}, '
                         f'got {priority}')
    try:
        for thread in thread_ids():
            os.sched_setscheduler(thread, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as error:
        raise ValueError(
            f'realtime_priority {priority} (SCHED_FIFO) refused by the OS: {error.strerror}. '
            f'It needs CAP_SYS_NICE, or an rtprio limit of at least {priority} for the user '
            '(ulimit -r; /etc/security/limits.conf)') from None
    except ProcessLookupError:
        pass  # a thread that ended meanwhile


def set_cpu_affinity(cpus: Sequence[int]) -> None:
    """Run every thread of this process on ``cpus`` only (ValueError if not all allowed)."""
    allowed = allowed_cpus()
    outside = sorted(set(cpus) - set(allowed))
    if outside:
        raise ValueError(f'cpu_affinity {list(cpus)}: this process may run on CPUs {allowed} '
                         f'only, not on {outside}')
    try:
        for thread in thread_ids():
            os.sched_setaffinity(thread, cpus)
    except OSError as error:
        raise ValueError(f'cpu_affinity {list(cpus)} refused by the OS: {error.strerror}') \
            from None


def lock_memory() -> None:
    """Lock this process's memory, now and to come, into RAM (ValueError if refused)."""
    libc = ctypes.CDLL(ctypes.util.find_library('c'), use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        number = ctypes.get_errno()
        raise ValueError(
            f'lock_memory refused by the OS: {os.strerror(number)}. It needs CAP_IPC_LOCK, '
            "or a memlock limit above the process's size (ulimit -l; "
            '/etc/security/limits.conf)')


def apply_scheduling(priority: int, cpus: Sequence[int], lock: bool) -> Optional[str]:
    """
    Apply ``realtime_priority``, ``cpu_affinity`` and ``lock_memory`` to this process.

    Each is off at its default (0, [], False) and then leaves the process as it is. Returns
    what was set, in words, or None when nothing was asked; raises ValueError naming the
    parameter the OS refused.
    """
    done = []
    if cpus:
        set_cpu_affinity([int(cpu) for cpu in cpus])
        done.append(f'CPUs {sorted(set(cpus))}')
    if priority:
        set_priority(int(priority))
        done.append(f'SCHED_FIFO priority {priority}')
    if lock:
        lock_memory()
        done.append('memory locked')
    return ', '.join(done) if done else None


class SafePointCollector:
    """
    Python's cyclic garbage collector, run only at a real-time loop's safe points.

    While any loop holds it, automatic collection is off and the objects that exist when the
    first loop takes hold are frozen (no collection scans them again); ``at_safe_point`` runs
    the collection of the generations CPython's own thresholds would have collected by then.
    The collector is the process's: loops of several nodes share it, and it is back to
    CPython's own once the last lets go.
    """

    def __init__(self) -> None:
        self._holders = 0
        self._enabled_before = True
        self.collections: Dict[int, int] = {0: 0, 1: 0, 2: 0}  # runs by generation

    def hold(self) -> None:
        """Take the collector for a loop: collect and freeze what exists, then stop automatic."""
        if self._holders == 0:
            self._enabled_before = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()
        self._holders += 1

    def release(self) -> None:
        """Let go of the collector; the last loop to let go gives it back to CPython."""
        if self._holders == 0:
            return
        self._holders -= 1
        if self._holders == 0:
            gc.unfreeze()
            if self._enabled_before:
                gc.enable()

    def at_safe_point(self) -> None:
        """Collect the generations whose thresholds are reached; cheap when none is."""
        counts, thresholds = gc.get_count(), gc.get_threshold()
        if counts[0] < thresholds[0]:
            return
        generation = 0
        while generation < 2 and counts[generation + 1] >= thresholds[generation + 1]:
            generation += 1
        gc.collect(generation)
        self.collections[generation] += 1


COLLECTOR = SafePointCollector()
