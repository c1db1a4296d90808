"""
Conversions between ROS messages and the math core's plain tuples.

Odometry follows REP-105: the pose of point c in ``odom``, the twist in the child frame
(linear.x = v, linear.y = d w, angular.z = w). Torques are std_msgs/Float64MultiArray with
data = [tau_right, tau_left], as ros2_control's effort forward-command controller takes.
"""

import math
from typing import Any, Sequence, Tuple

from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry

from tiny_decoupling.bags.cdr import OdometryReader

# (stamp_ns, (x, y, yaw), (v_x, v_y, w)): a planar odometry as the math core takes it.
Planar = Tuple[int, Tuple[float, float, float], Tuple[float, float, float]]


def deserialized(data: bytes, msg_type: Any) -> Any:
    """Return the ``msg_type`` message of serialized ``data``, or raise ValueError saying why."""
    from rclpy.serialization import deserialize_message

    # The serializer reads any encapsulation as CDR; the package takes CDR only.
    if data[:2] not in (b'\x00\x00', b'\x00\x01'):
        raise ValueError(f'{msg_type.__name__} is not CDR (encapsulation {data[:2].hex()!r})')
    try:
        return deserialize_message(data, msg_type)
    except Exception as error:  # the serializer raises its own, undocumented types
        raise ValueError(f'{msg_type.__name__} does not deserialize ({error})') from None


def check_stamp(stamp: Time, what: str) -> None:
    """Raise ValueError if ``stamp`` is no time: negative, or nanoseconds beyond a second."""
    if stamp.sec < 0 or stamp.nanosec >= 1_000_000_000:
        raise ValueError(f'{what} stamp ({stamp.sec} s, {stamp.nanosec} ns) is not a time')


def time_from_ns(nanoseconds: int) -> Time:
    """Return the builtin_interfaces/Time of an integer count of nanoseconds."""
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def ns_from_time(stamp: Time) -> int:
    """Return the integer nanoseconds of a builtin_interfaces/Time."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def fill_odometry(msg: Odometry, stamp: Time, pose: Sequence[float],
                  twist: Sequence[float]) -> Odometry:
    """
    Write a planar pose (x, y, theta) and body twist (v_x, v_y, w) into ``msg`` in place.

    Only the fields that change from step to step are touched, so one message object can be
    reused for every step; ``msg`` is returned.
    """
    msg.header.stamp = stamp
    position, orientation = msg.pose.pose.position, msg.pose.pose.orientation
    position.x, position.y = float(pose[0]), float(pose[1])
    half = 0.5 * pose[2]
    orientation.z, orientation.w = math.sin(half), math.cos(half)
    linear, angular = msg.twist.twist.linear, msg.twist.twist.angular
    linear.x, linear.y, angular.z = float(twist[0]), float(twist[1]), float(twist[2])
    return msg


def make_odometry(frame_id: str, child_frame_id: str) -> Odometry:
    """Return an Odometry message with its frames set, ready for :func:`fill_odometry`."""
    msg = Odometry()
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    return msg


def planar_from_odometry(msg: Odometry) -> Planar:
    """
    Return (stamp_ns, pose, twist) of an Odometry message, or raise ValueError saying why.

    The yaw is read from the quaternion of a planar pose; a quaternion that is not of unit
    length, or any non-finite field, is refused.
    """
    position, q = msg.pose.pose.position, msg.pose.pose.orientation
    linear, angular = msg.twist.twist.linear, msg.twist.twist.angular
    return planar_state(ns_from_time(msg.header.stamp), (position.x, position.y),
                        (q.x, q.y, q.z, q.w), (linear.x, linear.y, angular.z))


class PlanarReader:
    """
    :func:`planar_from_odometry` of the serialized Odometry messages of one topic.

    ``read`` does it in one call (OdometryReader.read_planar); the nodes hand that bound
    method on, for calling the reader itself costs more.
    """

    def __init__(self):
        self.read = OdometryReader().read_planar

    def __call__(self, data: bytes) -> Planar:
        """Return (stamp_ns, pose, twist) of serialized odometry, or raise ValueError."""
        return self.read(data)


def planar_state(stamp: int, position: Sequence[float], orientation: Sequence[float],
                 twist: Sequence[float]) -> Planar:
    """Return (stamp_ns, (x, y, yaw), twist) of odometry fields, or raise ValueError."""
    qx, qy, qz, qw = orientation
    # A NaN or an infinity in any field makes the sum non-finite (so would finite values
    # near 1e308, which no odometry has).
    if not math.isfinite(position[0] + position[1] + qx + qy + qz + qw + sum(twist)):
        raise ValueError('odometry has a non-finite field')
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f'odometry orientation is not a unit quaternion (norm {norm:.6g})')
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return stamp, (position[0], position[1], yaw), twist


def wheel_torques(data: Sequence[float]) -> Tuple[float, float]:
    """Return (tau_right, tau_left) of a command array, or raise ValueError saying why."""
    if len(data) != 2:
        raise ValueError(f'wheel torque array must have 2 entries, got {len(data)}')
    tau_right, tau_left = float(data[0]), float(data[1])
    if not (math.isfinite(tau_right) and math.isfinite(tau_left)):
        raise ValueError('wheel torque is not finite')
    return tau_right, tau_left
