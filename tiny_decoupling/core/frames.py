"""
The two points of a cart that odometry may describe: its axle centre and the paper's point c.

REP-105's ``base_link`` of a differential drive (what diff_drive_controller reports) is at
the axle centre; the paper's q = (x, y, theta) is point c, ``com_offset`` = d ahead of it:

    p_c = p_axle + d (cos theta, sin theta)

The heading is the same at both. In the cart's own frame the axle moves with (v, 0, w) and
point c with (v, d w, w): it moves sideways when the cart turns. No ROS here.
"""

import math
from typing import Sequence, Tuple

POINTS = ('c', 'axle')

Pose = Tuple[float, float, float]
Twist = Tuple[float, float, float]


def point_c_from_axle(pose: Sequence[float], twist: Sequence[float],
                      com_offset: float) -> Tuple[Pose, Twist]:
    """Return the pose and body twist of point c, from those of the axle centre."""
    x, y, theta = pose
    v, _, w = twist
    return ((x + com_offset * math.cos(theta), y + com_offset * math.sin(theta), theta),
            (v, com_offset * w, w))


def axle_from_point_c(pose: Sequence[float], twist: Sequence[float],
                      com_offset: float) -> Tuple[Pose, Twist]:
    """Return the pose and body twist of the axle centre, from those of point c."""
    x, y, theta = pose
    v, _, w = twist
    return ((x - com_offset * math.cos(theta), y - com_offset * math.sin(theta), theta),
            (v, 0.0, w))


def to_point_c(point: str, pose: Sequence[float], twist: Sequence[float],
               com_offset: float) -> Tuple[Pose, Twist]:
    """Return point c's pose and twist of odometry that describes ``point`` ('c' or 'axle')."""
    if point == 'axle':
        return point_c_from_axle(pose, twist, com_offset)
    return tuple(pose), tuple(twist)


def from_point_c(point: str, pose: Sequence[float], twist: Sequence[float],
                 com_offset: float) -> Tuple[Pose, Twist]:
    """Return the pose and twist of ``point`` ('c' or 'axle') from point c's."""
    if point == 'axle':
        return axle_from_point_c(pose, twist, com_offset)
    return tuple(pose), tuple(twist)
