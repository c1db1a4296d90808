"""`sim` end to end: the three nodes in lockstep, recorded, summarised and plotted."""

import json
from pathlib import Path
import subprocess
import sys

from mcap.reader import make_reader
import pytest
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from sim_runs import sim_main, sim_summary
from std_msgs.msg import Float64MultiArray
from tiny_decoupling.bags.reader import read_messages
import yaml

REPO = Path(__file__).resolve().parents[1]
STEP_TOPICS = {
    '/clock': 'rosgraph_msgs/msg/Clock',
    '/odom': 'nav_msgs/msg/Odometry',
    '/joint_states': 'sensor_msgs/msg/JointState',
    '/reference': 'nav_msgs/msg/Odometry',
    '/wheel_torques': 'std_msgs/msg/Float64MultiArray',
}


def run_sim(out, *arguments, duration='1.5'):
    return subprocess.run(
        [sys.executable, '-m', 'tiny_decoupling.tools.sim', '--params-file',
         str(REPO / 'config' / 'paper.yaml'), '--duration', duration, '--out', str(out),
         *arguments], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope='module')
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp('paper')
    result = run_sim(out)
    assert result.returncode == 0, result.stderr
    return out


def test_bag_holds_every_step_of_every_topic(paper_run):
    bag = paper_run / 'bag'
    assert (bag / 'metadata.yaml').is_file()
    counts, stamps, schemas = {}, {}, {}
    with open(bag / 'bag_0.mcap', 'rb') as stream:
        reader = make_reader(stream)
        assert reader.get_header().profile == 'ros2'
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = (schema.name, schema.encoding)
            assert channel.message_encoding == 'cdr'
            stamps.setdefault(channel.topic, []).append(message.log_time)
    for topic, type_name in STEP_TOPICS.items():
        # The reference runs a step ahead: it has also sent the step after the last.
        assert counts[topic] == 1500 + (topic == '/reference'), topic
        assert schemas[topic] == (type_name, 'ros2msg')
    assert counts['/reference_path'] == 1


def test_summary_reports_tracking_and_timing(paper_run):
    summary = json.loads((paper_run / 'summary.json').read_text())
    assert summary['steps'] == 1500 and not summary['diverged']
    assert summary['time_to_1cm_s'] < 2.0 * 0.75  # after 1.5 s the error is below 1 cm
    assert summary['final_position_error_m'] < 0.01
    assert summary['real_time_factor'] > 0 and summary['wall_time_s'] > 0
    for key in ('rms_position_error_m', 'max_abs_torque_nm'):
        assert summary[key] > 0


def test_figures_are_written(paper_run):
    for name in ('fig3_reference_path', 'fig4_tracking_path', 'fig5_velocity',
                 'position_error', 'wheel_torques'):
        path = paper_run / f'{name}.png'
        assert path.is_file() and path.stat().st_size > 10_000, name


def test_plot_remakes_the_figures_from_the_bag(paper_run, tmp_path):
    result = subprocess.run([sys.executable, '-m', 'tiny_decoupling.tools.plot',
                             str(paper_run / 'bag'), '--out', str(tmp_path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert len(list(tmp_path.glob('*.png'))) == 5


def payloads(bag_dir):
    by_topic = {}
    for topic, _, _, data in read_messages(bag_dir):
        by_topic.setdefault(topic, []).append(bytes(data))
    return by_topic


@pytest.mark.parametrize('composition', [[], ['--in-process']], ids=['processes', 'composed'])
def test_the_same_configuration_records_the_same_payloads(paper_run, tmp_path, composition):
    """Lockstep is deterministic: again, and with the nodes composed in one process."""
    sim_summary(REPO / 'config' / 'paper.yaml', '1.5', tmp_path, *composition)
    first, second = payloads(paper_run / 'bag'), payloads(tmp_path / 'bag')
    assert sorted(first) == sorted(second)
    for topic in first:
        assert first[topic] == second[topic], topic


@pytest.mark.parametrize('composition,failure', [
    ([], 'plant exited with code 2'), (['--in-process'], 'plant: ')],
    ids=['processes', 'composed'])
def test_a_node_that_cannot_start_fails_the_run_with_a_reason(tmp_path, capfd, composition,
                                                              failure):
    params = tmp_path / 'bad.yaml'
    params.write_text((REPO / 'config' / 'paper.yaml').read_text().replace(
        'inertia: 5.0', 'inertia: 10.0', 1))  # the plant's: singular
    assert sim_main(params, 1, tmp_path / 'out', *composition) == 1
    last = capfd.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f'sim: run failed: {failure}') and 'singular' in last


def test_physical_cart_with_model_mismatch_friction_and_torque_limits(tmp_path):
    """io_linearization on a real-looking cart: 10 % model error, friction, 100 N m limits."""
    params = yaml.safe_load((REPO / 'config' / 'physical.yaml').read_text())
    params['plant']['ros__parameters'].update(
        linear_friction=2.0, angular_friction=1.0, max_torque=100.0)
    params['controller']['ros__parameters'].update(mass=11.0, inertia=13.5, max_torque=100.0)
    path = tmp_path / 'mismatch.yaml'
    path.write_text(yaml.safe_dump(params))
    summary = sim_summary(path, 4, tmp_path / 'out', '--in-process')
    assert not summary['diverged']
    assert summary['final_position_error_m'] < 1e-3
    torques = [deserialize_message(data, Float64MultiArray).data
               for _, _, _, data in read_messages(tmp_path / 'out' / 'bag', ['/wheel_torques'])]
    efforts = [deserialize_message(data, JointState).effort
               for _, _, _, data in read_messages(tmp_path / 'out' / 'bag', ['/joint_states'])]
    assert len(torques) == len(efforts) == 4000
    assert max(abs(value) for sample in torques + efforts for value in sample) <= 100.0
    assert max(abs(value) for sample in torques for value in sample) == 100.0  # it bit
