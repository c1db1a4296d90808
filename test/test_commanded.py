"""The references driven from outside (velocity commands, paths), without ROS."""

import math
import time
import warnings

import numpy as np
import pytest

from tiny_decoupling.core import path_curve
from tiny_decoupling.core.commanded import MotionLimits, TwistReference
from tiny_decoupling.core.control import wrap_angle
from tiny_decoupling.core.path_curve import (
    Blend, MAX_LENGTH, MAX_PARTS, MAX_POINTS, path_points, path_spline, path_splines, Spline)
from tiny_decoupling.core.path_following import PathReference, waypoints_from_parameter

D = 1.0
DT = 1e-3
TOLERANCE = 1e-9  # relative slack on a limit, for rounding


def states(reference, times):
    """Return the axle's states at ``times`` as an array of (x, y, theta, v, w), sampled."""
    rows = []
    for t in times:
        reference.sample(t)
        s = reference.state(t)
        rows.append((s.x, s.y, s.theta, s.v, s.w))
    return np.array(rows)


def assert_within_limits(motion, limits, dt=DT):
    """Assert |v|, |w| and their finite-difference rates keep the limits."""
    v, w = motion[:, 3], motion[:, 4]
    assert np.abs(v).max() <= limits.max_linear_velocity * (1 + TOLERANCE)
    assert np.abs(w).max() <= limits.max_angular_velocity * (1 + TOLERANCE)
    assert np.abs(np.diff(v)).max() / dt <= limits.max_linear_acceleration * (1 + 1e-6)
    assert np.abs(np.diff(w)).max() / dt <= limits.max_angular_acceleration * (1 + 1e-6)


def assert_continuous(motion, limits, dt=DT):
    """Assert no jump between samples dt apart: pose by at most v dt, heading by w dt."""
    steps = np.hypot(*np.diff(motion[:, :2], axis=0).T)
    assert steps.max() <= limits.max_linear_velocity * dt * (1 + 1e-6)
    assert np.abs(np.diff(motion[:, 2])).max() <= limits.max_angular_velocity * dt * (1 + 1e-6)


# Velocity commands.

def commanded_circle(period=0.05, duration=6.0, end=8.0):
    """Return the reference and its axle at every ms: (0.8 m/s, 0.4 rad/s) for ``duration``."""
    reference = TwistReference(MotionLimits(), 0.5, (0.0, 0.0, 0.0), D)
    rows, every = [], int(round(period / DT))
    for k in range(int(round(end / DT)) + 1):
        t = k * DT
        if k % every == 0 and t < duration - 1e-9:
            reference.command(t, 0.8, 0.4)
        reference.sample(t)
        s = reference.state(t)
        rows.append((t, s.x, s.y, s.theta, s.v, s.w))
    return reference, np.array(rows)


def test_a_held_command_drives_a_circle_of_radius_v_over_w_and_stops_after_the_timeout():
    _, rows = commanded_circle()
    t, motion = rows[:, 0], rows[:, 1:]
    limits = MotionLimits()
    # The axle starts d behind point c (at the origin), heading 0: the circle's centre is
    # 2 m to its left, at (-1, 2).
    radius = np.hypot(motion[:, 0] + 1.0, motion[:, 1] - 2.0)
    # Acceleration phase: v and w ramp together (0.8 s at the linear limit), so the radius
    # is the command's from the start.
    np.testing.assert_allclose(radius, 2.0, atol=1e-9)
    reached = t[np.argmax(motion[:, 3] >= 0.8)]
    assert reached == pytest.approx(0.8, abs=DT)
    cruise = (t >= 0.8) & (t <= 6.45)
    assert np.abs(motion[cruise, 3:] - (0.8, 0.4)).max() < 1e-12
    # The last command came at 5.95 s: held until 6.45 s (cmd_vel_timeout), then to rest in
    # 0.8 s at the deceleration limit.
    assert motion[t <= 6.45 + 1e-9][-1, 3] == pytest.approx(0.8)
    stopped = t[np.argmax((t > 6.0) & (motion[:, 3] == 0.0))]
    assert stopped == pytest.approx(7.25, abs=DT)
    assert (motion[t >= 7.25 - 1e-9, 3:] == 0.0).all()
    assert_within_limits(motion, limits)
    assert_continuous(motion, limits)


def test_the_sample_is_point_c_of_a_feasible_cart():
    # Fewer commands than the plans a reference keeps, so that all of the run is previewed.
    reference, rows = commanded_circle(period=0.5, duration=3.0, end=4.5)
    times = np.arange(0.0, 4.5, 0.01)
    samples = [reference.sample(t) for t in times]
    poses = np.array([s.pose for s in samples])
    np.testing.assert_allclose(
        poses[:, :2], states(reference, times)[:, :2]
        + D * np.column_stack((np.cos(poses[:, 2]), np.sin(poses[:, 2]))), atol=1e-12)
    assert_point_c_kinematics(reference, times)


def assert_point_c_kinematics(reference, times, h=1e-5):
    """Assert twist and acceleration of point c match central differences of its motion."""
    for t in times[1:-1]:
        before, now, after = (reference.preview(t + dt) for dt in (-h, 0.0, h))
        theta = now.pose[2]
        c, s = math.cos(theta), math.sin(theta)
        # Where the acceleration steps (a phase starts) a central difference straddles it.
        if np.abs(np.array(after.acceleration) - before.acceleration).max() > 1e-6:
            continue
        velocity = (np.array(after.pose) - np.array(before.pose)) / (2 * h)
        v, lateral, w = now.twist
        np.testing.assert_allclose(velocity, (v * c - lateral * s, v * s + lateral * c, w),
                                   atol=1e-8)
        world = [np.array((x.twist[0] * math.cos(x.pose[2]) - x.twist[1] * math.sin(x.pose[2]),
                           x.twist[0] * math.sin(x.pose[2]) + x.twist[1] * math.cos(x.pose[2]),
                           x.twist[2])) for x in (before, after)]
        np.testing.assert_allclose((world[1] - world[0]) / (2 * h), now.acceleration,
                                   atol=1e-6)


def test_the_same_commands_give_the_same_samples_however_sampled():
    first, rows = commanded_circle(duration=2.0, end=3.5)
    second = TwistReference(MotionLimits(), 0.5, (0.0, 0.0, 0.0), D)
    for k in range(0, 2000, 50):
        second.command(k * DT, 0.8, 0.4)
        second.sample(k * DT)  # sampled every 50 ms only
    for t in (0.0123, 0.8, 1.999, 2.71828, 3.4):
        assert second.sample(t) == first.preview(t) == first.preview(t)


def test_a_command_beyond_the_limits_is_slowed_along_its_arc():
    reference = TwistReference(MotionLimits(max_linear_velocity=1.0, max_angular_velocity=2.0))
    reference.command(0.0, 3.0, 1.5)
    assert reference.target == pytest.approx((1.0, 0.5))
    reference.command(0.1, 0.5, 4.0)
    assert reference.target == pytest.approx((0.25, 2.0))
    reference.command(0.2, -2.0, 0.0)  # backwards too
    assert reference.target == (-1.0, 0.0)


def test_a_bad_command_is_refused_and_changes_nothing():
    reference = TwistReference()
    reference.command(0.0, 0.5, 0.1)
    before = reference.preview(3.0)
    for v, w in ((math.nan, 0.0), (0.0, math.inf), (-math.inf, math.nan)):
        with pytest.raises(ValueError, match='finite'):
            reference.command(1.0, v, w)
    with pytest.raises(ValueError, match='finite'):
        reference.command(math.nan, 0.5, 0.0)
    assert reference.preview(3.0) == before


def test_a_command_for_a_time_already_published_takes_effect_at_the_current_time():
    reference = TwistReference()
    ahead = reference.sample(0.101)   # the tick ahead, published already
    reference.command(0.1, 1.0, 0.0)  # arrives between the ticks
    # What was published stands (the acceleration at that instant is the new plan's).
    assert reference.sample(0.101)[:2] == ahead[:2]
    assert reference.sample(0.102).twist[0] == pytest.approx(1e-3)


@pytest.mark.parametrize('name', ['max_linear_velocity', 'max_angular_velocity',
                                  'max_linear_acceleration', 'max_angular_acceleration'])
@pytest.mark.parametrize('value', [0.0, -1.0, math.nan, math.inf])
def test_limits_are_refused_naming_the_bad_one(name, value):
    with pytest.raises(ValueError, match=name):
        MotionLimits(**{name: value})


def test_a_bad_timeout_is_refused():
    with pytest.raises(ValueError, match='cmd_vel_timeout'):
        TwistReference(timeout=0.0)


# Paths.

def test_path(spacing=0.05):
    """Return the test path: 2 m straight, a quarter circle of radius 1 m, 2 m straight."""
    straight = np.arange(0.0, 2.0, spacing)
    arc = np.arange(0.0, 0.5 * math.pi, spacing)
    up = np.arange(0.0, 2.0 + 1e-9, spacing)
    return np.concatenate((np.column_stack((straight, 0 * straight)),
                           np.column_stack((2.0 + np.sin(arc), 1.0 - np.cos(arc))),
                           np.column_stack((3.0 + 0 * up, 1.0 + up))))


test_path.__test__ = False  # a helper, not a test


def distance_to_test_path(x, y):
    """Return the distance of (x, y) to the test path's exact geometry."""
    candidates = [math.hypot(x - min(max(x, 0.0), 2.0), y),
                  math.hypot(x - 3.0, y - min(max(y, 1.0), 3.0))]
    angle = math.atan2(y - 1.0, x - 2.0)
    if -0.5 * math.pi <= angle <= 0.0:
        candidates.append(abs(math.hypot(x - 2.0, y - 1.0) - 1.0))
    return min(candidates)


PATH_LIMITS = MotionLimits(max_linear_velocity=1.0, max_angular_velocity=0.5,
                           max_linear_acceleration=1.0, max_angular_acceleration=2.0)


def test_a_path_is_followed_closely_within_the_limits_to_its_end():
    reference = PathReference(PATH_LIMITS, 0.1, com_offset=D, waypoints=test_path())
    end = reference.rest_time
    times = np.arange(0.0, end + 0.5, DT)
    motion = states(reference, times)
    distance = max(distance_to_test_path(x, y) for x, y in motion[:, :2])
    assert distance < 0.02  # measured: 5.1 mm
    assert_within_limits(motion, PATH_LIMITS)
    assert_continuous(motion, PATH_LIMITS)
    # Slower in the arc, where w = v kappa asks for it: 0.5 m/s on the 1 m radius.
    in_arc = (motion[:, 0] > 2.2) & (motion[:, 1] < 0.8)
    assert motion[in_arc, 3].max() <= 0.5 * 1.02
    assert motion[:, 3].max() == pytest.approx(1.0, rel=1e-3)
    # Heading along the path; at rest at its end, facing along its last straight.
    assert abs(wrap_angle(motion[-1, 2] - 0.5 * math.pi)) < 1e-6
    np.testing.assert_allclose(motion[-1], [3.0, 3.0, motion[-1, 2], 0.0, 0.0], atol=1e-9)
    assert 8.0 < end < 12.0
    assert_point_c_kinematics(reference, np.arange(0.0, end, 0.37))


def test_a_new_path_mid_way_takes_over_without_a_jump():
    reference = PathReference(PATH_LIMITS, 0.1, com_offset=D, waypoints=test_path())
    switch = 2.0
    before = states(reference, np.arange(0.0, switch, DT))
    now = reference.state(switch)
    assert now.v == pytest.approx(1.0) and now.x < 2.0
    # A planner's new path from a little behind the cart, 30 degrees to its left.
    start = np.array([now.x - 0.05, now.y])
    heading = np.array([math.cos(math.pi / 6), math.sin(math.pi / 6)])
    new = start + np.arange(0.0, 6.0, 0.05)[:, None] * heading
    reference.set_path(switch, new)
    after = states(reference, np.arange(switch, reference.rest_time + 0.5, DT))
    motion = np.concatenate((before, after))
    assert_within_limits(motion, PATH_LIMITS)
    assert_continuous(motion, PATH_LIMITS)
    # Once joined (after 3.7 m: to turn by 30 degrees at 1 m/s takes room when w <= 0.5
    # rad/s and w_dot <= 2 rad/s^2), on the new path, and at rest at its end.
    relative = after[:, :2] - start
    offsets = relative[:, 1] * heading[0] - relative[:, 0] * heading[1]
    along = relative @ heading
    assert np.abs(offsets[along > 3.8]).max() < 1e-9
    np.testing.assert_allclose(after[-1, :2], new[-1], atol=1e-9)


def test_a_noisy_path_with_a_corner_is_smoothed_into_bounded_turning():
    rng = np.random.default_rng(7)
    corner = np.concatenate((np.column_stack((np.arange(0.0, 2.0, 0.05), np.zeros(40))),
                             np.column_stack((np.full(41, 2.0), np.arange(0.0, 2.01, 0.05)))))
    noisy = corner + rng.normal(0.0, 0.005, corner.shape)
    reference = PathReference(MotionLimits(), 0.1, com_offset=D, waypoints=noisy)
    motion = states(reference, np.arange(0.0, reference.rest_time + 0.2, DT))
    assert_within_limits(motion, MotionLimits())
    assert_continuous(motion, MotionLimits())
    distance = [min(abs(y) if x <= 2.0 else math.hypot(x - 2.0, y),
                    abs(x - 2.0) if y >= 0.0 else math.hypot(x - 2.0, y))
                for x, y in motion[:, :2]]
    assert max(distance) < 0.06  # the corner is cut (measured 4.0 cm), the rest followed
    np.testing.assert_allclose(motion[-1, :2], noisy[-1], atol=1e-9)


def test_at_rest_the_cart_turns_on_the_spot_before_it_drives():
    reference = PathReference(MotionLimits(), 0.1, initial_pose=(0.0, 0.0, 0.0), com_offset=D)
    # The axle is at (-1, 0), heading +x; the path goes +y through it.
    reference.set_path(0.5, [(-1.0, -0.5 + 0.05 * k) for k in range(60)])
    motion = states(reference, np.arange(0.0, reference.rest_time + 0.2, DT))
    turning = motion[:, 3] == 0.0
    assert np.ptp(motion[turning][:np.argmin(turning), :2], axis=0).max() == 0.0
    assert_within_limits(motion, MotionLimits())
    assert_continuous(motion, MotionLimits())
    driving = motion[:, 3] > 0.0
    assert np.abs(motion[driving, 0] + 1.0).max() < 1e-9
    np.testing.assert_allclose(motion[driving, 2], 0.5 * math.pi, atol=1e-9)
    np.testing.assert_allclose(motion[-1, :2], (-1.0, 2.45), atol=1e-9)


def test_a_path_back_the_way_it_came_stops_the_cart_turns_it_and_follows():
    reference = PathReference(MotionLimits(), 0.1, com_offset=D, waypoints=test_path())
    now = reference.state(1.5)
    back = [(now.x - 0.05 * k, 0.3) for k in range(60)]
    before = states(reference, np.arange(0.0, 1.5, DT))
    reference.set_path(1.5, back)
    after = states(reference, np.arange(1.5, reference.rest_time + 0.2, DT))
    motion = np.concatenate((before, after))
    assert_within_limits(motion, MotionLimits())
    assert_continuous(motion, MotionLimits())
    np.testing.assert_allclose(after[-1, :2], back[-1], atol=1e-9)
    assert abs(wrap_angle(after[-1, 2] - math.pi)) < 1e-6


def test_bad_paths_are_refused_and_change_nothing():
    reference = PathReference(waypoints=test_path())
    before = reference.preview(4.0)
    for bad, words in (([(0.0, 0.0)], 'two distinct'), ([(0.0, 0.0)] * 5, 'two distinct'),
                       ([(0.0, 0.0), (math.nan, 1.0)], 'non-finite'),
                       ([(0.0, 0.0, 0.0), (1.0, 1.0, 1.0)], 'pairs'),
                       ([], 'pairs|two distinct'), ([(0.0, 0.0), (1e-4, 0.0)], 'shorter'),
                       ([(0.0, 0.0), (1e20, 0.0)], 'beyond 1e\\+06 m')):
        with pytest.raises(ValueError, match=words):
            reference.set_path(1.0, bad)
    assert reference.preview(4.0) == before


def test_path_waypoints_are_read_from_a_flat_list():
    assert waypoints_from_parameter([]) is None
    np.testing.assert_array_equal(waypoints_from_parameter([0, 0, 1.0, 2.0]),
                                  [[0.0, 0.0], [1.0, 2.0]])
    with pytest.raises(ValueError, match='path_waypoints must be pairs'):
        waypoints_from_parameter([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match='path_waypoints: .*two distinct'):
        waypoints_from_parameter([1.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match='path_waypoints: .*beyond'):
        waypoints_from_parameter([0.0, 0.0, 1e20, 0.0])  # once a crash drawing the path


def test_the_same_paths_at_the_same_times_give_the_same_samples():
    def run():
        reference = PathReference(PATH_LIMITS, 0.1, waypoints=test_path())
        for t in np.arange(0.0, 1.0, 0.01):
            reference.sample(t)
        reference.set_path(1.0, [(0.5, 0.2), (2.0, 1.0), (3.0, 1.0)])
        return [reference.sample(t) for t in np.arange(1.0, 6.0, 0.01)]
    assert run() == run()


def test_the_speed_limits_and_smoothing_can_change_mid_way():
    reference = PathReference(PATH_LIMITS, 0.1, waypoints=test_path())
    before = states(reference, np.arange(0.0, 1.0, DT))
    slower = MotionLimits(0.5, 0.5, 1.0, 2.0)
    reference.reconfigure(slower, 0.05)
    after = states(reference, np.arange(1.0, reference.rest_time + 0.2, DT))
    assert_within_limits(np.concatenate((before, after)), PATH_LIMITS)
    assert after[600:, 3].max() <= 0.5 * (1 + TOLERANCE)  # slowed from 1 m/s within 0.5 s
    np.testing.assert_allclose(after[-1, :2], (3.0, 3.0), atol=1e-9)


# The curves.

def test_the_spline_passes_through_its_points_with_zero_curvature_at_its_ends():
    points = np.array([(0.0, 0.0), (1.0, 0.5), (2.0, 0.0), (3.0, 1.0)])
    spline = Spline(points)
    values = spline.evaluate_many(spline.knots)
    np.testing.assert_allclose(values[:2].T, points, atol=1e-12)
    np.testing.assert_allclose(values[4:6, [0, -1]], 0.0, atol=1e-12)
    for u in (-0.5, 0.0, 0.3, 1.7, spline.length, spline.length + 1.0):
        np.testing.assert_allclose(spline.evaluate(u), spline.evaluate_many([u])[:, 0],
                                   atol=1e-12)


def test_the_smoothing_keeps_the_ends_and_straight_lines():
    line = np.column_stack((np.linspace(0.0, 3.0, 61), np.linspace(1.0, 2.0, 61)))
    spline = path_spline(line, 0.2)
    values = spline.evaluate_many(np.linspace(0.0, spline.length, 200))
    np.testing.assert_allclose(values[1], 1.0 + values[0] / 3.0, atol=1e-12)
    np.testing.assert_allclose(values[:2, [0, -1]].T, line[[0, -1]], atol=1e-12)
    assert spline.length == pytest.approx(math.hypot(3.0, 1.0))
    assert path_points([(0, 0), (0, 0), (1, 0)]).tolist() == [[0, 0], [1, 0]]


def test_a_blend_starts_with_the_derivatives_asked_for_and_becomes_the_base():
    base = path_spline(test_path(), 0.1)
    start = [(0.1, -0.2), (0.3, 0.1), (-0.5, 0.2), (1.0, -2.0)]
    blend = Blend(base, 0.7, start, 1.5)
    at_start, base_there = np.array(blend.evaluate(0.0)), np.array(base.evaluate(0.7))
    for k in range(4):
        np.testing.assert_allclose(at_start[2 * k:2 * k + 2] - base_there[2 * k:2 * k + 2],
                                   start[k], atol=1e-12)
    for u in (1.5, 1.5 + 1e-9, 2.0):
        np.testing.assert_allclose(blend.evaluate(u), base.evaluate(0.7 + u), atol=1e-9)
    u = np.linspace(0.0, 3.0, 17)
    np.testing.assert_allclose(blend.evaluate_many(u).T, [blend.evaluate(x) for x in u],
                               atol=1e-12)


def test_the_spline_is_the_natural_cubic_spline_of_any_number_of_points():
    rng = np.random.default_rng(3)
    for count in (3, 4, 5, 8, 33, 64, 65):
        points = np.cumsum(rng.normal(0.0, 1.0, (count, 2)), axis=0)
        spline = Spline(points)
        knots = spline.knots
        # The second derivatives at the knots solve the natural spline's tridiagonal system.
        h = np.diff(knots)
        matrix = np.zeros((count, count))
        rhs = np.zeros((count, 2))
        matrix[0, 0] = matrix[-1, -1] = 1.0
        for i in range(1, count - 1):
            matrix[i, i - 1:i + 2] = h[i - 1], 2.0 * (h[i - 1] + h[i]), h[i]
            rhs[i] = 6.0 * ((points[i + 1] - points[i]) / h[i]
                            - (points[i] - points[i - 1]) / h[i - 1])
        second = np.linalg.solve(matrix, rhs)
        np.testing.assert_allclose(spline.evaluate_many(knots)[4:6].T, second, atol=1e-9)
        np.testing.assert_allclose(spline.evaluate_many(knots)[:2].T, points, atol=1e-12)


def test_a_wide_smoothing_is_the_same_by_the_fft(monkeypatch):
    rng = np.random.default_rng(5)
    noisy = np.column_stack((np.arange(0.0, 3.0, 0.05), rng.normal(0.0, 0.02, 60))) + 100.0
    for smoothing in (0.3, 2.0, 50.0):  # kernels narrower and far wider than the path
        direct = path_spline(noisy, smoothing)
        monkeypatch.setattr(path_curve, '_DIRECT_TAPS', 1)
        by_fft = path_spline(noisy, smoothing)
        monkeypatch.undo()
        np.testing.assert_allclose(by_fft.points, direct.points, atol=1e-11)
    line = np.column_stack((np.linspace(0.0, 3.0, 61), np.linspace(1.0, 2.0, 61)))
    values = path_spline(line, 100.0).evaluate_many(np.linspace(0.0, math.hypot(3, 1), 50))
    np.testing.assert_allclose(values[1], 1.0 + values[0] / 3.0, atol=1e-9)


# Paths that turn back on themselves.

def drive(points, smoothing=0.1, limits=None):
    """Return the reference along ``points`` from rest and its axle at every ms, to rest."""
    limits = limits or MotionLimits()
    reference = PathReference(limits, smoothing, com_offset=D, waypoints=points)
    motion = states(reference, np.arange(0.0, reference.rest_time + 0.2, DT))
    assert_within_limits(motion, limits)
    assert_continuous(motion, limits)
    return reference, motion


@pytest.mark.parametrize('points, end', [
    ([(0.0, 0.0), (2.0, 0.0), (0.0, 0.0)], (0.0, 0.0)),
    ([(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (1.9, 0.0), (1.8, 0.0)], (1.8, 0.0)),
    ([(0.05 * k, 0.0) for k in range(41)] + [(2.0 - 0.05 * k, 0.0) for k in range(1, 41)],
     (0.0, 0.0))])
def test_a_path_that_turns_back_is_driven_to_rest_turned_on_the_spot_and_driven_on(points, end):
    assert len(path_splines(points, 0.1)) == 2
    reference, motion = drive(points)
    # Once heading +x, once -x, and never a flip: the turn is at rest, at the cusp.
    turning = (motion[:, 3] == 0.0) & (np.abs(motion[:, 4]) > 0.0)
    np.testing.assert_allclose(motion[turning, :2], [(2.0, 0.0)] * turning.sum(), atol=1e-9)
    assert turning.any() and abs(motion[0, 2]) < 1e-9
    assert abs(wrap_angle(motion[-1, 2] - math.pi)) < 1e-6
    np.testing.assert_allclose(motion[-1, :2], end, atol=1e-9)
    assert np.abs(motion[:, 1]).max() < 1e-9  # on the line all along


@pytest.mark.parametrize('offset', [1e-3, 0.01, 0.03, 0.1])
def test_a_hairpin_of_any_width_never_jumps(offset):
    _, motion = drive([(0.0, 0.0), (1.5, 0.0), (1.5, offset), (0.0, offset)])
    np.testing.assert_allclose(motion[-1, :2], (0.0, offset), atol=1e-9)
    assert abs(wrap_angle(motion[-1, 2] - math.pi)) < 1e-6


def test_a_tight_hairpin_is_cut_and_a_round_turn_is_not():
    def hairpin(offset):
        return [(0.0, 0.0), (1.5, 0.0), (1.5, offset), (0.0, offset)]
    assert len(path_splines(hairpin(1e-3), 0.1)) == 2  # a 1 mm hairpin: a turn back
    assert len(path_splines(hairpin(0.3), 0.1)) == 1   # a U-turn the cart drives round
    assert len(path_splines(test_path(), 0.1)) == 1
    # A 135 degree corner unsmoothed turns back; smoothed, it is a curve.
    corner = [(0.0, 0.0), (1.0, 0.0), (0.3, 0.7)]
    assert len(path_splines(corner, 0.0)) == 2 and len(path_splines(corner, 0.1)) == 1


def test_a_moving_cart_sent_a_path_that_turns_back_comes_to_rest_there_without_a_jump():
    reference = PathReference(MotionLimits(), 0.1, com_offset=D, waypoints=test_path())
    before = states(reference, np.arange(0.0, 1.5, DT))
    now = reference.state(1.5)
    assert now.v > 0.5
    ahead = [(now.x + 0.05 * k, 0.02) for k in range(40)]
    reference.set_path(1.5, ahead + ahead[-2::-1])
    after = states(reference, np.arange(1.5, reference.rest_time + 0.2, DT))
    motion = np.concatenate((before, after))
    assert_within_limits(motion, MotionLimits())
    assert_continuous(motion, MotionLimits())
    np.testing.assert_allclose(after[-1, :2], ahead[0], atol=1e-9)


def test_a_path_that_turns_back_too_often_is_refused_and_changes_nothing():
    reference = PathReference(waypoints=test_path())
    before = reference.preview(4.0)
    zigzag = [(0.5 * (k % 2), 0.0) for k in range(MAX_PARTS + 2)]
    with pytest.raises(ValueError, match=f'turns back on itself more than {MAX_PARTS - 1} '
                                         r'times \(first at \(0\.500, 0\.000\)\)'):
        reference.set_path(1.0, zigzag)
    assert reference.preview(4.0) == before
    reference.set_path(1.0, zigzag[:-1])  # MAX_PARTS parts: driven
    motion = states(reference, np.arange(1.0, reference.rest_time + 0.2, DT))
    assert_continuous(motion, MotionLimits())
    np.testing.assert_allclose(motion[-1, :2], zigzag[-2], atol=1e-9)


def zigzag_of_sharp_corners():
    """Return a zigzag of 0.5 m legs turning by 150 degrees: round, once smoothed."""
    points = [(0.0, 0.0)]
    for k in range(MAX_PARTS + 2):
        heading = 0.0 if k % 2 == 0 else math.radians(150.0)
        x, y = points[-1]
        points.append((x + 0.5 * math.cos(heading), y + 0.5 * math.sin(heading)))
    return points


def test_a_smoothing_that_would_cut_the_path_too_often_leaves_it_as_it_was():
    points = zigzag_of_sharp_corners()
    assert len(path_splines(points, 0.1)) == 1
    with pytest.raises(ValueError, match='turns back'):
        path_splines(points, 0.0)
    reference = PathReference(MotionLimits(), 0.1, waypoints=points)
    dt = 0.005
    before = states(reference, np.arange(0.0, 1.0, dt))
    reference.reconfigure(MotionLimits(0.5), 0.0)  # not raised: the path stays as smoothed
    assert reference.smoothing == 0.0 and reference.limits == MotionLimits(0.5)
    after = states(reference, np.arange(1.0, reference.rest_time + 0.2, dt))
    assert_continuous(np.concatenate((before, after)), MotionLimits(), dt)
    assert after[120:, 3].max() <= 0.5 * (1 + TOLERANCE)  # slowed within 0.6 s
    np.testing.assert_allclose(after[-1, :2], points[-1], atol=1e-9)


# Degenerate and large paths: refused, or planned quickly and quietly.

def test_a_degenerate_path_plans_without_a_numpy_warning():
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        for points in ([(0.0, 0.0), (1.0, 1e-300)], [(0.0, 0.0), (1e-3, 1e-300), (2e-3, 0.0)],
                       [(0.0, 0.0), (1.0, 5e-324), (2.0, 0.0)]):
            for smoothing in (0.0, 0.1):
                reference = PathReference(MotionLimits(), smoothing, waypoints=points)
                motion = states(reference, np.arange(0.0, reference.rest_time + 0.1, 0.01))
                assert np.isfinite(motion).all()
        assert waypoints_from_parameter([0, 0, 1, 1e-300]).shape == (2, 2)


def plan_seconds(points, moving):
    """Return the least CPU time of three to plan ``points`` (from rest, or at 1 m/s)."""
    best = math.inf
    for _ in range(3):
        reference = PathReference(MotionLimits(), 0.1, com_offset=D,
                                  waypoints=[(-3.0, 0.0), (10.0, 0.0)] if moving else None)
        reference.sample(3.0)
        start = time.process_time()
        reference.set_path(3.0, points)
        best = min(best, time.process_time() - start)
    return best


@pytest.mark.parametrize('moving', [False, True])
def test_the_longest_path_plans_well_within_a_controllers_input_timeout(moving):
    # MAX_LENGTH of a planner's poses 5 cm apart, bending all along (measured: about 20 ms).
    x = np.arange(0.0, MAX_LENGTH - 1.0, 0.05)
    points = [tuple(row) for row in np.column_stack((x, 0.3 * np.sin(x / 3.0))).tolist()]
    assert plan_seconds(points, moving) < 0.1


def test_a_path_too_long_or_too_dense_is_refused_before_it_is_planned(monkeypatch):
    reference = PathReference(waypoints=test_path())
    before = reference.preview(4.0)

    def planned(*_):
        pytest.fail('a path refused by its points was smoothed and planned first')
    monkeypatch.setattr('tiny_decoupling.core.path_following.path_splines', planned)
    for bad, words in (([(0.0, 0.0), (1e5, 0.0)], f'longer than {MAX_LENGTH:g} m'),
                       ([(0.0, 0.0), (MAX_LENGTH + 0.01, 0.0)], 'longer than'),
                       ([(1e-6 * k, 0.0) for k in range(MAX_POINTS + 1)],
                        f'{MAX_POINTS + 1} points, more than {MAX_POINTS}'),
                       ([(0.0, 0.0)] * 100_000, 'more than')):
        with pytest.raises(ValueError, match=words):
            reference.set_path(1.0, bad)
    assert reference.preview(4.0) == before
    with pytest.raises(ValueError, match='path_waypoints: .*longer than'):
        waypoints_from_parameter([0.0, 0.0, MAX_LENGTH + 1.0, 0.0])


def test_samples_do_not_depend_on_the_order_they_are_asked_in():
    reference = PathReference(PATH_LIMITS, 0.1, waypoints=test_path())
    times = np.random.default_rng(2).uniform(-1.0, reference.rest_time + 1.0, 400)
    in_order = {t: reference.preview(t) for t in sorted(times)}
    fresh = PathReference(PATH_LIMITS, 0.1, waypoints=test_path())
    assert all(fresh.preview(t) == in_order[t] for t in times)


@pytest.mark.parametrize('gap', [150.0, 3e3, 1e4, 5e5])
def test_a_path_that_starts_far_from_the_cart_is_refused_and_the_motion_goes_on(gap):
    """A path in another frame (UTM, some 5e5 m out) would have its join driven too fast."""
    reference = PathReference(initial_pose=(0.0, 0.0, 0.0), com_offset=1.0)
    line = np.column_stack((np.linspace(0.0, 5.0, 50), np.zeros(50)))
    reference.set_path(0.0, line)
    before = reference.sample(3.0)
    here = reference.state(3.0).x
    with pytest.raises(ValueError, match=f'path starts {gap - here:.6g} m from the '
                       'reference cart, farther than 100 m'):
        reference.set_path(3.0, line + [gap, 0.0])
    assert reference.sample(3.0) == before
    assert reference.state(30.0).x == pytest.approx(5.0)  # at the end of the line, at rest


@pytest.mark.parametrize('gap', [10.0, 50.0, 99.0])
def test_a_path_that_starts_within_reach_is_joined_within_the_limits(gap):
    limits = MotionLimits()
    reference = PathReference(limits, initial_pose=(0.0, 0.0, 0.0), com_offset=1.0)
    line = np.column_stack((np.linspace(0.0, 5.0, 50), np.zeros(50)))
    reference.set_path(0.0, line)
    reference.set_path(3.0, line + [gap + reference.state(3.0).x, 0.0])
    states = [reference.state(t) for t in np.arange(3.0, reference.rest_time + 1.0, 0.01)]
    assert max(abs(state.v) for state in states) <= limits.max_linear_velocity + 1e-9
    assert max(abs(state.w) for state in states) <= limits.max_angular_velocity + 1e-9
    assert states[-1].v == 0.0
