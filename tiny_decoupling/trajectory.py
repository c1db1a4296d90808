"""
Reference carts: where the target is at time t, how fast it moves, and how it accelerates.

A reference sample is the target's pose q_r = (x, y, theta), its twist in its own frame
(v_x, v_y, w) as a REP-105 odometry twist, and its world-frame acceleration q_ddot_r (for
feed-forward). No ROS here.
"""

from dataclasses import dataclass
import math


@dataclass(frozen=True)
class ReferenceSample:
    """One sample of the reference cart."""

    pose: tuple          # (x, y, theta) in m, m, rad
    twist: tuple         # (v_x, v_y, w) in the reference's frame, m/s, m/s, rad/s
    acceleration: tuple  # (x_ddot, y_ddot, theta_ddot) in the world frame


@dataclass(frozen=True)
class Circle:
    """
    The paper's reference cart: constant forward speed v and yaw rate w (a line if w = 0).

    The reference is a cart of the same kind as the tracked one: its pose is that of its
    point c, ``com_offset`` ahead of its axle, so its motion obeys the same no-side-slip
    constraint. The axle centre runs on a circle of radius v/w (paper fig. 3: v = 2.5 m/s,
    w = 1 rad/s, radius 2.5 m); point c on a concentric circle of radius sqrt((v/w)^2 + d^2).
    """

    linear_velocity: float = 2.5
    angular_velocity: float = 1.0
    initial_pose: tuple = (0.0, 0.0, 0.0)
    com_offset: float = 1.0

    def sample(self, t):
        """The reference at time t (s)."""
        x0, y0, th0 = self.initial_pose
        v, w, d = self.linear_velocity, self.angular_velocity, self.com_offset
        th = th0 + w * t
        c, s = math.cos(th), math.sin(th)
        # Axle centre, then point c ahead of it.
        if abs(w) > 1e-12:
            ax = x0 - d * math.cos(th0) + v / w * (s - math.sin(th0))
            ay = y0 - d * math.sin(th0) - v / w * (c - math.cos(th0))
        else:
            ax = x0 - d * c + v * t * c
            ay = y0 - d * s + v * t * s
        return ReferenceSample(
            pose=(ax + d * c, ay + d * s, th),
            twist=(v, d * w, w),
            acceleration=(-v * w * s - d * w * w * c, v * w * c - d * w * w * s, 0.0),
        )
