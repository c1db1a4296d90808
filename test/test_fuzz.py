"""
Every subscription of every node, in each mode, fed what a stranger on the graph can send.

For each subscription the cases (:mod:`fuzz_cases`) are made from a valid serialized message
of its type. Each case goes straight into the node's subscription callback (what the executor
would call), so a case costs microseconds and an exception is a crash. After each case the
node must answer a valid input exactly as it would have without the case, and nothing it
published may be non-finite or beyond its limits.
"""

import math
import struct
import time

from fuzz_cases import (
    clock_cases, close, MS, odometry, odometry_cases, READ_PLANAR, torque_cases)
from nav_msgs.msg import Odometry
import pytest
import rclpy
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from tiny_decoupling.bags.cdr import ClockWriter, Float64PairWriter, read_float64_array, read_stamp
from tiny_decoupling.core.control import LAWS, saturate, world_velocity
from tiny_decoupling.core.guards import implausible
from tiny_decoupling.core.model import CartParameters
from tiny_decoupling.core.trajectory import Circle, ReferenceSample
from tiny_decoupling.nodes.controller import ControllerNode
from tiny_decoupling.nodes.plant import PlantNode
from tiny_decoupling.nodes.qos import CONTROL_QOS
from tiny_decoupling.nodes.reference import ReferenceNode

MAX_TORQUE = 200.0  # N m, the limit of every controller and plant under fuzz
CASE_COUNTS = {}    # test id: cases run, printed by each test
HORIZON = 0.1       # s, how old an input the nodes under fuzz take in real time


# The nodes under fuzz.

class Capture:
    """Every message a node publishes, by topic, instead of sending it."""

    def __init__(self, node):
        self.messages = []
        for publisher in node.publishers:
            publisher.publish = (lambda data, topic=publisher.topic_name:
                                 self.messages.append((topic, data)))

    def since(self, index):
        return self.messages[index:]


def check_published(messages, max_torque=MAX_TORQUE):
    """Nothing published is non-finite, implausible or beyond the torque limit."""
    for topic, data in messages:
        if topic.endswith('wheel_torques'):
            torque = read_float64_array(data)
            assert len(torque) == 2 and all(map(math.isfinite, torque)), torque
            assert all(abs(value) <= max_torque for value in torque), torque
        elif topic.endswith(('odom', 'reference')):
            _, pose, twist = READ_PLANAR(data)
            assert not implausible(pose, twist), (topic, pose, twist)
        elif topic.endswith('joint_states'):
            msg = deserialize_message(data, JointState)
            values = [*msg.position, *msg.velocity, *msg.effort]
            assert all(map(math.isfinite, values)), values
            assert all(abs(value) <= max_torque for value in msg.effort)
        elif topic == '/clock':
            assert read_stamp(data) >= 0


def callbacks(node):
    """Return the callbacks of the node's subscriptions (what the executor calls) by topic."""
    return {subscription.topic_name: subscription.callback for subscription in node.subscriptions}


def fuzz(node, capture, topic, make_cases, valid, valid_round, request, clock=None):
    """
    Feed every case ``make_cases(valid)`` to ``topic``'s callback; check ``valid_round`` after.

    With ``clock`` (a function giving the node's time in ns), the cases of a node that judges
    stamps by its clock are stamped afresh as they go in, unless the case is about the stamp;
    a case the node judged more than HORIZON after its stamp (this process stalled on a busy
    machine) may be refused as stale, whatever it was meant to show.
    """
    valid_round()
    original = valid[4:12]
    count = 0
    drops = node.diagnostics.drops.counts
    callback = callbacks(node)[topic]  # every subscription is there by now, made once
    for name, data, refused in make_cases(valid):
        stamped_at = time.monotonic()
        if clock is not None and len(data) >= 12:
            if data[4:12] == original:
                sec, nanosec = divmod(clock(), 10**9)
                data = data[:4] + struct.pack('<iI', sec, nanosec) + data[12:]
        start, dropped = len(capture.messages), sum(drops.values())
        try:
            callback(data)
        except Exception as error:  # an exception here would end the node's executor
            pytest.fail(f'{topic}, {name}: the callback raised {error!r}')
        check_published(capture.since(start))
        if clock is not None and time.monotonic() - stamped_at > HORIZON:
            refused = None
        if refused is not None:
            assert sum(drops.values()) - dropped == int(refused), (
                f'{topic}, {name}: {"taken" if refused else "dropped"}')
        try:
            valid_round()
        except AssertionError as error:
            raise AssertionError(f'{topic}, after {name}: {error}') from None
        count += 1
    CASE_COUNTS[request.node.name] = count
    print(f'{request.node.name}: {count} cases')
    return count


CART = CartParameters()


def expected_torque(law, pose, twist, reference_pose, reference_twist, max_torque=MAX_TORQUE):
    sample = ReferenceSample(reference_pose, reference_twist, (0.0, 0.0, 0.0))
    return saturate(law.torque(pose, world_velocity(pose, twist), sample), max_torque)


# The controller.

CONTROLLER_OVERRIDES = {'max_torque': MAX_TORQUE, 'max_clock_skew': 0.0}


class ControllerDriver:
    """A controller node and valid rounds of its inputs: the answer must be the law's."""

    POSE, TWIST = (0.1, 1.0, 0.0), (0.5, 0.1, 0.1)
    TARGET, TARGET_TWIST = (0.0, 0.0, 0.0), (2.5, 1.0, 1.0)

    def __init__(self, context, mode):
        self.realtime = mode == 'realtime'
        self.node = ControllerNode(context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in
            dict(CONTROLLER_OVERRIDES, mode=mode).items()])
        self.node._subscribe()
        law = LAWS['paper'](CART, 1000.0, 100.0, False)
        self.expected = expected_torque(law, self.POSE, self.TWIST, self.TARGET,
                                        self.TARGET_TWIST)
        self.on = callbacks(self.node)
        self.stamp = 10**12
        self.capture = Capture(self.node)

    def now(self):
        return self.node.get_clock().now().nanoseconds if self.realtime else self.stamp

    def base(self, topic):
        """
        Return a valid message of ``topic`` for the cases to be made from.

        It is stamped now in real time (newer than any accepted yet), with the last answered
        stamp in lockstep (so that a case taken for a valid message asks for no second
        answer).
        """
        stamp = self.now()
        if topic == '/odom':
            return odometry(stamp, self.POSE, self.TWIST)
        return odometry(stamp, self.TARGET, self.TARGET_TWIST, child_frame_id='reference')

    def valid_round(self):
        """Send one valid (reference, odometry) pair: exactly one command, the law's torque."""
        deadline = time.monotonic() + 1.0
        while True:
            self.stamp = max(self.stamp + 1, self.now()) if self.realtime else self.stamp + MS
            start = len(self.capture.messages)
            self.on['/reference'](odometry(self.stamp, self.TARGET, self.TARGET_TWIST,
                                           child_frame_id='reference'))
            self.on['/odom'](odometry(self.stamp, self.POSE, self.TWIST))
            if self.realtime:
                self.node._on_timer()
            answers = [read_float64_array(data) for topic, data in self.capture.since(start)
                       if topic == '/wheel_torques']
            # In real time an accepted case that was far off makes the next valid input a
            # jump: it is refused until input_timeout has passed, and the stream starts
            # afresh. That takes real time; nothing else may.
            the_law = len(answers) == 1 and close(answers[0], self.expected, rel=1e-12)
            if the_law or not self.realtime:
                break
            assert time.monotonic() < deadline, answers
        assert the_law, (answers, self.expected)


@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
@pytest.mark.parametrize('topic', ['/odom', '/reference'])
def test_controller_survives_any_input(ros_context, request, mode, topic):
    driver = ControllerDriver(ros_context, mode)
    try:
        fuzz(driver.node, driver.capture, topic, odometry_cases, driver.base(topic),
             driver.valid_round, request, driver.now if driver.realtime else None)
    finally:
        driver.node.destroy_node()


@pytest.mark.parametrize('max_torque', [0.0, MAX_TORQUE])
def test_an_absurd_odometry_never_reaches_the_wheels(ros_context, max_torque):
    """One x = 1e100 once gave -2.5e102 N m with no torque limit: now it is refused."""
    node = ControllerNode(context=ros_context, parameter_overrides=[
        Parameter('max_torque', value=max_torque)])
    node._subscribe()
    capture = Capture(node)
    on = callbacks(node)
    for stamp, x in ((MS, 0.1), (2 * MS, 1e100), (3 * MS, 1e6 + 1), (4 * MS, -3e7)):
        on['/reference'](odometry(stamp, (0.0, 0.0, 0.0), (2.5, 1.0, 1.0)))
        on['/odom'](odometry(stamp, (x, 1.0, 0.0), (0.0, 0.0, 0.0)))
    torques = [read_float64_array(data) for topic, data in capture.messages
               if topic == '/wheel_torques']
    assert len(torques) == 1 and all(abs(value) < 1e3 for value in torques[0]), torques
    assert node.diagnostics.drops.counts == {'odom': 3}
    node.destroy_node()


# The plant.

# A physical cart (I > m d^2), so that the valid steps' braking torques brake.
PLANT_OVERRIDES = {'max_torque': MAX_TORQUE, 'initial_pose': [0.1, 1.0, 0.0], 'inertia': 15.0}


class PlantDriver:
    """A plant node stepped with valid torques (and clock or follower odometry)."""

    def __init__(self, context, mode, **overrides):
        self.mode = mode
        self.node = PlantNode(context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in
            dict(PLANT_OVERRIDES, mode=mode, **overrides).items()])
        self.capture = Capture(self.node)
        self.follower = not self.node._owns_clock
        # Its peers are taken as matched: the start gate opens at its first poll.
        self.node._gate._requirements = []
        self.node._gate._poll()
        self.clock = ClockWriter()

    def braking_torque(self):
        """Return the torque that stops the cart's v and w within a period, however it moves."""
        cart, period = self.node.configuration.cart, self.node.configuration.control_period
        _, _, _, v, w = self.node.state
        total = -v * cart.wheel_radius * cart.mass / period
        difference = (-w * cart.wheel_radius * (cart.inertia - cart.mass * cart.com_offset**2)
                      / (cart.half_track * period))
        return saturate((0.5 * (total + difference), 0.5 * (total - difference)), MAX_TORQUE)

    def step(self):
        """One valid step: the step's torque (and its clock) give the next step's odometry."""
        node, on = self.node, callbacks(self.node)
        index = node.step_index
        start = len(self.capture.messages)
        torque = self.braking_torque()
        if self.mode == 'realtime':
            on['/wheel_torques'](Float64PairWriter().pack(*torque))
            assert node._torque == torque
            node._last_tick = time.monotonic() - node.configuration.control_period
            node._realtime_tick()
            assert node.step_index > index
        else:
            for topic in node._followers:
                on[topic](odometry(node.sim_time_ns, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
            if self.follower:
                on['/clock'](self.clock.pack(node.sim_time_ns))
            on['/wheel_torques'](Float64PairWriter().pack(*torque))
            if self.follower:
                on['/clock'](self.clock.pack(node.sim_time_ns))
            assert node.step_index == index + 1
            published = [topic for topic, _ in self.capture.since(start)]
            assert node.get_namespace().rstrip('/') + '/odom' in published, published
        if '/reference' in on:
            x, y = node.state[:2]
            stamp = (node.get_clock().now().nanoseconds if self.mode == 'realtime'
                     else node.sim_time_ns)
            on['/reference'](odometry(stamp, (x + 0.1, y, 0.0), (node.state[3], 0.0, 0.0)))
        assert not node.done.done(), node.stop_reason

    def base(self, topic):
        node = self.node
        if topic == '/wheel_torques':
            return Float64PairWriter().pack(0.5, -0.5)
        if topic == '/clock':
            return self.clock.pack(node.sim_time_ns + node._period_ns)
        x, y = node.state[:2]
        stamp = (node.get_clock().now().nanoseconds if self.mode == 'realtime'
                 else node.sim_time_ns)
        return odometry(stamp, (x + 0.1, y, 0.0), (0.0, 0.0, 0.0))


PLANTS = {
    'lockstep clock owner': ('lockstep', {'follower_topics': ['/cart1/odom']},
                             ['/wheel_torques', '/reference', '/cart1/odom']),
    'lockstep follower': ('lockstep', {'publish_clock': False},
                          ['/wheel_torques', '/reference', '/clock']),
    'realtime': ('realtime', {}, ['/wheel_torques', '/reference']),
}


@pytest.mark.parametrize('plant, topic', [(plant, topic) for plant, (_, _, topics)
                                          in PLANTS.items() for topic in topics])
def test_plant_survives_any_input(ros_context, request, plant, topic):
    mode, overrides, _ = PLANTS[plant]
    driver = PlantDriver(ros_context, mode, **overrides)
    make = {'/wheel_torques': torque_cases, '/clock': clock_cases}.get(topic, odometry_cases)
    try:
        driver.step()  # the first torque subscribes the plant to reference
        # The plant judges a reference's stamp by its own clock, sim time in lockstep: a case
        # is stamped between the valid steps' references.
        clock = ((lambda: driver.node.get_clock().now().nanoseconds) if mode == 'realtime'
                 else (lambda: driver.node.sim_time_ns + driver.node._period_ns // 2))
        fuzz(driver.node, driver.capture, topic, make, driver.base(topic), driver.step, request,
             clock if topic == '/reference' else None)
        assert sum(driver.node.diagnostics.drops.counts.values())
    finally:
        driver.node.destroy_node()


def test_a_refused_torque_stream_is_a_warning_and_zero_torque(ros_context):
    driver = PlantDriver(ros_context, 'realtime')
    node, on = driver.node, callbacks(driver.node)
    driver.step()
    for _ in range(3):
        on['/wheel_torques'](Float64PairWriter().pack(math.nan, 1.0))
        node._realtime_tick()
        assert node._torque == (0.0, 0.0)
        assert node.diagnostics._level == node.diagnostics.WARN
        assert 'refused' in node.diagnostics._message
    driver.step()
    assert node.diagnostics._message == 'running'
    node.destroy_node()


# The reference.

class ReferenceDriver:
    """A reference node and valid rounds of its input: /clock, or the chased target."""

    def __init__(self, context, **overrides):
        self.node = ReferenceNode(context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in overrides.items()])
        self.capture = Capture(self.node)
        self.node._subscribe()
        self.on = callbacks(self.node)
        self.tick = 0
        self.circle = Circle()
        self.published = {}

    def clock_round(self):
        """
        Send a tick of /clock: the reference of that time must have been published.

        It comes with the tick, or a step ahead of it, and every reference published is the
        circle's at its stamp.
        """
        self.tick += MS
        start = len(self.capture.messages)
        self.on['/clock'](ClockWriter().pack(self.tick))
        published = {READ_PLANAR(data)[0]: READ_PLANAR(data)[1]
                     for topic, data in self.capture.since(start) if topic == '/reference'}
        for stamp, pose in published.items():
            assert close(pose, self.circle.sample(stamp * 1e-9).pose, abs_tol=1e-9), (stamp, pose)
        self.published.update(published)
        assert self.tick in self.published, sorted(published)

    def chase_round(self):
        """Send a target odometry: it is passed on as the reference, stamp and all."""
        self.tick += MS
        start = len(self.capture.messages)
        target = odometry(self.tick, (1.0, 2.0, 0.5), (1.0, 0.0, 0.2), child_frame_id='t')
        self.on['/target/odom'](target)
        published = [READ_PLANAR(data) for topic, data in self.capture.since(start)
                     if topic == '/reference']
        stamp, pose, twist = READ_PLANAR(target)
        assert [entry[0] for entry in published] == [stamp]
        assert close(published[0][1], pose) and close(published[0][2], twist), published


def test_reference_survives_any_clock(ros_context, request):
    driver = ReferenceDriver(ros_context)
    try:
        fuzz(driver.node, driver.capture, '/clock', clock_cases, ClockWriter().pack(MS),
             driver.clock_round, request)
        assert driver.node.diagnostics.drops.counts['/clock']
    finally:
        driver.node.destroy_node()


def test_chase_reference_survives_any_target(ros_context, request):
    driver = ReferenceDriver(ros_context, shape='chase')
    try:
        fuzz(driver.node, driver.capture, '/target/odom', odometry_cases,
             odometry(MS, (1.0, 2.0, 0.5), (1.0, 0.0, 0.2)), driver.chase_round, request)
        assert driver.node.diagnostics.drops.counts['target odometry']
    finally:
        driver.node.destroy_node()


# Over DDS, the whole loop.

def test_a_malformed_clock_and_a_nan_reference_change_nothing(ros_context, executor, cart_loop):
    """
    End a lockstep run where the math core does, whatever a stranger sends in the middle.

    The stranger sends 3 bytes on /clock and a NaN reference half-way through.
    """
    from rosgraph_msgs.msg import Clock

    from tiny_decoupling.core.closed_loop import run_closed_loop
    from tiny_decoupling.core.control import PaperLaw

    duration = 1.0
    loop = cart_loop(duration=duration)
    plant, reference, controller = (loop.nodes[name] for name in ('plant', 'reference',
                                                                  'controller'))
    stranger = rclpy.create_node('stranger', context=ros_context)
    clock = stranger.create_publisher(Clock, '/clock', CONTROL_QOS)
    nan_reference = stranger.create_publisher(Odometry, 'reference', CONTROL_QOS)
    sent = []

    def on_joint_state(data):
        # Once half the run is over and both are matched (the reference node with /clock,
        # controller and plant with reference), once.
        tick = read_stamp(data)
        if (tick >= 500 * MS and not sent and clock.get_subscription_count() >= 1
                and nan_reference.get_subscription_count() >= 2):
            clock.publish(b'\x00\x01\x00')
            nan_reference.publish(odometry(tick + MS, (math.nan, 0.0, 0.0), (2.5, 1.0, 1.0)))
            sent.append(tick)

    stranger.create_subscription(JointState, 'joint_states', on_joint_state, CONTROL_QOS,
                                 raw=True)
    executor.add_node(stranger)
    try:
        loop.run(duration)
        assert plant.done.result() == 'finished' and sent
        assert reference.diagnostics.drops.counts == {'/clock': 1}
        assert controller.diagnostics.drops.counts == {'reference': 1}
        assert plant.diagnostics.drops.counts == {'reference': 1}
        expected = run_closed_loop(CART, PaperLaw(CART, 1000.0, 100.0, False), Circle(),
                                   (0.1, 1.0, 0.0, 0.0, 0.0), 1e-3, duration + 1e-3)
        assert plant.state == pytest.approx(tuple(expected.state[-1]), rel=1e-9, abs=1e-12)
    finally:
        executor.remove_node(stranger)
        stranger.destroy_node()


def test_the_recorder_keeps_whatever_bytes_come_and_closes_its_bag(
        ros_context, executor, peer, tmp_path):
    """
    Record malformed messages byte for byte (a bag is a record of the wire).

    Nothing ends the recorder, and its bag closes and reads back. The stranger sending them is
    the suite's peer, a participant of its own.
    """
    from rclpy._rclpy_pybind11 import RCLError
    from rosgraph_msgs.msg import Clock

    from tiny_decoupling.bags.reader import read_messages
    from tiny_decoupling.tools.recorder import Recorder

    topics = {'/odom': (Odometry, odometry_cases, odometry(MS, (0.1, 1.0, 0.0), (1, 0, 0))),
              '/wheel_torques': (Float64MultiArray, torque_cases,
                                 Float64PairWriter().pack(1.0, -1.0)),
              '/clock': (Clock, clock_cases, ClockWriter().pack(MS))}
    publishers = {topic: peer.node.create_publisher(msg_type, topic, CONTROL_QOS)
                  for topic, (msg_type, _, _) in topics.items()}
    recorder = Recorder(tmp_path / 'bag', {
        '/odom': 'nav_msgs/msg/Odometry', '/wheel_torques': 'std_msgs/msg/Float64MultiArray',
        '/clock': 'rosgraph_msgs/msg/Clock'}, context=ros_context)
    executor.add_node(recorder)
    sent = {topic: [] for topic in topics}
    peer.spin_until(lambda: all(count == 1 for count in recorder.matched_publishers().values()),
                    what="the recorder matching the stranger's publishers")
    for topic, (_, make_cases, valid) in topics.items():
        # Every 13th case, the valid message last; what the middleware refuses to send
        # (Fast DDS: payloads too short for a CDR header) never reaches anyone.
        chosen = [data for index, (_, data, _) in enumerate(make_cases(valid))
                  if index % 13 == 0] + [valid]
        for data in chosen:
            try:
                publishers[topic].publish(data)
            except RCLError:
                continue
            sent[topic].append(data)
            peer.spin_until(lambda: recorder.message_counts[topic] == len(sent[topic]),
                            what=f'the recorder holding case {len(sent[topic])} of {topic}')
    recorder.close()
    recorded = {topic: [] for topic in topics}
    for topic, _, _, data in read_messages(tmp_path / 'bag'):
        recorded[topic].append(bytes(data))
    assert recorded == sent
    assert sum(map(len, sent.values())) > 500
