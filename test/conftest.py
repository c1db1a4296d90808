"""
The suite's set-up beyond the package's pytest plugin (tiny_decoupling.testing).

The plugin gives every test its isolation (DDS on this machine, a ROS domain of the run's
own, one per xdist worker, SIGINT as a foreground process has it) and the ``ros_context``,
``executor``, ``cart_loop``, ``topic_probe`` and ``spin_until`` fixtures. This adds another
participant, for the tests in which the node under test and the test's own node must be
separate peers on the graph, as separate processes are.
"""

import time

import pytest

from tiny_decoupling.testing import open_context


@pytest.fixture
def plain_executor(ros_context):
    """Yield a SingleThreadedExecutor on the test's context, shut down after the test."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=ros_context)
    try:
        yield executor
    finally:
        executor.shutdown()


@pytest.fixture
def second_context():
    """Another context: a participant of its own on the graph."""
    context = open_context()
    try:
        yield context
    finally:
        context.try_shutdown()


class Peer:
    """
    A node on a second context, spun in turns with the test's executor.

    ``node`` is the peer's node; the plugin's TopicProbe collects topics on it.
    """

    def __init__(self, context, executor):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.node = rclpy.create_node('peer', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self._test_executor = executor

    def spin_until(self, predicate, timeout=20.0, what='the condition'):
        """Spin both executors in short turns until ``predicate()`` holds; fail at ``timeout``."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                pytest.fail(f'{what} not met within {timeout:g} s', pytrace=False)
            self._test_executor.spin_once(timeout_sec=0.002)
            self.executor.spin_once(timeout_sec=0.002)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


@pytest.fixture
def peer(second_context, executor):
    """Return a :class:`Peer`: the test's node on a participant of its own."""
    spun = Peer(second_context, executor)
    try:
        yield spun
    finally:
        spun.close()
