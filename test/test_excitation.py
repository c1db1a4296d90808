"""The excitation reference: limits, the disc, a cart's kinematics, its spectrum; the node."""

import math
import random

from nav_msgs.msg import Odometry, Path
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from tiny_decoupling.core.commanded import MotionLimits, point_c_sample
from tiny_decoupling.core.excitation import Excitation, RAMP
from tiny_decoupling.core.multisine import ramp_envelope
from tiny_decoupling.nodes.messages import planar_from_odometry, time_from_ns
from tiny_decoupling.nodes.qos import CONTROL_QOS
from tiny_decoupling.nodes.reference import ReferenceNode
from tiny_decoupling.nodes.runtime import ConfigurationError

TEN_MINUTES = 600.0
SLACK = 1e-9  # relative, on a limit: the rounding of the interpolants

# (limits, radius, band, components, seed, reverse): the defaults, a real cart's, a small
# disc, a fast cart in a wide band, one sine each, a slow turner; forward and reversing.
DESIGNS = [
    (MotionLimits(), 2.0, (0.1, 2.0), 6, 0, False),
    (MotionLimits(), 2.0, (0.1, 2.0), 6, 0, True),
    (MotionLimits(0.8, 1.5, 0.5, 3.0), 2.0, (0.1, 2.0), 6, 7, False),
    (MotionLimits(0.8, 1.5, 0.5, 3.0), 2.0, (0.1, 2.0), 6, 7, True),
    (MotionLimits(), 0.5, (0.1, 2.0), 4, 3, False),
    (MotionLimits(2.0, 2.0, 4.0, 8.0), 5.0, (0.05, 4.0), 10, 11, True),
    (MotionLimits(), 2.0, (0.2, 1.0), 1, 0, False),
    (MotionLimits(0.5, 0.2, 0.5, 0.5), 3.0, (0.1, 1.0), 3, 2, False),
]
IDS = [f'{"reverse" if d[5] else "forward"}-{k}' for k, d in enumerate(DESIGNS)]


def excitation(design, **extra):
    """Return the Excitation of a row of DESIGNS."""
    return Excitation(*design[:5], reverse=design[5], **extra)


def axle_run(reference, duration=TEN_MINUTES, dt=0.005):
    """Return t and the axle's (x, y, theta, v, w, v_dot, w_dot) every dt over ``duration``."""
    times = np.arange(0.0, duration + dt / 2, dt)
    rows = []
    for t in times.tolist():
        s = reference.state(t)
        c, sin = math.cos(s.theta), math.sin(s.theta)
        rows.append((s.x, s.y, s.theta, s.v, s.w, s.ax * c + s.ay * sin, s.w_dot))
    return times, np.array(rows)


@pytest.fixture(scope='module', params=range(len(DESIGNS)), ids=IDS)
def design_run(request):
    """Return a design, its Excitation and its axle over ten minutes."""
    reference = excitation(DESIGNS[request.param], initial_pose=(1.0, -2.0, 0.7),
                           com_offset=0.2)
    return DESIGNS[request.param], reference, axle_run(reference)


def test_the_limits_hold_over_ten_minutes(design_run):
    (limits, *_), reference, (times, motion) = design_run
    v, w, v_dot, w_dot = motion[:, 3], motion[:, 4], motion[:, 5], motion[:, 6]
    for values, limit in ((v, limits.max_linear_velocity), (w, limits.max_angular_velocity),
                          (v_dot, limits.max_linear_acceleration),
                          (w_dot, limits.max_angular_acceleration)):
        assert np.abs(values).max() <= limit * (1 + SLACK)
    dt = times[1] - times[0]
    assert np.abs(np.diff(v)).max() / dt <= limits.max_linear_acceleration * (1 + SLACK)
    assert np.abs(np.diff(w)).max() / dt <= limits.max_angular_acceleration * (1 + SLACK)
    # The bounds it reports hold, and the limits are used: one of each pair is reached.
    peaks = np.abs(motion[:, 3:]).max(axis=0)
    assert (peaks <= np.array(reference.peaks) * (1 + SLACK)).all()
    assert max(peaks[1] / limits.max_angular_velocity,
               peaks[3] / limits.max_angular_acceleration) > 0.99
    assert max(peaks[0] / limits.max_linear_velocity,
               peaks[2] / limits.max_linear_acceleration) > 0.99 or reference.reach > 0.99 * (
                   reference.radius * (1 - 1e-6))
    # Forward, v never goes back: v >= 0, and w turns on average, 2 pi a period.
    if reference.reverse:
        assert v.min() < -0.5 * v.max()
    else:
        assert v.min() >= 0.0 and v.max() > 0.0
        assert reference.turn_rate.mean == pytest.approx(2 * math.pi / reference.period)


def test_the_axle_stays_in_its_disc_over_ten_minutes(design_run):
    (_, radius, *_), reference, (_, motion) = design_run
    distance = np.hypot(motion[:, 0] - motion[0, 0], motion[:, 1] - motion[0, 1])
    assert distance.max() <= reference.reach <= radius
    # The motion repeats after the ramp, the heading gaining 2 pi (forward) or nothing: the
    # disc of one period is that of all time.
    period = reference.period
    for t in (RAMP + 0.123, RAMP + 3.3, RAMP + 0.999 * period):
        now, later = reference.state(t), reference.state(t + 37 * period)
        assert later.theta == pytest.approx(now.theta + 37 * reference.turning, abs=1e-9)
        np.testing.assert_allclose(later._replace(theta=0.0), now._replace(theta=0.0),
                                   atol=1e-9)


@pytest.mark.parametrize('reverse', [False, True], ids=['forward', 'reverse'])
def test_a_small_disc_keeps_the_excitation_in(reverse):
    limits = MotionLimits(1.0, 1.0, 1.0, 2.0)
    wide = Excitation(limits, 10.0, reverse=reverse)
    narrow = Excitation(limits, 0.3, reverse=reverse)
    assert narrow.reach <= 0.3 < wide.reach
    _, motion = axle_run(narrow, duration=RAMP + 2 * narrow.period, dt=0.002)
    assert np.hypot(motion[:, 0] - motion[0, 0], motion[:, 1] - motion[0, 1]).max() <= 0.3
    # What the disc takes is speed at the low frequencies; w is as it was.
    assert narrow.turn_rate == wide.turn_rate
    assert narrow.speed.amplitudes[0] < wide.speed.amplitudes[0]


@pytest.mark.parametrize('reverse', [False, True], ids=['forward', 'reverse'])
def test_the_reference_is_a_cart_point_c_ahead_of_its_axle(reverse):
    reference = Excitation(reverse=reverse, initial_pose=(1.0, -2.0, 0.7), com_offset=0.2)
    d, h = 0.2, 1e-5
    for t in np.linspace(0.0, 3 * reference.period, 1201)[1:].tolist():
        before, now, after = (reference.sample(t + dt) for dt in (-h, 0.0, h))
        of_state = point_c_sample(reference.state(t), d)
        assert now[:2] == of_state[:2]
        assert now.acceleration == pytest.approx(of_state.acceleration, rel=1e-15, abs=1e-15)
        x, y, theta = now.pose
        v, lateral, w = now.twist
        assert lateral == d * w
        c, s = math.cos(theta), math.sin(theta)
        velocity = (np.array(after.pose) - np.array(before.pose)) / (2 * h)
        # Point c moves as the twist says; the axle, d behind it, never sideways.
        np.testing.assert_allclose(velocity, (v * c - d * w * s, v * s + d * w * c, w),
                                   atol=1e-8)
        assert -s * velocity[0] + c * velocity[1] - d * velocity[2] == pytest.approx(0, abs=1e-8)
        world = [np.array((q.twist[0] * math.cos(q.pose[2]) - q.twist[1] * math.sin(q.pose[2]),
                           q.twist[0] * math.sin(q.pose[2]) + q.twist[1] * math.cos(q.pose[2]),
                           q.twist[2])) for q in (before, after)]
        np.testing.assert_allclose((world[1] - world[0]) / (2 * h), now.acceleration, atol=1e-7)


@pytest.mark.parametrize('reverse', [False, True], ids=['forward', 'reverse'])
def test_the_motion_is_the_integral_of_its_speeds(reverse):
    """The table against RK4 of x, y, theta from the analytic v(t), w(t), 1 ms steps."""
    reference = Excitation(reverse=reverse, initial_pose=(0.5, 0.5, -1.0), com_offset=0.3)
    dt = 1e-3
    steps = int(round((RAMP + reference.period + 2.0) / dt))

    def speeds(t):
        """Return the analytic v and w at the times ``t`` (an array), as rows."""
        envelope = ramp_envelope(t, RAMP)[0]
        rows = []
        for signal in (reference.speed, reference.turn_rate):
            total = 0
            for f, a, phi in zip(*signal[:3]):
                total = total + a * np.sin(2 * math.pi * f * t + phi)
            rows.append((envelope * (signal.mean + total)).tolist())
        return rows

    # Each step's speeds at its start, middle and end, for all the steps at once.
    start = np.arange(steps) * dt
    (v0s, w0s), (vms, wms), (v1s, w1s) = (speeds(start + offset)
                                          for offset in (0.0, dt / 2, dt))
    state = reference.state(0.0)
    x, y, theta = state.x, state.y, state.theta
    for k in range(steps):
        t = k * dt
        v0, w0, vm, wm, v1, w1 = v0s[k], w0s[k], vms[k], wms[k], v1s[k], w1s[k]
        k1 = (v0 * math.cos(theta), v0 * math.sin(theta), w0)
        k2 = (vm * math.cos(theta + dt / 2 * k1[2]), vm * math.sin(theta + dt / 2 * k1[2]), wm)
        k3 = (vm * math.cos(theta + dt / 2 * k2[2]), vm * math.sin(theta + dt / 2 * k2[2]), wm)
        k4 = (v1 * math.cos(theta + dt * k3[2]), v1 * math.sin(theta + dt * k3[2]), w1)
        x, y, theta = ((q + dt / 6 * (a + 2 * b + 2 * c + e)) for q, a, b, c, e in
                       zip((x, y, theta), k1, k2, k3, k4))
        if k % 250 == 249:
            state = reference.state(t + dt)
            np.testing.assert_allclose((state.x, state.y, state.theta, state.v, state.w),
                                       (x, y, theta, v1, w1), atol=1e-10)


def test_it_starts_at_rest_and_its_acceleration_never_jumps():
    reference = Excitation(initial_pose=(1.0, 2.0, 0.5), com_offset=0.2)
    assert not reference.reverse  # the default
    rest = reference.sample(0.0)
    assert rest.pose == pytest.approx((1.0, 2.0, 0.5), abs=1e-15)
    assert rest.twist == (0.0, 0.0, 0.0) and rest.acceleration == (0.0, 0.0, 0.0)
    assert reference.sample(-3.0) == rest
    # Around the start, the end of the ramp, cell edges and the wrap onto the period.
    dt = 1e-6
    for t in (0.0, RAMP, 0.01, 0.02, 7.33, RAMP + reference.period, RAMP + 5 * reference.period):
        before, after = reference.state(t - dt), reference.state(t + dt)
        assert abs(after.w_dot - before.w_dot) < 1e-4
        assert math.hypot(after.ax - before.ax, after.ay - before.ay) < 1e-4
        assert math.hypot(after.x - before.x, after.y - before.y) < 2 * dt


def test_the_same_values_give_the_same_motion_however_sampled():
    first, second = Excitation(seed=5), Excitation(seed=5)
    times = [random.Random(1).uniform(-1.0, 100.0) for _ in range(500)]
    backwards = {t: second.sample(t) for t in sorted(times, reverse=True)}
    assert [first.sample(t) for t in times] == [backwards[t] for t in times]
    other = Excitation(seed=6)
    assert other.speed.phases != first.speed.phases
    assert other.speed.frequencies == first.speed.frequencies
    assert other.sample(20.0) != first.sample(20.0)
    with pytest.raises(ValueError, match='time must be finite'):
        first.sample(math.nan)
    with pytest.raises(ValueError, match='time must be finite'):
        first.sample(math.inf)


@pytest.mark.parametrize('design', DESIGNS[:6], ids=IDS[:6])
def test_the_spectrum_has_energy_at_each_design_frequency_and_nowhere_else(design):
    reference = excitation(design)
    periods = 2  # a whole number of periods after the ramp: exact lines
    samples = int(round(reference.period / 0.005))
    times = RAMP + np.arange(periods * samples) * reference.period / samples
    motion = np.array([reference.state(t)[3:5] for t in times.tolist()])
    resolution = 1.0 / (periods * reference.period)  # Hz between lines
    for column, signal in enumerate((reference.speed, reference.turn_rate)):
        spectrum = np.abs(np.fft.rfft(motion[:, column])) * 2 / len(times)
        spectrum[0] /= 2  # the mean
        lines = np.rint(np.array(signal.frequencies) / resolution).astype(int)
        np.testing.assert_allclose(spectrum[lines], signal.amplitudes, rtol=1e-6)
        assert spectrum[0] == pytest.approx(abs(signal.mean), abs=1e-9)
        assert min(signal.amplitudes) > 0.01 * max(signal.amplitudes)
        rest = np.delete(spectrum, np.concatenate(([0], lines)))
        assert rest.max() < 1e-8 * max(signal.amplitudes)
    # v on the odd harmonics of the band's low end, w on the even ones, spread over it.
    low, high = design[2]
    speed_n = np.rint(np.array(reference.speed.frequencies) / low).astype(int)
    turn_n = np.rint(np.array(reference.turn_rate.frequencies) / low).astype(int)
    assert len(speed_n) == len(turn_n) == design[3]
    assert (speed_n % 2 == 1).all() and (turn_n % 2 == 0).all()
    assert speed_n[0] == 1 and turn_n[0] == 2 and max(speed_n.max(), turn_n.max()) * low > (
        0.9 * high)


@pytest.mark.parametrize('reverse', [False, True], ids=['forward', 'reverse'])
def test_the_wheels_change_direction_often(reverse):
    """
    Coulomb friction shows where a wheel's rate changes sign: several times in 10 s.

    Both wheels when reversing (6 to 8 times); forward, the inner wheel of the mean turn (the
    left one, 4 to 10 times; the right one 0 to 2).
    """
    for limits in (MotionLimits(), MotionLimits(0.8, 1.5, 0.5, 3.0)):
        reference = Excitation(limits, reverse=reverse, com_offset=0.2)
        times = RAMP + np.arange(0.0, reference.period, 0.002)
        motion = np.array([reference.state(t)[3:5] for t in times.tolist()])
        for half_track in (0.25, 0.5):
            right, left = (motion[:, 0] + side * half_track * motion[:, 1] for side in (1, -1))
            for wheel in (right, left) if reverse else (left,):
                changes = np.count_nonzero(np.diff(np.sign(wheel)))
                assert changes >= (5 if reverse else 3) * reference.period / 10.0


@pytest.mark.parametrize('values, words', [
    ({'radius': 0.0}, 'excitation_radius must be a finite number > 0'),
    ({'radius': math.nan}, 'excitation_radius'),
    ({'band': (2.0, 1.0)}, 'excitation_band must be 2 finite frequencies'),
    ({'band': (0.0, 1.0)}, 'excitation_band must be'),
    ({'band': (0.1,)}, 'excitation_band must be'),
    ({'band': (0.1, 0.5)}, 'excitation_band .* fewer than excitation_components = 6'),
    ({'band': (0.001, 100.0)}, 'excitation_band .* is too wide'),
    ({'components': 0}, r'excitation_components must be an integer in \[1, 32\]'),
    ({'components': 2.0}, 'excitation_components must be an integer'),
    ({'seed': -1}, 'excitation_seed must be an integer'),
    ({'initial_pose': (0.0, math.inf, 0.0)}, 'initial_pose must be 3 finite numbers'),
    ({'com_offset': -0.1}, 'com_offset must be a finite number >= 0'),
])
def test_bad_values_are_refused_naming_them(values, words):
    with pytest.raises(ValueError, match=words):
        Excitation(**values)


# The node.

STEP = 10_000_000  # ns between the ticks
# Every drawing of reference_path: the latched one of the start, and each one after it.
DRAWINGS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def reference_node(ros_context, executor, **values):
    """Add a reference node of shape excitation with ``values`` to the executor."""
    values = dict(shape='excitation', **values)
    node = ReferenceNode(context=ros_context, parameter_overrides=[
        Parameter(name, value=value) for name, value in values.items()])
    executor.add_node(node)
    return node


def test_the_node_publishes_the_excitation_in_lockstep(
        ros_context, executor, topic_probe, spin_until):
    node = reference_node(ros_context, executor, initial_pose=[1.0, 2.0, 0.5], com_offset=0.2,
                          max_linear_acceleration=0.5, excitation_seed=3, path_duration=4.0)
    reference = topic_probe('reference', Odometry)
    drawings = topic_probe('reference_path', Path, qos=DRAWINGS)
    clock = topic_probe.node.create_publisher(Clock, '/clock', CONTROL_QOS)
    spin_until(lambda: clock.get_subscription_count() == 1, what='the node on /clock')
    expected = Excitation(MotionLimits(1.0, 1.0, 0.5, 2.0), seed=3, initial_pose=(1.0, 2.0, 0.5),
                          com_offset=0.2)
    ticks = 1201
    for k in range(ticks):
        # The first tick is answered for itself, the second for itself and the step ahead,
        # every later one for the step ahead.
        clock.publish(Clock(clock=time_from_ns(k * STEP)))
        ahead = k * STEP + (STEP if k else 0)
        spin_until(lambda: len(reference) and planar_from_odometry(reference.last)[0] == ahead,
                   what=f'the reference of tick {k}')
    received = [planar_from_odometry(message) for message in reference.messages]
    assert [stamp for stamp, _, _ in received] == [0] + [k * STEP for k in range(1, ticks + 1)]
    for stamp, pose, twist in received:
        sample = expected.sample(stamp * 1e-9)
        assert pose[:2] == sample.pose[:2] and twist == sample.twist
        assert math.isclose(math.remainder(pose[2] - sample.pose[2], 2 * math.pi), 0.0,
                            abs_tol=1e-12)
    speeds = np.array([twist[0] for _, _, twist in received])
    assert np.abs(np.diff(speeds)).max() / (STEP * 1e-9) <= 0.5 * (1 + SLACK)
    assert np.abs(speeds).max() <= 1.0
    # The next 4 s (path_duration) are drawn at the start and again every second of the
    # reference's time, from the newest time published.
    spin_until(lambda: len(drawings) == 13, what='the drawings of 12 s')
    starts = []
    for drawing in drawings.messages:
        stamps = [pose.header.stamp.sec + pose.header.stamp.nanosec * 1e-9
                  for pose in drawing.poses]
        starts.append(stamps[0])
        assert stamps[-1] == pytest.approx(stamps[0] + 4.0, abs=1e-9)
        for stamp, pose in zip(stamps[::50], drawing.poses[::50]):
            position = expected.sample(stamp).pose[:2]
            assert (pose.pose.position.x, pose.pose.position.y) == pytest.approx(position,
                                                                                 abs=1e-8)
    assert starts[0] == 0.0
    assert all(1.0 - 1e-9 <= later - earlier <= 1.01 + 1e-9
               for earlier, later in zip(starts, starts[1:]))
    assert node.configuration.trajectory.reach <= 2.0


@pytest.mark.parametrize('name, value, words', [
    ('excitation_radius', 0.0, 'excitation_radius must be a finite number > 0'),
    ('excitation_radius', -1.0, 'excitation_radius out of range'),
    ('excitation_band', [1.0, 0.5], 'excitation_band must be 2 finite frequencies'),
    ('excitation_band', [0.1, 0.4], 'excitation_band .* fewer than excitation_components'),
    ('excitation_components', 0, 'excitation_components out of range'),
    ('excitation_components', 11, 'fewer than excitation_components = 11'),
    ('excitation_seed', -1, 'excitation_seed out of range'),
    ('max_angular_velocity', 0.0, 'max_angular_velocity must be a finite number > 0'),
    ('initial_pose', [0.0, math.nan, 0.0], 'initial_pose must be 3 finite numbers'),
])
def test_bad_excitation_parameters_are_refused_at_start(ros_context, name, value, words):
    with pytest.raises(ConfigurationError, match=words):
        ReferenceNode(context=ros_context, parameter_overrides=[
            Parameter('shape', value='excitation'), Parameter(name, value=value)])


def test_what_the_excitation_is_made_of_cannot_change_while_it_runs(ros_context, executor):
    node = reference_node(ros_context, executor, reference_subscribers=0)
    trajectory = node.configuration.trajectory
    for name, value in (('max_linear_velocity', 0.5), ('excitation_seed', 4),
                        ('excitation_band', [0.1, 1.0]), ('com_offset', 0.5),
                        ('excitation_reverse', True)):
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful
        assert f'{name} cannot change while shape excitation runs' in result.reason
    assert node.get_parameter('max_linear_velocity').value == 1.0
    # The same value again, and what only draws, are taken; the motion stays the same.
    for name, value in (('max_linear_velocity', 1.0), ('excitation_band', [0.1, 2.0]),
                        ('path_duration', 3.0)):
        assert node.set_parameters([Parameter(name, value=value)])[0].successful
    assert node.configuration.trajectory is trajectory
    assert node.configuration.path_duration == 3.0


def test_the_node_publishes_the_excitation_in_realtime(
        ros_context, executor, topic_probe, spin_until):
    reference_node(ros_context, executor, mode='realtime', publish_rate=200.0)
    reference = topic_probe('reference', Odometry)
    spin_until(lambda: len(reference) >= 100
               and planar_from_odometry(reference.last)[2][0] != 0.0,
               what='the excitation under way')
    expected = Excitation()
    received = [planar_from_odometry(message) for message in reference.messages]
    # Stamped with the wall clock; its time is that since the start: each sample is the
    # excitation's at some time, and its speeds within the limits.
    for _, pose, twist in received:
        assert abs(twist[0]) <= 1.0 and abs(twist[2]) <= 1.0
        assert math.hypot(pose[0] - 1.0 * math.cos(pose[2]) + 1.0, pose[1]
                          - math.sin(pose[2])) <= expected.reach + 1e-9
