"""Tests of the rosbag2-compatible MCAP bag writer and reader (no ROS nodes)."""

import re
import shutil

from builtin_interfaces.msg import Time
from mcap.reader import make_reader
from nav_msgs.msg import Odometry
import numpy
import pytest
from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy)
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import get_types_from_msg, get_typestore, Stores
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from tiny_decoupling.bags.consistency import checked_metadata
from tiny_decoupling.bags.definitions import canonical_type_name, message_definition, type_hash
from tiny_decoupling.bags.qos import qos_profile_to_dict, serialize_qos_profiles
from tiny_decoupling.bags.reader import read_messages, read_metadata
from tiny_decoupling.bags.reindex import reindex
from tiny_decoupling.bags.writer import BagWriter
import yaml

ODOMETRY = 'nav_msgs/msg/Odometry'
TORQUES = 'std_msgs/msg/Float64MultiArray'
CLOCK = 'rosgraph_msgs/msg/Clock'
JOINTS = 'sensor_msgs/msg/JointState'
TOPICS = {'/odom': ODOMETRY, '/wheel_torques': TORQUES, '/clock': CLOCK, '/joint_states': JOINTS}
INFINITE = {'sec': 9223372036, 'nsec': 854775807}
START_NS = 1_700_000_000_000_000_000
STEP_NS = 1_000_000


def make_message(topic, index):
    """Build message number ``index`` of a topic, with contents that identify it."""
    stamp = Time(sec=1000 + index // 1000, nanosec=(index % 1000) * 1_000_000)
    if topic == '/odom':
        message = Odometry()
        message.header.stamp = stamp
        message.header.frame_id = 'odom'
        message.child_frame_id = 'base_link'
        message.pose.pose.position.x = 0.5 * index
        message.twist.twist.angular.z = -0.25 * index
        return message
    if topic == '/wheel_torques':
        return Float64MultiArray(data=[float(index), -float(index)])
    if topic == '/clock':
        return Clock(clock=stamp)
    return JointState(
        name=['right_wheel_joint', 'left_wheel_joint'],
        position=[0.1 * index, -0.1 * index], velocity=[1.0, 2.0], effort=[3.0, float(index)])


def write_bag(directory, count=50, **writer_options):
    """
    Write ``count`` messages on each of the four topics, interleaved, and return them.

    Returns a list of (topic, type_name, log_time_ns, data) in write (= log-time) order.
    """
    written = []
    with BagWriter(directory, **writer_options) as writer:
        for topic, type_name in TOPICS.items():
            writer.add_topic(topic, type_name, [QoSProfile(depth=10)])
        for index in range(count):
            for offset, topic in enumerate(TOPICS):
                log_time = START_NS + index * STEP_NS + offset
                data = serialize_message(make_message(topic, index))
                writer.write(topic, data, log_time)
                written.append((topic, TOPICS[topic], log_time, data))
    return written


@pytest.fixture
def written(tmp_path):
    """Write a closed bag of 50 messages on each topic."""
    directory = tmp_path / 'run'
    return directory, write_bag(directory)


def test_definition_has_every_nested_type_once():
    text = message_definition(ODOMETRY)
    assert text.startswith('# This represents an estimate of a position and velocity')
    headers = [line for line in text.splitlines() if line.startswith('MSG: ')]
    assert sorted(headers) == sorted(set(headers))
    assert set(headers) == {
        'MSG: std_msgs/Header', 'MSG: builtin_interfaces/Time',
        'MSG: geometry_msgs/PoseWithCovariance', 'MSG: geometry_msgs/Pose',
        'MSG: geometry_msgs/Point', 'MSG: geometry_msgs/Quaternion',
        'MSG: geometry_msgs/TwistWithCovariance', 'MSG: geometry_msgs/Twist',
        'MSG: geometry_msgs/Vector3'}
    # Each section: a blank line, 80 '=' and the MSG line, as rosbag2 writes it.
    assert text.count('\n\n' + '=' * 80 + '\nMSG: ') == len(headers)
    # Depth first in sorted order: Pose's dependencies right after Pose.
    assert headers[:4] == [
        'MSG: geometry_msgs/PoseWithCovariance', 'MSG: geometry_msgs/Pose',
        'MSG: geometry_msgs/Point', 'MSG: geometry_msgs/Quaternion']


@pytest.mark.parametrize('type_name, nested', [
    (TORQUES, {'std_msgs/MultiArrayLayout', 'std_msgs/MultiArrayDimension'}),
    (CLOCK, {'builtin_interfaces/Time'}),
    (JOINTS, {'std_msgs/Header', 'builtin_interfaces/Time'}),
])
def test_definition_of_other_types(type_name, nested):
    headers = {
        line[len('MSG: '):] for line in message_definition(type_name).splitlines()
        if line.startswith('MSG: ')}
    assert headers == nested


def test_unknown_type_is_refused():
    with pytest.raises(LookupError):
        message_definition('nonexistent_msgs/msg/Nothing')
    with pytest.raises(LookupError):
        type_hash('nonexistent_msgs/msg/Nothing')
    with pytest.raises(ValueError):
        message_definition('not a type')


def test_type_hash_comes_from_the_installed_description():
    value = type_hash(ODOMETRY)
    assert value.startswith('RIHS01_')
    assert len(value) == len('RIHS01_') + 64
    assert value != type_hash(TORQUES)


def test_qos_profiles_serialise_like_rosbag2_version_9():
    profile = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=7, reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL, liveliness=LivelinessPolicy.AUTOMATIC,
        deadline=Duration(nanoseconds=2**63 - 1), lifespan=Duration(seconds=1.5))
    assert qos_profile_to_dict(profile) == {
        'history': 'keep_last', 'depth': 7, 'reliability': 'best_effort',
        'durability': 'transient_local', 'deadline': INFINITE,
        'lifespan': {'sec': 1, 'nsec': 500_000_000}, 'liveliness': 'automatic',
        'liveliness_lease_duration': {'sec': 0, 'nsec': 0},
        'avoid_ros_namespace_conventions': False}
    plain = {'history': 3, 'depth': 0, 'reliability': 'RELIABLE', 'deadline': INFINITE}
    converted = qos_profile_to_dict(plain)
    assert converted['history'] == 'unknown'
    assert converted['reliability'] == 'reliable'
    assert converted['durability'] == 'volatile'
    assert converted['deadline'] == INFINITE
    text = serialize_qos_profiles([plain])
    assert text.startswith('- history: unknown\n  depth: 0\n  reliability: reliable\n')
    assert yaml.safe_load(text) == [converted]
    assert serialize_qos_profiles([]) == '[]'
    with pytest.raises(ValueError):
        qos_profile_to_dict({'reliability': 'sometimes'})


def test_mcap_library_reads_the_bag(written):
    directory, messages = written
    files = sorted(directory.iterdir())
    assert [f.name for f in files] == ['metadata.yaml', 'run_0.mcap']
    with open(directory / 'run_0.mcap', 'rb') as stream:
        reader = make_reader(stream)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == set(TOPICS.values())
        for name, schema in schemas.items():
            assert schema.encoding == 'ros2msg'
            assert schema.data.decode() == message_definition(name)
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == set(TOPICS)
        for topic, channel in channels.items():
            assert channel.message_encoding == 'cdr'
            assert summary.schemas[channel.schema_id].name == TOPICS[topic]
            assert channel.metadata['topic_type_hash'] == type_hash(TOPICS[topic])
            profiles = yaml.safe_load(channel.metadata['offered_qos_profiles'])
            assert profiles[0]['history'] == 'keep_last'
            assert profiles[0]['depth'] == 10
            assert profiles[0]['reliability'] == 'reliable'
            assert summary.statistics.channel_message_counts[channel.id] == 50
        assert summary.statistics.message_count == len(messages)
        read = [
            (channel.topic, schema.name, message.log_time, message.data)
            for schema, channel, message in reader.iter_messages(log_time_order=True)]
        assert read == messages
        records = [m for m in reader.iter_metadata() if m.name == 'rosbag2']
        assert len(records) == 2
        final = yaml.safe_load(records[-1].metadata['serialized_metadata'])
        assert final['version'] == 9
        assert final['message_count'] == len(messages)


def test_metadata_yaml_has_the_jazzy_layout(written):
    directory, messages = written
    document = yaml.safe_load((directory / 'metadata.yaml').read_text())
    info = document['rosbag2_bagfile_information']
    assert list(info) == [
        'version', 'storage_identifier', 'duration', 'starting_time', 'message_count',
        'topics_with_message_count', 'compression_format', 'compression_mode',
        'relative_file_paths', 'files', 'custom_data', 'ros_distro']
    assert info['version'] == 9
    assert info['storage_identifier'] == 'mcap'
    assert info['message_count'] == len(messages)
    assert info['starting_time']['nanoseconds_since_epoch'] == messages[0][2]
    assert info['duration']['nanoseconds'] == messages[-1][2] - messages[0][2]
    assert info['relative_file_paths'] == ['run_0.mcap']
    assert info['files'][0]['path'] == 'run_0.mcap'
    assert info['files'][0]['message_count'] == len(messages)
    assert info['compression_format'] == info['compression_mode'] == ''
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert set(topics) == set(TOPICS)
    for name, entry in topics.items():
        assert entry['message_count'] == 50
        metadata = entry['topic_metadata']
        assert metadata['type'] == TOPICS[name]
        assert metadata['serialization_format'] == 'cdr'
        assert metadata['type_description_hash'] == type_hash(TOPICS[name])
        assert metadata['offered_qos_profiles'][0]['durability'] == 'volatile'
    assert read_metadata(directory) == info


def test_rosbags_decodes_every_message_from_the_bags_own_schemas(written):
    directory, messages = written
    typestore = get_typestore(Stores.EMPTY)
    with Reader(directory) as reader:
        assert reader.message_count == len(messages)
        for connection in reader.connections:
            assert connection.msgdef.format.name == 'MSG'
            typestore.register(get_types_from_msg(connection.msgdef.data, connection.msgtype))
        decoded = [
            (connection.topic, log_time, typestore.deserialize_cdr(data, connection.msgtype))
            for connection, log_time, data in reader.messages()]
    assert [(topic, log_time) for topic, log_time, _ in decoded] == [
        (topic, log_time) for topic, _, log_time, _ in messages]
    for topic, log_time, message in decoded:
        index = (log_time - START_NS) // STEP_NS
        if topic == '/odom':
            assert message.child_frame_id == 'base_link'
            assert message.pose.pose.position.x == 0.5 * index
        elif topic == '/wheel_torques':
            assert list(message.data) == [float(index), -float(index)]
        elif topic == '/clock':
            assert message.clock.sec == 1000 + index // 1000
        else:
            assert list(message.name) == ['right_wheel_joint', 'left_wheel_joint']
            assert message.effort[1] == float(index)


def test_read_messages_filters_topics_and_reads_bare_files(written):
    directory, messages = written
    assert list(read_messages(directory)) == messages
    odometry = [m for m in messages if m[0] == '/odom']
    assert list(read_messages(directory / 'run_0.mcap', topics=['/odom'])) == odometry


def chunk_ends(path):
    """Return (end offset, message_end_time) of every chunk of a complete file."""
    with open(path, 'rb') as stream:
        summary = make_reader(stream).get_summary()
    return sorted(
        (index.chunk_start_offset + index.chunk_length, index.message_end_time)
        for index in summary.chunk_indexes)


@pytest.mark.parametrize('compression', [None, 'zstd'])
def test_truncated_file_yields_its_complete_chunks(tmp_path, compression):
    directory = tmp_path / 'killed'
    messages = write_bag(directory, count=400, chunk_size=8 * 1024, compression=compression)
    source = directory / 'killed_0.mcap'
    ends = chunk_ends(source)
    assert len(ends) > 5
    data = source.read_bytes()
    # Cut in the middle of the fourth chunk, as a writer killed there would leave the file.
    cut = (ends[2][0] + ends[3][0]) // 2
    copy = tmp_path / 'copy'
    copy.mkdir()
    (copy / 'copy_0.mcap').write_bytes(data[:cut])
    complete = [m for m in messages if m[2] <= ends[2][1]]
    assert 0 < len(complete) < len(messages)
    assert list(read_messages(copy)) == complete
    assert list(read_messages(copy, topics=['/clock'])) == [
        m for m in complete if m[0] == '/clock']
    # Without metadata.yaml the metadata is rebuilt from what the file holds.
    info = read_metadata(copy)
    assert info['message_count'] == len(complete)
    assert {t['topic_metadata']['name']: t['message_count']
            for t in info['topics_with_message_count']} == {
        topic: sum(1 for m in complete if m[0] == topic) for topic in TOPICS}
    assert info['starting_time']['nanoseconds_since_epoch'] == complete[0][2]
    # A file cut inside its first chunk, or inside its header, holds no message.
    (copy / 'copy_0.mcap').write_bytes(data[:ends[0][0] - 10])
    assert list(read_messages(copy)) == []
    (copy / 'copy_0.mcap').write_bytes(data[:5])
    assert list(read_messages(copy)) == []


def test_messages_come_back_in_log_time_order(tmp_path):
    directory = tmp_path / 'shuffled'
    data = serialize_message(Float64MultiArray(data=[1.0]))
    # Log times go backwards within and across chunks.
    times = [START_NS + ((7 * i) % 200) * STEP_NS for i in range(200)]
    with BagWriter(directory, chunk_size=512) as writer:
        writer.add_topic('/wheel_torques', TORQUES)
        for log_time in times:
            writer.write('/wheel_torques', data, log_time)
    assert [m[2] for m in read_messages(directory)] == sorted(times)
    # The same without the summary: drop the footer as a killed writer would.
    source = directory / 'shuffled_0.mcap'
    copy = tmp_path / 'copy.mcap'
    copy.write_bytes(source.read_bytes()[:-40])
    read = [m[2] for m in read_messages(copy)]
    assert read == sorted(read)
    assert len(read) == len(times)


def test_unclosed_writer_leaves_flushed_chunks_readable(tmp_path):
    directory = tmp_path / 'open'
    writer = BagWriter(directory)
    writer.add_topic('/clock', CLOCK)
    data = serialize_message(Clock(clock=Time(sec=3)))
    for index in range(10):
        writer.write('/clock', data, START_NS + index)
    assert list(read_messages(directory)) == []
    writer.flush()
    assert len(list(read_messages(directory))) == 10
    writer.write('/clock', data, START_NS + 10)
    writer.close()
    writer.close()
    assert len(list(read_messages(directory))) == 11
    assert read_metadata(directory)['message_count'] == 11
    with pytest.raises(ValueError):
        writer.write('/clock', data, START_NS + 11)


def test_existing_bags_are_not_overwritten(written, tmp_path):
    directory, _ = written
    with pytest.raises(FileExistsError, match='not empty'):
        BagWriter(directory)
    empty = tmp_path / 'empty'
    empty.mkdir()
    with BagWriter(empty) as writer:
        writer.add_topic('/clock', CLOCK)
    info = read_metadata(empty)
    assert info['message_count'] == 0
    assert info['topics_with_message_count'][0]['message_count'] == 0
    assert list(read_messages(empty)) == []


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError):
        BagWriter(tmp_path / 'a', compression='lz4')
    with BagWriter(tmp_path / 'b') as writer:
        writer.add_topic('/clock', CLOCK)
        with pytest.raises(ValueError):
            writer.add_topic('/clock', CLOCK)
        with pytest.raises(KeyError):
            writer.write('/nowhere', b'', 0)


def test_zstd_chunks_are_compressed(tmp_path):
    messages = write_bag(tmp_path / 'small', count=200, compression='zstd')
    with open(tmp_path / 'small' / 'small_0.mcap', 'rb') as stream:
        summary = make_reader(stream).get_summary()
    assert {index.compression for index in summary.chunk_indexes} == {'zstd'}
    assert list(read_messages(tmp_path / 'small')) == messages
    info = read_metadata(tmp_path / 'small')
    assert info['compression_format'] == info['compression_mode'] == ''


def test_copy_of_a_bag_directory_is_still_a_bag(written, tmp_path):
    directory, messages = written
    # metadata.yaml names files relative to the bag, so a renamed copy still reads.
    moved = tmp_path / 'moved'
    shutil.copytree(directory, moved)
    assert list(read_messages(moved)) == messages


def test_reads_a_bag_written_by_another_rosbag2_writer(tmp_path):
    directory = tmp_path / 'rosbags'
    typestore = get_typestore(Stores.ROS2_JAZZY)
    written = []
    with Writer(directory, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection('/wheel_torques', TORQUES, typestore=typestore)
        for index in range(20):
            message = typestore.types[TORQUES](
                layout=typestore.types['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0),
                data=numpy.array([float(index), 1.0]))
            data = bytes(typestore.serialize_cdr(message, TORQUES))
            writer.write(connection, START_NS + index, data)
            written.append(('/wheel_torques', TORQUES, START_NS + index, data))
    assert list(read_messages(directory)) == written
    info = read_metadata(directory)
    assert info['message_count'] == 20
    assert info['topics_with_message_count'][0]['topic_metadata']['type'] == TORQUES


def decode_with_rosbags(directory):
    """Read a bag with the rosbags library, types from its own schemas: (topic, log time, msg)."""
    typestore = get_typestore(Stores.EMPTY)
    with Reader(directory) as reader:
        for connection in reader.connections:
            assert connection.msgdef.format.name == 'MSG'
            typestore.register(get_types_from_msg(connection.msgdef.data, connection.msgtype))
        return reader.message_count, [
            (connection.topic, log_time, typestore.deserialize_cdr(data, connection.msgtype))
            for connection, log_time, data in reader.messages()]


def file_summary(path):
    """Return (channel topics, chunk compressions, message log times) of a complete MCAP file."""
    with open(path, 'rb') as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        times = [message.log_time for _, _, message in reader.iter_messages()]
    return (
        {c.topic for c in summary.channels.values()},
        {index.compression for index in summary.chunk_indexes}, times)


# Split sizes that make a few files of the test bags (zstd shrinks the chunks about 4 times).
SPLIT_SIZES = {None: 32 * 1024, 'zstd': 12 * 1024}


@pytest.mark.parametrize('compression', [None, 'zstd'])
def test_split_by_size_like_rosbag2(tmp_path, compression):
    directory = tmp_path / 'sized'
    limit = SPLIT_SIZES[compression]
    messages = write_bag(
        directory, count=120, chunk_size=2048, compression=compression, max_bagfile_size=limit)
    info = yaml.safe_load((directory / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    names = info['relative_file_paths']
    assert len(names) >= 3
    assert names == [f'sized_{index}.mcap' for index in range(len(names))]
    assert sorted(p.name for p in directory.glob('*.mcap')) == sorted(names)
    sizes = [(directory / name).stat().st_size for name in names]
    # Each file but the last was closed once it held the limit (rosbag2: size >= max).
    assert all(size >= limit for size in sizes[:-1])
    first = 0
    for name, entry in zip(names, info['files']):
        topics, compressions, times = file_summary(directory / name)
        # Every file registers every topic, as rosbag2 re-creates them after a split.
        assert topics == set(TOPICS)
        assert compressions == {compression or ''}
        assert list(entry) == ['path', 'starting_time', 'duration', 'message_count']
        assert entry['path'] == name
        assert entry['message_count'] == len(times)
        assert entry['starting_time'] == {'nanoseconds_since_epoch': min(times)}
        assert entry['duration'] == {'nanoseconds': max(times) - min(times)}
        assert times == [m[2] for m in messages[first:first + len(times)]]
        first += len(times)
    assert first == info['message_count'] == len(messages)
    assert list(read_messages(directory)) == messages


def test_split_by_duration_like_rosbag2(tmp_path):
    directory = tmp_path / 'timed'
    limit = 0.0105  # s; messages 1 ms apart on each topic
    messages = write_bag(directory, count=50, max_bagfile_duration=limit)
    files = read_metadata(directory)['files']
    assert len(files) == 5
    starts = [f['starting_time']['nanoseconds_since_epoch'] for f in files]
    for index, entry in enumerate(files):
        assert entry['duration']['nanoseconds'] <= limit * 1e9
        if index + 1 < len(files):
            # The message that opened the next file came more than the limit after this start.
            assert starts[index + 1] - starts[index] > limit * 1e9
    assert sum(f['message_count'] for f in files) == len(messages)
    assert list(read_messages(directory)) == messages


@pytest.mark.parametrize('compression', [None, 'zstd'])
def test_rosbags_decodes_split_and_compressed_bags(tmp_path, compression):
    directory = tmp_path / 'split'
    messages = write_bag(
        directory, count=120, chunk_size=2048, compression=compression,
        max_bagfile_size=SPLIT_SIZES[compression])
    assert len(list(directory.glob('*.mcap'))) > 2
    count, decoded = decode_with_rosbags(directory)
    assert count == len(decoded) == len(messages)
    assert [(topic, log_time) for topic, log_time, _ in decoded] == [
        (topic, log_time) for topic, _, log_time, _ in messages]
    for topic, log_time, message in decoded:
        index = (log_time - START_NS) // STEP_NS
        if topic == '/odom':
            assert message.pose.pose.position.x == 0.5 * index
        elif topic == '/wheel_torques':
            assert list(message.data) == [float(index), -float(index)]


def test_split_sizes_are_refused_below_the_rosbag2_minimum(tmp_path):
    with pytest.raises(ValueError, match='1024'):
        BagWriter(tmp_path / 'a', max_bagfile_size=1000)
    with pytest.raises(ValueError):
        BagWriter(tmp_path / 'b', max_bagfile_duration=-1.0)
    with BagWriter(tmp_path / 'c', max_bagfile_size=1024) as writer:
        writer.add_topic('/clock', CLOCK)
        # A file is never split before it holds a message, however large its header is.
        writer.write('/clock', serialize_message(Clock()), START_NS)
    assert [p.name for p in writer.paths] == ['c_0.mcap']


def kill_copy(source, target):
    """
    Copy a bag being written as a SIGKILL would leave it.

    No metadata.yaml, and the last file cut in the middle of the chunk being written.
    """
    target.mkdir()
    paths = sorted(source.glob('*.mcap'))
    for path in paths[:-1]:
        shutil.copy(path, target / path.name.replace(source.name, target.name))
    data = paths[-1].read_bytes()
    last = target / paths[-1].name.replace(source.name, target.name)
    # A Chunk record (opcode 6) announcing 500 bytes, of which 100 made it to disk.
    last.write_bytes(data + b'\x06' + (500).to_bytes(8, 'little') + b'\x00' * 100)
    return last


@pytest.mark.parametrize('compression', [None, 'zstd'])
def test_reindex_repairs_a_killed_split_bag(tmp_path, compression):
    source = tmp_path / 'live'
    writer = BagWriter(
        source, chunk_size=2048, compression=compression,
        max_bagfile_size=SPLIT_SIZES[compression],
        custom_data={'run': 'kill test'})
    for topic, type_name in TOPICS.items():
        writer.add_topic(topic, type_name, [QoSProfile(depth=10)])
    written = []
    for index in range(100):
        for offset, topic in enumerate(TOPICS):
            log_time = START_NS + index * STEP_NS + offset
            data = serialize_message(make_message(topic, index))
            writer.write(topic, data, log_time, log_time - 7, sequence=index + 1)
            written.append((topic, TOPICS[topic], log_time, data))
    writer.flush()
    killed = tmp_path / 'killed'
    last = kill_copy(source, killed)
    assert not (killed / 'metadata.yaml').exists()
    with pytest.raises(Exception):
        Reader(killed).open()
    before = read_metadata(killed)
    assert list(read_messages(killed)) == written
    assert before['message_count'] == len(written)

    info = reindex(killed)
    assert info == before
    assert read_metadata(killed) == info
    # What only the bag's own record held survives (rosbag2#1699).
    assert info['custom_data'] == {'run': 'kill test'}
    assert info['ros_distro'] == writer.ros_distro
    assert not list(killed.glob('*.partial'))
    with open(last, 'rb') as stream:
        reader = make_reader(stream)
        assert {i.compression for i in reader.get_summary().chunk_indexes} == {
            compression or ''}
        recovered = list(reader.iter_messages())
    assert all(m.publish_time == m.log_time - 7 for _, _, m in recovered)
    assert [m.sequence for _, _, m in recovered] == sorted(m.sequence for _, _, m in recovered)
    count, decoded = decode_with_rosbags(killed)
    assert count == len(decoded) == len(written)
    writer.close()


def test_reindex_leaves_a_closed_bag_as_it_was(written):
    directory, messages = written
    original = (directory / 'run_0.mcap').read_bytes()
    expected = read_metadata(directory)
    assert reindex(directory) == expected
    assert (directory / 'run_0.mcap').read_bytes() == original
    assert read_metadata(directory) == expected
    with pytest.raises(FileNotFoundError):
        reindex(directory / 'missing')


@pytest.mark.parametrize('damage', ['magic overwritten', 'short', 'another format'])
def test_reindex_refuses_a_file_that_is_no_mcap_and_leaves_the_bag_as_it_was(
        written, damage, capsys):
    """A file whose start is overwritten used to be replaced by an empty MCAP file."""
    directory, _ = written
    path = directory / 'run_0.mcap'
    data = path.read_bytes()
    path.write_bytes({'magic overwritten': b'XXXXXXXX' + data[8:], 'short': b'\x00\x01',
                      'another format': b'\x89PNG\r\n\x1a\n' + bytes(100)}[damage])
    (directory / 'metadata.yaml').unlink()
    damaged = path.read_bytes()
    with pytest.raises(ValueError, match='run_0.mcap is not an MCAP file'):
        reindex(directory)
    assert path.read_bytes() == damaged and sorted(p.name for p in directory.iterdir()) == [
        'run_0.mcap']
    from tiny_decoupling.tools.recorder import reindex_main
    assert reindex_main(directory) == 2
    assert capsys.readouterr().err == (
        f'error: {path} is not an MCAP file (it does not start with the MCAP magic): the bag '
        'is left as it is\n')


def test_reindex_completes_a_file_its_writer_was_killed_in_as_it_opened_it(written):
    """Cut within the magic, or empty: nothing in it to lose, so an empty file is written."""
    directory, messages = written
    for cut in (0, 3):
        path = directory / 'run_0.mcap'
        path.write_bytes(path.read_bytes()[:cut])
        assert reindex(directory)['message_count'] == 0
        assert list(read_messages(directory)) == []


# ----------------------------------------------------------------------------------------------
# The files, not metadata.yaml, say what a bag holds

def rewrite_metadata(directory, change):
    """Let ``change`` edit a bag's metadata.yaml (its rosbag2_bagfile_information) in place."""
    path = directory / 'metadata.yaml'
    document = yaml.safe_load(path.read_text())
    change(document['rosbag2_bagfile_information'])
    path.write_text(yaml.safe_dump(document, sort_keys=False))


def last_file_only(info):
    """Give the span and counts of the last file as the bag's, as a rosbag2 bag was seen to."""
    last = info['files'][-1]
    info['starting_time'] = dict(last['starting_time'])
    info['duration'] = dict(last['duration'])
    info['message_count'] = last['message_count']
    for entry in info['topics_with_message_count']:
        entry['message_count'] = last['message_count'] // len(TOPICS)


def over_stated(info):
    """Say the bag starts an hour earlier, twice as long, with ten times the messages."""
    info['starting_time']['nanoseconds_since_epoch'] -= 3600 * 10**9
    info['duration']['nanoseconds'] *= 2
    info['message_count'] *= 10
    for entry in info['topics_with_message_count']:
        entry['message_count'] *= 10


def files_reversed(info):
    info['relative_file_paths'].reverse()
    info['files'].reverse()


def first_file_unlisted(info):
    del info['relative_file_paths'][0]
    del info['files'][0]


def gone_file_listed(info):
    info['relative_file_paths'].append('split_9.mcap')


def topic_unlisted(info):
    del info['topics_with_message_count'][0]


@pytest.mark.parametrize('change, said', [
    (last_file_only, [
        r'metadata.yaml says 40 messages from 1700000000\.040000000 s to 1700000000\.049000003 s;'
        r' the files hold 200 messages from 1700000000\.000000000 s to 1700000000\.049000003 s',
        'metadata.yaml counts /odom 10, /wheel_torques 10, /clock 10, /joint_states 10; '
        'the files hold /odom 50, /wheel_torques 50, /clock 50, /joint_states 50']),
    (over_stated, [
        r'metadata.yaml says 2,000 messages from 1699996400\.000000000 s to '
        r'1699996400\.098000006 s; the files hold 200 messages from 1700000000\.000000000 s',
        'metadata.yaml counts /odom 500, ']),
    (files_reversed, []),
    (first_file_unlisted, ['holds split_0.mcap, which metadata.yaml does not list']),
    (gone_file_listed, ['metadata.yaml lists split_9.mcap, not in ']),
    (topic_unlisted, [
        r'metadata.yaml does not list /odom \(nav_msgs/msg/Odometry, 50 messages\), which the '
        'files hold']),
])
def test_every_message_of_the_files_is_read_whatever_metadata_yaml_says(tmp_path, change, said):
    """A five-file split bag read whole, in log-time order, its metadata.yaml rewritten to lie."""
    directory = tmp_path / 'split'
    # Ten steps (40 messages) in each file: the 11th step is more than 9.5 ms after a file's
    # first message.
    messages = write_bag(directory, count=50, max_bagfile_duration=0.0095)
    assert len(read_metadata(directory)['files']) == 5
    assert checked_metadata(directory)[1] == []
    rewrite_metadata(directory, change)
    assert list(read_messages(directory)) == messages
    metadata, disagreements = checked_metadata(directory)
    assert len(disagreements) == len(said)
    for sentence, pattern in zip(disagreements, said):
        assert re.search(pattern, sentence), sentence
    # What the files hold, whatever metadata.yaml said.
    assert metadata['message_count'] == len(messages)
    assert metadata['starting_time'] == {'nanoseconds_since_epoch': messages[0][2]}
    assert metadata['duration'] == {'nanoseconds': messages[-1][2] - messages[0][2]}
    assert metadata['relative_file_paths'] == [f'split_{index}.mcap' for index in range(5)]
    assert {entry['topic_metadata']['name']: entry['message_count']
            for entry in metadata['topics_with_message_count']} == dict.fromkeys(TOPICS, 50)
    # The rest stays metadata.yaml's.
    assert metadata['ros_distro'] == read_metadata(directory)['ros_distro']


def test_an_unreadable_metadata_yaml_leaves_the_files_readable(written):
    directory, messages = written
    (directory / 'metadata.yaml').write_text('rosbag2_bagfile_information: [unclosed\n')
    assert list(read_messages(directory)) == messages
    metadata, [disagreement] = checked_metadata(directory)
    assert 'metadata.yaml is not valid YAML' in disagreement
    assert metadata['message_count'] == len(messages)
    with pytest.raises(ValueError, match='not valid YAML'):
        read_metadata(directory)


def write_legacy_bag(directory, count=5):
    """
    Write std_msgs/String messages with the rosbags library, the type named 'std_msgs/String'.

    Returns the payloads written.
    """
    typestore = get_typestore(Stores.ROS2_JAZZY)
    definition, _ = typestore.generate_msgdef('std_msgs/msg/String', ros_version=2)
    payloads = []
    with Writer(directory, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(
            '/chatter', 'std_msgs/String', msgdef=definition,
            rihs01=typestore.hash_rihs01('std_msgs/msg/String'))
        for index in range(count):
            message = typestore.types['std_msgs/msg/String'](data=f'message {index}')
            payloads.append(bytes(typestore.serialize_cdr(message, 'std_msgs/msg/String')))
            writer.write(connection, START_NS + index * STEP_NS, payloads[-1])
    return payloads


def test_legacy_type_names_are_read_as_rosbag2_reads_them(tmp_path):
    """'pkg/Type' in metadata.yaml and in the MCAP schema is 'pkg/msg/Type'."""
    directory = tmp_path / 'legacy'
    payloads = write_legacy_bag(directory)
    assert 'type: std_msgs/String\n' in (directory / 'metadata.yaml').read_text()
    read = list(read_messages(directory))
    assert [(m[0], m[1], m[3]) for m in read] == [
        ('/chatter', 'std_msgs/msg/String', data) for data in payloads]
    [entry] = read_metadata(directory)['topics_with_message_count']
    assert entry['topic_metadata']['type'] == 'std_msgs/msg/String'
    metadata, disagreements = checked_metadata(directory)
    assert disagreements == []
    assert metadata['topics_with_message_count'][0]['topic_metadata']['type'] == (
        'std_msgs/msg/String')
    # Without metadata.yaml, from the schema alone; the new names are left as they are.
    (directory / 'metadata.yaml').unlink()
    [entry] = read_metadata(directory)['topics_with_message_count']
    assert entry['topic_metadata']['type'] == 'std_msgs/msg/String'
    assert canonical_type_name('std_msgs/msg/String') == 'std_msgs/msg/String'
    assert canonical_type_name('example_interfaces/srv/AddTwoInts_Request') == (
        'example_interfaces/srv/AddTwoInts_Request')
