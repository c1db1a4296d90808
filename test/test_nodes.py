"""The three nodes over real DDS topics, each on its own context, and the lockstep loop."""

import math
import re

from nav_msgs.msg import Odometry
import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray

from tiny_decoupling.core.closed_loop import run_closed_loop
from tiny_decoupling.core.control import PaperLaw, world_velocity, wrap_angle
from tiny_decoupling.core.frames import axle_from_point_c
from tiny_decoupling.core.model import CartParameters
from tiny_decoupling.core.trajectory import Circle, make_reference, ReferenceSample
from tiny_decoupling.nodes.composition import run_nodes
from tiny_decoupling.nodes.controller import ControllerNode
from tiny_decoupling.nodes.messages import (
    fill_odometry, make_odometry, planar_from_odometry, time_from_ns)
from tiny_decoupling.nodes.odometry import OdometryNode
from tiny_decoupling.nodes.plant import PlantNode
from tiny_decoupling.nodes.qos import CONTROL_QOS
from tiny_decoupling.nodes.reference import ReferenceNode
from tiny_decoupling.nodes.runtime import ConfigurationError
from tiny_decoupling.testing import TopicProbe


def publisher(topic_probe, msg_type, topic):
    """Return a publisher of the test's own node, with the nodes' QoS."""
    return topic_probe.node.create_publisher(msg_type, topic, CONTROL_QOS)


def test_plant_answers_torques_with_odometry(ros_context, executor, topic_probe, spin_until):
    plant = PlantNode(context=ros_context)
    executor.add_node(plant)
    odom, clock = topic_probe('odom', Odometry), topic_probe('/clock', Clock)
    torques = publisher(topic_probe, Float64MultiArray, 'wheel_torques')
    # The plant starts once /clock and odom are matched, with step 0: the cart at rest.
    spin_until(lambda: len(odom) == 1 and len(clock) == 1
               and torques.get_subscription_count() == 1, what='step 0')
    stamp, pose, twist = planar_from_odometry(odom.messages[0])
    assert stamp == 0 and pose == pytest.approx((0.1, 1.0, 0.0)) and twist == (0, 0, 0)
    assert clock.messages[0].clock.sec == 0
    # Equal torques: straight acceleration (tau_r + tau_l) / (rho m) = 4 m/s^2.
    torques.publish(Float64MultiArray(data=[1.0, 1.0]))
    spin_until(lambda: len(odom) == 2, what='step 1')
    stamp, pose, twist = planar_from_odometry(odom.messages[1])
    assert stamp == 1_000_000
    assert twist[0] == pytest.approx(4e-3) and twist[2] == 0.0
    assert pose[0] == pytest.approx(0.1 + 0.5 * 4.0 * 1e-6)
    # Malformed commands are dropped, counted, and the step waits for a valid torque.
    for bad in ([1.0, math.nan], [1.0, 1.0, 1.0], [math.inf, 0.0]):
        torques.publish(Float64MultiArray(data=bad))
    torques.publish(Float64MultiArray(data=[0.0, 0.0]))
    spin_until(lambda: len(odom) == 3, what='step 2')
    assert plant.diagnostics.drops.counts == {'wheel_torques': 3}
    assert planar_from_odometry(odom.messages[2])[2][0] == pytest.approx(4e-3)
    assert plant.step_index == 2


def test_reference_answers_the_clock(ros_context, executor, topic_probe, spin_until):
    executor.add_node(ReferenceNode(context=ros_context))
    reference = topic_probe('reference', Odometry)
    clock = publisher(topic_probe, Clock, '/clock')
    spin_until(lambda: clock.get_subscription_count() == 1, what='the reference on /clock')
    clock.publish(Clock(clock=time_from_ns(1_500_000_000)))
    spin_until(lambda: len(reference) == 1, what='a reference')
    stamp, pose, twist = planar_from_odometry(reference.messages[0])
    expected = Circle().sample(1.5)
    assert stamp == 1_500_000_000
    np.testing.assert_allclose(pose, expected.pose, atol=1e-12)
    np.testing.assert_allclose(twist, expected.twist, atol=1e-12)


def test_controller_answers_each_stamp_once_with_the_law(
        ros_context, executor, topic_probe, spin_until):
    executor.add_node(ControllerNode(context=ros_context))
    torques = topic_probe('wheel_torques', Float64MultiArray)
    odometry = publisher(topic_probe, Odometry, 'odom')
    reference = publisher(topic_probe, Odometry, 'reference')
    cart = make_odometry('odom', 'base_link')
    target = make_odometry('odom', 'reference')
    sample = Circle().sample(0.25)
    pose, twist = (0.3, 1.1, 0.2), (0.5, 0.1, 0.1)
    spin_until(lambda: odometry.get_subscription_count() == 1
               and reference.get_subscription_count() == 1, what='the controller subscribed')
    # A reference of another stamp is not an answerable pair.
    reference.publish(fill_odometry(target, time_from_ns(0), sample.pose, sample.twist))
    stamp = time_from_ns(250_000_000)
    odometry.publish(fill_odometry(cart, stamp, pose, twist))
    reference.publish(fill_odometry(target, stamp, sample.pose, sample.twist))
    odometry.publish(fill_odometry(cart, stamp, pose, twist))  # a repeat: no second answer
    spin_until(lambda: len(torques) >= 1, what='a torque')
    law = PaperLaw(CartParameters(), 1000.0, 100.0)
    expected = law.torque(pose, world_velocity(pose, twist),
                          ReferenceSample(sample.pose, sample.twist, (0.0, 0.0, 0.0)))
    np.testing.assert_allclose(torques.messages[0].data, expected, rtol=1e-9)
    # The next stamp is answered; the repeat of the last one never was.
    stamp = time_from_ns(251_000_000)
    odometry.publish(fill_odometry(cart, stamp, pose, twist))
    reference.publish(fill_odometry(target, stamp, sample.pose, sample.twist))
    spin_until(lambda: len(torques) >= 2, what='a second torque')
    assert len(torques) == 2


@pytest.mark.parametrize('odom_point, reference_point', [('axle', 'c'), ('axle', 'axle')])
def test_controller_reads_odometry_of_the_axle_as_of_point_c(
        ros_context, executor, topic_probe, spin_until, odom_point, reference_point):
    """Base_link at the axle (REP-105) gives the torque its point c, d ahead, gives."""
    executor.add_node(ControllerNode(context=ros_context, parameter_overrides=[
        Parameter('odom_point', value=odom_point),
        Parameter('reference_point', value=reference_point)]))
    torques = topic_probe('wheel_torques', Float64MultiArray)
    odometry = publisher(topic_probe, Odometry, 'odom')
    reference = publisher(topic_probe, Odometry, 'reference')
    sample = Circle().sample(0.25)
    pose, twist = (0.3, 1.1, 0.2), (0.5, 0.1, 0.1)  # point c's, d = 1 m
    points = {'c': lambda p, t: (p, t), 'axle': lambda p, t: axle_from_point_c(p, t, 1.0)}
    spin_until(lambda: odometry.get_subscription_count() == 1
               and reference.get_subscription_count() == 1, what='the controller subscribed')
    stamp = time_from_ns(250_000_000)
    reference.publish(fill_odometry(make_odometry('odom', 'reference'), stamp,
                                    *points[reference_point](sample.pose, sample.twist)))
    odometry.publish(fill_odometry(make_odometry('odom', 'base_link'), stamp,
                                   *points[odom_point](pose, twist)))
    spin_until(lambda: len(torques) == 1, what='a torque')
    law = PaperLaw(CartParameters(), 1000.0, 100.0)
    expected = law.torque(pose, world_velocity(pose, twist),
                          ReferenceSample(sample.pose, sample.twist, (0.0, 0.0, 0.0)))
    np.testing.assert_allclose(torques.messages[0].data, expected, rtol=1e-9)


@pytest.mark.parametrize('feedforward', [False, True])
def test_lockstep_loop_tracks_the_circle_exactly_as_the_math_core(cart_loop, feedforward):
    """Plant, reference and controller in one executor give the closed loop of the math."""
    duration = 2.5
    loop = cart_loop(overrides={'controller': {'feedforward': feedforward}}, duration=duration)
    summary = loop.run(duration)
    plant = loop.nodes['plant']
    assert plant.done.result() == 'finished' and not summary['diverged']
    assert plant.step_index == 2500
    cart = CartParameters()
    expected = run_closed_loop(cart, PaperLaw(cart, 1000.0, 100.0, feedforward), Circle(),
                               (0.1, 1.0, 0.0, 0.0, 0.0), 1e-3, duration + 1e-3)
    np.testing.assert_allclose(plant.state, expected.state[-1], rtol=1e-6, atol=1e-8)
    error = math.dist(plant.state[:2], Circle().sample(duration).pose[:2])
    assert error < (1e-3 if feedforward else 3e-3)


@pytest.mark.parametrize('node_class, name, value, words', [
    (PlantNode, 'mass', -1.0, 'mass'),
    (PlantNode, 'inertia', 10.0, 'singular'),
    (PlantNode, 'mode', 'fast', 'mode must be one of lockstep, realtime'),
    (PlantNode, 'mass', 'heavy', 'mass'),
    (PlantNode, 'substeps', 2.5, 'substeps'),
    (PlantNode, 'initial_pose', [0.0, 1.0], 'initial_pose must be 3 finite numbers'),
    (ControllerNode, 'law', 'magic', 'law must be one of'),
    (ControllerNode, 'law', 'os:system', "law 'os:system' is not a law"),
    (ControllerNode, 'law', 'json:JSONDecoder', "law 'json:JSONDecoder' is not a law"),
    (ControllerNode, 'law', f'{__name__}:LawThatCannotBeMade',
     'law test_nodes:LawThatCannotBeMade cannot be made: RuntimeError: no such motor'),
    (ControllerNode, 'k0', -5.0, 'k0'),
    (ReferenceNode, 'initial_pose', [0.0, math.nan, 0.0], 'initial_pose'),
    (PlantNode, 'follower_topics', ['bad topic!'], 'follower_topics must be a ROS topic name, '
     "got 'bad topic!': topic name must not contain characters other than"),
    (PlantNode, 'follower_topics', [''], 'follower_topics must be a ROS topic name'),
    (ReferenceNode, 'target_topic', 'bad topic!', 'target_topic must be a ROS topic name'),
])
def test_bad_parameters_are_refused_at_start(ros_context, node_class, name, value, words):
    with pytest.raises(ConfigurationError, match=words):
        node_class(context=ros_context, parameter_overrides=[Parameter(name, value=value)])


class LawThatCannotBeMade:
    """A law of a user's whose constructor fails."""

    def __init__(self, *_):
        raise RuntimeError('no such motor')

    def torque(self, *_):
        """Never reached."""


def test_an_empty_list_of_joints_is_the_default_on_every_node(ros_context):
    """An empty array has no type in ROS: ``-p joints:=[]`` leaves the default, on each node."""
    for node_class in (PlantNode, ControllerNode, OdometryNode):
        node = node_class(context=ros_context, cli_args=['--ros-args', '-p', 'joints:=[]'])
        try:
            assert node.parameter_value('joints') == ['right_wheel_joint', 'left_wheel_joint']
        finally:
            node.destroy_node()


def test_bad_parameter_change_is_refused_and_the_old_value_stays(ros_context):
    controller = ControllerNode(context=ros_context)
    try:
        result = controller.set_parameters([Parameter('inertia', value=10.0)])[0]
        assert not result.successful and 'singular' in result.reason
        assert controller.get_parameter('inertia').value == 5.0
        result = controller.set_parameters([Parameter('k0', value=-1.0)])[0]
        assert not result.successful and 'k0' in result.reason
        assert controller.set_parameters([Parameter('k1', value=50.0)])[0].successful
        assert controller.configuration.law.k1 == 50.0
    finally:
        controller.destroy_node()


CART_RULES = [
    ('mass', 0, 'mass out of range'),  # an integer: taken as the double it means, 0.0
    ('mass', math.nan, 'mass out of range'),
    ('inertia', -1.0, 'inertia out of range'),
    ('wheel_radius', 0.0, 'wheel_radius out of range'),
    ('half_track', math.inf, 'half_track out of range'),
    ('com_offset', -0.5, 'com_offset out of range'),
    ('inertia', 10.0, 'inertia must differ from mass\\*com_offset\\^2 = 10.0 .* singular'),
]


@pytest.mark.parametrize('node_class', [PlantNode, ControllerNode])
@pytest.mark.parametrize('name, value, words', CART_RULES)
def test_cart_model_rules_refuse_at_start(ros_context, node_class, name, value, words):
    with pytest.raises(ConfigurationError, match=words):
        node_class(context=ros_context, parameter_overrides=[Parameter(name, value=value)])


@pytest.mark.parametrize('node_class', [PlantNode, ControllerNode])
@pytest.mark.parametrize('name, value, words', CART_RULES)
def test_cart_model_rules_refuse_at_run_time(ros_context, node_class, name, value, words):
    node = node_class(context=ros_context)
    try:
        before = node.get_parameter(name).value
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful
        assert re.search(words.replace('must be in', 'must be in|out of range'), result.reason)
        assert node.get_parameter(name).value == before
    finally:
        node.destroy_node()


def test_indefinite_mass_matrix_is_said_once(ros_context, capfd):
    plant = PlantNode(context=ros_context)
    try:
        assert plant.set_parameters([Parameter('inertia', value=4.0)])[0].successful
        assert plant.set_parameters([Parameter('inertia', value=15.0)])[0].successful
        assert plant.set_parameters([Parameter('inertia', value=3.0)])[0].successful
    finally:
        plant.destroy_node()
    assert capfd.readouterr().err.count('the mass matrix is indefinite') == 1


def test_io_linearization_needs_point_c_ahead_of_the_axle(ros_context):
    with pytest.raises(ConfigurationError, match='com_offset must be > 0 for law io_linear'):
        ControllerNode(context=ros_context, parameter_overrides=[
            Parameter('law', value='io_linearization'), Parameter('com_offset', value=0.0),
            Parameter('inertia', value=1.0)])


@pytest.mark.parametrize('shape, values', [
    ('circle', {}),
    ('line', {'linear_velocity': -1.5}),
    ('figure_eight', {'size': 3.0, 'period': 12.0}),
    ('sinusoid', {'linear_velocity': 1.0, 'amplitude': 0.4, 'period': 4.0}),
])
def test_reference_shapes_answer_the_clock(
        ros_context, executor, topic_probe, spin_until, shape, values):
    overrides = [Parameter('shape', value=shape), Parameter('initial_pose', value=[1.0, 2.0, 0.5])]
    overrides += [Parameter(name, value=value) for name, value in values.items()]
    executor.add_node(ReferenceNode(context=ros_context, parameter_overrides=overrides))
    reference = topic_probe('reference', Odometry)
    clock = publisher(topic_probe, Clock, '/clock')
    spin_until(lambda: clock.get_subscription_count() == 1, what='the reference on /clock')
    clock.publish(Clock(clock=time_from_ns(2_250_000_000)))
    spin_until(lambda: len(reference) == 1, what='a reference')
    _, pose, twist = planar_from_odometry(reference.messages[0])
    expected = make_reference(shape, initial_pose=(1.0, 2.0, 0.5), **values).sample(2.25)
    np.testing.assert_allclose(pose[:2], expected.pose[:2], atol=1e-12)
    assert wrap_angle(pose[2] - expected.pose[2]) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(twist, expected.twist, atol=1e-12)


def test_chase_reference_passes_the_target_on(ros_context, executor, topic_probe, spin_until):
    executor.add_node(ReferenceNode(context=ros_context, parameter_overrides=[
        Parameter('shape', value='chase'), Parameter('target_topic', value='/leader/odom')]))
    reference = topic_probe('reference', Odometry)
    target = publisher(topic_probe, Odometry, '/leader/odom')
    leader = make_odometry('odom', 'leader/base_link')
    spin_until(lambda: target.get_subscription_count() == 1, what='the reference on the target')
    target.publish(fill_odometry(leader, time_from_ns(7), (1.0, 2.0, 0.3), (1.0, 0.1, 0.1)))
    leader.pose.pose.orientation.w = 5.0  # not a unit quaternion: dropped
    target.publish(leader)
    target.publish(fill_odometry(leader, time_from_ns(8), (1.1, 2.0, 0.3), (1.0, 0.1, 0.1)))
    spin_until(lambda: len(reference) == 2, what='two references')
    assert [planar_from_odometry(m)[0] for m in reference.messages] == [7, 8]
    assert reference.messages[0].child_frame_id == 'reference'


def test_controller_saturates_its_command(ros_context, executor, topic_probe, spin_until):
    executor.add_node(ControllerNode(context=ros_context, parameter_overrides=[
        Parameter('max_torque', value=20.0)]))
    torques = topic_probe('wheel_torques', Float64MultiArray)
    odometry = publisher(topic_probe, Odometry, 'odom')
    reference = publisher(topic_probe, Odometry, 'reference')
    spin_until(lambda: odometry.get_subscription_count() == 1
               and reference.get_subscription_count() == 1, what='the controller subscribed')
    sample = Circle().sample(0.0)
    reference.publish(fill_odometry(make_odometry('odom', 'reference'), time_from_ns(0),
                                    sample.pose, sample.twist))
    odometry.publish(fill_odometry(make_odometry('odom', 'base_link'), time_from_ns(0),
                                   (0.1, 1.0, 0.0), (0.0, 0.0, 0.0)))
    spin_until(lambda: len(torques) == 1, what='a torque')
    # Unsaturated this is (512.5, -387.5) N m (see wheel_torques.png of the paper run).
    assert list(torques.messages[0].data) == [20.0, -20.0]


def test_plant_stops_as_diverged_beyond_the_error_bound(
        ros_context, executor, topic_probe, spin_until):
    plant = PlantNode(context=ros_context, parameter_overrides=[
        Parameter('max_position_error', value=0.5)])
    executor.add_node(plant)
    odom, _ = topic_probe('odom', Odometry), topic_probe('/clock', Clock)
    torques = publisher(topic_probe, Float64MultiArray, 'wheel_torques')
    reference = publisher(topic_probe, Odometry, 'reference')
    spin_until(lambda: len(odom) == 1 and torques.get_subscription_count() == 1,
               what='step 0')
    # The plant reads reference from its first torque on (see PlantNode._watch_reference).
    assert reference.get_subscription_count() == 0
    torques.publish(Float64MultiArray(data=[0.0, 0.0]))
    spin_until(lambda: len(odom) == 2 and reference.get_subscription_count() == 1,
               what='step 1 and the plant on reference')
    reference.publish(fill_odometry(make_odometry('odom', 'reference'), time_from_ns(0),
                                    (3.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    spin_until(lambda: plant._reference_position is not None, what='the reference taken')
    torques.publish(Float64MultiArray(data=[0.0, 0.0]))
    spin_until(plant.done.done, what='the plant stopped')
    assert plant.done.result() == 'diverged' and plant.exit_code == 3
    assert len(odom) == 2  # nothing published after the stop


def test_plant_limits_the_torque_it_applies(ros_context, executor, topic_probe, spin_until):
    executor.add_node(PlantNode(context=ros_context, parameter_overrides=[
        Parameter('max_torque', value=1.0), Parameter('linear_friction', value=10.0),
        Parameter('initial_velocity', value=[1.0, 0.0])]))
    odom, _ = topic_probe('odom', Odometry), topic_probe('/clock', Clock)
    torques = publisher(topic_probe, Float64MultiArray, 'wheel_torques')
    spin_until(lambda: len(odom) == 1 and torques.get_subscription_count() == 1,
               what='step 0')
    torques.publish(Float64MultiArray(data=[100.0, 100.0]))
    spin_until(lambda: len(odom) == 2, what='step 1')
    _, _, twist = planar_from_odometry(odom.messages[1])
    # m v_dot = 2 * 1 N m / rho - b_v v = 40 - 10 N at v = 1 m/s.
    assert twist[0] == pytest.approx(1.0 + 1e-3 * 30.0 / 10.0, rel=1e-3)


def test_lockstep_diagnostics_say_what_the_nodes_do(cart_loop, topic_probe, spin_until):
    """In lockstep, as in real time, /diagnostics says running and tracking, not 'starting'."""
    from diagnostic_msgs.msg import DiagnosticArray
    diagnostics = topic_probe('/diagnostics', DiagnosticArray)
    loop = cart_loop(duration=0.5)
    loop.run(0.5)
    assert loop.nodes['plant'].done.result() == 'finished'

    def said():
        return {(status.name, status.message)
                for message in diagnostics.messages for status in message.status}
    # What each says now (it says it again every second, for late listeners).
    spin_until(lambda: {('/plant', 'finished: ran 500 steps'), ('/controller', 'tracking'),
                        ('/reference', 'publishing')} <= said(),
               timeout=20.0, what='the three nodes saying what they do')


def test_a_stranger_subscribed_first_does_not_stall_the_lockstep_loop(
        ros_context, executor, peer, monkeypatch):
    """
    Send step 0 again to a reference and a controller that missed it.

    A subscriber of /clock and odom that is there before the loop's own nodes opens the
    plant's start gate alone: the reference and the controller come late and miss step 0,
    which the plant sends again once it has waited a while for its torque (here 0.1 s, not
    the second it waits outside tests).
    """
    monkeypatch.setattr(PlantNode, 'STALL_PERIOD', 0.1)
    duration = 0.2
    TopicProbe(peer.node, 'odom', Odometry)
    clock = TopicProbe(peer.node, '/clock', Clock)
    plant = PlantNode(context=ros_context, parameter_overrides=[
        Parameter('duration', value=duration)])
    executor.add_node(plant)
    peer.spin_until(lambda: len(clock) == 1, what="the stranger's step 0")
    executor.add_node(ReferenceNode(context=ros_context))
    executor.add_node(ControllerNode(context=ros_context))
    executor.spin_until_future_complete(plant.done, timeout_sec=30.0)
    assert plant.done.result() == 'finished'
    cart = CartParameters()
    expected = run_closed_loop(cart, PaperLaw(cart, 1000.0, 100.0, False), Circle(),
                               (0.1, 1.0, 0.0, 0.0, 0.0), 1e-3, duration + 1e-3)
    np.testing.assert_allclose(plant.state, expected.state[-1], rtol=1e-9, atol=1e-12)


def test_a_stranger_subscribed_is_not_taken_for_the_recorder(
        ros_context, second_context, executor, peer, tmp_path):
    """
    Start a controller with wait_for_recorder only once the recorder is there.

    The controller waits for the plant and a recorder on wheel_torques: a stranger subscribed
    there counts, but it is not a recorder.
    """
    from tiny_decoupling.tools.recorder import Recorder
    controller = ControllerNode(context=ros_context, parameter_overrides=[
        Parameter('wait_for_recorder', value=True)])
    executor.add_node(controller)
    TopicProbe(peer.node, 'wheel_torques', Float64MultiArray)  # the plant
    stranger = rclpy.create_node('stranger', context=second_context)
    TopicProbe(stranger, 'wheel_torques', Float64MultiArray)
    peer.executor.add_node(stranger)
    started = lambda: any(sub.topic_name == '/odom' for sub in controller.subscriptions)  # noqa
    recorder = None
    try:
        peer.spin_until(lambda: controller._publisher.get_subscription_count() == 2,
                        what='the plant and the stranger matched')
        # Matched twice, as the gate asks: ten more of its polls see no recorder yet.
        polls = controller._gate._waited + 10
        peer.spin_until(lambda: controller._gate._waited >= polls, what='ten more polls')
        assert not started()
        recorder = Recorder(tmp_path / 'bag', {'/wheel_torques': None}, context=second_context)
        peer.executor.add_node(recorder)
        peer.spin_until(started, what='the controller started')
    finally:
        for node in (stranger, recorder):
            if node is not None:
                node.destroy_node()


def test_a_best_effort_lockstep_fleet_runs_to_its_end_and_tracks(
        ros_context, executor, spin_until):
    """
    Run a fleet of two carts with ``qos_reliability: best_effort`` as a reliable one runs.

    /clock (to the reference and the follower) and the follower's odometry (to the clock
    owner) are subscribed with the configured profile too, which once they were not, and the
    run never started. The carts start on the circle, so that a short run shows tracking.
    """
    duration, start = 0.3, Circle().sample(0.0)
    classes = {'plant': PlantNode, 'reference': ReferenceNode, 'controller': ControllerNode}
    specs = run_nodes(2, duration, qos_reliability='best_effort', feedforward=True,
                      initial_pose=list(start.pose),
                      initial_velocity=[start.twist[0], start.twist[2]])
    nodes = [classes[spec.kind](
        context=ros_context, namespace=spec.namespace, cli_args=spec.node_arguments,
        parameter_overrides=[Parameter(name, value=value)
                             for name, value in spec.parameters.items()]) for spec in specs]
    plants = [node for node in nodes if isinstance(node, PlantNode)]
    for node in nodes:
        executor.add_node(node)
    spin_until(lambda: all(plant.done.done() for plant in plants), 60.0, 'both plants done')
    cart = CartParameters()
    expected = run_closed_loop(cart, PaperLaw(cart, 1000.0, 100.0, True), Circle(),
                               (*start.pose, start.twist[0], start.twist[2]), 1e-3,
                               duration + 1e-3)
    for plant in plants:
        assert plant.done.result() == 'finished' and plant.step_index == 300
        np.testing.assert_allclose(plant.state, expected.state[-1], rtol=1e-6, atol=1e-8)
        assert math.dist(plant.state[:2], Circle().sample(duration).pose[:2]) < 1e-3


@pytest.mark.parametrize('shape, name, value', [
    ('circle', 'linear_velocity', 5.0), ('circle', 'angular_velocity', -1.0),
    ('circle', 'initial_pose', [1e5, 0.0, 0.0]), ('circle', 'com_offset', 1000.0),
    ('line', 'linear_velocity', 2.0), ('figure_eight', 'size', 3.0),
    ('sinusoid', 'period', 2.0), ('sinusoid', 'amplitude', 2.0),
])
def test_a_motion_of_time_cannot_change_while_it_runs(ros_context, shape, name, value):
    """A circle of another speed is elsewhere at the same instant: the reference would jump."""
    node = ReferenceNode(context=ros_context, parameter_overrides=[
        Parameter('shape', value=shape)])
    try:
        trajectory, before = node.configuration.trajectory, node.parameter_value(name)
        result, = node.set_parameters([Parameter(name, value=value)])
        assert not result.successful
        assert result.reason == (f'{name} cannot change while shape {shape} runs: its motion '
                                 'would jump (set it at start)')
        assert node.parameter_value(name) == before
        # The same value again, and a limit, are taken; the motion stays the same.
        assert node.set_parameters([Parameter(name, value=before)])[0].successful
        assert node.set_parameters([Parameter('max_linear_velocity', value=2.0)])[0].successful
        assert node.configuration.trajectory.sample(1.0) == trajectory.sample(1.0)
    finally:
        node.destroy_node()
