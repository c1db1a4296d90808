"""nav_msgs/Path read from its CDR bytes: the same as rclpy's, at once, and safe on bad bytes."""

import struct
import time

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from tiny_decoupling.bags.path_cdr import read_path


def path_message(points, frame_id='map', pose_frames=None, stamp=(12, 345)):
    """Return a serialized Path of ``points``, its poses in ``pose_frames`` (else frame_id)."""
    message = Path()
    message.header.frame_id = frame_id
    message.header.stamp.sec, message.header.stamp.nanosec = stamp
    for index, (x, y) in enumerate(points):
        pose = PoseStamped()
        pose.header.frame_id = pose_frames[index] if pose_frames else frame_id
        pose.header.stamp.sec = index
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = x, y, 0.5
        pose.pose.orientation.w = 1.0
        message.poses.append(pose)
    return serialize_message(message)


def cdr(points, frame_id, pose_frames, stamp, endian):
    """Return a Path serialized here, in either byte order (to check the reader on both)."""
    out = bytearray(b'\x00' + (b'\x01' if endian == '<' else b'\x00') + b'\x00\x00')

    def align(size):
        out.extend(b'\x00' * ((-(len(out) - 4)) % size))

    def string(text):
        align(4)
        raw = text.encode() + b'\x00'
        out.extend(struct.pack(endian + 'I', len(raw)) + raw)

    out.extend(struct.pack(endian + 'iI', *stamp))
    string(frame_id)
    align(4)
    out.extend(struct.pack(endian + 'I', len(points)))
    for index, (x, y) in enumerate(points):
        align(4)
        out.extend(struct.pack(endian + 'iI', index, 0))
        string(pose_frames[index])
        align(8)
        out.extend(struct.pack(endian + '7d', x, y, 0.5, 0.0, 0.0, 0.0, 1.0))
    return bytes(out)


FRAMES = {'one frame': lambda count: ['map'] * count,
          'frames of two lengths': lambda count: ['map', 'odom'] * (count // 2) + ['map'] * (
              count % 2),
          'no frames': lambda count: [''] * count,
          'frames of every length': lambda count: ['f' * (index % 9) for index in range(count)]}


@pytest.mark.parametrize('frames', FRAMES)
@pytest.mark.parametrize('count', [0, 1, 2, 3, 50])
def test_a_path_reads_as_rclpy_deserializes_it(frames, count):
    rng = np.random.default_rng(count)
    points = rng.normal(0.0, 10.0, (count, 2)).tolist()
    pose_frames = FRAMES[frames](count)
    data = path_message(points, 'odom', pose_frames)
    message = deserialize_message(data, Path)
    fields = read_path(data)
    assert fields.stamp_ns == 12_000_000_345 and fields.frame_id == message.header.frame_id
    expected = [(pose.pose.position.x, pose.pose.position.y) for pose in message.poses]
    np.testing.assert_array_equal(fields.points, np.reshape(expected, (-1, 2)))
    # The serializer here writes what rclpy reads (its padding bytes are zeros, rclpy's not).
    assert deserialize_message(cdr(points, 'odom', pose_frames, (12, 345), '<'), Path) == (
        message)
    big = read_path(cdr(points, 'odom', pose_frames, (12, 345), '>'))
    assert big.stamp_ns == fields.stamp_ns and big.frame_id == 'odom'
    np.testing.assert_array_equal(big.points, fields.points)
    assert big.points.dtype == np.dtype(float)


def test_a_truncated_path_is_refused_at_every_length():
    data = path_message([(1.0, 2.0), (3.0, 4.0), (5.0, 6.0)], 'map', ['map', 'odom', 'map'])
    for end in range(len(data)):
        with pytest.raises(ValueError, match='truncated|not CDR'):
            read_path(data[:end])


def test_bad_stamps_counts_and_encapsulations_are_refused():
    points = [(0.0, 0.0), (1.0, 0.0)]
    with pytest.raises(ValueError, match='stamp .* is not a time'):
        read_path(cdr(points, 'map', ['map'] * 2, (-1, 0), '<'))
    with pytest.raises(ValueError, match='stamp .* is not a time'):
        read_path(cdr(points, 'map', ['map'] * 2, (0, 1_000_000_000), '<'))
    data = bytearray(path_message(points))
    count = data.index(struct.pack('<I', 2), 16)
    data[count:count + 4] = struct.pack('<I', 2 ** 32 - 1)  # four billion poses, said
    with pytest.raises(ValueError, match='truncated'):
        read_path(bytes(data))
    with pytest.raises(ValueError, match='3 poses, more than 2'):
        read_path(path_message(points + [(2.0, 0.0)]), max_poses=2)
    with pytest.raises(ValueError, match='not CDR'):
        read_path(b'\x00\x02\x00\x00' + path_message(points)[4:])


def test_any_bytes_are_read_or_refused_with_a_value_error():
    data = path_message([(1.0, 2.0), (3.0, 4.0), (5.0, 6.0)], 'map', ['map', 'od', 'map'])
    rng = np.random.default_rng(1)
    for _ in range(2000):
        mutated = bytearray(data)
        for index in rng.integers(0, len(data), rng.integers(1, 4)):
            mutated[index] = int(rng.integers(0, 256))
        try:
            fields = read_path(bytes(mutated))
        except ValueError:
            continue
        assert fields.points.shape[1] == 2


def test_a_hundred_thousand_poses_read_in_milliseconds():
    x = np.arange(100_000) * 0.01
    data = cdr(np.column_stack((x, -x)).tolist(), 'map', ['map'] * len(x), (1, 2), '<')
    start = time.process_time()
    points = read_path(data).points
    assert time.process_time() - start < 0.05  # measured: 2 ms (rclpy: 4 s)
    np.testing.assert_array_equal(points, np.column_stack((x, -x)))
