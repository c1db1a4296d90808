"""
The recorder against what a stranger or the machine does to it.

Publishers of another type on a recorded topic, and a disk that fills up or cannot be written:
in process with a file that fails as a full disk does, and with the `recorder` and `sim`
executables on a real 3 MiB tmpfs.
"""

from argparse import ArgumentTypeError
import errno
import os
from pathlib import Path
import struct
import subprocess
import sys
import time
from types import SimpleNamespace

from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC
from nav_msgs.msg import Odometry
import pytest
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosbags.rosbag2 import Reader
from std_msgs.msg import String, UInt8MultiArray
from tiny_decoupling.bags import bag_file
from tiny_decoupling.bags.bag_file import BagWriteError
from tiny_decoupling.bags.definitions import type_hash
from tiny_decoupling.bags.layout import RESERVE_FILE
from tiny_decoupling.bags.reader import read_messages, read_metadata
from tiny_decoupling.bags.reindex import reindex
from tiny_decoupling.bags.writer import BagWriter, RESERVE_SIZE
from tiny_decoupling.testing import open_context
from tiny_decoupling.tools.command_line import parse_remap, topic_argument
from tiny_decoupling.tools.recorder import main as recorder_main
from tiny_decoupling.tools.recorder import Recorder
import yaml

ODOMETRY = 'nav_msgs/msg/Odometry'
STRING = 'std_msgs/msg/String'
BLOB = 'std_msgs/msg/UInt8MultiArray'
REPOSITORY = Path(__file__).resolve().parents[1]
TIMEOUT = 60.0
SPIN_TIMEOUT = 20.0  # s, for what the recorder in this process awaits


def odometry(index):
    message = Odometry()
    message.header.frame_id = 'odom'
    message.pose.pose.position.x = float(index)
    return message


def recorded_topics(directory):
    """Map each topic of a bag's metadata to its entry."""
    return {entry['topic_metadata']['name']: entry
            for entry in read_metadata(directory)['topics_with_message_count']}


# ----------------------------------------------------------------------------------------------
# Several types on one topic

@pytest.fixture
def third_context():
    """
    Yield a context for a publisher of another type.

    DDS refuses two types on one topic in one participant.
    """
    context = open_context()
    try:
        yield context
    finally:
        context.try_shutdown()


@pytest.mark.parametrize('order', ['stray first', 'real first', 'stray gone before'])
def test_a_stray_publisher_of_another_type_does_not_take_the_topic(
        ros_context, executor, spin_until, second_context, third_context, tmp_path, order):
    """
    A String publisher on /odom changes nothing of /odom asked for as Odometry.

    Before, beside or instead of the real one, it changes nothing in what is recorded, its QoS
    or its type hash.
    """
    recorder = Recorder(tmp_path / 'bag', {'/odom': ODOMETRY}, context=ros_context)
    executor.add_node(recorder)
    stray_node = rclpy.create_node('stray', context=second_context)
    real_node = rclpy.create_node('odometry', context=third_context)
    # The stray is reliable, the real publisher best-effort: a subscription adapted to both
    # would be best-effort too, but its offered profiles and hash would name the stray.
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    try:
        if order != 'real first':
            stray = stray_node.create_publisher(String, '/odom', 10)
            spin_until(lambda: any(
                STRING in types for name, types in recorder.get_topic_names_and_types()
                if name == '/odom'), timeout=SPIN_TIMEOUT, what='the stray in the graph')
            # A discovery poll with only the stray in the graph: nothing to subscribe to.
            recorder._discover()
            assert recorder.matched_publishers() == {'/odom': 0}
            assert not list(recorder.subscriptions)
            if order == 'stray gone before':
                stray_node.destroy_publisher(stray)
        real = real_node.create_publisher(Odometry, '/odom', best_effort)
        if order == 'real first':
            stray_node.create_publisher(String, '/odom', 10)
        spin_until(lambda: recorder.matched_publishers()['/odom'] == 1
                   and real.get_subscription_count() == 1, timeout=SPIN_TIMEOUT,
                   what='the recorder matched with the real publisher')
        for index in range(5):
            real.publish(odometry(index))
        spin_until(lambda: recorder.message_counts['/odom'] == 5, timeout=SPIN_TIMEOUT,
                   what='5 odometry messages recorded')
        [subscription] = recorder.subscriptions
        assert subscription.msg_type is Odometry
        assert subscription.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        recorder.close()
    finally:
        recorder.destroy_node()
        stray_node.destroy_node()
        real_node.destroy_node()
    read = list(read_messages(tmp_path / 'bag'))
    assert [m[1] for m in read] == [ODOMETRY] * 5
    assert [deserialize_message(m[3], Odometry).pose.pose.position.x for m in read] == [
        0.0, 1.0, 2.0, 3.0, 4.0]
    metadata = recorded_topics(tmp_path / 'bag')['/odom']['topic_metadata']
    assert metadata['type'] == ODOMETRY
    assert metadata['type_description_hash'] == type_hash(ODOMETRY)
    assert [p['reliability'] for p in metadata['offered_qos_profiles']] == ['best_effort']


@pytest.mark.parametrize('topics', [None, ['/odom']], ids=['all', 'no type'])
def test_without_a_type_the_first_one_seen_is_recorded_and_others_warned_about(
        ros_context, executor, spin_until, second_context, third_context, tmp_path, capfd,
        topics):
    recorder = Recorder(tmp_path / 'bag', topics, context=ros_context)
    executor.add_node(recorder)
    node = rclpy.create_node('first', context=second_context)
    other_node = rclpy.create_node('second', context=third_context)
    try:
        first = node.create_publisher(String, '/odom', 10)
        spin_until(lambda: recorder.matched_publishers().get('/odom') == 1
                   and first.get_subscription_count() == 1, timeout=SPIN_TIMEOUT,
                   what='the recorder matched with the String publisher')
        second = other_node.create_publisher(Odometry, '/odom', 10)
        errors = []

        def warned():
            errors.append(capfd.readouterr().err)
            return 'a publisher of /odom offers nav_msgs/msg/Odometry' in ''.join(errors)

        spin_until(warned, timeout=SPIN_TIMEOUT,
                   what='the warning about the Odometry publisher')
        first.publish(String(data='first'))
        second.publish(odometry(1))
        spin_until(lambda: recorder.message_counts['/odom'] == 1, timeout=SPIN_TIMEOUT,
                   what='one message recorded')
        assert recorder.matched_publishers()['/odom'] == 1
        recorder.close()
    finally:
        recorder.destroy_node()
        node.destroy_node()
        other_node.destroy_node()
    [(topic, type_name, _, data)] = read_messages(tmp_path / 'bag')
    assert (topic, type_name) == ('/odom', STRING)
    assert deserialize_message(data, String).data == 'first'


def test_of_several_types_at_once_the_one_most_publishers_offer_is_chosen(
        ros_context, tmp_path):
    recorder = Recorder(tmp_path / 'bag', context=ros_context)

    def offers(*types):
        return [SimpleNamespace(topic_type=type_name) for type_name in types]

    try:
        assert recorder._first_type('/x', offers(STRING, ODOMETRY, ODOMETRY)) == ODOMETRY
        assert recorder._first_type('/x', offers(ODOMETRY, STRING)) == ODOMETRY  # by name
        # A type whose Python interface is missing is passed over (and warned about once).
        assert recorder._first_type(
            '/x', offers('nope_msgs/msg/A', 'nope_msgs/msg/A', STRING)) == STRING
        assert recorder._first_type('/x', offers('nope_msgs/msg/A')) is None
    finally:
        recorder.destroy_node()


def test_a_type_that_cannot_be_recorded_is_refused_by_name(ros_context, tmp_path):
    with pytest.raises(ValueError, match='cannot record /odom as nope_msgs/msg/Nothing'):
        Recorder(tmp_path / 'a', {'/odom': 'nope_msgs/msg/Nothing'}, context=ros_context)
    with pytest.raises(ValueError, match='/odom is asked for as nav_msgs/msg/Odometry and as'):
        Recorder(tmp_path / 'b', [('/odom', ODOMETRY), ('/odom', STRING)],
                 context=ros_context)
    # The old way of naming a type is the same type.
    recorder = Recorder(tmp_path / 'c', [('/odom', 'nav_msgs/Odometry'), '/odom'],
                        context=ros_context)
    recorder.destroy_node()
    assert not (tmp_path / 'a').exists() and not (tmp_path / 'b').exists()


@pytest.mark.parametrize('text, parsed', [
    ('/odom', ('/odom', None)),
    ('odom:nav_msgs/msg/Odometry', ('odom', ODOMETRY)),
])
def test_topics_are_given_with_or_without_a_type(text, parsed):
    assert topic_argument(text) == parsed


@pytest.mark.parametrize('text', ['bad topic name', '/odom!', '1odom'])
def test_a_topic_that_is_no_ros_name_is_refused_by_the_argument(text):
    """It used to reach rcl, which raised RCLError with its source location."""
    with pytest.raises(ArgumentTypeError, match=f'TOPIC must be a ROS topic name, got {text!r}'):
        topic_argument(text)


@pytest.mark.parametrize('rule, words', [
    ('/odom:=bad name', "TO must be a ROS topic name, got 'bad name'"),
    ('bad name:=/odom', "FROM must be a ROS topic name, got 'bad name'"),
])
def test_a_remapping_to_no_ros_name_is_refused(rule, words):
    with pytest.raises(ValueError, match=words):
        parse_remap(rule)
    assert parse_remap('/odom:=/cart1/odom') == ('/odom', '/cart1/odom')


def test_an_integer_flush_period_is_the_double_it_means(ros_context, tmp_path):
    """`-p flush_period:=1` was refused with rclpy's InvalidParameterTypeException."""
    recorder = Recorder(tmp_path / 'bag', {}, context=ros_context,
                        cli_args=['--ros-args', '-p', 'flush_period:=1'])
    try:
        assert recorder.get_parameter('flush_period').value == 1.0
    finally:
        recorder.close()
        recorder.destroy_node()


def test_command_line_topic_with_a_bad_type_is_one_line(tmp_path, capsys):
    finished = run_recorder('--topics', '/odom:nope_msgs/msg/Nothing', '--out',
                            str(tmp_path / 'bag'))
    assert finished.returncode == 2
    assert finished.stderr.splitlines() == [
        'error: cannot record /odom as nope_msgs/msg/Nothing: the Python interface of '
        'nope_msgs/msg/Nothing is not installed'], finished.stderr
    assert not (tmp_path / 'bag').exists()
    # A malformed item is a usage error, as argparse reports them (before any ROS set-up, so
    # in this process).
    with pytest.raises(SystemExit) as usage_error:
        recorder_main(['--topics', '/odom:', '--out', str(tmp_path / 'bag')])
    assert usage_error.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == (
        "recorder: error: argument --topics: '/odom:' is not TOPIC or TOPIC:TYPE "
        '(e.g. /odom:nav_msgs/msg/Odometry)')


# ----------------------------------------------------------------------------------------------
# A disk that fails: in process

class FailingFile:
    """
    The file under a bag file, failing as a full disk does.

    A write past ``room`` bytes puts what fits and raises ENOSPC. With ``once`` the disk has
    room again after that failure (as when the bag gives its reserve back), else it stays full.
    """

    def __init__(self, file, room, once):
        self._file = file
        self.room = room
        self._once = once
        self.failures = 0

    def write(self, data):
        if len(data) > self.room and (self.failures == 0 or not self._once):
            self.failures += 1
            self._file.write(data[:self.room])
            self.room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if not self.failures or not self._once:
            self.room -= len(data)
        return self._file.write(data)

    def __getattr__(self, name):
        return getattr(self._file, name)


def fill(directory, room, once, when, **options):
    """
    Write 4 KiB messages into a bag whose disk has ``room`` bytes after the first chunk.

    Return (messages written before the error, the error).
    """
    writer = BagWriter(directory, chunk_size=16 * 1024, **options)
    writer.add_topic('/blob', BLOB, [{}])
    written = 0
    payload = bytearray(4096)

    def write():
        nonlocal written
        struct.pack_into('<I', payload, 0, written)
        writer.write('/blob', bytes(payload), 1_000_000 * (written + 1))
        written += 1

    for _ in range(6):
        write()  # the first chunk is on disk by now
    current = writer._files[-1].stream
    disk = current._file = FailingFile(current._file, room, once)
    with pytest.raises(BagWriteError) as raised:
        while written < 1000:
            if when == 'flush' and written % 3 == 0:
                writer.flush()
            if when == 'close' and written == 10:
                writer.flush()
                disk.room = 100  # the messages are on disk, the metadata and summary not
                writer.close()
            write()
    assert disk.failures >= 1
    assert writer.closed
    with pytest.raises(ValueError, match='is closed'):
        writer.write('/blob', b'', 0)
    writer.close()  # nothing more to do
    return written, raised.value


def indices(messages):
    return [struct.unpack_from('<I', data)[0] for _, _, _, data in messages]


@pytest.mark.parametrize('when', ['write', 'flush', 'close'])
@pytest.mark.parametrize('once', [True, False], ids=['room after', 'still full'])
def test_a_full_disk_ends_the_bag_where_it_is_on_disk(tmp_path, when, once):
    directory = tmp_path / 'bag'
    written, error = fill(directory, 40 * 1024, once, when)
    assert error.errno == errno.ENOSPC
    assert str(error).startswith(
        f'cannot write {directory / "bag_0.mcap"}: [Errno 28] No space left on device; ')
    assert '\n' not in str(error)
    read = list(read_messages(directory))
    # Everything of the chunks on disk, in order; what the failed chunk held is lost.
    assert indices(read) == list(range(len(read)))
    assert written - 16 * 1024 // 4096 - 1 <= len(read) <= written
    if when == 'close':
        assert len(read) == written  # the close flushes first: nothing lost
    metadata = read_metadata(directory)
    assert metadata['message_count'] == len(read)
    assert recorded_topics(directory)['/blob']['message_count'] == len(read)
    assert metadata['files'][0]['message_count'] == len(read)
    assert f'{len(read)} messages kept in {directory}, metadata.yaml written' in str(error)
    assert sorted(p.name for p in directory.iterdir()) == ['bag_0.mcap', 'metadata.yaml']
    # Ended by a footer when the disk had room for it; else cut short at its last chunk.
    ends_well = (directory / 'bag_0.mcap').read_bytes().endswith(MCAP_MAGIC)
    assert ends_well == once
    if once:
        with Reader(directory) as reader:
            assert reader.message_count == len(read)
            assert len(list(reader.messages())) == len(read)
    assert reindex(directory)['message_count'] == len(read)
    with Reader(directory) as reader:
        assert indices((None, None, None, data) for _, _, data in reader.messages()) == (
            list(range(len(read))))


def test_a_full_disk_at_a_split_keeps_the_files_before(tmp_path, monkeypatch):
    directory = tmp_path / 'bag'
    writer = BagWriter(directory, chunk_size=16 * 1024, max_bagfile_size=64 * 1024)
    writer.add_topic('/blob', BLOB, [{}])
    for index in range(40):
        writer.write('/blob', struct.pack('<I', index) + bytes(4092), index + 1)
    assert len(writer.paths) > 1

    def no_room(path, mode, **options):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    # The next file cannot even be created.
    monkeypatch.setattr(bag_file, 'open', no_room, raising=False)
    with pytest.raises(BagWriteError, match=r'bag_\d+\.mcap: \[Errno 28\] No space left'):
        for index in range(40, 400):
            writer.write('/blob', struct.pack('<I', index) + bytes(4092), index + 1)
    monkeypatch.undo()
    read = list(read_messages(directory))
    assert indices(read) == list(range(len(read)))
    metadata = read_metadata(directory)
    assert metadata['message_count'] == len(read) > 40
    assert metadata['relative_file_paths'] == [p.name for p in writer.paths]
    with Reader(directory) as reader:
        assert reader.message_count == len(read)


def test_the_disk_reserve_holds_room_for_the_ending_of_many_topics(tmp_path):
    directory = tmp_path / 'bag'
    writer = BagWriter(directory)
    reserve = directory / RESERVE_FILE
    assert reserve.stat().st_size == RESERVE_SIZE
    for index in range(80):
        writer.add_topic(f'/topic_{index}', BLOB, [{}])
    held = reserve.stat()
    writer.close()
    metadata = (directory / 'metadata.yaml').stat().st_size
    # The ending is the metadata twice: the last metadata record and metadata.yaml.
    assert held.st_size >= 2 * metadata > RESERVE_SIZE
    assert held.st_blocks * 512 >= held.st_size  # taken for real, not a hole
    assert not reserve.exists()


def test_metadata_that_cannot_be_written_leaves_no_half_file(tmp_path):
    directory = tmp_path / 'bag'
    writer = BagWriter(directory)
    writer.add_topic('/blob', BLOB, [{}])
    writer.write('/blob', bytes(10), 1)
    # A directory where metadata.yaml's temporary file would go: the rename cannot happen.
    (directory / '.metadata.yaml.partial').mkdir()
    with pytest.raises(BagWriteError, match='metadata.yaml: .*recorder --reindex'):
        writer.close()
    assert not (directory / 'metadata.yaml').exists()
    (directory / '.metadata.yaml.partial').rmdir()
    assert reindex(directory)['message_count'] == 1


@pytest.mark.parametrize('when', ['receiving', 'closing'])
def test_the_recorder_node_stops_on_a_full_disk_without_raising_into_the_executor(
        ros_context, executor, spin_until, second_context, tmp_path, when):
    recorder = Recorder(tmp_path / 'bag', {'/blob': BLOB}, chunk_size=16 * 1024,
                        context=ros_context)
    executor.add_node(recorder)
    node = rclpy.create_node('blobs', context=second_context)
    publisher = node.create_publisher(UInt8MultiArray, '/blob', QoSProfile(depth=100))
    sent = 0

    def publish(count):
        nonlocal sent
        for _ in range(count):
            publisher.publish(UInt8MultiArray(data=struct.pack('<I', sent) + bytes(4092)))
            sent += 1

    try:
        spin_until(lambda: recorder.matched_publishers()['/blob'] == 1
                   and publisher.get_subscription_count() == 1, timeout=SPIN_TIMEOUT,
                   what='the recorder matched with the blob publisher')
        publish(10)
        spin_until(lambda: recorder.message_counts['/blob'] == 10, timeout=SPIN_TIMEOUT,
                   what='10 blobs recorded')
        stream = recorder._bag._files[-1].stream
        stream._file = FailingFile(stream._file, 30 * 1024 if when == 'receiving' else 0, True)
        if when == 'receiving':
            # The executor spins on: the error ends the recording, not the process.
            while not recorder.done.done():
                publish(5)
                spin_until(lambda: recorder.done.done()
                           or recorder.message_counts['/blob'] == sent, timeout=SPIN_TIMEOUT,
                           what='the recorder ended or holding every blob sent')
            assert recorder.failure is not None
        with pytest.raises(BagWriteError) as raised:
            recorder.on_exit()
        assert raised.value is recorder.failure
        assert raised.value.errno == errno.ENOSPC
        assert 'metadata.yaml written' in str(raised.value)
        received = recorder.message_counts['/blob']
    finally:
        recorder.destroy_node()
        node.destroy_node()
    read = [struct.unpack_from('<I', deserialize_message(data, UInt8MultiArray).data)[0]
            for _, _, _, data in read_messages(tmp_path / 'bag')]
    # What the failed chunk held is lost: at most 4 of these messages.
    assert read == list(range(len(read))) and received - 4 <= len(read) <= received
    assert read_metadata(tmp_path / 'bag')['message_count'] == len(read)


# ----------------------------------------------------------------------------------------------
# A disk that fails: the executables on a real one

def run_recorder(*arguments, timeout=TIMEOUT):
    return subprocess.run(
        [sys.executable, '-m', 'tiny_decoupling.tools.recorder', *arguments], cwd=REPOSITORY,
        env=executable_environment(), capture_output=True, text=True, timeout=timeout)


def executable_environment():
    environment = dict(os.environ)
    environment['PYTHONPATH'] = os.pathsep.join(
        [str(REPOSITORY)] + [p for p in environment.get('PYTHONPATH', '').split(os.pathsep) if p])
    return environment


@pytest.fixture
def small_disk(tmp_path):
    """Mount a 3 MiB tmpfs in tmp_path (root only), unmounted at the end."""
    mount_point = tmp_path / 'small'
    mount_point.mkdir()
    try:
        mounted = subprocess.run(
            ['mount', '-t', 'tmpfs', '-o', 'size=3m', 'tmpfs', str(mount_point)],
            capture_output=True, text=True)
    except FileNotFoundError:
        pytest.skip('cannot mount a tmpfs here: no mount command')
    if mounted.returncode != 0:
        pytest.skip(f'cannot mount a tmpfs here: {mounted.stderr.strip()}')
    try:
        yield mount_point
    finally:
        subprocess.run(['umount', '-l', str(mount_point)], check=True)


def remount(mount_point, options):
    subprocess.run(['mount', '-o', f'remount,{options}', str(mount_point)], check=True)


def failure_lines(stderr):
    return [line for line in stderr.splitlines() if 'cannot write' in line]


def test_recorder_on_a_disk_that_fills_up_says_so_and_leaves_a_readable_bag(
        ros_context, plain_executor, small_disk):
    out = small_disk / 'bag'
    process = subprocess.Popen(
        [sys.executable, '-m', 'tiny_decoupling.tools.recorder', '--topics', f'/blob:{BLOB}',
         '--out', str(out)],
        cwd=REPOSITORY, env=executable_environment(), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    node = rclpy.create_node('flood', context=ros_context)
    publisher = node.create_publisher(UInt8MultiArray, '/blob', QoSProfile(depth=100))
    sent = []

    def publish():
        if publisher.get_subscription_count() > 0:
            for _ in range(5):  # 80 KiB every 10 ms: 3 MiB in well under a second
                data = struct.pack('<I', len(sent)) + bytes(16 * 1024 - 4)
                publisher.publish(UInt8MultiArray(data=data))
                sent.append(len(sent))

    node.create_timer(0.01, publish)
    plain_executor.add_node(node)
    deadline = time.monotonic() + TIMEOUT
    try:
        while process.poll() is None:
            if time.monotonic() > deadline:
                pytest.fail(f'the recorder did not end within {TIMEOUT:g} s', pytrace=False)
            plain_executor.spin_once(timeout_sec=0.05)
        _, stderr = process.communicate(timeout=TIMEOUT)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        node.destroy_node()
    assert process.returncode == 1, stderr
    assert 'Traceback' not in stderr
    [line] = failure_lines(stderr)
    assert line.startswith(
        f'recorder: cannot write {out / "bag_0.mcap"}: [Errno 28] No space left on device; ')
    assert 'metadata.yaml written' in line
    with Reader(out) as reader:
        count = reader.message_count
        received = [struct.unpack_from('<I', deserialize_message(
            data, UInt8MultiArray).data)[0] for _, _, data in reader.messages()]
    assert len(received) == count > 100
    assert received == sorted(received) and set(received) <= set(sent)
    assert f'{count} messages kept' in line
    print(f'3 MiB tmpfs: {len(sent)} messages sent, {count} in the bag '
          f'({(out / "bag_0.mcap").stat().st_size} bytes), rosbags read {len(received)}')

    # On the disk still full, repairing fails without leaving anything half-written.
    before = sorted((p.name, p.stat().st_size) for p in out.iterdir())
    finished = run_recorder('--reindex', str(out))
    assert finished.returncode == 1
    assert 'Traceback' not in finished.stderr
    [line] = failure_lines(finished.stderr)
    assert 'No space left on device' in line and 'no file is left half-written' in line
    assert sorted((p.name, p.stat().st_size) for p in out.iterdir()) == before
    # With room again it completes the file with its summary.
    remount(small_disk, 'size=6m')
    finished = run_recorder('--reindex', str(out))
    assert finished.returncode == 0, finished.stderr
    with Reader(out) as reader:
        assert reader.message_count == count


def test_recorder_refuses_an_out_it_cannot_write_in_one_line(small_disk):
    (small_disk / 'file').write_text('')
    (small_disk / 'bag').mkdir()
    for out, reason in [(small_disk / 'file' / 'bag', '[Errno 20] Not a directory'),
                        (small_disk / 'new', '[Errno 30] Read-only file system'),
                        (small_disk / 'bag', '[Errno 30] Read-only file system')]:
        if out.name == 'new':
            remount(small_disk, 'ro')
        finished = run_recorder('--topics', '/odom', '--out', str(out))
        assert finished.returncode == 2, finished.stderr
        assert 'Traceback' not in finished.stderr
        assert finished.stderr.strip().splitlines() == [
            f'error: cannot write {out}: {reason}'], finished.stderr


def test_reindex_on_a_read_only_disk_changes_nothing(small_disk, capsys):
    out = small_disk / 'bag'
    writer = BagWriter(out, chunk_size=1024)
    writer.add_topic('/blob', BLOB, [{}])
    for index in range(20):
        writer.write('/blob', bytes(100), index)
    writer.flush()
    # A killed writer: no summary, no metadata.yaml, its reserve left behind.
    writer._files[-1].stream.close()
    before = sorted((p.name, p.stat().st_size) for p in out.iterdir())
    remount(small_disk, 'ro')
    # --reindex sets up no ROS: the executable's main, in this process, raises nothing.
    assert recorder_main(['--reindex', str(out)]) == 1
    [line] = failure_lines(capsys.readouterr().err)
    assert 'Read-only file system' in line
    assert sorted((p.name, p.stat().st_size) for p in out.iterdir()) == before
    remount(small_disk, 'rw')
    assert recorder_main(['--reindex', str(out)]) == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ['bag_0.mcap', 'metadata.yaml']


def failed_sim_line(out, duration):
    """Run sim on the paper into ``out``; check it failed in one line, exit 1; return it."""
    finished = subprocess.run(
        [sys.executable, '-m', 'tiny_decoupling.tools.sim', '--params-file',
         str(REPOSITORY / 'config' / 'paper.yaml'), '--duration', str(duration), '--out',
         str(out)], cwd=REPOSITORY, env=executable_environment(), capture_output=True,
        text=True, timeout=300)
    assert finished.returncode == 1, finished.stderr
    assert 'Traceback' not in finished.stderr
    [line] = failure_lines(finished.stderr)
    return line


def test_sim_on_a_disk_that_fills_up_says_so_and_leaves_a_readable_bag(small_disk):
    out = small_disk / 'run'
    line = failed_sim_line(out, 60)
    assert line.startswith(f'sim: run failed: cannot write {out / "bag" / "bag_0.mcap"}: '
                           '[Errno 28] No space left on device; ')
    with Reader(out / 'bag') as reader:
        count = reader.message_count
        assert len(list(reader.messages())) == count > 1000
    information = yaml.safe_load((out / 'bag' / 'metadata.yaml').read_text())
    assert information['rosbag2_bagfile_information']['message_count'] == count
    print(f'sim on a 3 MiB tmpfs: {count} messages in the bag')


def test_sim_on_a_disk_already_full_says_so_in_one_line(small_disk):
    """No room for the bag's first bytes: refused before a node starts, in one line."""
    (small_disk / 'fill').write_bytes(bytes(3 * 1024 * 1024 - 40 * 1024))
    out = small_disk / 'run'
    assert failed_sim_line(out, 5) == (
        f'sim: run failed: cannot write {out / "bag"}: [Errno 28] No space left on device')
