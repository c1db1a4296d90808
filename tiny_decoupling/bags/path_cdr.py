"""
nav_msgs/Path read directly from its CDR bytes: the stamp, the frame and the poses' (x, y).

rclpy deserializes a Path pose by pose into Python objects, some 40 us a pose: a planner's
path of 2,000 poses keeps a node from its other callbacks for 80 ms or more, longer than a
controller waits for its reference. Here the positions are read at once with numpy when the
poses' frame ids are all of one length (as a planner's are: its frame's), else pose by pose
with struct, a microsecond or two each. The layout is that of :mod:`tiny_decoupling.bags.cdr`
(plain CDR, either byte order, fields aligned to their size from the end of the 4-byte
encapsulation header): the header's stamp and frame_id, the count of poses, then each
PoseStamped's stamp, frame_id and pose (position and orientation, 7 doubles, 8-aligned).
"""

import struct
from typing import NamedTuple, Optional, Tuple

import numpy as np

__all__ = ['PathFields', 'read_path']

_HEADER = 4     # alignment is counted from the end of the encapsulation header
_POSE = 7 * 8   # a pose: position (x, y, z) and orientation (x, y, z, w)
# The least bytes of a PoseStamped: stamp, frame_id's length (an empty string's), the pose.
_LEAST_POSE = 8 + 4 + _POSE


class PathFields(NamedTuple):
    """The fields of a nav_msgs/Path a reference reads: stamp (ns), frame and (x, y)."""

    stamp_ns: int
    frame_id: str
    points: np.ndarray  # (poses, 2) floats, in the native byte order


def _align(offset: int, size: int) -> int:
    return offset + (-(offset - _HEADER)) % size


def _string(data: bytes, offset: int, endian: str) -> Tuple[str, int]:
    """Return the CDR string at ``offset`` (aligned to 4 first) and the offset past it."""
    offset = _align(offset, 4)
    (length,) = struct.unpack_from(endian + 'I', data, offset)
    if offset + 4 + length > len(data):
        raise struct.error('string beyond the message')
    text = bytes(data[offset + 4:offset + 4 + length]).split(b'\x00', 1)[0]
    return text.decode('utf-8', errors='replace'), offset + 4 + length


def read_path(data: bytes, max_poses: Optional[int] = None) -> PathFields:
    """
    Return the stamp, frame and positions of a serialized nav_msgs/Path.

    Raises
    ------
    ValueError
        If the bytes are not plain CDR, are truncated, the stamp is no time, or there are
        more than ``max_poses`` poses (refused before they are read).

    """
    if len(data) < _HEADER + 16 or data[0] != 0 or data[1] not in (0, 1):
        raise ValueError(f'Path is not CDR (encapsulation {bytes(data[:2]).hex()!r}) '
                         'or is truncated')
    endian = '<' if data[1] else '>'
    try:
        sec, nanosec = struct.unpack_from(endian + 'iI', data, _HEADER)
        frame_id, offset = _string(data, _HEADER + 8, endian)
        offset = _align(offset, 4)
        (count,) = struct.unpack_from(endian + 'I', data, offset)
    except struct.error:
        raise ValueError('path is truncated') from None
    if sec < 0 or nanosec >= 1_000_000_000:
        raise ValueError(f'path stamp ({sec} s, {nanosec} ns) is not a time')
    if max_poses is not None and count > max_poses:
        raise ValueError(f'path has {count} poses, more than {max_poses}')
    offset += 4
    if count * _LEAST_POSE > len(data) - offset:
        raise ValueError(f'path is truncated ({count} poses in {len(data)} bytes)')
    try:
        points = _positions(data, offset, count, endian)
    except struct.error:
        raise ValueError('path is truncated') from None
    return PathFields(sec * 1_000_000_000 + nanosec, frame_id, points)


def _positions(data: bytes, offset: int, count: int, endian: str) -> np.ndarray:
    """Return the (x, y) of ``count`` PoseStamped from ``offset`` on."""
    if count == 0:
        return np.empty((0, 2))
    # The first pose: its frame id's length, and where its position is.
    start = _align(offset, 4)
    (length,) = struct.unpack_from(endian + 'I', data, start + 8)
    position = _align(start + 12 + length, 8)
    first = _position(data, position, endian)
    if count == 1:
        return np.array([first])
    # Every next pose starts 8-aligned, after the doubles of the one before: with frame ids
    # of the first's length, they lie at a stride, and are read at once.
    start = position + _POSE
    stride = _align(start + 12 + length, 8) + _POSE - start
    if start + (count - 1) * stride <= len(data):
        lengths = np.ndarray((count - 1,), endian + 'u4', data, start + 8, (stride,))
        if (lengths == length).all():
            rest = np.ndarray((count - 1, 2), endian + 'f8', data,
                              _align(start + 12 + length, 8), (stride, 8))
            return np.concatenate(([first], rest)).astype(float)
    points = np.empty((count, 2))
    points[0] = first
    for index in range(1, count):
        start = _align(start, 4)
        (length,) = struct.unpack_from(endian + 'I', data, start + 8)
        position = _align(start + 12 + length, 8)
        points[index] = _position(data, position, endian)
        start = position + _POSE
    return points


def _position(data: bytes, offset: int, endian: str) -> Tuple[float, float]:
    """Return the (x, y) of the pose at ``offset``, all of whose 7 doubles must be there."""
    if offset + _POSE > len(data):
        raise struct.error('pose beyond the message')
    return struct.unpack_from(endian + '2d', data, offset)
