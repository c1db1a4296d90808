"""Tests of the recorder node, in process and as the command-line program."""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from geometry_msgs.msg import PoseStamped
from mcap.reader import make_reader
from nav_msgs.msg import Odometry, Path as PathMessage
import pytest
import rclpy
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy, QoSProfile, ReliabilityPolicy)
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray
from tiny_decoupling.bags.definitions import type_hash
from tiny_decoupling.bags.reader import read_messages, read_metadata
from tiny_decoupling.tools.drops import SequenceGaps
from tiny_decoupling.tools.recorder import main as recorder_main
from tiny_decoupling.tools.recorder import QUEUE_DEPTH, Recorder
import yaml

ODOMETRY = 'nav_msgs/msg/Odometry'
TORQUES = 'std_msgs/msg/Float64MultiArray'
TIMEOUT = 20.0
REPOSITORY = Path(__file__).resolve().parents[1]
EXECUTORS = {'events': EventsExecutor, 'single': SingleThreadedExecutor}


@pytest.fixture
def context(ros_context):
    """Return the test's rclpy context, from the package's pytest plugin."""
    return ros_context


def spin_until(executor, condition, timeout=TIMEOUT):
    """Spin until ``condition()`` holds; fail after ``timeout`` seconds of wall time."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, 'timed out waiting for a condition'
        executor.spin_once(timeout_sec=0.05)


def odometry(index):
    message = Odometry()
    message.header.frame_id = 'odom'
    message.child_frame_id = 'base_link'
    message.pose.pose.position.x = float(index)
    return message


def channel_metadata(directory):
    with open(next(Path(directory).glob('*.mcap')), 'rb') as stream:
        summary = make_reader(stream).get_summary()
    return {c.topic: c.metadata for c in summary.channels.values()}


@pytest.mark.parametrize('executor_name', sorted(EXECUTORS))
def test_records_two_types_byte_for_byte(context, tmp_path, executor_name):
    count = 300
    publisher_node = rclpy.create_node('publisher', context=context)
    reliable = QoSProfile(depth=count)
    publishers = {
        '/odom': publisher_node.create_publisher(Odometry, 'odom', reliable),
        '/wheel_torques': publisher_node.create_publisher(
            Float64MultiArray, 'wheel_torques', reliable),
    }
    # A raw subscription of the test's own sees the bytes as they arrive: CDR padding is not
    # zeroed, so bytes from serialize_message here may differ from those on the wire.
    arrived = {'/odom': [], '/wheel_torques': []}
    for topic, message_type in (('/odom', Odometry), ('/wheel_torques', Float64MultiArray)):
        publisher_node.create_subscription(
            message_type, topic, lambda data, topic=topic: arrived[topic].append(data),
            reliable, raw=True)
    recorder = Recorder(
        tmp_path / 'bag', {'odom': ODOMETRY, 'wheel_torques': TORQUES}, context=context)
    executor = EXECUTORS[executor_name](context=context)
    executor.add_node(publisher_node)
    executor.add_node(recorder)
    try:
        spin_until(executor, lambda: min(recorder.matched_publishers().values()) >= 1)
        spin_until(executor, lambda: all(p.get_subscription_count() == 2
                                         for p in publishers.values()))
        assert set(recorder.matched_publishers()) == set(publishers)
        sent = {'/odom': [], '/wheel_torques': []}
        for index in range(count):
            messages = {
                '/odom': odometry(index),
                '/wheel_torques': Float64MultiArray(data=[float(index), -float(index)]),
            }
            for topic, message in messages.items():
                publishers[topic].publish(message)
                sent[topic].append(message)
        spin_until(executor, lambda: min(recorder.message_counts.values()) >= count)
        spin_until(executor, lambda: min(len(a) for a in arrived.values()) >= count)
        assert recorder.message_counts == {'/odom': count, '/wheel_torques': count}
        assert recorder.drop_counts == {'/odom': 0, '/wheel_torques': 0}
        recorder.close()
        recorder.close()
    finally:
        executor.shutdown()
        recorder.destroy_node()
        publisher_node.destroy_node()
    read = list(read_messages(tmp_path / 'bag'))
    for topic, message_type in (('/odom', Odometry), ('/wheel_torques', Float64MultiArray)):
        recorded = [m[3] for m in read if m[0] == topic]
        assert recorded == arrived[topic]
        assert [deserialize_message(d, message_type) for d in recorded] == sent[topic]
    assert {m[1] for m in read} == {ODOMETRY, TORQUES}
    log_times = [m[2] for m in read]
    assert log_times == sorted(log_times)
    check_recorded_as_rosbag2(tmp_path / 'bag', count)


def check_recorded_as_rosbag2(directory, count):
    """Check the metadata of ``count`` messages on each topic of one reliable publisher."""
    assert read_metadata(directory)['message_count'] == 2 * count
    metadata = channel_metadata(directory)
    assert metadata['/odom']['topic_type_hash'] == type_hash(ODOMETRY)
    offered = yaml.safe_load(metadata['/odom']['offered_qos_profiles'])
    assert len(offered) == 1
    assert offered[0]['reliability'] == 'reliable'
    assert offered[0]['durability'] == 'volatile'
    # Each message keeps the publisher's numbering and its send time, as rosbag2 Jazzy keeps
    # send_timestamp as the MCAP publish time.
    for topic, sequences, times in mcap_sequences(directory):
        assert sequences == list(range(1, count + 1)), topic
        assert all(0 <= log - sent < 5_000_000_000 for sent, log in times), topic


def mcap_sequences(directory):
    """Yield (topic, MCAP sequence numbers, (publish, log) times) of each topic of a bag."""
    found = {}
    for path in sorted(Path(directory).glob('*.mcap')):
        with open(path, 'rb') as stream:
            for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
                entry = found.setdefault(channel.topic, ([], []))
                entry[0].append(message.sequence)
                entry[1].append((message.publish_time, message.log_time))
    for topic, (sequences, times) in found.items():
        yield topic, sequences, times


@pytest.mark.parametrize('sequences, missing, first', [
    ([1, 2, 3, 4], 0, 1),
    ([7, 8, 12, 13, 20], 3 + 6, 7),  # what came before 7 is not known to be lost
    ([5, 6, 1, 2, 4], 1, 5),  # a new publisher starts again from 1
    ([], 0, None),
])
def test_sequence_gaps_count_what_never_arrived(sequences, missing, first):
    gaps = SequenceGaps()
    for sequence in sequences:
        gaps.add(sequence)
    assert (gaps.missing, gaps.first, gaps.numbered) == (missing, first, True)
    gaps.add(None)
    assert not gaps.numbered


@pytest.mark.parametrize('executor_name', sorted(EXECUTORS))
def test_queue_overflow_is_counted_as_drops(context, second_context, tmp_path, executor_name):
    burst = 3 * QUEUE_DEPTH
    recorder = Recorder(tmp_path / 'overflow', {'/odom': ODOMETRY}, context=context)
    executor = EXECUTORS[executor_name](context=context)
    executor.add_node(recorder)
    node = rclpy.create_node('odometry_burst', context=second_context)
    # The writer keeps the whole burst: whatever is lost, the recorder's queue lost it.
    publisher = node.create_publisher(Odometry, '/odom', QoSProfile(depth=burst + 1))
    try:
        spin_until(executor, lambda: recorder.matched_publishers()['/odom'] >= 1
                   and publisher.get_subscription_count() >= 1)
        publisher.publish(odometry(0))
        spin_until(executor, lambda: recorder.message_counts['/odom'] == 1)
        # The recorder does not spin while the burst arrives: its queue keeps the last
        # QUEUE_DEPTH messages and silently drops the others.
        for index in range(1, burst + 1):
            publisher.publish(odometry(index))
        assert publisher.wait_for_all_acked(Duration(seconds=TIMEOUT))
        spin_until(executor, lambda: recorder.message_counts['/odom']
                   + (recorder.drop_counts['/odom'] or 0) == burst + 1)
        recorded = recorder.message_counts['/odom']
        dropped = recorder.drop_counts['/odom']
        assert 1 < recorded <= 1 + QUEUE_DEPTH
        assert dropped == burst + 1 - recorded
        assert recorder.first_sequence_numbers == {'/odom': 1}
        assert recorder.report() == [f'/odom: {recorded} recorded, {dropped} dropped']
        recorder.close()
    finally:
        executor.shutdown()
        recorder.destroy_node()
        node.destroy_node()
    positions = [deserialize_message(m[3], Odometry).pose.pose.position.x
                 for m in read_messages(tmp_path / 'overflow')]
    # The first message, then the newest ones: the gap is in the bag's sequence numbers too.
    assert positions == [0.0] + [float(i) for i in range(burst + 2 - recorded, burst + 1)]
    [(_, sequences, _)] = mcap_sequences(tmp_path / 'overflow')
    assert sequences == [1] + list(range(burst + 3 - recorded, burst + 2))


def test_topic_appearing_after_start_is_recorded(context, tmp_path):
    recorder = Recorder(tmp_path / 'late', context=context)
    executor = EventsExecutor(context=context)
    executor.add_node(recorder)
    node = rclpy.create_node('talker', context=context)
    executor.add_node(node)
    early = node.create_publisher(Odometry, '/early', QoSProfile(depth=10))
    try:
        spin_until(executor, lambda: recorder.matched_publishers().get('/early')
                   and early.get_subscription_count() >= 1)
        early.publish(odometry(0))
        spin_until(executor, lambda: recorder.message_counts.get('/early') == 1)
        # Only now, with the recording under way, does /late get a publisher.
        assert '/late' not in recorder.matched_publishers()
        late = node.create_publisher(
            Float64MultiArray, '/late',
            QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        spin_until(executor, lambda: recorder.matched_publishers().get('/late')
                   and late.get_subscription_count() >= 1)
        for index in range(20):
            late.publish(Float64MultiArray(data=[float(index)]))
        spin_until(executor, lambda: recorder.message_counts.get('/late') == 20)
        subscriptions = {s.topic_name: s for s in recorder.subscriptions}
        assert subscriptions['/late'].qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        recorder.close()
    finally:
        executor.shutdown()
        recorder.destroy_node()
        node.destroy_node()
    late = [deserialize_message(m[3], Float64MultiArray).data[0]
            for m in read_messages(tmp_path / 'late', topics=['/late'])]
    assert late == [float(index) for index in range(20)]
    topics = {t['topic_metadata']['name']: t for t in
              read_metadata(tmp_path / 'late')['topics_with_message_count']}
    assert topics['/late']['message_count'] == 20
    assert topics['/late']['topic_metadata']['offered_qos_profiles'][0]['reliability'] == (
        'best_effort')


def test_records_everything_with_qos_adapted_to_the_offers(context, tmp_path):
    node = rclpy.create_node('talker', namespace='cart1', context=context)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    path_publisher = node.create_publisher(PathMessage, 'reference_path', latched)
    node.create_publisher(
        Clock, '/clock', QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    path = PathMessage()
    path.header.frame_id = 'odom'
    path.poses = [PoseStamped() for _ in range(3)]
    # Published before the recorder exists: only a transient-local subscription gets it.
    path_publisher.publish(path)
    recorder = Recorder(tmp_path / 'all', context=context)
    executor = EventsExecutor(context=context)
    executor.add_node(node)
    executor.add_node(recorder)
    try:
        spin_until(executor, lambda: recorder.message_counts.get('/cart1/reference_path'))
        spin_until(executor, lambda: recorder.matched_publishers().get('/clock'))
        subscriptions = {s.topic_name: s for s in recorder.subscriptions}
        assert subscriptions['/cart1/reference_path'].qos_profile.durability == (
            DurabilityPolicy.TRANSIENT_LOCAL)
        assert subscriptions['/clock'].qos_profile.reliability == (
            ReliabilityPolicy.BEST_EFFORT)
        assert subscriptions['/clock'].qos_profile.depth >= 1000
        assert '/rosout' not in recorder.matched_publishers()
        assert '/parameter_events' not in recorder.matched_publishers()
        recorder.close()
    finally:
        executor.shutdown()
        recorder.destroy_node()
        node.destroy_node()
    read = list(read_messages(tmp_path / 'all', topics=['/cart1/reference_path']))
    assert [m[3] for m in read] == [serialize_message(path)]
    topics = {t['topic_metadata']['name']
              for t in read_metadata(tmp_path / 'all')['topics_with_message_count']}
    assert topics == {'/cart1/reference_path', '/clock'}


def test_names_resolve_against_the_namespace(context, tmp_path):
    recorder = Recorder(
        tmp_path / 'names', {'odom': ODOMETRY, '/clock': None}, namespace='/cart2',
        context=context)
    try:
        assert recorder.matched_publishers() == {'/cart2/odom': 0, '/clock': 0}
        assert recorder.message_counts == {'/cart2/odom': 0, '/clock': 0}
    finally:
        recorder.destroy_node()
    assert read_metadata(tmp_path / 'names')['message_count'] == 0


def test_existing_bag_is_refused(context, tmp_path):
    (tmp_path / 'full').mkdir()
    (tmp_path / 'full' / 'metadata.yaml').write_text('')
    with pytest.raises(FileExistsError):
        Recorder(tmp_path / 'full', {'odom': ODOMETRY}, context=context)


def recorded_count(directory):
    """Count the messages readable so far in a bag that may still be being written."""
    if not any(directory.glob('*.mcap')):
        return 0
    return sum(1 for _ in read_messages(directory))


def recorder_environment():
    environment = dict(os.environ)
    environment['PYTHONPATH'] = os.pathsep.join(
        [str(REPOSITORY)] + [p for p in environment.get('PYTHONPATH', '').split(os.pathsep) if p])
    return environment


@pytest.mark.parametrize('stop_signal, executor_name', [
    (signal.SIGINT, 'events'), (signal.SIGTERM, 'events'), (signal.SIGINT, 'single')])
def test_command_line_recorder_closes_the_bag_on_a_signal(
        context, tmp_path, stop_signal, executor_name):
    out = tmp_path / 'cli'
    environment = recorder_environment()
    environment['TINY_DECOUPLING_EXECUTOR'] = executor_name
    process = subprocess.Popen(
        [sys.executable, '-m', 'tiny_decoupling.tools.recorder', '--topics', '/odom', '--out',
         str(out), '--ros-args', '-p', 'flush_period:=0.1'],
        cwd=REPOSITORY, env=environment, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    node = rclpy.create_node('odometry_source', context=context)
    publisher = node.create_publisher(Odometry, '/odom', QoSProfile(depth=100))
    sent = []

    def publish():
        if publisher.get_subscription_count() > 0:
            message = odometry(len(sent))
            publisher.publish(message)
            sent.append(message)

    node.create_timer(0.01, publish)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        # The recorder hands its chunk to the OS every flush_period: read the open bag.
        spin_until(executor, lambda: recorded_count(out) >= 5)
        process.send_signal(stop_signal)
        output, _ = process.communicate(timeout=TIMEOUT)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        executor.shutdown()
        node.destroy_node()
    assert process.returncode == 0, output
    assert 'Traceback' not in output
    assert (out / 'metadata.yaml').is_file()
    info = read_metadata(out)
    recorded = [deserialize_message(m[3], Odometry) for m in read_messages(out)]
    assert info['message_count'] == len(recorded) >= 5
    assert info['topics_with_message_count'][0]['topic_metadata']['name'] == '/odom'
    assert recorded == sent[:len(recorded)]


def test_command_line_recorder_refuses_an_existing_bag(tmp_path):
    out = tmp_path / 'taken'
    out.mkdir()
    (out / 'metadata.yaml').write_text('')
    finished = subprocess.run(
        [sys.executable, '-m', 'tiny_decoupling.tools.recorder', '--all', '--out', str(out)],
        cwd=REPOSITORY, env=recorder_environment(), capture_output=True, text=True,
        timeout=TIMEOUT)
    assert finished.returncode == 2
    assert 'not empty' in finished.stderr
    assert 'Traceback' not in finished.stderr


@pytest.mark.parametrize('arguments', [
    ['--all'],  # no --out
    ['--all', '--out', 'x', '--compression', 'lz4'],
    ['--topics', '--out', 'x'],
    ['--all', '--reindex', 'x'],
])
def test_command_line_arguments_are_checked(arguments):
    with pytest.raises(SystemExit):
        recorder_main(arguments)


def test_command_line_recorder_refuses_a_split_size_rosbag2_refuses(tmp_path):
    finished = subprocess.run(
        [sys.executable, '-m', 'tiny_decoupling.tools.recorder', '--all', '--out',
         str(tmp_path / 'small'), '--max-size', '100'],
        cwd=REPOSITORY, env=recorder_environment(), capture_output=True, text=True,
        timeout=TIMEOUT)
    assert finished.returncode == 2
    assert 'at least 1024' in finished.stderr
    assert 'Traceback' not in finished.stderr


def test_killed_recorder_leaves_a_bag_readable_up_to_its_last_flush(context, tmp_path):
    out = tmp_path / 'killed'
    flush_period = 0.2  # s
    split_period = 1.0  # s: the recording is killed within its second file
    process = subprocess.Popen(
        [sys.executable, '-m', 'tiny_decoupling.tools.recorder', '--topics', '/odom', '--out',
         str(out), '--max-duration', str(split_period), '--compression', 'zstd',
         '--ros-args', '-p', f'flush_period:={flush_period}'],
        cwd=REPOSITORY, env=recorder_environment(), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    node = rclpy.create_node('odometry_source', context=context)
    publisher = node.create_publisher(Odometry, '/odom', QoSProfile(depth=100))
    sent = []
    sent_at = []

    def publish():
        if publisher.get_subscription_count() > 0:
            publisher.publish(odometry(len(sent)))
            sent.append(odometry(len(sent)))
            sent_at.append(time.monotonic())

    node.create_timer(0.01, publish)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)

    def in_second_file():
        second = out / 'killed_1.mcap'
        return second.is_file() and sum(1 for _ in read_messages(second)) >= 10

    try:
        # The second file's messages are readable only once a chunk of it was flushed by
        # time: at 100 messages/s it is far from full. Wait on what the file holds.
        spin_until(executor, in_second_file)
        # Kill three quarters of a flush period after a flush was seen, not right after it.
        target = len(sent) + 15
        spin_until(executor, lambda: len(sent) >= target)
        process.kill()
        killed_at = time.monotonic()
        process.communicate(timeout=TIMEOUT)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        executor.shutdown()
        node.destroy_node()
    assert not (out / 'metadata.yaml').exists()
    recorded = [deserialize_message(m[3], Odometry) for m in read_messages(out)]
    assert len(recorded) >= 100
    assert recorded == sent[:len(recorded)]
    # What is lost is at most what came in the last flush period (with 0.3 s for delivery
    # and scheduling on a loaded machine).
    assert killed_at - sent_at[len(recorded) - 1] < flush_period + 0.3
    info = read_metadata(out)
    assert info['message_count'] == len(recorded)
    assert info['relative_file_paths'][:2] == ['killed_0.mcap', 'killed_1.mcap']
    assert info['topics_with_message_count'][0]['topic_metadata']['name'] == '/odom'
    check_reindexed(out, info, recorded)


def check_reindexed(out, info, recorded):
    """Complete the cut-short file and write metadata.yaml: then any reader opens the bag."""
    assert recorder_main(['--reindex', str(out)]) == 0
    assert read_metadata(out) == info
    with Reader(out) as reader:
        assert reader.message_count == len(recorded)
        assert [deserialize_message(data, Odometry) for _, _, data in reader.messages()] == (
            recorded)


@pytest.mark.parametrize('sim_time', [False, True])
def test_log_time_is_the_node_clock_at_receipt(context, tmp_path, sim_time):
    """Wall time by default; with use_sim_time, the time /clock says (as --use-sim-time)."""
    publisher_node = rclpy.create_node('publisher', context=context)
    clock = publisher_node.create_publisher(Clock, '/clock', 10)
    odom = publisher_node.create_publisher(Odometry, 'odom', 10)
    recorder = Recorder(tmp_path / 'bag', {'odom': ODOMETRY}, context=context,
                        parameter_overrides=[Parameter('use_sim_time', value=sim_time)])
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(publisher_node)
    executor.add_node(recorder)
    sim_now = 42_000_000_000
    try:
        spin_until(executor, lambda: odom.get_subscription_count() == 1
                   and (not sim_time or clock.get_subscription_count() >= 1))
        if sim_time:
            clock.publish(Clock(clock=rclpy.time.Time(nanoseconds=sim_now).to_msg()))
            spin_until(executor, lambda: recorder.get_clock().now().nanoseconds == sim_now)
        before = time.time_ns()
        odom.publish(odometry(1))
        spin_until(executor, lambda: recorder.message_counts['/odom'] == 1)
        after = time.time_ns()
        recorder.close()
    finally:
        executor.shutdown()
        recorder.destroy_node()
        publisher_node.destroy_node()
    (_, _, log_time, _), = read_messages(tmp_path / 'bag')
    if sim_time:
        assert log_time == sim_now
    else:
        assert before <= log_time <= after
