"""
What a stranger on the graph can send: malformed and absurd variants of valid messages.

From a valid serialized message: every truncated prefix, every byte set to 0xff and flipped,
every 4-byte word set to a huge length, every double set to NaN, an infinity or an absurd
finite value, stamps out of range, other byte orders and random bytes (with and without a CDR
header). Each case says whether a node must drop it, take it, or may do either.
"""

import functools
import math
import random
import struct

from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from tiny_decoupling.bags.cdr import OdometryWriter
from tiny_decoupling.nodes.messages import fill_odometry, make_odometry, PlanarReader, time_from_ns

MS = 1_000_000
READ_PLANAR = PlanarReader()


def _set(data, offset, packed):
    return data[:offset] + packed + data[offset + len(packed):]


def cases(valid, doubles=(), refused=lambda offset, value: None, stamped=True, seed=0):
    """
    Yield (name, bytes, refused) of malformed and absurd variants of the serialized ``valid``.

    ``refused`` is True for a case that must be dropped, False for one that must be taken,
    None where either is right (a flipped bit may leave a valid message).

    ``doubles`` are the offsets of the float64 fields worth setting to non-finite and absurd
    values, ``refused(offset, value)`` says whether such a value must be dropped; ``stamped``
    says the message starts with a builtin_interfaces/Time.
    """
    valid = bytes(valid)
    for length in range(len(valid)):
        yield f'truncated to {length} bytes', valid[:length], True
    for offset in range(len(valid)):
        yield f'byte {offset} = 0xff', _set(valid, offset, b'\xff'), None
        yield f'byte {offset} flipped', _set(valid, offset, bytes([valid[offset] ^ 0x80])), None
    for offset in range(4, len(valid) - 3, 4):
        for huge in (0xFFFFFFFF, 0x7FFFFFFF, len(valid)):
            yield (f'word {offset} = {huge:#x}', _set(valid, offset, struct.pack('<I', huge)),
                   None)
    for offset in doubles:
        for value in (math.nan, math.inf, -math.inf, 1e100, -1e300, 1e7, 5e3):
            yield (f'double {offset} = {value}', _set(valid, offset, struct.pack('<d', value)),
                   refused(offset, value))
    if stamped:
        for sec, nanosec in ((-1, 0), (0, 10**9), (0, 2**32 - 1), (-2**31, 0)):
            yield (f'stamp ({sec}, {nanosec})',
                   _set(valid, 4, struct.pack('<iI', sec, nanosec)), True)
        yield 'stamp (2**31 - 1, 999999999)', _set(
            valid, 4, struct.pack('<iI', 2**31 - 1, 999_999_999)), None
    yield 'big-endian header', _set(valid, 0, b'\x00\x00'), None
    yield 'unknown encapsulation', _set(valid, 0, b'\x00\x07'), True
    yield 'not CDR', _set(valid, 0, b'\x07\x01'), True
    yield 'doubled', valid + valid, None
    yield 'empty', b'', True
    rng = random.Random(seed)
    for index in range(100):
        yield f'random {index}', rng.randbytes(rng.randrange(0, 2 * len(valid) + 16)), None
    for index in range(100):
        yield (f'random after a header {index}',
               valid[:4] + rng.randbytes(rng.randrange(0, 2 * len(valid))), None)


def odometry(stamp, pose, twist, frame_id='odom', child_frame_id='base_link'):
    """Serialize an Odometry with a planar pose and body twist."""
    return odometry_writer(frame_id, child_frame_id).pack(stamp, pose, twist)


@functools.lru_cache
def odometry_writer(frame_id, child_frame_id):
    """Return the OdometryWriter of these frames, made once: a round of a test makes many."""
    return OdometryWriter(frame_id, child_frame_id)


def close(actual, expected, rel=0.0, abs_tol=1e-12):
    """
    Say whether each number of ``actual`` is within max(rel |e|, abs_tol) of its ``expected`` e.

    What ``pytest.approx`` checks, in a hundredth of its time: a test checks thousands of
    rounds.
    """
    return len(actual) == len(expected) and all(
        a == e or abs(a - e) <= max(rel * abs(e), abs_tol) for a, e in zip(actual, expected))


def odometry_doubles(data):
    """
    Return the offsets of every double of a serialized Odometry, and the judge of a value there.

    What a planar cart's odometry says (x, y, the quaternion, v_x, v_y, w) must be finite and
    plausible, the rest (z, roll and pitch rates, covariances) is unread.
    """
    start = len(data) - 8 * (7 + 36 + 6 + 36)
    position, quaternion = (start, start + 8), range(start + 24, start + 56, 8)
    twist = start + 8 * 43
    speeds, turn_rate = (twist, twist + 8), twist + 40

    def refused(offset, value):
        if offset in quaternion:
            return True  # no longer of unit length
        if offset in position:  # a plausible one far off is a jump in real time
            return True if not abs(value) <= 1e6 else None
        if offset in speeds or offset == turn_rate:
            return not abs(value) <= 1e3
        return None if offset == start + 16 else False

    return range(start, len(data), 8), refused


def odometry_cases(valid):
    """Yield the cases of an odometry, and of one with other frame ids and covariances."""
    yield from cases(valid, *odometry_doubles(valid))
    stamp, pose, twist = READ_PLANAR(valid)
    msg = fill_odometry(make_odometry('map_frame_of_another_length', 'x'), time_from_ns(stamp),
                        pose, twist)
    msg.pose.covariance = [0.01] * 36
    other = serialize_message(msg)
    yield 'other frame ids', other, False
    yield from ((f'other frame ids, {name}', data, refused) for name, data, refused in
                cases(other, *odometry_doubles(other), seed=1))


def torque_cases(valid):
    """Yield the cases of a torque command: the package's own form and one with a layout."""
    def refused(offset, value):
        return not math.isfinite(value)  # a finite torque is taken, and saturated

    yield from cases(valid, (20, 28), refused, stamped=False)
    msg = Float64MultiArray(data=[1.0, -1.0])
    msg.layout.dim = [MultiArrayDimension(label='wheels', size=2, stride=2)]
    laid_out = serialize_message(msg)
    yield 'laid out', laid_out, False
    yield from ((f'laid out, {name}', data, refused) for name, data, refused in
                cases(laid_out, (len(laid_out) - 16, len(laid_out) - 8), refused, stamped=False,
                      seed=2))
    yield 'three entries', serialize_message(Float64MultiArray(data=[1.0, 1.0, 1.0])), True
    yield 'no entries', serialize_message(Float64MultiArray(data=[])), True


def clock_cases(valid):
    yield from cases(valid)
