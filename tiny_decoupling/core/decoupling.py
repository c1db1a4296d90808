"""
The decoupled form of the equation of motion (paper, section III, Theorem 1), as printed.

psi(q) is the Moore-Penrose left inverse of the input matrix E(q) (psi E = I_2). Multiplying
(5) by psi gives (9): M_bar q_ddot + C_bar q_dot + A_bar lambda = tau, with M_bar = psi M,
C_bar = psi C, A_bar = psi A^T. M_bar is 2x3; its pseudo-inverse M_bar^+ is given in closed
form. The paper's printed M_bar^+ has a typo in the denominator of its first two rows: it is
m rho (I^2 + d^2 m^2), not I d^2 m rho + d^2 m^3 rho (the third row is right).

These are the paper's forms, used only by the tests: they check them against psi times the
matrices of :mod:`tiny_decoupling.core.model` and ``numpy.linalg.pinv``, and the fast form
the controller runs, :meth:`tiny_decoupling.core.control.PaperLaw.torque`, against them.
"""

from collections.abc import Sequence
import math

import numpy as np

from tiny_decoupling.core.model import CartParameters

__all__ = ['a_bar', 'c_bar', 'm_bar', 'm_bar_pinv', 'psi']


def psi(q: Sequence[float], params: CartParameters) -> np.ndarray:
    """Return the left inverse of E(q), (rho/2) [[cos, sin, 1/R], [cos, sin, -1/R]]."""
    c, s, r = math.cos(q[2]), math.sin(q[2]), params.half_track
    return 0.5 * params.wheel_radius * np.array([[c, s, 1.0 / r], [c, s, -1.0 / r]])


def m_bar(q: Sequence[float], params: CartParameters) -> np.ndarray:
    """
    Return M_bar(q) = psi M, 2x3, in the closed form printed in the paper.

    See Also
    --------
    tiny_decoupling.core.control.PaperLaw.torque : the law M_bar u + C_bar q_dot +
        A_bar lambda, inlined.

    """
    m, d, inertia = params.mass, params.com_offset, params.inertia
    rho, r = params.wheel_radius, params.half_track
    c, s = math.cos(q[2]), math.sin(q[2])
    return np.array([
        [m * rho * c / 2 + d * m * rho * s / (2 * r), m * rho * s / 2 - d * m * rho * c / (2 * r),
         inertia * rho / (2 * r)],
        [m * rho * c / 2 - d * m * rho * s / (2 * r), m * rho * s / 2 + d * m * rho * c / (2 * r),
         -inertia * rho / (2 * r)],
    ])


def c_bar(q: Sequence[float], q_dot: Sequence[float], params: CartParameters) -> np.ndarray:
    """Return C_bar(q, q_dot) = psi C, 2x3: only its last column, d m rho w / 2, is non-zero."""
    entry = params.com_offset * params.mass * params.wheel_radius * q_dot[2] / 2
    return np.array([[0.0, 0.0, entry], [0.0, 0.0, entry]])


def a_bar(q: Sequence[float], params: CartParameters) -> np.ndarray:
    """Return A_bar(q) = psi A^T, 2x1: (-d rho / 2R, d rho / 2R)."""
    entry = params.com_offset * params.wheel_radius / (2 * params.half_track)
    return np.array([[-entry], [entry]])


def m_bar_pinv(q: Sequence[float], params: CartParameters) -> np.ndarray:
    """
    Return M_bar^+(q), 3x2, the closed form of the paper with its denominator corrected.

    Rows 1-2: ((I^2 + d^2 m^2) cos theta +/- d m^2 R sin theta) / (m rho (I^2 + d^2 m^2)) and
    the matching sin/cos pair; row 3: +/- I R / (rho (I^2 + d^2 m^2)).
    """
    m, d, inertia = params.mass, params.com_offset, params.inertia
    rho, r = params.wheel_radius, params.half_track
    c, s = math.cos(q[2]), math.sin(q[2])
    k = inertia ** 2 + d ** 2 * m ** 2
    den = m * rho * k
    return np.array([
        [(k * c + d * m ** 2 * r * s) / den, (k * c - d * m ** 2 * r * s) / den],
        [(k * s - d * m ** 2 * r * c) / den, (k * s + d * m ** 2 * r * c) / den],
        [inertia * r / (rho * k), -inertia * r / (rho * k)],
    ])
