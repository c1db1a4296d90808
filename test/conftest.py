"""
The suite's set-up beyond the package's pytest plugin (tiny_decoupling.testing).

The plugin gives every test its isolation (DDS on this machine, a ROS domain of the run's
own, one per xdist worker, SIGINT as a foreground process has it) and the ``ros_context``,
``executor``, ``cart_loop``, ``topic_probe`` and ``spin_until`` fixtures; this adds a second
context and executors of either kind for the tests that need them.
"""

import time

import pytest

from tiny_decoupling.testing import open_context


@pytest.fixture
def second_context():
    """Another context, so that a node under test and the test's own node are separate peers."""
    context = open_context()
    try:
        yield context
    finally:
        context.try_shutdown()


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
