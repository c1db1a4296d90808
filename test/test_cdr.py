"""The CDR readers and writers against rclpy's own serialization."""

import math

from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

from tiny_decoupling.bags.cdr import (
    ClockWriter, Float64PairWriter, JointStateWriter, OdometryReader, OdometryWriter,
    read_float64_array, read_odometry, read_stamp)
from tiny_decoupling.nodes.messages import fill_odometry, make_odometry, time_from_ns

FRAMES = [('odom', 'base_link'), ('', ''), ('o', 'ab'), ('map', 'cart_7/base_link_long_name')]


@pytest.mark.parametrize('frame_id,child_frame_id', FRAMES)
def test_odometry_writer_is_what_rclpy_reads(frame_id, child_frame_id):
    writer = OdometryWriter(frame_id, child_frame_id)
    data = writer.pack(12_345_678_901, (1.5, -2.25, 2.0), (0.5, 0.75, -1.25))
    msg = deserialize_message(data, Odometry)
    assert (msg.header.frame_id, msg.child_frame_id) == (frame_id, child_frame_id)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 345_678_901)
    position, q = msg.pose.pose.position, msg.pose.pose.orientation
    assert (position.x, position.y, position.z) == (1.5, -2.25, 0.0)
    assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, math.sin(1.0), math.cos(1.0))
    twist = msg.twist.twist
    assert (twist.linear.x, twist.linear.y, twist.angular.z) == (0.5, 0.75, -1.25)
    assert list(msg.pose.covariance) == [0.0] * 36 == list(msg.twist.covariance)
    # The same bytes as rclpy writes for that message, padding aside.
    assert len(data) == len(serialize_message(msg))


@pytest.mark.parametrize('frame_id,child_frame_id', FRAMES)
def test_read_odometry_reads_what_rclpy_writes(frame_id, child_frame_id):
    msg = fill_odometry(make_odometry(frame_id, child_frame_id), time_from_ns(3_000_000_007),
                        (4.0, 5.0, -0.5), (1.0, 2.0, 3.0))
    msg.pose.pose.position.z = 9.0
    msg.pose.covariance[0] = msg.twist.covariance[35] = 7.0
    msg.twist.twist.linear.z = msg.twist.twist.angular.x = 8.0
    stamp, position, orientation, twist = read_odometry(serialize_message(msg))
    assert stamp == 3_000_000_007
    assert position == (4.0, 5.0)
    assert orientation == (0.0, 0.0, math.sin(-0.25), math.cos(-0.25))
    assert twist == (1.0, 2.0, 3.0)


def test_read_odometry_of_another_writers_bytes_and_big_endian():
    msg = Odometry()
    msg.header.stamp = Time(sec=1, nanosec=2)
    msg.pose.pose.position.x = 0.25
    msg.pose.pose.orientation.w = 1.0
    msg.twist.twist.angular.z = -4.0
    little = serialize_message(msg)
    # The same message big-endian: every 4- and 8-byte field swapped. An empty-framed
    # Odometry has only uint32s/int32s before the doubles.
    doubles_at = len(little) - 8 * 85
    swapped = bytearray(b'\x00\x00\x00\x00')
    for offset in range(4, doubles_at, 4):
        swapped += little[offset:offset + 4][::-1]
    for offset in range(doubles_at, len(little), 8):
        swapped += little[offset:offset + 8][::-1]
    for data in (little, bytes(swapped)):
        assert read_odometry(data) == (1_000_000_002, (0.25, 0.0), (0.0, 0.0, 0.0, 1.0),
                                       (0.0, 0.0, -4.0))


@pytest.mark.parametrize('data', [
    b'', b'\x00\x01\x00\x00', b'\x00\x03\x00\x00' + bytes(720), b'\x01\x01\x00\x00' + bytes(720),
    b'\x00\x01\x00\x00' + bytes(100),
    # a frame_id longer than the message
    b'\x00\x01\x00\x00' + bytes(8) + b'\xff\xff\x00\x00' + bytes(700)])
def test_read_odometry_refuses_what_is_not_an_odometry(data):
    with pytest.raises(ValueError):
        read_odometry(data)


def test_read_odometry_of_a_truncated_message():
    data = serialize_message(make_odometry('odom', 'base_link'))
    with pytest.raises(ValueError, match='truncated'):
        read_odometry(data[:-1])


def test_clock_writer_and_read_stamp():
    data = ClockWriter().pack(7_000_000_123)
    msg = deserialize_message(data, Clock)
    assert (msg.clock.sec, msg.clock.nanosec) == (7, 123)
    assert read_stamp(data) == 7_000_000_123
    assert read_stamp(serialize_message(Clock(clock=Time(sec=2, nanosec=5)))) == 2_000_000_005
    with pytest.raises(ValueError):
        read_stamp(data[:8])


def test_float64_pair_writer_is_what_rclpy_reads():
    data = Float64PairWriter().pack(1.5, -2.5)
    assert list(deserialize_message(data, Float64MultiArray).data) == [1.5, -2.5]
    assert read_float64_array(data) == (1.5, -2.5)


@pytest.mark.parametrize('msg', [
    Float64MultiArray(data=[1.0, 2.0]),
    Float64MultiArray(data=[]),
    Float64MultiArray(data=[3.0, 4.0, 5.0]),
    Float64MultiArray(data=[6.0, 7.0], layout=MultiArrayLayout(
        dim=[MultiArrayDimension(label='wheels', size=2, stride=2),
             MultiArrayDimension(label='x', size=1, stride=1)], data_offset=0)),
])
def test_read_float64_array_reads_what_rclpy_writes(msg):
    assert read_float64_array(serialize_message(msg)) == tuple(msg.data)


def test_an_empty_float64_array_is_empty_without_the_padding_rclpy_adds():
    """The bytes of rclpy, 20, and of a writer with no padding after the count, 16."""
    data = serialize_message(Float64MultiArray())
    assert read_float64_array(data) == read_float64_array(data[:16]) == ()


def test_read_float64_array_refuses_truncated_bytes():
    data = serialize_message(Float64MultiArray(data=[1.0, 2.0]))
    for end in (0, 6, 12, 20, len(data) - 1):
        with pytest.raises(ValueError):
            read_float64_array(data[:end])


@pytest.mark.parametrize('names', [['right_wheel_joint', 'left_wheel_joint'], ['r', 'l'],
                                   ['a', 'bb', 'ccc']])
def test_joint_state_writer_is_what_rclpy_reads(names):
    n = len(names)
    writer = JointStateWriter('', names)
    values = [[float(10 * k + i) for i in range(n)] for k in range(3)]
    msg = deserialize_message(writer.pack(5_000_000_001, *values), JointState)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (5, 1)
    assert list(msg.name) == names
    assert [list(msg.position), list(msg.velocity), list(msg.effort)] == values
    reference = JointState(name=names, position=values[0], velocity=values[1],
                           effort=values[2])
    assert len(serialize_message(reference)) == len(writer.pack(0, *values))


def test_one_reader_follows_messages_whose_frames_change():
    reader = OdometryReader()
    for index in range(6):
        frame_id, child_frame_id = FRAMES[index % len(FRAMES)]
        data = OdometryWriter(frame_id, child_frame_id).pack(index, (index, 1.0, 0.0),
                                                             (2.0, 3.0, 4.0))
        assert reader.read(data) == (index, (float(index), 1.0), (0.0, 0.0, 0.0, 1.0),
                                     (2.0, 3.0, 4.0))
    with pytest.raises(ValueError, match='truncated'):
        reader.read(data[:-8])
