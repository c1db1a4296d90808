"""
One cart chases another through topics: two plants, two controllers, one reference.

The nodes get the ROS arguments of the command lines README gives (namespace, params file,
remap, parameters) and run composed on one executor with the recorder: rcl reads the
arguments alike and the lockstep run is the same, without five processes to start.
"""

import math
from pathlib import Path

from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message
from tiny_decoupling.bags.reader import read_messages
from tiny_decoupling.nodes.controller import ControllerNode
from tiny_decoupling.nodes.messages import planar_from_odometry
from tiny_decoupling.nodes.plant import PlantNode
from tiny_decoupling.nodes.reference import ReferenceNode
from tiny_decoupling.tools.recorder import Recorder

REPO = Path(__file__).resolve().parents[1]
PARAMS = str(REPO / 'config' / 'chase.yaml')
# The chaser is within 1 cm from 1.1 s on (2.5 mm, the paper law's lag): its last second.
DURATION = 3.0
STEPS = 3000
TOPICS = {
    '/clock': 'rosgraph_msgs/msg/Clock',
    '/cart1/odom': 'nav_msgs/msg/Odometry',
    '/cart2/odom': 'nav_msgs/msg/Odometry',
    '/cart1/joint_states': 'sensor_msgs/msg/JointState',
    '/cart2/joint_states': 'sensor_msgs/msg/JointState',
    '/cart1/wheel_torques': 'std_msgs/msg/Float64MultiArray',
    '/cart2/wheel_torques': 'std_msgs/msg/Float64MultiArray',
    '/cart2/reference': 'nav_msgs/msg/Odometry',
}
NODES = [
    (ReferenceNode, '/cart2', []),
    (ControllerNode, '/cart2', []),
    (ControllerNode, '/cart1', ['-r', 'reference:=/cart2/odom']),
    (PlantNode, '/cart1', ['-p', f'duration:={DURATION}']),
    (PlantNode, '/cart2', ['-p', f'duration:={DURATION}']),
]


def test_second_cart_on_the_circle_is_chased_by_the_first(
        ros_context, executor, spin_until, tmp_path):
    recorder = Recorder(tmp_path / 'bag', dict(TOPICS), context=ros_context)
    executor.add_node(recorder)
    nodes = [node_class(context=ros_context, cli_args=[
        '--ros-args', '-r', f'__ns:={namespace}', '--params-file', PARAMS, '-p',
        'wait_for_recorder:=true', *extra]) for node_class, namespace, extra in NODES]
    plants = nodes[3:]
    for node in nodes:
        executor.add_node(node)
    try:
        spin_until(lambda: all(plant.done.done() for plant in plants)
                   and recorder.message_counts['/cart1/wheel_torques'] >= STEPS, timeout=120,
                   what='both plants finishing and the recorder holding every torque')
        assert [plant.done.result() for plant in plants] == ['finished'] * 2
        assert [plant.exit_code for plant in plants] == [0, 0]
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        recorder.close()
    counts = recorder.message_counts
    # The reference runs a step ahead: it has also sent the step after the last.
    assert counts == {**{topic: STEPS for topic in TOPICS}, '/cart2/reference': STEPS + 1}
    poses = {'/cart1/odom': {}, '/cart2/odom': {}}
    for topic, _, _, data in read_messages(tmp_path / 'bag', topics=list(poses)):
        stamp, pose, _ = planar_from_odometry(deserialize_message(data, Odometry))
        poses[topic][stamp] = pose
    errors = {stamp: math.dist(pose[:2], poses['/cart2/odom'][stamp][:2])
              for stamp, pose in poses['/cart1/odom'].items()}
    assert errors[0] > 1.0  # the chaser starts elsewhere
    assert max(error for stamp, error in errors.items() if stamp >= 2_000_000_000) <= 0.01
