"""
Tracking laws: wheel torques that make the cart follow a reference cart (paper, section IV).

The paper's two-loop law: the inner loop cancels the Coriolis and constraint terms of the
decoupled dynamics (9), the outer loop injects a PD term on the error of q = (x, y, theta):

    tau = M_bar(q) u + C_bar(q, q_dot) q_dot + A_bar(q) lambda(q, q_dot)
    u   = k0 (q_r - q) + k1 (q_dot_r - q_dot)  [+ q_ddot_r, feed-forward, optional]

with the heading error wrapped to (-pi, pi]. Equivalently tau = psi(q) (M u + C q_dot +
A^T lambda), which is how it is evaluated here, in plain floats.
"""

import math


def wrap_angle(angle):
    """Wrap an angle to (-pi, pi]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def world_velocity(pose, twist):
    """q_dot = (x_dot, y_dot, theta_dot) from a pose and its REP-105 body twist (v_x, v_y, w)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return (twist[0] * c - twist[1] * s, twist[0] * s + twist[1] * c, twist[2])


class PaperLaw:
    """
    The paper's decoupling law (eqs. 9-12) with gains H0 = k0 I, H1 = k1 I.

    Parameters
    ----------
    params : CartParameters
        The controller's model of the cart (may differ from the plant).
    k0, k1 : float
        Position and velocity gains (1/s^2, 1/s).
    feedforward : bool
        Add the reference acceleration q_ddot_r to u (the paper omits it).
    """

    name = 'paper'

    def __init__(self, params, k0, k1, feedforward=False):
        self.params = params
        self.k0 = float(k0)
        self.k1 = float(k1)
        self.feedforward = bool(feedforward)

    def torque(self, q, q_dot, reference):
        """
        Wheel torques (tau_r, tau_l) in N m.

        Parameters
        ----------
        q, q_dot : sequence of float
            The cart's (x, y, theta) and its time derivative.
        reference : ReferenceSample
            The target pose, twist and acceleration.
        """
        p = self.params
        m, d, inertia = p.mass, p.com_offset, p.inertia
        q_r = reference.pose
        q_dot_r = world_velocity(q_r, reference.twist)
        e = (q_r[0] - q[0], q_r[1] - q[1], wrap_angle(q_r[2] - q[2]))
        u = [self.k0 * e[i] + self.k1 * (q_dot_r[i] - q_dot[i]) for i in range(3)]
        if self.feedforward:
            u = [u[i] + reference.acceleration[i] for i in range(3)]
        c, s = math.cos(q[2]), math.sin(q[2])
        w = q_dot[2]
        lam = -m * (q_dot[0] * c + q_dot[1] * s) * w
        # f = M u + C q_dot + A^T lambda, the generalised force the law asks for.
        f1 = m * u[0] + m * d * s * u[2] + m * d * w * w * c - s * lam
        f2 = m * u[1] - m * d * c * u[2] + m * d * w * w * s + c * lam
        f3 = m * d * s * u[0] - m * d * c * u[1] + inertia * u[2] - d * lam
        # tau = psi f: psi is the left inverse of E.
        along = 0.5 * p.wheel_radius * (c * f1 + s * f2)
        turn = 0.5 * p.wheel_radius * f3 / p.half_track
        return (along + turn, along - turn)


LAWS = {PaperLaw.name: PaperLaw}
