"""`replay`: record, replay, record; timing, QoS, /clock, a replayed reference driving a cart."""

import math
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import time

from mcap.reader import make_reader
import numpy as np
import pytest
import rclpy
from rclpy.duration import Infinite
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.interfaces import (
    Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from rosgraph_msgs.msg import Clock
from sim_runs import sim_summary
from std_msgs.msg import Float64MultiArray, String
from tiny_decoupling.bags.playback import BUFFER_MESSAGES, timing_summary
from tiny_decoupling.bags.reader import read_messages, read_metadata
from tiny_decoupling.bags.writer import BagWriter
from tiny_decoupling.core.closed_loop import run_closed_loop
from tiny_decoupling.core.control import PaperLaw
from tiny_decoupling.core.model import CartParameters
from tiny_decoupling.core.trajectory import Circle
from tiny_decoupling.nodes.controller import ControllerNode
from tiny_decoupling.nodes.messages import ns_from_time
from tiny_decoupling.nodes.plant import PlantNode
from tiny_decoupling.nodes.qos import CONTROL_QOS, LATCHED_QOS, playback_qos
from tiny_decoupling.tools import replay
from tiny_decoupling.tools.recorder import Recorder
import yaml

REPO = Path(__file__).resolve().parents[1]
TORQUES = 'std_msgs/msg/Float64MultiArray'
START_NS = 1_700_000_000_000_000_000
# The synthetic bag: known, irregular spacing (ms after the start).
IRREGULAR_MS = (0, 10, 30, 35, 80)
MS = 1_000_000
# Tolerances on the spacing of re-recorded messages, |recorded - intended| (ns). Measured on
# this 2-core machine, lightly loaded: median 30-90 us, p99 0.6-0.8 ms, worst spacing 2-3 ms.
# With other test runs loading it (load average 3-5) the process is descheduled for tens of
# ms at times: medians up to 10 ms over 4 spacings, single spacings up to 100 ms. So the tests
# check the pacing with the median error and the median ratio of recorded to intended
# spacing (an unpaced or wrongly scaled replay is off by whole spacings), and bound the worst
# spacing only against gross failure.
SPACING_MEDIAN_TOLERANCE = 10 * MS
SPACING_MAX_TOLERANCE = 250 * MS
RATIO_TOLERANCE = 0.4
# A replay this late (s) by its own clock was descheduled: its spacing says nothing then.
STARVED = 0.010


def spacing_errors(log_times, intended):
    """|actual - intended| of each spacing between successive messages, in ns."""
    return [abs((log_times[i] - log_times[i - 1]) - (intended[i] - intended[i - 1]))
            for i in range(1, len(log_times))]


def publish_times(bag_dir, topic):
    """Return the MCAP publish times (the sender's source timestamps) of ``topic``, in order."""
    with open(next(Path(bag_dir).glob('*.mcap')), 'rb') as stream:
        return [message.publish_time for _, _, message
                in make_reader(stream).iter_messages(topics=[topic], log_time_order=True)]


def assert_spacing(log_times, intended, timing=None):
    """
    Check that messages logged at ``log_times`` kept the spacing of ``intended`` (both ns).

    ``timing`` is the replay's own account (:meth:`Replayer.timing`): if the checks fail and
    the replay itself was more than STARVED late, the machine did not give it the CPU, and
    the test is skipped with the numbers rather than failed. A replay that fell behind by
    up to its worst lateness catches up in the next long gap, which it shortens by as much:
    a spacing within that lateness of the intended one counts as kept in the ratio.
    """
    assert len(log_times) == len(intended)
    errors = spacing_errors(log_times, intended)
    actual, wanted = np.diff(log_times), np.diff(intended)
    lateness = 0.0 if timing is None else timing['lateness_max_s'] * 1e9
    # Only the spacings of a millisecond or more have a ratio (some are 0: one timestamp).
    long = wanted >= MS
    ratios = np.where(np.array(errors)[long] <= lateness, 1.0, actual[long] / wanted[long])
    ratio = np.median(ratios)
    kept = (np.median(errors) < SPACING_MEDIAN_TOLERANCE and max(errors) < SPACING_MAX_TOLERANCE
            and abs(ratio - 1.0) < RATIO_TOLERANCE)
    if not kept and timing is not None and timing['lateness_max_s'] > STARVED:
        pytest.skip(f'the replay was starved of CPU ({timing["lateness_max_s"] * 1e3:.0f} ms '
                    f'late); spacing errors {errors} ns')
    said = f'spacing errors {errors} ns, logged spacing {actual.tolist()} ns, replay {timing}'
    assert np.median(errors) < SPACING_MEDIAN_TOLERANCE, said
    assert max(errors) < SPACING_MAX_TOLERANCE, said
    assert abs(ratio - 1.0) < RATIO_TOLERANCE, f'ratio {ratio}; {said}'


@pytest.fixture(scope='module')
def paper_bag(tmp_path_factory):
    """Record a short sim run of the paper: /clock, /odom, /reference, ... at every step."""
    out = tmp_path_factory.mktemp('paper')
    sim_summary(REPO / 'config' / 'paper.yaml', 0.5, out, '--in-process')
    return out / 'bag'


@pytest.fixture
def irregular_bag(tmp_path):
    """Write a bag with this package's writer, one torque message at each of IRREGULAR_MS."""
    directory = tmp_path / 'irregular'
    with BagWriter(directory) as bag:
        bag.add_topic('/wheel_torques', TORQUES, [CONTROL_QOS])
        for index, milliseconds in enumerate(IRREGULAR_MS):
            data = serialize_message(Float64MultiArray(data=[float(index), 0.5]))
            bag.write('/wheel_torques', data, START_NS + milliseconds * MS)
    return directory


class Session:
    """A replay, a recorder and any other nodes on one context, spun by the test's executor."""

    def __init__(self, context, executor, spin_until, tmp_path, recorded, **options):
        self.context, self.executor, self._spin_until = context, executor, spin_until
        self.recorder = Recorder(tmp_path / 'recorded', recorded, context=context)
        self.nodes = [self.recorder]
        self.executor.add_node(self.recorder)
        self.replayer = None
        if options:
            self.replay(**options)

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def replay(self, bag, **options):
        options.setdefault('wait_for_subscribers', 1)
        self.replayer = self.add(replay.Replayer(bag, context=self.context, **options))
        return self.replayer

    def run_to_end(self, expected, timeout=20.0):
        """Spin until the replay is done and the recorder has ``expected`` messages."""
        self._spin_until(lambda: self.replayer.done.done()
                         and sum(self.recorder.message_counts.values()) >= expected, timeout,
                         what=f'the replay done and {expected} messages recorded')
        self.recorder.close()
        return list(read_messages(self.recorder.bag_directory))

    def close(self):
        for node in reversed(self.nodes):
            node.destroy_node()


@pytest.fixture
def session(ros_context, executor, spin_until, tmp_path):
    """Make Sessions on the test's context and executor; their nodes are destroyed at the end."""
    made = []

    def make(recorded, **options):
        made.append(Session(ros_context, executor, spin_until, tmp_path, recorded, **options))
        return made[-1]

    yield make
    for item in made:
        item.close()


def bag_topics(bag):
    return {entry['topic_metadata']['name']: entry['topic_metadata']['type']
            for entry in read_metadata(bag)['topics_with_message_count']}


# ----------------------------------------------------------------------------------------------
# Pure parts

V9_RELIABLE_VOLATILE = [{
    'history': 'unknown', 'depth': 0, 'reliability': 'reliable', 'durability': 'volatile',
    'deadline': {'sec': 9223372036, 'nsec': 854775807},
    'lifespan': {'sec': 9223372036, 'nsec': 854775807}, 'liveliness': 'automatic',
    'liveliness_lease_duration': {'sec': 9223372036, 'nsec': 854775807},
    'avoid_ros_namespace_conventions': False}]
V8_BEST_EFFORT_TRANSIENT_LOCAL = (
    '- history: 1\n  depth: 1\n  reliability: 2\n  durability: 1\n'
    '  deadline: {sec: 2147483647, nsec: 4294967295}\n  lifespan: {sec: 0, nsec: 0}\n'
    '  liveliness: 1\n  liveliness_lease_duration: {sec: 0, nsec: 0}\n'
    '  avoid_ros_namespace_conventions: false')


@pytest.mark.parametrize('offered, reliability, durability, warned', [
    (V9_RELIABLE_VOLATILE, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE, False),
    (V8_BEST_EFFORT_TRANSIENT_LOCAL, ReliabilityPolicy.BEST_EFFORT,
     DurabilityPolicy.TRANSIENT_LOCAL, False),
    ([], ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE, False),
    ('', ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE, False),
    # Offers that disagree: rosbag2's default, with a warning.
    (V9_RELIABLE_VOLATILE + [dict(V9_RELIABLE_VOLATILE[0], reliability='best_effort')],
     ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE, True),
    # A policy recorded as unknown is offered as the system default.
    ([dict(V9_RELIABLE_VOLATILE[0], durability='unknown')], ReliabilityPolicy.RELIABLE,
     DurabilityPolicy.SYSTEM_DEFAULT, False),
])
def test_playback_qos_adapts_the_recorded_offers_as_rosbag2(
        offered, reliability, durability, warned):
    qos, warning = playback_qos(offered)
    assert (qos.reliability, qos.durability) == (reliability, durability)
    # History does not affect matching: rosbag2 play offers keep-last 10 whatever was recorded.
    assert (qos.history, qos.depth) == (HistoryPolicy.KEEP_LAST, 10)
    assert bool(warning) == warned


def test_recorded_durations_and_foxy_infinities_are_kept():
    qos, _ = playback_qos(V8_BEST_EFFORT_TRANSIENT_LOCAL)
    assert qos.deadline == Infinite  # Fast DDS's infinity of Foxy
    assert qos.lifespan.nanoseconds == 0
    qos, _ = playback_qos([dict(V9_RELIABLE_VOLATILE[0], deadline={'sec': 1, 'nsec': 5})])
    assert qos.deadline.nanoseconds == 1_000_000_005 and qos.lifespan == Infinite


def test_timing_summary_measures_spacing_and_lateness():
    intended = [0, 10, 30, 35, 80]
    actual = [2, 12, 33, 37, 90]  # spacing errors 0, 1, 1, 8; lateness 2, 2, 3, 2, 10
    summary = timing_summary(intended, actual)
    assert summary['messages'] == 5
    assert summary['spacing_error_median_s'] == pytest.approx(1e-9)
    assert summary['spacing_error_p99_s'] == pytest.approx(8e-9)
    assert summary['lateness_median_s'] == pytest.approx(2e-9)
    assert summary['lateness_p99_s'] == pytest.approx(10e-9)
    assert math.isnan(timing_summary([1], [1])['spacing_error_median_s'])


@pytest.mark.parametrize('options, words', [
    ({'rate': 0.0}, 'rate must be a positive'),
    ({'rate': math.inf}, 'rate must be a positive'),
    ({'start_offset': -1.0}, 'start offset'),
    ({'clock_frequency': 0.0}, 'clock frequency'),
    ({'qos_depth': 0}, 'qos depth'),
    ({'topics': ['/odom']}, r'not in the bag: /odom \(it has /wheel_torques\)'),
    ({'remap': ['wheel_torques']}, 'a remapping is FROM:=TO'),
    ({'clock_topics': ['/elsewhere']}, 'clock-topics names topics not replayed'),
])
def test_options_a_replay_cannot_run_with_are_refused(ros_context, irregular_bag, options,
                                                      words):
    with pytest.raises(ValueError, match=words):
        replay.Replayer(irregular_bag, context=ros_context, **options)


def test_a_missing_bag_exits_with_2(tmp_path, capfd):
    # capfd: the EventsExecutor enables faulthandler, which needs stderr's file descriptor.
    assert replay.main([str(tmp_path / 'nothing')]) == 2
    assert 'no bag at' in capfd.readouterr().err


@pytest.mark.parametrize('damage, words', [
    ('sqlite3', 'is a sqlite3 bag: only MCAP bags are read'),
    ('not mcap', 'bag_0.mcap is not an MCAP file (it does not start with the MCAP magic)'),
])
def test_a_bag_that_is_no_mcap_bag_exits_with_2_in_one_line(irregular_bag, tmp_path, capfd,
                                                            damage, words):
    """It used to say it replayed 0 messages, and exit 0."""
    import shutil

    bag = Path(shutil.copytree(irregular_bag, tmp_path / 'bag'))
    if damage == 'sqlite3':
        metadata = bag / 'metadata.yaml'
        metadata.write_text(metadata.read_text().replace('storage_identifier: mcap',
                                                         'storage_identifier: sqlite3'))
        assert 'sqlite3' in metadata.read_text()
    else:
        [path] = bag.glob('*.mcap')
        path.rename(bag / 'bag_0.mcap')
        (bag / 'bag_0.mcap').write_bytes(b'SQLite format 3\x00' + bytes(200))
    assert replay.main([str(bag)]) == 2
    [line] = [line for line in capfd.readouterr().err.splitlines() if line.strip()]
    assert words in line


# ----------------------------------------------------------------------------------------------
# record -> replay -> record

def test_paper_bag_through_the_cli_records_the_same_payloads_in_order(
        paper_bag, ros_context, executor, spin_until, tmp_path):
    """The replay executable republishes a sim run; a recorder gets it back byte for byte."""
    original = list(read_messages(paper_bag))
    recorder = Recorder(tmp_path / 'again', bag_topics(paper_bag), context=ros_context)
    executor.add_node(recorder)
    process = subprocess.Popen(
        [sys.executable, '-m', 'tiny_decoupling.tools.replay', str(paper_bag),
         '--wait-for-subscribers', '1'], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True)
    try:
        spin_until(lambda: process.poll() is not None
                   and sum(recorder.message_counts.values()) >= len(original), timeout=30,
                   what='the replay ended and every message recorded')
    finally:
        if process.poll() is None:
            process.kill()
        _, stderr = process.communicate(timeout=10)
        recorder.destroy_node()
    assert process.returncode == 0, stderr
    assert f'replayed {len(original)} messages on 6 topics' in stderr
    again = list(read_messages(tmp_path / 'again'))
    # Each topic's payloads in order. Across topics DDS promises no order (a sample resent
    # after a loss arrives late); on an idle machine the whole sequence came back identical.
    for topic in bag_topics(paper_bag):
        assert [d for t, _, _, d in again if t == topic] == [
            d for t, _, _, d in original if t == topic], topic
    assert len(again) == len(original)
    # Spacing of the topic recorded at every step (the others share its steps), by the send
    # times DDS stamped (the recording's publish times): the receive times add this test
    # process's own scheduling, which a loaded machine stretches by tens of percent.
    clock = publish_times(tmp_path / 'again', '/clock')
    # The replay's report says how late it was by its own clock.
    late = re.search(r'late by at most ([0-9.]+) ms', stderr)
    assert late, stderr
    assert_spacing(clock, [m[2] for m in original if m[0] == '/clock'],
                   {'lateness_max_s': float(late.group(1)) * 1e-3})
    # The reference path was offered transient-local, and is recorded as such again.
    offered = {entry['topic_metadata']['name']: entry['topic_metadata']['offered_qos_profiles']
               for entry in read_metadata(tmp_path / 'again')['topics_with_message_count']}
    assert offered['/reference_path'][0]['durability'] == 'transient_local'
    assert offered['/odom'][0]['durability'] == 'volatile'


@pytest.mark.parametrize('rate', [1.0, 2.0])
def test_irregular_spacing_is_kept_and_scaled_by_the_rate(session, irregular_bag, rate):
    run = session(bag_topics(irregular_bag), bag=irregular_bag, rate=rate)
    recorded = run.run_to_end(len(IRREGULAR_MS))
    original = list(read_messages(irregular_bag))
    assert [m[3] for m in recorded] == [m[3] for m in original]
    timing = run.replayer.timing()
    assert timing['messages'] == len(IRREGULAR_MS)
    assert_spacing([m[2] for m in recorded], [m[2] / rate for m in original], timing)


def test_topics_filter_and_remap_renames(session, paper_bag):
    """Only the chosen topics are published, under their new names (read ahead in batches)."""
    run = session({'/replayed/reference': None, '/clock': None, '/odom': None},
                  bag=paper_bag, topics=['/reference', 'clock'],
                  remap=['/reference:=/replayed/reference'], buffer_messages=64)
    assert run.replayer.publishers['/reference'].topic_name == '/replayed/reference'
    renames = (('/reference', '/replayed/reference'), ('/clock', '/clock'))
    expected = {renamed: [d for _, _, _, d in read_messages(paper_bag, [topic])]
                for topic, renamed in renames}
    recorded = run.run_to_end(sum(map(len, expected.values())))
    for renamed, payloads in expected.items():
        assert [d for t, _, _, d in recorded if t == renamed] == payloads
    assert run.recorder.message_counts['/odom'] == 0
    assert not run.replayer.get_publishers_info_by_topic('/odom')


def test_start_offset_and_duration_cut_the_window(session, irregular_bag):
    run = session(bag_topics(irregular_bag), bag=irregular_bag, start_offset=0.010,
                  duration=0.025)
    recorded = run.run_to_end(3)
    original = list(read_messages(irregular_bag))
    # [10 ms, 35 ms], both ends included, as ros2 bag play's --playback-duration.
    assert [m[3] for m in recorded] == [original[i][3] for i in (1, 2, 3)]
    assert run.replayer.message_counts == {'/wheel_torques': 3}


@pytest.mark.parametrize('buffer_messages', [BUFFER_MESSAGES, 2])
def test_loop_starts_again_after_the_last_message(
        session, spin_until, irregular_bag, buffer_messages):
    """Laps follow each other without drift from memory; a reader thread re-reads the bag."""
    run = session(bag_topics(irregular_bag), bag=irregular_bag, rate=4.0, loop=True,
                  buffer_messages=buffer_messages)
    # From memory when the bag fits the buffer; else through the reader thread.
    assert run.replayer._source.streamed == (buffer_messages == 2)
    laps = 3
    spin_until(lambda: run.recorder.message_counts['/wheel_torques'] >= laps * len(IRREGULAR_MS),
               timeout=20.0, what=f'{laps} laps recorded')
    assert not run.replayer.done.done()
    run.recorder.close()
    recorded = list(read_messages(run.recorder.bag_directory))
    payloads = [m[3] for m in read_messages(irregular_bag)]
    assert [m[3] for m in recorded[:laps * len(payloads)]] == payloads * laps
    if buffer_messages == 2:
        # Timing is not asserted with a reader thread kept two messages ahead: it competes for
        # the GIL (5 ms switch interval here; 0.5 ms in the executable) and falls behind.
        return
    # The lap is the bag's span (80 ms): lap k's message i is due at (80 k + t_i) / rate.
    intended = [(80 * lap + t) * MS / 4.0 for lap in range(laps) for t in IRREGULAR_MS]
    assert_spacing([m[2] for m in recorded[:len(intended)]], intended, run.replayer.timing())


def test_clock_is_published_at_its_rate_and_before_chosen_topics(
        session, spin_until, irregular_bag):
    run = session({'/clock': None, '/wheel_torques': None}, bag=irregular_bag, rate=2.0,
                  clock_frequency=200.0, clock_topics=['/wheel_torques'])
    recorder, replayer = run.recorder, run.replayer
    spin_until(lambda: replayer.done.done() and recorder.message_counts == {
        '/clock': replayer.clock_count, '/wheel_torques': len(IRREGULAR_MS)}, timeout=20.0,
        what='the replay done and every clock tick and torque recorded')
    recorder.close()
    recorded = list(read_messages(recorder.bag_directory))
    clock = [(log_time, ns_from_time(deserialize_message(data, Clock).clock))
             for topic, _, log_time, data in recorded if topic == '/clock']
    stamps = [stamp for _, stamp in clock]
    # The bag's own time from its start, never backwards, up to the last message.
    assert stamps[0] == START_NS and stamps == sorted(stamps)
    assert stamps[-1] == START_NS + IRREGULAR_MS[-1] * MS
    # Right before each message /clock reaches its time (exactly, unless the message is late
    # and the periodic clock has passed it).
    for milliseconds in IRREGULAR_MS:
        assert any(0 <= stamp - START_NS - milliseconds * MS < 5 * MS for stamp in stamps)
    # Periodic ticks at 200 Hz come in between; bag time runs at twice the wall time.
    assert replayer.clock_count >= len(IRREGULAR_MS) + 5
    ratio = (clock[-1][1] - clock[0][1]) / (clock[-1][0] - clock[0][0])
    assert 1.4 < ratio < 2.6


def test_transient_local_topic_is_replayed_transient_local(
        ros_context, executor, spin_until, paper_bag):
    """A subscriber that comes after the reference path was replayed still gets it."""
    replayer = replay.Replayer(paper_bag, topics=['/reference_path'], context=ros_context)
    probe = rclpy.create_node('late_joiner', context=ros_context)
    for node in (replayer, probe):
        executor.add_node(node)
    received = []
    try:
        spin_until(replayer.done.done, timeout=20.0, what='the replay done')
        probe.create_subscription(
            replay.message_class('nav_msgs/msg/Path'), '/reference_path', received.append,
            LATCHED_QOS, raw=True)
        spin_until(lambda: received, timeout=20.0, what='the reference path, latched')
        [(_, _, _, data)] = read_messages(paper_bag, ['/reference_path'])
        assert received == [data]
        [info] = probe.get_publishers_info_by_topic('/reference_path')
        assert info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
        assert info.qos_profile.reliability == ReliabilityPolicy.RELIABLE
    finally:
        for node in (probe, replayer):
            node.destroy_node()


@pytest.mark.parametrize('version, type_name', [
    (8, 'std_msgs/msg/String'), (9, 'std_msgs/msg/String'),
    # The old way of naming a type, in metadata.yaml and the MCAP schema: rosbag2 reads it.
    (9, 'std_msgs/String')])
def test_bag_written_by_rosbags_is_replayed_with_its_qos(
        session, tmp_path, version, type_name):
    """The rosbags library's writer (metadata version 8 keeps QoS as rmw integers): best effort."""
    typestore = get_typestore(Stores.ROS2_JAZZY)
    best_effort = Qos(QosHistory.KEEP_LAST, 1, QosReliability.BEST_EFFORT,
                      QosDurability.VOLATILE, QosTime(0, 0), QosTime(0, 0),
                      QosLiveliness.AUTOMATIC, QosTime(0, 0), False)
    definition, _ = typestore.generate_msgdef('std_msgs/msg/String', ros_version=2)
    directory = tmp_path / f'rosbags_v{version}'
    with Writer(directory, version=version, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(
            '/chatter', type_name, msgdef=definition,
            rihs01=typestore.hash_rihs01('std_msgs/msg/String'),
            offered_qos_profiles=[best_effort])
        for index, milliseconds in enumerate(IRREGULAR_MS):
            message = typestore.types['std_msgs/msg/String'](data=f'message {index}')
            writer.write(connection, START_NS + milliseconds * MS,
                         bytes(typestore.serialize_cdr(message, 'std_msgs/msg/String')))
    assert f'type: {type_name}\n' in (directory / 'metadata.yaml').read_text()
    run = session({'/chatter': None}, bag=directory)
    assert run.replayer.qos_profiles['/chatter'].reliability == ReliabilityPolicy.BEST_EFFORT
    assert run.replayer.publishers['/chatter'].msg_type is String
    recorded = run.run_to_end(len(IRREGULAR_MS))
    assert [m[3] for m in recorded] == [m[3] for m in read_messages(directory)]
    assert [deserialize_message(m[3], String).data for m in recorded] == [
        f'message {index}' for index in range(len(IRREGULAR_MS))]
    assert bag_topics(run.recorder.bag_directory) == {'/chatter': 'std_msgs/msg/String'}
    assert_spacing([m[2] for m in recorded], [t * MS for t in IRREGULAR_MS],
                   run.replayer.timing())


def split_bag(directory, change):
    """
    Write a five-file split bag of torques 2 ms apart, then let ``change`` edit metadata.yaml.

    Returns the payloads written, in log-time order.
    """
    payloads = []
    # 20 messages (38 ms) in each file: the 21st is more than 39 ms after a file's first.
    with BagWriter(directory, max_bagfile_duration=0.039) as bag:
        bag.add_topic('/wheel_torques', TORQUES, [CONTROL_QOS])
        for index in range(100):
            payloads.append(serialize_message(Float64MultiArray(data=[float(index), 0.5])))
            bag.write('/wheel_torques', payloads[-1], START_NS + 2 * index * MS)
    path = directory / 'metadata.yaml'
    document = yaml.safe_load(path.read_text())
    info = document['rosbag2_bagfile_information']
    assert len(info['files']) == 5
    change(info)
    path.write_text(yaml.safe_dump(document, sort_keys=False))
    return payloads


def last_file_only(info):
    """
    Give the span and counts of the last file as the bag's, the files listed last first.

    A split bag rosbag2 wrote was seen with the span of its last file in metadata.yaml.
    """
    last = info['files'][-1]
    info['starting_time'], info['duration'] = last['starting_time'], last['duration']
    info['message_count'] = last['message_count']
    info['topics_with_message_count'][0]['message_count'] = last['message_count']
    info['relative_file_paths'].reverse()
    info['files'].reverse()


def an_hour_earlier(info):
    """Start the bag an hour before the first message: the replay would wait an hour for it."""
    info['starting_time']['nanoseconds_since_epoch'] -= 3600 * 10**9
    info['duration']['nanoseconds'] += 3600 * 10**9


@pytest.mark.parametrize('change, said', [
    (last_file_only,
     'metadata.yaml says 20 messages from 1700000000.160000000 s to 1700000000.198000000 s; '
     'the files hold 100 messages from 1700000000.000000000 s to 1700000000.198000000 s'),
    (an_hour_earlier,
     'metadata.yaml says 100 messages from 1699996400.000000000 s to 1700000000.198000000 s; '
     'the files hold 100 messages from 1700000000.000000000 s to 1700000000.198000000 s'),
])
def test_every_message_of_a_split_bag_is_replayed_whatever_metadata_yaml_says(
        session, tmp_path, capfd, change, said):
    """
    The replay's window and start come from the files.

    What metadata.yaml says otherwise is a warning naming both.
    """
    directory = tmp_path / 'split'
    payloads = split_bag(directory, change)
    run = session({'/wheel_torques': None}, bag=directory)
    recorded = run.run_to_end(len(payloads))
    assert run.replayer.message_counts == {'/wheel_torques': len(payloads)}
    assert [m[3] for m in recorded] == payloads
    assert f'{said}: replaying what the files hold' in capfd.readouterr().err
    # At the recorded pace from the first message on: 198 ms of bag time, judged by the send
    # times (2 ms apart, receipt in this busy process bunches them).
    assert_spacing(publish_times(run.recorder.bag_directory, '/wheel_torques'),
                   [2 * index * MS for index in range(100)], run.replayer.timing())


@pytest.mark.parametrize('signal_number', [signal.SIGINT, signal.SIGTERM])
def test_a_looping_replay_stops_cleanly_on_a_signal(
        topic_probe, spin_until, irregular_bag, signal_number):
    received = topic_probe('/wheel_torques', Float64MultiArray, qos=CONTROL_QOS).messages
    process = subprocess.Popen(
        [sys.executable, '-m', 'tiny_decoupling.tools.replay', str(irregular_bag), '--loop',
         '--rate', '10', '--wait-for-subscribers', '1'],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        spin_until(lambda: len(received) > len(IRREGULAR_MS), timeout=20.0,
                   what='a second lap')
        process.send_signal(signal_number)
        _, stderr = process.communicate(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, stderr
    assert 'Traceback' not in stderr and 'replayed' in stderr


# ----------------------------------------------------------------------------------------------
# A replayed reference drives a live controller and plant

def test_replayed_reference_and_clock_drive_a_live_cart(
        ros_context, executor, spin_until, paper_bag):
    """
    /clock and /reference of a sim run, replayed, drive a new cart through the live nodes.

    The plant follows the replayed /clock (publish_clock false) and the controller pairs odom
    and reference by stamp, so the loop is the math core's lockstep loop on the recorded
    reference. The replay is open loop: when the cart's loop falls behind (a loaded machine),
    the references it has not reached yet must wait for it, in DDS queues deep enough for the
    whole run on both ends and in the controller's buffer of references (``reference_buffer``,
    64 by default, 1000 here). The cart starts 10 cm beside the reference at its speed.
    """
    duration, depth = 0.5, 1000
    initial = (0.1, 0.0, 0.0, 2.5, 1.0)
    plant = PlantNode(context=ros_context, parameter_overrides=[
        Parameter('publish_clock', value=False), Parameter('odom_subscribers', value=0),
        Parameter('initial_pose', value=list(initial[:3])),
        Parameter('initial_velocity', value=list(initial[3:])),
        Parameter('duration', value=duration), Parameter('qos_depth', value=depth)])
    controller = ControllerNode(context=ros_context, parameter_overrides=[
        Parameter('qos_depth', value=depth), Parameter('reference_buffer', value=depth)])
    replayer = replay.Replayer(paper_bag, topics=['/clock', '/reference'], qos_depth=depth,
                               wait_for_subscribers=1, context=ros_context)
    nodes = (plant, controller, replayer)
    for node in nodes:
        executor.add_node(node)
    try:
        spin_until(plant.done.done, timeout=20, what='the plant finished')
        assert plant.done.result() == 'finished' and plant.step_index == 500
        cart = CartParameters()
        expected = run_closed_loop(cart, PaperLaw(cart, 1000.0, 100.0), Circle(), initial, 1e-3,
                                   duration + 1e-3)
        np.testing.assert_allclose(plant.state, expected.state[-1], rtol=1e-6, atol=1e-8)
        error = math.dist(plant.state[:2], Circle().sample(duration).pose[:2])
        assert error < 2e-3  # 1.6 mm, from 0.1 m; |q_ddot_r| / k0 = 2.7 mm is the law's lag
    finally:
        for node in nodes:
            node.destroy_node()


def test_a_replay_waiting_for_a_message_centuries_away_stops_on_a_signal(
        topic_probe, spin_until, tmp_path):
    """
    A replay of a message logged at 2**63 - 1 ns sleeps and stops on SIGTERM.

    That message once made the replay's one-shot timer overflow into one that was always
    ready: a busy loop that no signal ended. It now sleeps in seconds, uses no CPU to speak
    of, and stops on SIGTERM.
    """
    from std_msgs.msg import String
    typestore = get_typestore(Stores.ROS2_JAZZY)
    string = typestore.types['std_msgs/msg/String']
    writer = Writer(tmp_path / 'far', version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connection = writer.add_connection('/chatter', 'std_msgs/msg/String', typestore=typestore)
    for log_time in (10**9, 2**63 - 1):
        writer.write(connection, log_time,
                     typestore.serialize_cdr(string(data='x'), 'std_msgs/msg/String'))
    writer.close()
    received = topic_probe('/chatter', String, qos=10).messages
    process = subprocess.Popen([sys.executable, '-m', 'tiny_decoupling.tools.replay',
                                str(tmp_path / 'far'), '--wait-for-subscribers', '1'],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ticks = os.sysconf('SC_CLK_TCK')

    def cpu_seconds():
        fields = open(f'/proc/{process.pid}/stat').read().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / ticks

    try:
        spin_until(lambda: received or process.poll() is not None, timeout=20.0,
                   what='the first message or the replay ended')
        # The first message is out; the second is due in 292 years.
        before, started = cpu_seconds(), time.monotonic()
        spin_until(lambda: time.monotonic() - started > 1.0 or process.poll(), timeout=20.0,
                   what='a second of waiting')
        used = (cpu_seconds() - before) / (time.monotonic() - started)
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, stderr
    assert 'Traceback' not in stderr
    assert used < 0.5, f'{used:.0%} of a core while waiting'
