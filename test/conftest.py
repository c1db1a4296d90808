"""
Shared test set-up: DDS traffic stays on this machine and in a domain of the test run's own.

Every ROS test builds its nodes on a fresh rclpy Context (the ``ros_context`` fixture) and
shuts it down afterwards, so nothing crosses between tests or between test runs.
"""

import os
import signal
import time

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
# A suite started in the background of a shell inherits SIGINT ignored, and so would every
# executable it starts, which then could not be stopped as a terminal stops them: they get
# SIGINT as a foreground process has it.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
# A domain of this run's own: runs side by side on one machine do not hear each other, and
# neither do the pytest-xdist workers of one run (a domain each, from the run's id).
if 'PYTEST_XDIST_WORKER' in os.environ:
    os.environ['ROS_DOMAIN_ID'] = str(
        10 + int(os.environ['PYTEST_XDIST_TESTRUNUID'], 16) % 50 * 4
        + int(os.environ['PYTEST_XDIST_WORKER'].removeprefix('gw')) % 4)
else:
    os.environ.setdefault('ROS_DOMAIN_ID', str(10 + os.getpid() % 200))


def _fresh_context():
    import rclpy
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        context.try_shutdown()


@pytest.fixture
def ros_context():
    """Yield a fresh, initialised rclpy Context, shut down after the test."""
    yield from _fresh_context()


@pytest.fixture
def second_context():
    """Another context, so that a node under test and the test's own node are separate peers."""
    yield from _fresh_context()


_EXECUTORS = []


def make_test_executor(context, kind=None):
    """Return the package's executor (or ``kind``: 'single') on ``context``, shut at the end."""
    from rclpy.executors import SingleThreadedExecutor

    from tiny_decoupling.nodes.session import make_executor
    executor = SingleThreadedExecutor(context=context) if kind == 'single' else make_executor(
        context)
    _EXECUTORS.append(executor)
    return executor


@pytest.fixture(autouse=True)
def _shut_executors_down():
    """Shut down every executor of the test: one left running would spin on and starve the rest."""
    yield
    while _EXECUTORS:
        _EXECUTORS.pop().shutdown()


def spin_until(executor, condition, timeout=20.0):
    """Spin ``executor`` until ``condition()`` holds; fail the test after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f'condition not met within {timeout} s')
        executor.spin_once(timeout_sec=0.05)
