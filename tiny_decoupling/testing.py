"""
Test ROS 2 code of a cart with plain pytest: the package's fixtures, as a pytest plugin.

Installing the package registers this module with pytest (entry point ``pytest11``), so any
project's tests have these fixtures without a conftest of their own:

- ``ros_context``: a fresh, initialised rclpy Context, shut down after the test;
- ``executor``: the package's executor on that context; after the test the nodes on it are
  destroyed and it is shut down;
- ``cart_loop``: ``cart_loop(params_file=None, overrides=None, duration=None, law=None)``
  composes plant, reference and controller in lockstep in the test's process; its
  ``run(seconds)`` returns the numbers ``summary.json`` holds;
- ``topic_probe``: ``topic_probe(topic, msg_type, raw=False)`` collects what a topic carries;
  ``topic_probe.node`` is the test's own node, for the publishers a test feeds a node with;
- ``spin_until``: ``spin_until(predicate, timeout=10.0)`` spins the executor until the
  predicate holds, and fails the test with what the probes saw when the time runs out.

Every test run talks on this machine only (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) and
in a ROS domain of its own, each pytest-xdist worker in another; both are set when pytest
starts, so that the processes a test starts inherit them. ``--ros-domain-id N`` chooses the
domain. rclpy is imported when a fixture is first used, not when pytest loads the plugin.
"""

import os
import signal
import time
from typing import Any, Callable, Dict, List, Mapping, Optional

import pytest

# Test runs side by side on one machine take domains FIRST_DOMAIN + DOMAINS_PER_RUN * k,
# k from the run's process id, and each of a run's xdist workers the next ones.
FIRST_DOMAIN = 10
DOMAINS_PER_RUN = 4
RUNS = 50
DOMAIN_BASE_VARIABLE = 'TINY_DECOUPLING_TEST_DOMAIN_BASE'
CART_NODES = ('reference', 'controller', 'plant')
# A probe's history (reliable, keep-last): deep enough that a burst is collected whole.
PROBE_DEPTH = 10000


def pytest_addoption(parser: pytest.Parser) -> None:
    """Add ``--ros-domain-id``, the ROS domain of the test run."""
    parser.getgroup('tiny_decoupling').addoption(
        '--ros-domain-id', type=int, default=None,
        help='ROS_DOMAIN_ID of this test run (default: one of its own, from its process id)')


def pytest_configure(config: pytest.Config) -> None:
    """Keep the run's DDS traffic on this machine and in a domain of its own."""
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.pop('ROS_STATIC_PEERS', None)
    # A run started in the background of a shell inherits SIGINT ignored, and so would every
    # executable a test starts, which then could not be stopped as a terminal stops it: they
    # get SIGINT as a foreground process has it.
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    domain = config.getoption('ros_domain_id')
    if domain is None:
        # The first process of the run (the xdist controller, if any) picks the base; its
        # workers inherit it.
        base = os.environ.setdefault(
            DOMAIN_BASE_VARIABLE, str(FIRST_DOMAIN + os.getpid() % RUNS * DOMAINS_PER_RUN))
        worker = os.environ.get('PYTEST_XDIST_WORKER', 'gw0').removeprefix('gw')
        domain = int(base) + int(worker or 0) % DOMAINS_PER_RUN
    os.environ['ROS_DOMAIN_ID'] = str(domain)


def open_context() -> Any:
    """Return a fresh rclpy Context, initialised without rclpy's signal handlers."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    return context


@pytest.fixture
def ros_context() -> Any:
    """Yield a fresh, initialised rclpy Context, shut down after the test."""
    context = open_context()
    try:
        yield context
    finally:
        context.try_shutdown()


@pytest.fixture
def executor(ros_context: Any) -> Any:
    """
    Yield the package's EventsExecutor on the test's context.

    After the test, the nodes still on it are destroyed and it is shut down: a test adds
    the nodes under test and leaves their end to the fixture.
    """
    from tiny_decoupling.nodes.session import make_executor

    spinner = make_executor(ros_context)
    try:
        yield spinner
    finally:
        for node in spinner.get_nodes():
            spinner.remove_node(node)
            node.destroy_node()
        spinner.shutdown()


class TopicProbe:
    """
    The messages one topic carried, collected by a subscription of a node of the test.

    ``messages`` holds them in arrival order: message objects of ``msg_type``, or their
    serialized bytes with ``raw=True``. The subscription is reliable and PROBE_DEPTH deep
    unless ``qos`` says otherwise.
    """

    def __init__(self, node: Any, topic: str, msg_type: Any, raw: bool = False,
                 qos: Any = None) -> None:
        from tiny_decoupling.nodes.qos import control_qos

        self.topic, self.msg_type = topic, msg_type
        self.messages: List[Any] = []
        self.subscription = node.create_subscription(
            msg_type, topic, self.messages.append, qos or control_qos(depth=PROBE_DEPTH),
            raw=raw)

    def __len__(self) -> int:
        """Return how many messages arrived."""
        return len(self.messages)

    @property
    def last(self) -> Any:
        """Return the newest message, or None before the first."""
        return self.messages[-1] if self.messages else None

    def __repr__(self) -> str:
        """Say what the probe saw: its topic, the count and the newest message."""
        last = '' if self.last is None else f', last {self.last!r:.300}'
        return f'{self.topic}: {len(self.messages)} messages{last}'


class ProbeNode:
    """The test's node for its probes, created with the first probe."""

    def __init__(self, context: Any, executor: Any) -> None:
        self._context, self._executor = context, executor
        self._node = None
        self.probes: List[TopicProbe] = []

    @property
    def node(self) -> Any:
        """Return the test's node: it holds the probes, and a test's publishers go on it."""
        if self._node is None:
            import rclpy

            self._node = rclpy.create_node('topic_probe', context=self._context)
            self._executor.add_node(self._node)
        return self._node

    def __call__(self, topic: str, msg_type: Any, raw: bool = False,
                 qos: Any = None) -> TopicProbe:
        """Return a probe collecting ``topic`` (see :class:`TopicProbe`)."""
        probe = TopicProbe(self.node, topic, msg_type, raw, qos)
        self.probes.append(probe)
        return probe

    def destroy(self) -> None:
        """Destroy the probes' node."""
        if self._node is not None:
            self._executor.remove_node(self._node)
            self._node.destroy_node()


@pytest.fixture
def topic_probe(ros_context: Any, executor: Any) -> Callable[..., TopicProbe]:
    """Return a factory of probes, called with a topic, its message type, ``raw`` and ``qos``."""
    probes = ProbeNode(ros_context, executor)
    try:
        yield probes
    finally:
        probes.destroy()


@pytest.fixture
def spin_until(executor: Any, topic_probe: ProbeNode) -> Callable[..., None]:
    """
    Return a function that spins until a condition holds or fails the test.

    ``spin_until(predicate, timeout=10.0, what=None)`` spins the executor until
    ``predicate()`` is true; when ``timeout`` s of wall time
    pass first, it fails the test saying what was awaited and what each probe saw.
    """
    def spin(predicate: Callable[[], Any], timeout: float = 10.0,
             what: Optional[str] = None) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                seen = '\n'.join(f'  {probe!r}' for probe in topic_probe.probes) or '  no probe'
                pytest.fail(f'{what or getattr(predicate, "__name__", "the condition")} not '
                            f'met within {timeout:g} s; the probes saw:\n{seen}',
                            pytrace=False)
            executor.spin_once(timeout_sec=0.01)
    return spin


class CartLoop:
    """
    Plant, reference and controller composed in lockstep on the test's executor.

    Parameters are those of ``params_file`` (a ROS 2 params file; the nodes' defaults, the
    paper's cart, without one) with ``overrides`` (``{node: {parameter: value}}``) on top.
    ``law`` is the controller's law: a name of the package's laws, a ``module:Class`` name,
    or a law object (anything with ``torque(q, q_dot, reference) -> (tau_right, tau_left)``).
    The loop's odometry, reference and torques are recorded as a bag would hold them.

    Attributes
    ----------
    nodes : dict
        The nodes by name: ``plant``, ``reference``, ``controller``.

    """

    STALL_TIMEOUT = 10.0  # s of wall time without a step before run() says the loop stalled

    def __init__(self, context: Any, executor: Any, params_file: Optional[str] = None,
                 overrides: Optional[Mapping[str, Mapping[str, Any]]] = None,
                 duration: Optional[float] = None, law: Any = None) -> None:
        from rclpy.parameter import Parameter

        from tiny_decoupling.nodes.composition import node_parameters
        from tiny_decoupling.nodes.controller import ControllerNode
        from tiny_decoupling.nodes.plant import PlantNode
        from tiny_decoupling.nodes.reference import ReferenceNode

        overrides = dict(overrides or {})
        unknown = sorted(set(overrides) - set(CART_NODES))
        if unknown:
            raise ValueError(f'overrides name no node of the loop: {unknown} '
                             f'(the nodes are {", ".join(CART_NODES)})')
        self._executor = executor
        classes = {'plant': PlantNode, 'reference': ReferenceNode, 'controller': ControllerNode}
        self.nodes: Dict[str, Any] = {}
        for name in CART_NODES:
            # Each node starts once the loop's recorder hears it too, so none starts talking
            # before its peers are there (the recorder would open their start gates alone).
            values = {'wait_for_recorder': True}
            values.update(node_parameters(params_file, name) if params_file else {})
            values.update(overrides.get(name, {}))
            extra = {}
            if name == 'plant' and duration is not None:
                values['duration'] = float(duration)
            if name == 'controller' and law is not None:
                if isinstance(law, str):
                    values['law'] = law
                else:
                    extra['law'] = law
            node = classes[name](
                context=context, parameter_overrides=[
                    Parameter(key, value=value) for key, value in values.items()], **extra)
            self.nodes[name] = node
            executor.add_node(node)
        self._messages: List[tuple] = []
        self._recorder = self._record(context)
        self._target_ns = 0
        self._reached = None  # a Future of the current run(), done at its target
        self._wall_time = 0.0  # s spent in run()
        self.nodes['plant'].done.add_done_callback(lambda _: self._reach())

    def _reach(self) -> None:
        if self._reached is not None and not self._reached.done():
            self._reached.set_result(True)

    def _record(self, context: Any) -> Any:
        """
        Subscribe to the loop's topics as its recorder, keeping each message as a bag would.

        The nodes' start gates wait for it on each topic they publish; it keeps the three
        a run's numbers are made of.
        """
        import rclpy
        from nav_msgs.msg import Odometry
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from tiny_decoupling.nodes.runtime import StartGate

        node = rclpy.create_node(StartGate.RECORDER, context=context)
        qos = self.nodes['plant'].control_qos()
        for topic, msg_type, type_name in (
                ('odom', Odometry, 'nav_msgs/msg/Odometry'),
                ('reference', Odometry, 'nav_msgs/msg/Odometry'),
                ('wheel_torques', Float64MultiArray, 'std_msgs/msg/Float64MultiArray')):
            name = node.resolve_topic_name(topic)
            node.create_subscription(
                msg_type, topic, lambda data, name=name, type_name=type_name: self._keep(
                    name, type_name, data), qos, raw=True)
        for topic, msg_type in (('/clock', Clock), ('joint_states', JointState)):
            node.create_subscription(msg_type, topic, self._watch, qos, raw=True)
        self._executor.add_node(node)
        return node

    def _keep(self, topic: str, type_name: str, data: bytes) -> None:
        self._messages.append((topic, type_name, time.monotonic_ns(), data))
        self._watch(data)

    def _watch(self, _: bytes) -> None:
        if self.nodes['plant'].sim_time_ns >= self._target_ns:
            self._reach()

    def run(self, seconds: float) -> Dict[str, Any]:
        """
        Run the loop ``seconds`` of sim time further (or to its end); return its summary.

        The summary has the keys of ``summary.json`` (see :meth:`summary`). Fails the test
        when the loop makes no step for STALL_TIMEOUT s of wall time.
        """
        from rclpy.task import Future

        plant = self.nodes['plant']
        self._target_ns = plant.sim_time_ns + round(seconds * 1e9)
        self._reached = Future()
        if plant.done.done():
            self._reach()
        started, step, last_progress = time.monotonic(), plant.step_index, time.monotonic()
        while not self._reached.done():
            self._executor.spin_until_future_complete(self._reached, timeout_sec=1.0)
            if plant.step_index != step:
                step, last_progress = plant.step_index, time.monotonic()
            elif time.monotonic() - last_progress > self.STALL_TIMEOUT:
                pytest.fail(f'the lockstep loop made no step for {self.STALL_TIMEOUT:g} s, at '
                            f'step {step}', pytrace=False)
        self._wall_time += time.monotonic() - started
        return self.summary()

    @property
    def samples(self) -> Any:
        """Return the recorded run as :class:`tiny_decoupling.tools.analysis.RunData`."""
        from tiny_decoupling.tools.analysis import run_from_messages

        return run_from_messages(self._messages, source='cart_loop')

    def summary(self) -> Dict[str, Any]:
        """
        Return the run's numbers, under the names ``summary.json`` gives them.

        Those of :func:`tiny_decoupling.tools.analysis.summarize` (``final_position_error_m``,
        ``tail_rms_position_error_m``, ``time_to_1cm_s``, ``max_abs_torque_nm``, ...), and
        ``diverged``, ``divergence_reason``, ``wall_time_s``, ``real_time_factor``.
        """
        from tiny_decoupling.tools.analysis import summarize

        plant = self.nodes['plant']
        summary = summarize(self.samples)
        diverged = plant.done.done() and plant.done.result() == 'diverged'
        wall = self._wall_time
        simulated = plant.sim_time_ns * 1e-9
        summary.update({
            'diverged': diverged,
            'divergence_reason': plant.stop_reason if diverged else None,
            'wall_time_s': wall,
            'real_time_factor': simulated / wall if wall > 0 else float('nan'),
        })
        return summary

    def swap(self, name: str, node: Any) -> Any:
        """Put ``node`` in place of the loop's node ``name``; return the one taken out."""
        old = self.nodes[name]
        self._executor.remove_node(old)
        self._executor.add_node(node)
        self.nodes[name] = node
        return old

    def destroy(self) -> None:
        """Take the nodes off the executor and destroy them."""
        for node in [*self.nodes.values(), self._recorder]:
            self._executor.remove_node(node)
            node.destroy_node()


@pytest.fixture
def cart_loop(ros_context: Any, executor: Any) -> Callable[..., CartLoop]:
    """
    Return a factory of lockstep loops of the package's three nodes.

    ``cart_loop(params_file=None, overrides=None, duration=None, law=None)``: each call
    composes a :class:`CartLoop` on the test's context and executor; every loop
    is destroyed after the test.
    """
    loops: List[CartLoop] = []

    def make(params_file: Optional[str] = None,
             overrides: Optional[Mapping[str, Mapping[str, Any]]] = None,
             duration: Optional[float] = None, law: Any = None) -> CartLoop:
        loop = CartLoop(ros_context, executor, params_file, overrides, duration, law)
        loops.append(loop)
        return loop

    try:
        yield make
    finally:
        for loop in loops:
            loop.destroy()
