"""
The lockstep loop across a network link.

Plant and reference run in one network namespace, the controller in another, joined by a
veth pair (scripts/netns_pair.sh). To DDS they are two hosts; every odometry, reference and
torque message of the run crosses the veth.
"""

import os
from pathlib import Path
import re
import shutil
import signal
import subprocess
import sys

from nav_msgs.msg import Odometry
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray
from tiny_decoupling import EXECUTABLES
from tiny_decoupling.core.closed_loop import run_closed_loop
from tiny_decoupling.core.control import LAWS
from tiny_decoupling.core.model import CartParameters
from tiny_decoupling.core.trajectory import make_reference
import yaml

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / 'scripts' / 'netns_pair.sh'
PARAMS = REPO / 'config' / 'paper.yaml'
ADDRESS_A, ADDRESS_B = '10.231.7.1', '10.231.7.2'  # what netns_pair.sh gives A and B
DURATION = 2.0
STEPS = 2000  # of config/paper.yaml's control_period, 1 ms
PLANT_TIMEOUT = 45.0  # s; the run itself takes about 2 s of wall time
STOP_TIMEOUT = 10.0
FINAL = re.compile(r'ran (\d+) steps in .*?, (\d+) us a step\); final state x=(\S+) y=(\S+) '
                   r'theta=(\S+) v=(\S+) w=(\S+)')
CART = ('mass', 'inertia', 'wheel_radius', 'half_track', 'com_offset')
# Anything in the caller's environment that would change discovery or transports.
CLEARED = ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS', 'ROS_LOCALHOST_ONLY',
           'ROS_DISCOVERY_SERVER', 'FASTDDS_DEFAULT_PROFILES_FILE',
           'FASTRTPS_DEFAULT_PROFILES_FILE', 'RMW_FASTRTPS_USE_QOS_FROM_XML')


pytestmark = [
    pytest.mark.skipif(os.geteuid() != 0,
                       reason='needs root: creates network namespaces and a veth pair'),
    pytest.mark.skipif(shutil.which('ip') is None, reason='needs the ip command (iproute2)'),
]


@pytest.fixture(scope='module')
def netns_usable():
    """Skip unless a network namespace can be made here (not in every container it can)."""
    probe = f'td-probe-{os.getpid()}'
    result = subprocess.run(['ip', 'netns', 'add', probe], capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f'ip netns is not usable here: {result.stderr.strip()}')
    subprocess.run(['ip', 'netns', 'delete', probe], capture_output=True)


@pytest.fixture
def namespaces(netns_usable, request):
    """Make a namespace pair of this test's own, (A, B, B's veth end); remove it afterwards."""
    name = f'td{os.getpid()}{request.node.callspec.id[:6]}'
    a, b = f'{name}a', f'{name}b'
    subprocess.run([str(SCRIPT), 'down', a, b], check=True, capture_output=True)
    result = subprocess.run([str(SCRIPT), 'up', a, b], capture_output=True, text=True)
    if result.returncode != 0:
        pytest.fail(f'netns_pair.sh up failed: {result.stderr.strip()}')
    try:
        veth_b = subprocess.run([str(SCRIPT), 'ifname', b], check=True, capture_output=True,
                                text=True).stdout.strip()
        yield a, b, veth_b
    finally:
        subprocess.run([str(SCRIPT), 'down', a, b], check=True, capture_output=True)


def link_bytes(namespace, interface):
    """Return the (rx, tx) byte counters of ``interface`` in ``namespace``."""
    def read(counter):
        return int(subprocess.run(
            ['ip', 'netns', 'exec', namespace, 'cat',
             f'/sys/class/net/{interface}/statistics/{counter}_bytes'],
            check=True, capture_output=True, text=True).stdout)
    return read('rx'), read('tx')


def math_core_final_state():
    """Return the final state of the same run computed without ROS: config/paper.yaml, 2 s."""
    config = yaml.safe_load(PARAMS.read_text())
    plant, reference, controller = (
        config[node]['ros__parameters'] for node in ('plant', 'reference', 'controller'))
    cart = CartParameters(**{name: float(plant[name]) for name in CART})
    model = CartParameters(**{name: float(controller[name]) for name in CART})
    law = LAWS[controller['law']](model, controller['k0'], controller['k1'],
                                  controller['feedforward'])
    trajectory = make_reference(reference['shape'], **dict(
        reference, initial_pose=tuple(reference['initial_pose'])))
    period = plant['control_period']
    # One period more: the last row is then the state after the plant's last step.
    result = run_closed_loop(cart, law, trajectory,
                             tuple(plant['initial_pose'] + plant['initial_velocity']),
                             period, DURATION + period, substeps=plant['substeps'])
    return result.state[-1]


def environment(discovery, peer, tmp_path):
    env = {name: value for name, value in os.environ.items() if name not in CLEARED}
    env.update({
        'ROS_DOMAIN_ID': str(30 + os.getpid() % 100),
        'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp',
        # /dev/shm is shared between the namespaces: with UDP only, the samples have no way
        # but the veth.
        'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4',
        'ROS_LOG_DIR': str(tmp_path / 'ros_log'),
    })
    if discovery == 'subnet':
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
    else:
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        env['ROS_STATIC_PEERS'] = peer
    return env


@pytest.mark.parametrize('discovery', ['subnet', 'static_peers'])
def test_plant_and_controller_in_two_namespaces_run_the_loop_of_the_math_core(
        namespaces, discovery, tmp_path):
    a, b, veth_b = namespaces
    env_a = environment(discovery, ADDRESS_B, tmp_path)
    env_b = environment(discovery, ADDRESS_A, tmp_path)
    params = ['--ros-args', '--params-file', str(PARAMS)]
    nodes = {
        'reference': (a, env_a, ['reference_node', *params]),
        'controller': (b, env_b, ['controller_node', *params]),
        'plant': (a, env_a, ['plant_node', *params, '-p', f'duration:={DURATION}']),
    }
    logs = {name: tmp_path / f'{name}.log' for name in nodes}

    def log_tails():
        return '\n'.join(f'--- {name}:\n' + '\n'.join(
            path.read_text(errors='replace').splitlines()[-8:])
            for name, path in logs.items() if path.exists())

    before = link_bytes(b, veth_b)
    processes = {}
    try:
        for name, (namespace, env, command) in nodes.items():
            with open(logs[name], 'w') as log:
                processes[name] = subprocess.Popen(
                    ['ip', 'netns', 'exec', namespace, sys.executable, '-m',
                     EXECUTABLES[command[0]], *command[1:]],
                    cwd=REPO, env=env, stdin=subprocess.DEVNULL, stdout=log,
                    stderr=subprocess.STDOUT)
        try:
            plant_code = processes['plant'].wait(timeout=PLANT_TIMEOUT)
        except subprocess.TimeoutExpired:
            pytest.fail(f'the plant did not finish within {PLANT_TIMEOUT} s\n{log_tails()}')
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        for process in processes.values():
            try:
                process.wait(timeout=STOP_TIMEOUT)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
    after = link_bytes(b, veth_b)

    assert plant_code == 0, log_tails()
    match = FINAL.search(logs['plant'].read_text())
    assert match, log_tails()
    assert int(match[1]) == STEPS
    final_state = [float(value) for value in match.groups()[2:]]
    # The log prints 4 decimals.
    np.testing.assert_allclose(final_state, math_core_final_state(), rtol=0, atol=1e-3)

    # Every step's odom and reference came into B over the veth and its torque went out:
    # at least their serialized payloads, without any RTPS, UDP or IP header.
    odometry = Odometry(child_frame_id='base_link')
    odometry.header.frame_id = 'odom'
    torque = Float64MultiArray(data=[0.0, 0.0])
    received, sent = after[0] - before[0], after[1] - before[1]
    assert received >= 2 * STEPS * len(serialize_message(odometry)), (received, sent)  # 2.9 MB
    assert sent >= STEPS * len(serialize_message(torque)), (received, sent)
