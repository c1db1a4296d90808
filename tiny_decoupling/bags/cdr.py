"""
The control topics' messages read and written directly as CDR bytes.

rclpy turns a message into Python objects field by field and back: for an Odometry, with its
two 36-double covariances, that costs tens of microseconds each way, more than the cart's
dynamics and the control law together. The loop's messages have a fixed shape, so the nodes
publish bytes laid out once, with only the fields that change packed in at each step, and
read the few fields they need at offsets computed from the two frame-id strings.

The bytes are the serialized form ROS 2 puts on the wire (OMG CDR, XCDR1, as rosbag2 stores
it too): a 4-byte encapsulation header whose second byte says the byte order, then the
fields, each aligned to its own size counted from the end of the header. Readers take either
byte order; writers write little-endian, as every ROS 2 middleware on x86 and ARM does.
"""

import math
import struct
from typing import Sequence, Tuple

# (stamp_ns, (x, y), (qx, qy, qz, qw), (v_x, v_y, w)) of an Odometry.
OdometryFields = Tuple[int, Tuple[float, float], Tuple[float, float, float, float],
                       Tuple[float, float, float]]

# The same, flat: (stamp_ns, x, y, qx, qy, qz, qw, v_x, v_y, w).
FlatOdometryFields = Tuple[int, float, float, float, float, float, float, float, float, float]

_ENCAPSULATION_LE = b'\x00\x01\x00\x00'
_HEADER = 4  # alignment is counted from the end of the encapsulation header

# Odometry, after the two frame ids: pose.pose (3 + 4 doubles), pose.covariance (36),
# twist.twist (3 + 3), twist.covariance (36).
_ODOMETRY_BODY = 8 * (7 + 36 + 6 + 36)


def _structs(layout):
    return {byte_order: struct.Struct(prefix + layout)
            for byte_order, prefix in ((0, '>'), (1, '<'))}


_STAMP = _structs('iI')
# The latest time a builtin_interfaces/Time holds (int32 seconds), in nanoseconds.
MAX_STAMP_NS = 2**31 * 1_000_000_000 - 1
_UINT32 = _structs('I')
# pose.pose, pose.covariance skipped, twist.twist.
_POSE_TWIST = _structs('7d288x6d')


def _align(offset, size):
    return offset + (-(offset - _HEADER)) % size


def _byte_order(data):
    if len(data) < 8 or data[0] != 0 or data[1] not in (0, 1):
        raise ValueError('not a plain CDR message')
    return data[1]


def _skip_string(data, offset, order):
    """Offset just past a CDR string at ``offset`` (aligned to 4 first)."""
    offset = _align(offset, 4)
    (length,) = _UINT32[order].unpack_from(data, offset)
    return offset + 4 + length


def _odometry_body_offset(data, order):
    """Offset of pose.pose.position.x in a serialized Odometry."""
    offset = _skip_string(data, _HEADER + 8, order)  # header.stamp, then header.frame_id
    offset = _skip_string(data, offset, order)       # child_frame_id
    offset = _align(offset, 8)
    if offset + _ODOMETRY_BODY > len(data):
        raise ValueError('odometry is truncated')
    return offset


class OdometryReader:
    """
    Read the fields of serialized nav_msgs/Odometry messages that the loop uses.

    The offset of the pose depends on the two frame-id strings; a reader remembers the frame
    ids of the last message and finds the fields of the next with the same ids at once, with
    one struct for the stamp and the fields.
    """

    def __init__(self):
        self._frames = None  # bytes from frame_id's length to the pose, of the last message
        self._pose = 0  # the offset of the pose in it
        self._whole = None  # the remembered layout's struct: stamp, then pose and twist

    def read(self, data: bytes) -> OdometryFields:
        """
        Return the fields of a serialized Odometry the loop uses, or raise ValueError.

        They are ``(stamp_ns, (x, y), (qx, qy, qz, qw), (v_x, v_y, w))``: the stamp, the
        position and orientation of the pose, the twist's forward, lateral and yaw rates.
        """
        stamp, x, y, qx, qy, qz, qw, v_x, v_y, w = self.read_flat(data)
        return stamp, (x, y), (qx, qy, qz, qw), (v_x, v_y, w)

    def read_flat(self, data: bytes) -> FlatOdometryFields:
        """
        Return :meth:`read`'s fields as one flat tuple, or raise ValueError.

        That is ``(stamp_ns, x, y, qx, qy, qz, qw, v_x, v_y, w)``, for readers that use each
        field at once.
        """
        whole = self._whole
        if (whole is not None and len(data) >= whole.size and data[0] == 0 and data[1] == 1
                and data[_HEADER + 8:self._pose] == self._frames):
            sec, nanosec, x, y, _, qx, qy, qz, qw, v_x, v_y, _, _, _, w = whole.unpack_from(data)
        else:
            offset = self._layout(data)
            try:
                order = data[1]
                sec, nanosec = _STAMP[order].unpack_from(data, _HEADER)
                x, y, _, qx, qy, qz, qw, v_x, v_y, _, _, _, w = _POSE_TWIST[order].unpack_from(
                    data, offset)
            except struct.error:
                raise ValueError('odometry is truncated') from None
        if sec < 0 or nanosec >= 1_000_000_000:
            raise ValueError(f'odometry stamp ({sec} s, {nanosec} ns) is not a time')
        return sec * 1_000_000_000 + nanosec, x, y, qx, qy, qz, qw, v_x, v_y, w

    def read_planar(self, data: bytes) -> Tuple[int, Tuple[float, float, float],
                                                Tuple[float, float, float]]:
        """
        Return ``(stamp_ns, (x, y, yaw), (v_x, v_y, w))`` of planar odometry, or raise ValueError.

        The yaw is read from the quaternion of a planar pose; a quaternion that is not of
        unit length, or any non-finite field, is refused (as ``planar_state`` of
        :mod:`tiny_decoupling.nodes.messages` refuses them). This is what the loop reads every
        message with: one call, one struct.
        """
        whole = self._whole
        if (whole is not None and len(data) >= whole.size and data[0] == 0 and data[1] == 1
                and data[_HEADER + 8:self._pose] == self._frames):
            sec, nanosec, x, y, _, qx, qy, qz, qw, v_x, v_y, _, _, _, w = whole.unpack_from(data)
            if sec < 0 or nanosec >= 1_000_000_000:
                raise ValueError(f'odometry stamp ({sec} s, {nanosec} ns) is not a time')
            stamp = sec * 1_000_000_000 + nanosec
        else:
            stamp, x, y, qx, qy, qz, qw, v_x, v_y, w = self.read_flat(data)
        # A NaN or an infinity in any field makes the sum non-finite.
        if not math.isfinite(x + y + qx + qy + qz + qw + v_x + v_y + w):
            raise ValueError('odometry has a non-finite field')
        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f'odometry orientation is not a unit quaternion (norm {norm:.6g})')
        return stamp, (x, y, math.atan2(2.0 * (qw * qz + qx * qy),
                                        1.0 - 2.0 * (qy * qy + qz * qz))), (v_x, v_y, w)

    def _layout(self, data):
        try:
            offset = _odometry_body_offset(data, _byte_order(data))
        except struct.error:
            raise ValueError('odometry is truncated') from None
        if data[1] == 1:  # the little-endian layout is the one remembered
            self._frames, self._pose = bytes(data[_HEADER + 8:offset]), offset
            # As long as a whole message: a truncated one is refused as such.
            self._whole = struct.Struct(f'<{_HEADER}xiI{offset - _HEADER - 8}x7d288x6d288x')
        return offset


def read_odometry(data: bytes) -> OdometryFields:
    """Return :meth:`OdometryReader.read` of one message."""
    return OdometryReader().read(data)


def read_stamp(data: bytes) -> int:
    """Return header.stamp (or a Clock's clock) of a serialized message, in nanoseconds."""
    if len(data) < 8 or data[0] != 0 or data[1] not in (0, 1):  # _byte_order, inlined
        raise ValueError('not a plain CDR message')
    try:
        sec, nanosec = _STAMP[data[1]].unpack_from(data, _HEADER)
    except struct.error:
        raise ValueError('message is truncated') from None
    if sec < 0 or nanosec >= 1_000_000_000:
        raise ValueError(f'stamp ({sec} s, {nanosec} ns) is not a time')
    return sec * 1_000_000_000 + nanosec


_PAIR_HEAD = _ENCAPSULATION_LE + struct.pack('<III', 0, 0, 2)
_PAIR = struct.Struct('<20x2d')


def read_float64_array(data: bytes) -> Tuple[float, ...]:
    """Return the data of a serialized std_msgs/Float64MultiArray, or raise ValueError."""
    if len(data) == 36 and data[:16] == _PAIR_HEAD:  # two entries, no layout: the usual
        return _PAIR.unpack(data)
    try:
        order = _byte_order(data)
        uint32 = _UINT32[order]
        (dimensions,) = uint32.unpack_from(data, _HEADER)
        offset = _HEADER + 4
        if dimensions > len(data):
            raise ValueError('Float64MultiArray layout is malformed')
        for _ in range(dimensions):  # MultiArrayDimension: label, size, stride
            offset = _align(_skip_string(data, offset, order), 4) + 8
        offset = _align(offset, 4) + 4  # data_offset
        (count,) = uint32.unpack_from(data, offset)
        if count == 0:  # nothing follows: not even the padding before the doubles
            return ()
        offset = _align(offset + 4, 8)
        if offset + 8 * count > len(data):
            raise ValueError('Float64MultiArray is truncated')
        return struct.unpack_from(('<' if order else '>') + f'{count}d', data, offset)
    except struct.error:
        raise ValueError('Float64MultiArray is truncated') from None


def _cdr_string(offset, text):
    """Bytes of a CDR string at ``offset`` (with the padding before it) and the new offset."""
    encoded = text.encode() + b'\x00'
    padding = _align(offset, 4) - offset
    chunk = b'\x00' * padding + struct.pack('<I', len(encoded)) + encoded
    return chunk, offset + len(chunk)


def _padding(offset, size):
    return bytes(_align(offset, size) - offset)


# Each writer packs a whole message with one struct: the parts that never change (the
# encapsulation header, strings, lengths, padding) as byte strings, zero covariances as pad
# bytes, and the changing fields as numbers.

class OdometryWriter:
    """Serialized nav_msgs/Odometry with fixed frame ids; covariances zero."""

    def __init__(self, frame_id: str, child_frame_id: str):
        frames = b''
        for text in (frame_id, child_frame_id):
            chunk, _ = _cdr_string(_HEADER + 8 + len(frames), text)
            frames += chunk
        frames += _padding(_HEADER + 8 + len(frames), 8)
        self._frames = frames
        self._struct = struct.Struct(f'<4siI{len(frames)}s7d288x6d288x')

    def pack(self, stamp_ns: int, pose: Sequence[float], twist: Sequence[float]) -> bytes:
        """Return the odometry of a planar ``pose`` (x, y, theta) and ``twist`` (v_x, v_y, w)."""
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        half = 0.5 * pose[2]
        return self._struct.pack(
            _ENCAPSULATION_LE, sec, nanosec, self._frames, pose[0], pose[1], 0.0, 0.0, 0.0,
            math.sin(half), math.cos(half), twist[0], twist[1], 0.0, 0.0, 0.0, twist[2])


class ClockWriter:
    """Serialized rosgraph_msgs/Clock."""

    _struct = struct.Struct('<4siI')

    def pack(self, stamp_ns: int) -> bytes:
        """Return a Clock at ``stamp_ns``."""
        return self._struct.pack(_ENCAPSULATION_LE, *divmod(stamp_ns, 1_000_000_000))


class Float64PairWriter:
    """Serialized std_msgs/Float64MultiArray of two entries and an empty layout."""

    # layout.dim: 0 entries; layout.data_offset: 0; data: 2 entries, padded to 8.
    _struct = struct.Struct('<16s4x2d')

    def pack(self, first: float, second: float) -> bytes:
        """Return the array of data = [first, second]."""
        return self._struct.pack(_PAIR_HEAD, first, second)


class JointStateWriter:
    """Serialized sensor_msgs/JointState of fixed joint names, positions, velocities, efforts."""

    def __init__(self, frame_id: str, names: Sequence[str]):
        count = len(names)
        head, _ = _cdr_string(_HEADER + 8, frame_id)
        offset = _HEADER + 8 + len(head)
        head += _padding(offset, 4) + struct.pack('<I', count)
        for name in names:
            chunk, _ = _cdr_string(_HEADER + 8 + len(head), name)
            head += chunk
        offset = _HEADER + 8 + len(head)
        # Each array: its length (aligned to 4), then its doubles (aligned to 8).
        arrays = []
        for _ in range(3):
            prefix = _padding(offset, 4) + struct.pack('<I', count)
            prefix += _padding(offset + len(prefix), 8)
            arrays.append(prefix)
            offset += len(prefix) + 8 * count
        self._parts = (head, *arrays)
        self._struct = struct.Struct('<4siI' + ''.join(
            f'{len(part)}s' + (f'{count}d' if index else '')
            for index, part in enumerate(self._parts)))

    def pack(self, stamp_ns: int, position: Sequence[float], velocity: Sequence[float],
             effort: Sequence[float]) -> bytes:
        """Return a joint state at ``stamp_ns``; each array has one entry per name."""
        head, positions, velocities, efforts = self._parts
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        return self._struct.pack(_ENCAPSULATION_LE, sec, nanosec, head, positions, *position,
                                 velocities, *velocity, efforts, *effort)
