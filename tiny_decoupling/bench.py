"""
Measure the lockstep loop against the middleware floor, in the same run on the same machine.

    bench [--steps 5000] [--repeat 3] [--out bench.json]

The floor is bare rclpy nodes of a lockstep step's shape (plant -> reference -> controller ->
plant over /clock, odom, reference and wheel_torques, plus joint_states), forwarding
messages of the same types and doing no math. Against it: the package's nodes in three
processes, the same three nodes in one process (one executor), and the math core alone (one
control period of plant integration and control law, no ROS). Medians of ``--repeat`` runs;
on a shared 2-core machine quote the ratios. Asserts nothing.
"""

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time

FLOOR_ROLES = ('reference', 'controller', 'plant')


def floor_node(role, steps):
    """One bare node of the floor loop; the plant prints its microseconds a step."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.task import Future
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from .node_runtime import make_executor

    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    rclpy.init()
    node = rclpy.create_node(f'floor_{role}')
    done = Future()
    if role == 'plant':
        clock_pub = node.create_publisher(Clock, '/clock', qos)
        odom_pub = node.create_publisher(Odometry, 'odom', qos)
        joint_pub = node.create_publisher(JointState, 'joint_states', qos)
        clock, odom = Clock(), Odometry()
        joint = JointState(name=['right', 'left'], position=[0.0] * 2, velocity=[0.0] * 2,
                           effort=[0.0] * 2)
        state = {'k': 0, 'start': 0.0}

        def publish_step():
            clock.clock.nanosec = odom.header.stamp.nanosec = state['k']
            clock_pub.publish(clock)
            odom_pub.publish(odom)
            joint_pub.publish(joint)

        def on_torque(msg):
            state['k'] += 1
            if state['k'] == steps:
                done.set_result(time.perf_counter() - state['start'])
            else:
                publish_step()

        node.create_subscription(Float64MultiArray, 'wheel_torques', on_torque, qos)

        def gate():
            if clock_pub.get_subscription_count() and odom_pub.get_subscription_count():
                timer.cancel()
                state['start'] = time.perf_counter()
                publish_step()
        timer = node.create_timer(0.01, gate)
    elif role == 'reference':
        reference_pub = node.create_publisher(Odometry, 'reference', qos)
        reference = Odometry()

        def on_clock(msg):
            reference.header.stamp = msg.clock
            reference_pub.publish(reference)
        node.create_subscription(Clock, '/clock', on_clock, qos)
    else:
        torque_pub = node.create_publisher(Float64MultiArray, 'wheel_torques', qos)
        command = Float64MultiArray(data=[0.0, 0.0])
        stamps = {}

        def answer(key, msg):
            stamps[key] = msg.header.stamp.nanosec
            if stamps.get('odom') is not None and stamps.get('odom') == stamps.get('reference'):
                stamps['odom'] = None
                torque_pub.publish(command)
        node.create_subscription(Odometry, 'odom', lambda msg: answer('odom', msg), qos)
        node.create_subscription(Odometry, 'reference', lambda msg: answer('reference', msg),
                                 qos)
    executor = make_executor()
    executor.add_node(node)
    deadline = time.monotonic() + 120.0
    while not done.done() and time.monotonic() < deadline:
        executor.spin_until_future_complete(done, timeout_sec=0.5)
    if role == 'plant' and done.done():
        print(f'{done.result() / steps * 1e6:.1f}')
    node.destroy_node()
    rclpy.try_shutdown()


def _spawn(module_args, environment):
    return subprocess.Popen([sys.executable, '-m', *module_args], env=environment,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def floor_three_processes(steps, environment):
    """Microseconds a step of the bare loop in three processes."""
    others = [_spawn(['tiny_decoupling.bench', '--floor-role', role, '--steps', str(steps)],
                     environment) for role in FLOOR_ROLES[:2]]
    plant = _spawn(['tiny_decoupling.bench', '--floor-role', 'plant', '--steps', str(steps)],
                   environment)
    output, _ = plant.communicate(timeout=300)
    for process in others:
        process.terminate()
        process.wait(timeout=20)
    return float(output.strip().splitlines()[-1])


def package_three_processes(steps, environment):
    """Microseconds a step of plant_node, reference_node and controller_node in lockstep."""
    config = os.path.join(os.path.dirname(__file__), '..', 'config', 'paper.yaml')
    if not os.path.isfile(config):
        from ament_index_python.packages import get_package_share_directory
        config = os.path.join(get_package_share_directory('tiny_decoupling'), 'config',
                              'paper.yaml')
    others = [_spawn([f'tiny_decoupling.{name}_node', '--ros-args', '--params-file', config,
                      '--log-level', 'warn'], environment) for name in ('reference', 'controller')]
    plant = subprocess.Popen(
        [sys.executable, '-m', 'tiny_decoupling.plant_node', '--ros-args', '--params-file',
         config, '-p', f'duration:={steps * 0.001!r}'], env=environment,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, log = plant.communicate(timeout=300)
    for process in others:
        process.send_signal(2)
        process.wait(timeout=20)
    # The plant logs 'ran N steps in T s wall time (...)': its own measure, from the first
    # step to the last, without the start-up.
    match = re.search(r'ran (\d+) steps in ([0-9.]+) s wall time', log)
    return float(match.group(2)) / int(match.group(1)) * 1e6


def package_one_process(steps):
    """Microseconds a step of the three nodes composed in one process, one executor."""
    import rclpy
    from rclpy.parameter import Parameter

    from .controller_node import ControllerNode
    from .node_runtime import make_executor
    from .plant_node import PlantNode
    from .reference_node import ReferenceNode

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        plant = PlantNode(context=context, parameter_overrides=[
            Parameter('duration', value=steps * 0.001)])
        nodes = [plant, ReferenceNode(context=context), ControllerNode(context=context)]
        executor = make_executor(context)
        for node in nodes:
            executor.add_node(node)
        while not plant.done.done():
            executor.spin_until_future_complete(plant.done, timeout_sec=1.0)
        elapsed = time.monotonic() - plant._started_at
        for node in nodes:
            node.destroy_node()
        executor.shutdown()
    finally:
        context.try_shutdown()
    return elapsed / steps * 1e6


def math_core(steps):
    """Microseconds of one control period of integration and law, no ROS."""
    from .closed_loop import run_closed_loop
    from .control import PaperLaw
    from .model import CartParameters
    from .trajectory import Circle
    cart = CartParameters()
    start = time.perf_counter()
    run_closed_loop(cart, PaperLaw(cart, 1000.0, 100.0), Circle(), (0.1, 1.0, 0.0, 0.0, 0.0),
                    1e-3, steps * 1e-3)
    return (time.perf_counter() - start) / steps * 1e6


def main(args=None):
    """Command line of ``bench``."""
    parser = argparse.ArgumentParser(prog='bench', description=__doc__.split('\n\n')[0])
    parser.add_argument('--steps', type=int, default=5000, help='lockstep steps a run')
    parser.add_argument('--repeat', type=int, default=3, help='runs of each measurement')
    parser.add_argument('--out', help='write the results as JSON here')
    parser.add_argument('--floor-role', choices=FLOOR_ROLES, help=argparse.SUPPRESS)
    options = parser.parse_args(args)
    if options.floor_role:
        floor_node(options.floor_role, options.steps)
        return 0
    environment = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                       ROS_DOMAIN_ID=str(220 + os.getpid() % 10))
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                      ROS_DOMAIN_ID=environment['ROS_DOMAIN_ID'])
    runs = {'floor, 3 processes': [], 'package, 3 processes': [],
            'package, 1 process': [], 'math core': []}
    for _ in range(options.repeat):
        # Interleaved, so that the machine's mood weighs on each alike.
        runs['floor, 3 processes'].append(floor_three_processes(options.steps, environment))
        runs['package, 3 processes'].append(package_three_processes(options.steps, environment))
        runs['package, 1 process'].append(package_one_process(options.steps))
        runs['math core'].append(math_core(options.steps))
    medians = {name: statistics.median(values) for name, values in runs.items()}
    floor = medians['floor, 3 processes']
    print(f'{"loop":24} {"us/step":>9} {"steps/s":>9} {"RTF @1kHz":>10} {"vs floor":>9}')
    for name, value in medians.items():
        print(f'{name:24} {value:9.1f} {1e6 / value:9.0f} {1000.0 / value:10.2f} '
              f'{value / floor:9.2f}')
    print(f'(medians of {options.repeat} runs of {options.steps} steps; the math core is '
          f'{medians["math core"] / medians["package, 3 processes"]:.1%} of a 3-process step)')
    if options.out:
        with open(options.out, 'w') as stream:
            json.dump({'steps': options.steps, 'runs': runs, 'medians': medians}, stream,
                      indent=2)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
