"""
The floors of the lockstep benchmark: bare rclpy nodes in the places of the package's nodes.

A floor node has the name, namespace, topics, subscriptions and start gate of the package's
node it stands for, and forwards prepared messages, counting instead of reading stamps. A
clock-owning plant sets ``wall_time`` and completes ``done`` once it has run its steps, as
the package's plant does. What the nodes of a floor do is its :class:`FloorKind`.
"""

from dataclasses import dataclass
import time
from typing import Any, Callable, Dict, List, Optional, Tuple

from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.node import Node
from rclpy.task import Future
from rclpy.timer import Timer
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from tiny_decoupling.bags.cdr import (
    ClockWriter, Float64PairWriter, JointStateWriter, OdometryReader, OdometryWriter,
    read_float64_array, read_stamp)
from tiny_decoupling.core.control import PaperLaw, reference_acceleration, world_velocity
from tiny_decoupling.core.model import CartIntegrator, CartParameters
from tiny_decoupling.core.trajectory import Circle, ReferenceSample
from tiny_decoupling.nodes.composition import NodeSpec
from tiny_decoupling.nodes.messages import make_odometry, planar_state
from tiny_decoupling.nodes.qos import CONTROL_QOS
from tiny_decoupling.nodes.runtime import StartGate

PERIOD_NS = 1_000_000  # the paper's control period, 1 ms
JOINTS = ['right_wheel_joint', 'left_wheel_joint']


@dataclass(frozen=True)
class FloorKind:
    """
    What the nodes of a floor do.

    ``typed``: message objects in and out, in the three-hop shape of a step (plant ->
    /clock -> reference -> controller -> plant: the reference answers each tick for that
    tick); else raw bytes, the reference a step ahead (two hops), the package's own shape.
    ``computes``: read each message, compute (the plant's RK4 period, the reference's sample,
    the law) and pack what is sent; else prepared messages, nothing read.
    """

    typed: bool
    computes: bool


FLOOR_KINDS = {
    'floor': FloorKind(typed=True, computes=False),  # bare rclpy nodes as usually written
    'bytes floor': FloorKind(typed=False, computes=False),  # the least rclpy and DDS cost
    # The bytes floor doing the least a Python node must; still no checks, stamps or
    # anything else the package's nodes do.
    'lean': FloorKind(typed=False, computes=True),
}


class FloorNode(Node):
    """A floor node in its spec's place; a role's ``setup`` says what its gate waits for."""

    def __init__(self, spec: NodeSpec, steps: int, kind: FloorKind,
                 context: Optional[Context] = None):
        super().__init__(spec.kind, namespace=spec.namespace or None, context=context,
                         cli_args=spec.node_arguments)
        self.spec, self.steps, self.kind = spec, steps, kind
        self.cart = CartParameters()
        self.done = Future()
        self.wall_time: Optional[float] = None
        self.gate = StartGate(self, self.setup(), self.start)

    def create_wall_timer(self, period: float, callback: Callable[[], None]) -> Timer:
        """Return a timer on the node's clock, for the start gate."""
        return self.create_timer(period, callback)

    def subscribe(self, msg_type: type, topic: str, callback: Callable[[Any], None]) -> Any:
        """Subscribe to a control topic: message objects if the kind is typed, else bytes."""
        return self.create_subscription(msg_type, topic, callback, CONTROL_QOS,
                                        raw=not self.kind.typed)

    def publisher(self, msg_type: type, topic: str) -> Any:
        """Return a publisher of a control topic."""
        return self.create_publisher(msg_type, topic, CONTROL_QOS)


class FloorPlant(FloorNode):
    """The plant: steps on its torque and, owning the clock, every follower's odometry."""

    def setup(self) -> List[Tuple[Any, int]]:
        """Make the publishers and subscriptions; return what the gate waits for."""
        self.step = self.torques = self.ticks = 0
        self.started = 0.0
        self.integrator, self.state = CartIntegrator(self.cart), (0.1, 1.0, 0.0, 0.0, 0.0)
        self.writers = (OdometryWriter('odom', 'base_link'), JointStateWriter('', JOINTS),
                        ClockWriter())
        self.prepared = self._prepared_messages()
        self.read_reference = OdometryReader().read
        self.reference_subscription = None
        self.odometry_publisher = self.publisher(Odometry, 'odom')
        self.joint_publisher = self.publisher(JointState, 'joint_states')
        self.subscribe(Float64MultiArray, 'wheel_torques', self._on_torque)
        self.followers = dict.fromkeys(self.spec.parameters.get('follower_topics', []), 0)
        for topic in self.followers:
            self.subscribe(Odometry, topic, lambda data, topic=topic: self._on_follower(topic))
        self.owns_clock = self.spec.parameters.get('publish_clock', True)
        if not self.owns_clock:
            self.clock_publisher = None
            return [(self.odometry_publisher, 2)]
        self.clock_publisher = self.publisher(Clock, '/clock')
        return [(self.clock_publisher, 1 + len(self.followers)), (self.odometry_publisher, 1)]

    def _prepared_messages(self) -> Tuple[Any, Any, Any]:
        if self.kind.typed:
            joints = JointState(name=JOINTS, position=[0.0] * 2, velocity=[0.0] * 2,
                                effort=[0.0] * 2)
            return make_odometry('odom', 'base_link'), joints, Clock()
        odometry, joints, clock = self.writers
        return (odometry.pack(0, (0.0, 0.0, 0.0), (0.0,) * 3),
                joints.pack(0, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)), clock.pack(0))

    def start(self) -> None:
        """Publish step 0, owning the clock; else wait for /clock."""
        if self.owns_clock:
            self.started = time.monotonic()
            self._publish_state()
        else:
            self.subscribe(Clock, '/clock', self._on_clock)

    def _on_torque(self, data: Any) -> None:
        if self.kind.computes:
            torque = read_float64_array(data)
            self.state = self.integrator.step(self.state, (torque[0], torque[1]), 1e-3)
        if self.reference_subscription is None:
            # As the plant: reference is read from the first torque on.
            self.reference_subscription = self.subscribe(
                Odometry, 'reference',
                self.read_reference if self.kind.computes else lambda data: None)
        self.torques += 1
        self._try_step()

    def _on_follower(self, topic: str) -> None:
        self.followers[topic] += 1
        self._try_step()

    def _on_clock(self, data: Any) -> None:
        self.ticks += 1
        self._try_step()

    def _try_step(self) -> None:
        k = self.step
        if self.owns_clock:
            # Step k + 1 once the torque of step k and every follower's odom k are in.
            if self.torques > k and all(n > k for n in self.followers.values()):
                self.step += 1
                if self.step == self.steps:
                    self.wall_time = time.monotonic() - self.started
                    self.done.set_result('finished')
                else:
                    self._publish_state()
        elif self.ticks > k and self.torques >= k and k < self.steps:
            # A follower: step k when /clock has reached it and the torque of step k - 1 is in.
            self.step += 1
            self._publish_state()

    def _publish_state(self) -> None:
        if self.kind.computes:
            odometry, joints, clock = self.writers
            x, y, theta, v, w = self.state
            stamp = self.step * PERIOD_NS
            messages = (odometry.pack(stamp, (x, y, theta), (v, self.cart.com_offset * w, w)),
                        joints.pack(stamp, (0.0, 0.0), (v, w), (0.0, 0.0)), clock.pack(stamp))
        else:
            messages = self.prepared
        self.odometry_publisher.publish(messages[0])
        if self.clock_publisher is not None:
            self.clock_publisher.publish(messages[2])
        self.joint_publisher.publish(messages[1])


class FloorReference(FloorNode):
    """The reference: answers each /clock tick (typed, each for itself; else a step ahead)."""

    def setup(self) -> List[Tuple[Any, int]]:
        """Make the publisher; return what the gate waits for."""
        self.ticks = 0
        self.writer, self.circle = OdometryWriter('odom', 'reference'), Circle()
        self.prepared = (make_odometry('odom', 'reference') if self.kind.typed
                         else self.writer.pack(0, (0.0, 0.0, 0.0), (0.0,) * 3))
        self.reference_publisher = self.publisher(Odometry, 'reference')
        return [(self.reference_publisher, self.spec.parameters.get('reference_subscribers', 1))]

    def start(self) -> None:
        """Answer /clock from now on."""
        self.subscribe(Clock, '/clock', self._on_clock)

    def _on_clock(self, data: Any) -> None:
        # As the reference node: the first tick answered for itself, the second for itself
        # and a step ahead, every later one a step ahead.
        self.ticks += 1
        if self.kind.typed:  # three hops: each tick answered for itself
            self._publish_reference(data, ahead=False)
            return
        self._publish_reference(data, ahead=self.ticks > 1)
        if self.ticks == 2:
            self._publish_reference(data, ahead=False)

    def _publish_reference(self, tick: Any, ahead: bool) -> None:
        if not self.kind.computes:
            self.reference_publisher.publish(self.prepared)
            return
        stamp = read_stamp(tick) + PERIOD_NS * ahead
        sample = self.circle.sample(stamp * 1e-9)
        self.reference_publisher.publish(self.writer.pack(stamp, sample.pose, sample.twist))


class FloorController(FloorNode):
    """The controller: a torque for each odometry once its reference is in."""

    def setup(self) -> List[Tuple[Any, int]]:
        """Make the publisher; return what the gate waits for."""
        self.counts = {'odom': 0, 'reference': 0, 'answered': 0}
        self.writer, self.law = Float64PairWriter(), PaperLaw(self.cart, 1000.0, 100.0)
        self.prepared = (Float64MultiArray(data=[0.0, 0.0]) if self.kind.typed
                         else self.writer.pack(0.0, 0.0))
        self.readers = {'odom': OdometryReader().read, 'reference': OdometryReader().read}
        self.latest: Dict[str, Any] = {'odom': None, 'reference': None, 'sample': None}
        self.torque_publisher = self.publisher(Float64MultiArray, 'wheel_torques')
        return [(self.torque_publisher, 1)]

    def start(self) -> None:
        """Take odometry and reference from now on."""
        self.subscribe(Odometry, 'odom', lambda data: self._answer('odom', data))
        self.subscribe(Odometry, 'reference', lambda data: self._answer('reference', data))

    def _read(self, topic: str, data: bytes) -> None:
        stamp, pose, twist = self.latest[topic] = planar_state(*self.readers[topic](data))
        if topic == 'reference':
            previous = self.latest['sample']
            self.latest['sample'] = ReferenceSample(pose, twist, reference_acceleration(
                pose, twist, previous and previous.twist, 1e-3))

    def _answer(self, topic: str, data: Any) -> None:
        self.counts[topic] += 1
        if self.kind.computes:
            self._read(topic, data)
        counts = self.counts
        if counts['answered'] < counts['odom'] <= counts['reference']:
            counts['answered'] += 1
            if not self.kind.computes:
                self.torque_publisher.publish(self.prepared)
                return
            _, pose, twist = self.latest['odom']
            torque = self.law.torque(pose, world_velocity(pose, twist), self.latest['sample'])
            self.torque_publisher.publish(self.writer.pack(*torque))


FLOOR_NODES = {'plant': FloorPlant, 'reference': FloorReference, 'controller': FloorController}


def floor_node(spec: NodeSpec, steps: int, context: Optional[Context] = None,
               kind: str = 'bytes floor') -> FloorNode:
    """Return the floor node of ``kind`` in the place of ``spec``, for a run of ``steps``."""
    return FLOOR_NODES[spec.kind](spec, steps, FLOOR_KINDS[kind], context)
