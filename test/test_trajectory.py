"""Reference carts: every shape is a feasible cart motion, placed, unwrapped and trackable."""

from dataclasses import dataclass
import math

import numpy as np
import pytest

from tiny_decoupling.core.closed_loop import run_closed_loop
from tiny_decoupling.core.control import (
    IoLinearizationLaw, reference_acceleration, world_velocity, wrap_angle)
from tiny_decoupling.core.model import CartParameters, constraint_matrix
from tiny_decoupling.core.trajectory import (
    AxleCurve, Circle, FigureEight, Line, make_reference, ReferenceSample, SHAPES, Sinusoid)

POSES = [(0.0, 0.0, 0.0), (1.5, -2.0, 0.7), (-3.0, 4.0, -2.5), (0.2, 0.1, 3.1)]
COM_OFFSETS = [0.0, 0.3, 1.0]
VARIANTS = {
    'circle': [{'linear_velocity': 2.5, 'angular_velocity': 1.0},
               {'linear_velocity': -1.5, 'angular_velocity': 0.4}],
    'line': [{'linear_velocity': 2.5}, {'linear_velocity': -0.8}],
    'figure_eight': [{'size': 2.0, 'period': 20.0}, {'size': 0.5, 'period': 4.0}],
    'sinusoid': [{'linear_velocity': 1.0, 'amplitude': 0.5, 'period': 5.0},
                 {'linear_velocity': -2.0, 'amplitude': 1.5, 'period': 3.0}],
}
CASES = [pytest.param(shape, values, pose, d, id=f'{shape}{i}-pose{j}-d{d}')
         for shape in SHAPES for i, values in enumerate(VARIANTS[shape])
         for j, pose in enumerate(POSES) for d in COM_OFFSETS]
# Times to check at: the start, odd times, and late times (many laps, big arguments).
TIMES = [0.0, 0.37, 1.9, 4.2, 7.77, 13.0, 101.3, 2345.6]
# Central differences with step H: truncation error H^2/6 |q'''| < 1e-8 for these shapes,
# round-off about 1e-16 |q| / H < 1e-9 up to |q| ~ 6e3 m, so 1e-6 leaves a wide margin.
H = 1e-5
FD_TOLERANCE = 1e-6


def build(shape, values, pose, d):
    """Build the reference of one case."""
    return make_reference(shape, initial_pose=pose, com_offset=d, **values)


def start_heading(shape, values, pose):
    """Where each shape heads at t = 0, by its definition."""
    theta0 = pose[2]
    if shape == 'figure_eight':
        return theta0 + math.pi / 4
    if shape == 'sinusoid':
        v = values['linear_velocity']
        slope = 2 * math.pi * values['amplitude'] / values['period']
        return theta0 + (math.atan2(slope, v) if v > 0 else math.atan2(-slope, -v))
    return theta0


def axle(sample, d):
    """Return the axle centre of a reference cart, d behind its point c."""
    x, y, theta = sample.pose
    return np.array([x - d * math.cos(theta), y - d * math.sin(theta)])


@pytest.mark.parametrize('shape, values, pose, d', CASES)
def test_point_c_starts_at_the_initial_pose(shape, values, pose, d):
    sample = build(shape, values, pose, d).sample(0.0)
    assert isinstance(sample, ReferenceSample)
    assert sample.pose[:2] == pytest.approx(pose[:2], abs=1e-12)
    assert sample.pose[2] == pytest.approx(start_heading(shape, values, pose), abs=1e-12)


@pytest.mark.parametrize('shape, values, pose, d', CASES)
def test_reference_is_a_feasible_cart_motion(shape, values, pose, d):
    """A(q_r) q_dot_r = 0 exactly, and the twist has the cart's form (v, d w, w)."""
    reference = build(shape, values, pose, d)
    constraint = CartParameters(com_offset=d)
    for t in TIMES:
        sample = reference.sample(t)
        assert all(isinstance(value, float) for value in (*sample.pose, *sample.twist,
                                                          *sample.acceleration))
        q_dot = world_velocity(sample.pose, sample.twist)
        assert (constraint_matrix(sample.pose, constraint) @ q_dot)[0] == pytest.approx(
            0.0, abs=1e-9)
        assert sample.twist[1] == pytest.approx(d * sample.twist[2], abs=1e-15)


@pytest.mark.parametrize('shape, values, pose, d', CASES)
def test_twist_matches_finite_differences_of_the_pose(shape, values, pose, d):
    reference = build(shape, values, pose, d)
    for t in TIMES:
        sample = reference.sample(t)
        ahead, behind = reference.sample(t + H).pose, reference.sample(t - H).pose
        rate = (np.array(ahead) - np.array(behind)) / (2 * H)
        np.testing.assert_allclose(world_velocity(sample.pose, sample.twist), rate, rtol=0,
                                   atol=FD_TOLERANCE)


@pytest.mark.parametrize('shape, values, pose, d', CASES)
def test_acceleration_matches_finite_differences_of_the_world_velocity(shape, values, pose, d):
    reference = build(shape, values, pose, d)

    def velocity(t):
        sample = reference.sample(t)
        return np.array(world_velocity(sample.pose, sample.twist))

    for t in TIMES:
        rate = (velocity(t + H) - velocity(t - H)) / (2 * H)
        np.testing.assert_allclose(reference.sample(t).acceleration, rate, rtol=0,
                                   atol=FD_TOLERANCE)


@pytest.mark.parametrize('shape, values, pose, d', CASES)
def test_the_acceleration_is_recovered_from_two_twists_a_period_apart(shape, values, pose, d):
    """
    Recover q_ddot_r from twists alone, as the controller does: exact or first order.

    Its q_ddot_r from the twist now and one period earlier is exact where the body twist is
    constant (circle, line) and first order in the period elsewhere (a tenth of the period,
    a tenth of the error).
    """
    reference = build(shape, values, pose, d)

    def error(t, period):
        sample = reference.sample(t)
        recovered = reference_acceleration(sample.pose, sample.twist,
                                           reference.sample(t - period).twist, period)
        return np.max(np.abs(np.subtract(recovered, sample.acceleration)))

    for t in TIMES[1:]:
        coarse, fine = error(t, 1e-3), error(t, 1e-4)
        if shape in ('circle', 'line'):
            assert coarse < 1e-9 and fine < 1e-9
        else:
            assert coarse < 0.05
            assert fine == pytest.approx(coarse / 10, rel=0.2, abs=1e-9)
    # With no earlier twist (the first reference) the rates are taken as zero: still exact
    # for a constant twist.
    if shape in ('circle', 'line'):
        sample = reference.sample(1.9)
        np.testing.assert_allclose(reference_acceleration(sample.pose, sample.twist, None, 0.0),
                                   sample.acceleration, rtol=0, atol=1e-12)


@pytest.mark.parametrize('shape, values', [(shape, values) for shape in SHAPES
                                           for values in VARIANTS[shape]])
@pytest.mark.parametrize('theta0', [0.0, 3.1, -3.1])
def test_heading_is_continuous_over_a_long_run(shape, values, theta0):
    """
    No 2 pi jumps over 500 s: each 10 ms step turns by what w says, and nothing drifts.

    With theta0 = +-3.1 every shape starts next to the atan2 branch cut at +-pi; the figure
    eight's heading spans 3 pi / 2, so it crosses the cut whatever theta0 is. The step
    tolerance bounds the trapezoidal rule's error, dt^3 / 12 max|theta_dddot| (2e-5 rad for
    the fast figure eight); a jump would be off by 2 pi.
    """
    reference = build(shape, values, (0.5, -0.5, theta0), 1.0)
    dt = 0.01
    times = dt * np.arange(50001)
    samples = [reference.sample(t) for t in times.tolist()]  # floats: faster than np.float64
    heading = np.array([sample.pose[2] for sample in samples])
    rate = np.array([sample.twist[2] for sample in samples])
    turning = 0.5 * dt * (rate[1:] + rate[:-1])  # trapezoidal rule, step by step
    np.testing.assert_allclose(np.diff(heading), turning, rtol=0, atol=1e-4)
    if shape == 'circle':
        np.testing.assert_allclose(heading, theta0 + values['angular_velocity'] * times,
                                   rtol=0, atol=1e-12)
    else:  # no net turning: the heading stays in the band it sweeps in the first lap
        first_lap = heading[:int(round(values.get('period', 1.0) / dt)) + 1]
        assert first_lap.min() - 1e-9 <= heading.min()
        assert heading.max() <= first_lap.max() + 1e-9
        if shape == 'figure_eight':
            assert np.ptp(first_lap) == pytest.approx(1.5 * math.pi, abs=1e-3)


@pytest.mark.parametrize('pose', POSES)
@pytest.mark.parametrize('d', COM_OFFSETS)
@pytest.mark.parametrize('speed', [2.5, -0.8])
def test_line_drives_straight_forwards_or_backwards(pose, d, speed):
    """A negative speed backs the cart along its heading: v < 0, no flip of the heading."""
    line = Line(speed, pose, d)
    for t in TIMES:
        sample = line.sample(t)
        assert sample.pose[2] == pose[2]
        assert sample.twist == (speed, 0.0, 0.0)
        assert sample.acceleration == pytest.approx((0.0, 0.0, 0.0), abs=1e-15)
        expected = np.array(pose[:2]) + speed * t * np.array([math.cos(pose[2]),
                                                              math.sin(pose[2])])
        np.testing.assert_allclose(sample.pose[:2], expected, rtol=1e-13, atol=1e-12)
        # The paper's Circle with w = 0 is the same motion.
        circle = Circle(speed, 0.0, pose, d).sample(t)
        np.testing.assert_allclose(sample.pose, circle.pose, rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize('speed', [1.0, -2.0])
def test_sinusoid_of_no_amplitude_is_a_line(speed):
    pose = (1.0, 2.0, 0.4)
    sinusoid, line = Sinusoid(speed, 0.0, 3.0, pose, 0.5), Line(speed, pose, 0.5)
    for t in TIMES:
        a, b = sinusoid.sample(t), line.sample(t)
        np.testing.assert_allclose(a.pose, b.pose, rtol=1e-13, atol=1e-12)
        assert a.twist == pytest.approx(b.twist, abs=1e-15)


@pytest.mark.parametrize('pose', POSES)
@pytest.mark.parametrize('d', COM_OFFSETS)
@pytest.mark.parametrize('speed', [1.0, -2.0])
def test_sinusoid_has_its_amplitude_and_wavelength(pose, d, speed):
    sinusoid = Sinusoid(speed, 0.7, 4.0, pose, d)
    rotation = np.array([[math.cos(pose[2]), math.sin(pose[2])],
                         [-math.sin(pose[2]), math.cos(pose[2])]])  # world to local frame
    start = axle(sinusoid.sample(0.0), d)
    times = np.linspace(0.0, 4.0, 401)
    local = np.array([rotation @ (axle(sinusoid.sample(t), d) - start) for t in times])
    np.testing.assert_allclose(local[:, 0], speed * times, atol=1e-12)
    np.testing.assert_allclose(local[:, 1], 0.7 * np.sin(2 * math.pi * times / 4.0), atol=1e-12)
    assert all(sinusoid.sample(t).twist[0] * speed >= speed ** 2 - 1e-12 for t in times)


@pytest.mark.parametrize('pose', POSES)
@pytest.mark.parametrize('d', COM_OFFSETS)
@pytest.mark.parametrize('size, period', [(2.0, 20.0), (0.5, 4.0)])
def test_figure_eight_closes_after_one_period_and_has_its_size(pose, d, size, period):
    eight = FigureEight(size, period, pose, d)
    for laps in (1, 2, 7):
        first, later = eight.sample(0.3), eight.sample(0.3 + laps * period)
        np.testing.assert_allclose(later.pose, first.pose, rtol=0, atol=1e-9)
        np.testing.assert_allclose(later.twist, first.twist, rtol=0, atol=1e-9)
        np.testing.assert_allclose(later.acceleration, first.acceleration, rtol=0, atol=1e-9)
    # In the local frame the axle runs on (size sin W t, size/2 sin 2 W t), from the crossing.
    rotation = np.array([[math.cos(pose[2]), math.sin(pose[2])],
                         [-math.sin(pose[2]), math.cos(pose[2])]])
    start = axle(eight.sample(0.0), d)
    times = np.linspace(0.0, period, 801)  # hits W t = k pi / 4 exactly
    local = np.array([rotation @ (axle(eight.sample(t), d) - start) for t in times])
    assert local[:, 0].max() == pytest.approx(size, rel=1e-12)
    assert local[:, 0].min() == pytest.approx(-size, rel=1e-12)
    assert local[:, 1].max() == pytest.approx(size / 2, rel=1e-12)
    assert local[:, 1].min() == pytest.approx(-size / 2, rel=1e-12)
    np.testing.assert_allclose(local[[0, 400, 800]], 0.0, atol=1e-12)  # the crossing


@pytest.mark.parametrize('shape', SHAPES)
def test_make_reference_builds_each_shape_and_ignores_other_keys(shape):
    node_values = {'shape': shape, 'linear_velocity': 2, 'angular_velocity': 0.5, 'size': 3,
                   'period': 10, 'amplitude': 1, 'initial_pose': [1, 2, 3], 'com_offset': 0.5,
                   'path_duration': 0.0, 'frame_id': 'odom', 'wait_for_recorder': False}
    reference = make_reference(shape, **node_values)
    expected = {
        'circle': Circle(2.0, 0.5, (1.0, 2.0, 3.0), 0.5),
        'line': Line(2.0, (1.0, 2.0, 3.0), 0.5),
        'figure_eight': FigureEight(3.0, 10.0, (1.0, 2.0, 3.0), 0.5),
        'sinusoid': Sinusoid(2.0, 1.0, 10.0, (1.0, 2.0, 3.0), 0.5),
    }[shape]
    assert reference == expected
    assert type(reference.initial_pose) is tuple
    hash(reference)
    assert make_reference(shape) == type(expected)()  # parameters not given: the defaults


@pytest.mark.parametrize('shape, values, message', [
    ('square', {}, 'shape must be one of circle, line, figure_eight, sinusoid'),
    ('figure_eight', {'size': 0.0}, 'size of FigureEight must be a finite number > 0'),
    ('figure_eight', {'size': -2.0}, 'size'),
    ('figure_eight', {'size': math.inf}, 'size'),
    ('figure_eight', {'period': 0.0}, 'period of FigureEight must be a finite number > 0'),
    ('sinusoid', {'period': math.nan}, 'period of Sinusoid must be a finite number > 0'),
    ('sinusoid', {'amplitude': -0.1}, 'amplitude of Sinusoid must be a finite number >= 0'),
    ('sinusoid', {'linear_velocity': 0.0}, 'linear_velocity of Sinusoid must be a finite '
                                           'number != 0'),
    ('line', {'linear_velocity': 0.0}, 'linear_velocity of Line must be a finite number != 0'),
    ('line', {'linear_velocity': -math.inf}, 'linear_velocity of Line'),
    ('line', {'com_offset': -1.0}, 'com_offset of Line must be a finite number >= 0'),
    ('circle', {'com_offset': -0.5}, 'com_offset of Circle must be a finite number >= 0'),
    ('circle', {'angular_velocity': math.nan}, 'angular_velocity of Circle must be a finite'),
    ('circle', {'linear_velocity': 'fast'}, 'linear_velocity of Circle'),
    ('circle', {'initial_pose': (0.0, 0.0)}, 'initial_pose must be 3 finite numbers'),
    ('sinusoid', {'initial_pose': (0.0, math.nan, 0.0)}, 'initial_pose must be 3 finite'),
    ('line', {'initial_pose': None}, 'initial_pose must be 3 finite numbers'),
])
def test_bad_values_are_refused_naming_the_parameter(shape, values, message):
    with pytest.raises(ValueError, match=message):
        make_reference(shape, **values)


@pytest.mark.parametrize('build_bad', [
    lambda: FigureEight(size=0.0), lambda: FigureEight(period=-1.0),
    lambda: Sinusoid(amplitude=-1.0), lambda: Line(0.0), lambda: Line(com_offset=math.nan)])
def test_shapes_check_their_fields_when_built_directly(build_bad):
    with pytest.raises(ValueError):
        build_bad()


def test_circle_is_left_as_it_was():
    """make_reference validates a circle, but Circle itself still takes what it took."""
    assert Circle().sample(1.0) == Circle(2.5, 1.0, (0.0, 0.0, 0.0), 1.0).sample(1.0)
    assert Circle(1.0, 1.0, [0, 0, 0], -1.0).sample(0.0).pose == pytest.approx((0.0, 0.0, 0.0))


# The building block, with curves of the tests' own.

@dataclass(frozen=True)
class CircleCurve(AxleCurve):
    """A circle of the axle as a curve: a = (R sin w t, R (1 - cos w t)), R = v / w."""

    linear_velocity: float = 2.5
    angular_velocity: float = 1.0
    initial_pose: tuple = (0.0, 0.0, 0.0)
    com_offset: float = 1.0
    reversing: bool = False

    @property
    def velocity_period(self):
        return 2 * math.pi / abs(self.angular_velocity)

    def axle(self, t):
        v, w = self.linear_velocity, self.angular_velocity
        s, c = math.sin(w * t), math.cos(w * t)
        return (v / w * s, v / w * (1 - c), v * c, v * s, -v * w * s, v * w * c,
                -v * w * w * c, -v * w * w * s)


@dataclass(frozen=True)
class Spiral(AxleCurve):
    """An Archimedean spiral a = (t cos t, t sin t): not periodic; heading t + atan(t)."""

    initial_pose: tuple = (0.0, 0.0, 0.0)
    com_offset: float = 1.0

    def axle(self, t):
        s, c = math.sin(t), math.cos(t)
        return (t * c, t * s, c - t * s, s + t * c, -2 * s - t * c, 2 * c - t * s,
                -3 * c + t * s, -3 * s - t * c)


@dataclass(frozen=True)
class Stopping(AxleCurve):
    """a = ((t - 1)^3, 0): the axle stops at t = 1."""

    initial_pose: tuple = (0.0, 0.0, 0.0)
    com_offset: float = 1.0

    def axle(self, t):
        return ((t - 1) ** 3, 0.0, 3 * (t - 1) ** 2, 0.0, 6 * (t - 1), 0.0, 6.0, 0.0)


@pytest.mark.parametrize('v, w', [(2.5, 1.0), (1.0, -3.0), (0.2, 7.0)])
@pytest.mark.parametrize('pose', POSES)
def test_curve_of_a_circle_is_the_papers_circle(v, w, pose):
    """
    Placement and the unwrapped heading over many laps (it turns 2 pi every period).

    Driven forwards it is Circle(v, w); driven backwards (v < 0 in Circle) it is the same
    curve with ``reversing`` set, whose heading is that of -a_dot.
    """
    for circle, curve in [(Circle(v, w, pose, 0.7), CircleCurve(v, w, pose, 0.7)),
                          (Circle(-v, w, pose, 0.7), CircleCurve(-v, w, pose, 0.7, True))]:
        for t in [*TIMES, 1e4 + 0.123]:
            expected, sample = circle.sample(t), curve.sample(t)
            np.testing.assert_allclose(sample.pose, expected.pose, rtol=1e-11, atol=1e-9)
            np.testing.assert_allclose(sample.twist, expected.twist, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(sample.acceleration, expected.acceleration, rtol=1e-11,
                                       atol=1e-9)


def test_heading_of_a_curve_without_a_period_is_tracked_from_the_start():
    spiral = Spiral((1.0, -1.0, 0.5), 0.4)
    for t in [0.0, 0.5, 3.0, 10.0, 31.4, 100.0, 250.0]:
        assert spiral.sample(t).pose[2] == pytest.approx(0.5 + t + math.atan(t), abs=1e-9)
    assert spiral.sample(-4.0).pose[2] == pytest.approx(0.5 - 4.0 - math.atan(4.0), abs=1e-9)


def test_a_curve_whose_axle_stops_is_refused_where_it_stops():
    stopping = Stopping()
    assert stopping.sample(0.5).pose[2] == 0.0
    with pytest.raises(ValueError, match='a_dot = 0 are not allowed'):
        stopping.sample(1.0)


# Closed loop: the cart of the paper's experiment made physical (I = 15 > m d^2 = 10) with
# the input-output linearization law tracks every shape.

CART = CartParameters(inertia=15.0)
TRACKED = [
    Circle(), Line(), FigureEight(), Sinusoid(),
    FigureEight(1.0, 5.0, (1.0, -2.0, 1.0)), Sinusoid(3.0, 1.5, 3.0, (0.0, 1.0, -0.5)),
]
REVERSING = [Circle(-2.5, 1.0), Line(-2.5), Line(-0.5, (1.0, 2.0, 0.5)), Sinusoid(-1.0)]


def track(reference):
    """20 s at 1 ms from the reference's start offset by (0.1, 0.2) m, at rest."""
    law = IoLinearizationLaw(CART, 1000.0, 100.0, feedforward=True)
    x, y, theta = reference.sample(0.0).pose
    result = run_closed_loop(CART, law, reference, (x + 0.1, y + 0.2, theta, 0.0, 0.0),
                             1e-3, 20.0)
    assert not result.diverged, result.reason
    heading_error = abs(wrap_angle(result.reference[-1, 2] - result.state[-1, 2]))
    return result.position_error[-1], heading_error


@pytest.mark.parametrize('reference', TRACKED, ids=repr)
def test_io_linearization_law_tracks_every_shape(reference):
    """Measured final position errors: 4e-15 m (circle) to 4e-6 m (the fast figure eight)."""
    position_error, heading_error = track(reference)
    assert position_error < 1e-3
    assert heading_error < 1e-3


@pytest.mark.parametrize('reference', REVERSING, ids=repr)
def test_a_reversing_reference_is_tracked_by_a_cart_that_turns_around(reference):
    """
    Point c still tracks, but backing up is the unstable branch of the heading dynamics.

    The law leaves the heading as internal dynamics, d theta_dot = |p_dot| sin(phi - theta)
    with phi the direction p_dot of point c: theta = phi (driving forwards) is stable and
    theta = phi + pi (backing up) unstable. So the cart follows a reversing reference's
    point c driving forwards, turned round (heading error about pi, 2.4-2.5 rad where the
    reference turns and point c moves sideways too).
    """
    position_error, heading_error = track(reference)
    assert position_error < 1e-3
    assert heading_error > 2.0
