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

_ENCAPSULATION_LE = b'\x00\x01\x00\x00'
_HEADER = 4  # alignment is counted from the end of the encapsulation header

# Odometry, after the two frame ids: pose.pose (3 + 4 doubles), pose.covariance (36),
# twist.twist (3 + 3), twist.covariance (36).
_ODOMETRY_BODY = 8 * (7 + 36 + 6 + 36)
_TWIST_OFFSET = 8 * (7 + 36)


def _structs(layout):
    return {byte_order: struct.Struct(prefix + layout)
            for byte_order, prefix in ((0, '>'), (1, '<'))}


_STAMP = _structs('iI')
_UINT32 = _structs('I')
_POSE = _structs('7d')
_TWIST = _structs('6d')
_STAMP_LE = _STAMP[1]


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


def read_odometry(data):
    """
    The fields of a serialized nav_msgs/Odometry the loop uses, or raise ValueError.

    Returns ``(stamp_ns, (x, y), (qx, qy, qz, qw), (v_x, v_y, w))``: the stamp, the pose's
    position and orientation and the twist's forward, lateral and yaw rates.
    """
    try:
        order = _byte_order(data)
        sec, nanosec = _STAMP[order].unpack_from(data, _HEADER)
        offset = _odometry_body_offset(data, order)
        x, y, _, qx, qy, qz, qw = _POSE[order].unpack_from(data, offset)
        v_x, v_y, _, _, _, w = _TWIST[order].unpack_from(data, offset + _TWIST_OFFSET)
    except struct.error:
        raise ValueError('odometry is truncated') from None
    return sec * 1_000_000_000 + nanosec, (x, y), (qx, qy, qz, qw), (v_x, v_y, w)


def read_stamp(data):
    """header.stamp (or a Clock's clock) of a serialized message, in nanoseconds."""
    try:
        sec, nanosec = _STAMP[_byte_order(data)].unpack_from(data, _HEADER)
    except struct.error:
        raise ValueError('message is truncated') from None
    return sec * 1_000_000_000 + nanosec


def read_float64_array(data):
    """The data of a serialized std_msgs/Float64MultiArray as a tuple, or raise ValueError."""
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


class OdometryWriter:
    """Serialized nav_msgs/Odometry with fixed frame ids; covariances zero."""

    _pose = struct.Struct('<7d')
    _twist = struct.Struct('<6d')

    def __init__(self, frame_id, child_frame_id):
        head = bytearray(_ENCAPSULATION_LE + bytes(8))
        for text in (frame_id, child_frame_id):
            chunk, _ = _cdr_string(len(head), text)
            head += chunk
        self._pose_offset = _align(len(head), 8)
        head += bytes(self._pose_offset - len(head) + _ODOMETRY_BODY)
        self._buffer = head

    def pack(self, stamp_ns, pose, twist):
        """
        The bytes of the odometry of a planar ``pose`` (x, y, theta) and body ``twist``
        (v_x, v_y, w) at ``stamp_ns``.
        """
        buffer = self._buffer
        _STAMP_LE.pack_into(buffer, _HEADER, *divmod(stamp_ns, 1_000_000_000))
        half = 0.5 * pose[2]
        self._pose.pack_into(buffer, self._pose_offset, pose[0], pose[1], 0.0, 0.0, 0.0,
                             math.sin(half), math.cos(half))
        self._twist.pack_into(buffer, self._pose_offset + _TWIST_OFFSET, twist[0], twist[1],
                              0.0, 0.0, 0.0, twist[2])
        return bytes(self._buffer)


class ClockWriter:
    """Serialized rosgraph_msgs/Clock."""


    def __init__(self):
        self._buffer = bytearray(_ENCAPSULATION_LE + bytes(8))

    def pack(self, stamp_ns):
        """The bytes of a Clock at ``stamp_ns``."""
        _STAMP_LE.pack_into(self._buffer, _HEADER, *divmod(stamp_ns, 1_000_000_000))
        return bytes(self._buffer)


class Float64PairWriter:
    """Serialized std_msgs/Float64MultiArray of two entries and an empty layout."""

    _data = struct.Struct('<2d')

    def __init__(self):
        # layout.dim: 0 entries; layout.data_offset: 0; data: 2 entries, then 4 bytes of
        # padding to the doubles' alignment.
        self._buffer = bytearray(
            _ENCAPSULATION_LE + struct.pack('<III', 0, 0, 2) + bytes(4 + 16))

    def pack(self, first, second):
        """The bytes of data = [first, second]."""
        self._data.pack_into(self._buffer, _HEADER + 16, first, second)
        return bytes(self._buffer)


class JointStateWriter:
    """Serialized sensor_msgs/JointState of fixed joint names, positions, velocities, efforts."""


    def __init__(self, frame_id, names):
        head = bytearray(_ENCAPSULATION_LE + bytes(8))
        chunk, _ = _cdr_string(len(head), frame_id)
        head += chunk
        head += bytes(_align(len(head), 4) - len(head)) + struct.pack('<I', len(names))
        for name in names:
            chunk, _ = _cdr_string(len(head), name)
            head += chunk
        self._arrays = []
        for _ in range(3):  # position, velocity, effort
            head += bytes(_align(len(head), 4) - len(head)) + struct.pack('<I', len(names))
            head += bytes(_align(len(head), 8) - len(head))
            self._arrays.append(len(head))
            head += bytes(8 * len(names))
        self._values = struct.Struct(f'<{len(names)}d')
        self._buffer = head

    def pack(self, stamp_ns, position, velocity, effort):
        """The bytes of a joint state at ``stamp_ns``; each array has one entry per name."""
        buffer = self._buffer
        _STAMP_LE.pack_into(buffer, _HEADER, *divmod(stamp_ns, 1_000_000_000))
        for offset, values in zip(self._arrays, (position, velocity, effort)):
            self._values.pack_into(buffer, offset, *values)
        return bytes(self._buffer)
