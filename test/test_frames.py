"""The axle centre (REP-105 base_link) and point c: one cart, two points, converted exactly."""

import math

import numpy as np
import pytest

from tiny_decoupling.core.closed_loop import run_closed_loop
from tiny_decoupling.core.control import PaperLaw
from tiny_decoupling.core.frames import (
    axle_from_point_c, from_point_c, point_c_from_axle, to_point_c)
from tiny_decoupling.core.model import CartParameters
from tiny_decoupling.core.trajectory import Circle


def test_point_c_is_com_offset_ahead_of_the_axle_along_the_heading():
    pose, twist = point_c_from_axle((1.0, 2.0, math.pi / 2), (0.5, 0.0, 0.2), 0.3)
    assert pose == pytest.approx((1.0, 2.3, math.pi / 2))
    assert twist == (0.5, 0.3 * 0.2, 0.2)


@pytest.mark.parametrize('point', ['c', 'axle'])
def test_the_conversions_undo_each_other(point):
    pose, twist = (0.4, -1.2, 2.9), (1.5, 0.6, 0.75)  # point c's, d = 0.8
    there = from_point_c(point, pose, twist, 0.8)
    back = to_point_c(point, *there, 0.8)
    np.testing.assert_allclose(back[0], pose, atol=1e-15)
    np.testing.assert_allclose(back[1], twist, atol=1e-15)


def test_the_axle_of_a_simulated_cart_has_no_sideways_velocity():
    """The axle's world velocity is along the heading: base_link's twist is (v, 0, w)."""
    cart = CartParameters(mass=20.0, inertia=4.0, com_offset=0.3)
    run = run_closed_loop(cart, PaperLaw(cart, 100.0, 20.0), Circle(com_offset=0.3),
                          (0.1, 1.0, 0.0, 0.0, 0.0), 1e-3, 2.0)
    axle = np.array([axle_from_point_c(state[:3], (state[3], 0.0, state[4]), 0.3)[0]
                     for state in run.state])
    velocity = np.gradient(axle[:, :2], 1e-3, axis=0)[5:-5]
    heading = axle[5:-5, 2]
    sideways = -velocity[:, 0] * np.sin(heading) + velocity[:, 1] * np.cos(heading)
    assert np.max(np.abs(sideways)) < 1e-3
