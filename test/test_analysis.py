"""Tests of the run analysis and the figures, on synthetic runs whose answers are known."""

import logging
import math
from pathlib import Path

import numpy as np
import pytest

from tiny_decoupling.core.control import wrap_angle
from tiny_decoupling.core.metrics import settling_time
from tiny_decoupling.tools.analysis import (
    fit_circle, resolve_topic, RunData, summarize, tracking_error, yaw_from_quaternion)

# The paper's reference cart: v_r = 2.5 m/s, w_r = 1 rad/s from the origin, heading 0.
SPEED = 2.5
YAW_RATE = 1.0
STEP = 1e-3


def circle_reference(time):
    """Return point c of the paper's reference cart (d = 1 m ahead of the axle) at ``time``."""
    theta = YAW_RATE * time
    radius = SPEED / YAW_RATE
    x = radius * np.sin(theta) + np.cos(theta) - 1.0
    y = radius * (1.0 - np.cos(theta)) + np.sin(theta)
    return x, y, wrap_angle(theta)


def decaying_run(duration=4.0, initial_error=0.5, time_constant=0.4, direction=0.7,
                 with_torque=True):
    """Make a run of a cart on the circle with an offset e0 exp(-t / tau) in one direction."""
    time = np.arange(int(round(duration / STEP)) + 1) * STEP
    x_r, y_r, theta_r = circle_reference(time)
    offset = initial_error * np.exp(-time / time_constant)
    ones = np.ones_like(time)
    arrays = {
        'odom_time': time,
        'odom_x': x_r + offset * math.cos(direction),
        'odom_y': y_r + offset * math.sin(direction),
        'odom_theta': wrap_angle(theta_r + offset),
        'odom_v': SPEED * ones - offset,
        'odom_w': YAW_RATE * ones + offset,
        'reference_time': time,
        'reference_x': x_r,
        'reference_y': y_r,
        'reference_theta': theta_r,
        'reference_v': SPEED * ones,
        'reference_w': YAW_RATE * ones,
    }
    if with_torque:
        arrays.update({'torque_time': time, 'tau_right': 300.0 * offset + 0.1,
                       'tau_left': -400.0 * offset - 0.1})
    return RunData(**arrays, source='synthetic')


@pytest.mark.parametrize('angle, expected', [
    (0.0, 0.0), (math.pi, math.pi), (-math.pi, math.pi), (3.0 * math.pi, math.pi),
    (-0.5, -0.5), (2.0 * math.pi + 0.25, 0.25), (-2.0 * math.pi - 0.25, -0.25),
])
def test_wrap_angle_half_open_interval(angle, expected):
    np.testing.assert_allclose(wrap_angle(angle), expected, atol=1e-12)


@pytest.mark.parametrize('theta', [0.0, 0.3, -2.0, math.pi - 1e-9, -math.pi + 1e-9])
def test_yaw_from_quaternion(theta):
    np.testing.assert_allclose(
        yaw_from_quaternion(math.sin(theta / 2.0), math.cos(theta / 2.0)), theta, atol=1e-9)


@pytest.mark.parametrize('namespace, expected', [
    ('', '/odom'), ('/', '/odom'), ('/cart1', '/cart1/odom'), ('cart1/', '/cart1/odom'),
    ('/fleet/cart2', '/fleet/cart2/odom'),
])
def test_resolve_topic(namespace, expected):
    assert resolve_topic(namespace, 'odom') == expected


def test_decaying_offset_matches_analytic_answers():
    initial_error, time_constant, duration = 0.5, 0.4, 4.0
    summary = summarize(decaying_run(duration, initial_error, time_constant))
    assert summary['steps'] == 4001
    assert summary['pairing'] == 'stamp'
    assert summary['paired_samples'] == 4001
    np.testing.assert_allclose(summary['sim_duration_s'], duration, rtol=1e-12)
    np.testing.assert_allclose(summary['final_position_error_m'],
                               initial_error * math.exp(-duration / time_constant), rtol=1e-9)
    # e0 exp(-t / tau) = 1 cm at t = tau ln(e0 / 1 cm); the sampled crossing is interpolated.
    np.testing.assert_allclose(summary['time_to_1cm_s'],
                               time_constant * math.log(initial_error / 0.01), atol=1e-5)
    # Continuous rms of e0 exp(-t / tau) over [0, T]; the samples add O(STEP / tau).
    rms = initial_error * math.sqrt(time_constant / (2.0 * duration)
                                    * (1.0 - math.exp(-2.0 * duration / time_constant)))
    np.testing.assert_allclose(summary['rms_position_error_m'], rms, rtol=5e-3)
    half = duration / 2.0
    tail_rms = initial_error * math.sqrt(
        time_constant / (2.0 * half)
        * (math.exp(-2.0 * half / time_constant) - math.exp(-2.0 * duration / time_constant)))
    np.testing.assert_allclose(summary['tail_rms_position_error_m'], tail_rms, rtol=5e-3)
    np.testing.assert_allclose(summary['max_position_error_m'], initial_error, rtol=1e-12)
    # The heading is offset by the same e0 exp(-t / tau), in rad, with theta_r - theta < 0.
    np.testing.assert_allclose(summary['final_heading_error_rad'],
                               -initial_error * math.exp(-duration / time_constant),
                               rtol=1e-6)
    np.testing.assert_allclose(summary['max_abs_torque_nm'], 400.0 * initial_error + 0.1)
    assert summary['torque_samples'] == 4001
    assert summary['finite'] is True


@pytest.mark.parametrize('threshold', [0.05, 0.001])
def test_settle_threshold_is_a_parameter(threshold):
    summary = summarize(decaying_run(), settle_threshold_m=threshold)
    assert summary['settle_threshold_m'] == threshold
    np.testing.assert_allclose(summary['time_to_1cm_s'], 0.4 * math.log(0.5 / threshold),
                               atol=1e-5)


def test_never_settling_run_reports_none():
    summary = summarize(decaying_run(duration=1.0, initial_error=0.5, time_constant=10.0))
    assert summary['time_to_1cm_s'] is None
    assert summary['final_position_error_m'] > 0.01


@pytest.mark.parametrize('theta_reference, theta_cart, expected', [
    (math.pi - 0.05, -math.pi + 0.05, -0.1),
    (-math.pi + 0.05, math.pi - 0.05, 0.1),
    (0.2, -0.1, 0.3),
])
def test_heading_error_wraps_across_pi(theta_reference, theta_cart, expected):
    run = decaying_run(duration=0.01)
    run.reference_theta[:] = theta_reference
    run.odom_theta[:] = theta_cart
    error = tracking_error(run)
    np.testing.assert_allclose(error.heading_error, expected, atol=1e-12)
    np.testing.assert_allclose(summarize(run)['final_heading_error_rad'], expected, atol=1e-12)


@pytest.mark.parametrize('error, expected', [
    ([0.5, 0.2, 0.005, 0.001], 1.0 + (0.2 - 0.01) / (0.2 - 0.005)),
    ([0.001, 0.002, 0.003], 0.0),
    ([0.5, 0.2, 0.1], None),
    ([0.5, 0.001, 0.02, 0.001], 2.0 + (0.02 - 0.01) / (0.02 - 0.001)),
    ([0.5, math.nan, 0.001], 2.0),
    ([0.5, 0.001, math.nan], None),
    ([], None),
])
def test_settling_time_uses_the_last_crossing(error, expected):
    result = settling_time(np.arange(len(error), dtype=float), error, 0.01)
    if expected is None:
        assert result is None
    else:
        np.testing.assert_allclose(result, expected, rtol=1e-12)


def test_stamps_that_differ_fall_back_to_interpolation():
    # A cart exactly on the circle, with the reference sampled half a step later.
    time = np.arange(2001) * STEP
    x, y, theta = circle_reference(time)
    reference_time = time + 0.5 * STEP
    x_r, y_r, theta_r = circle_reference(reference_time)
    run = RunData(odom_time=time, odom_x=x, odom_y=y, odom_theta=theta,
                  odom_v=np.zeros_like(time), odom_w=np.zeros_like(time),
                  reference_time=reference_time, reference_x=x_r, reference_y=y_r,
                  reference_theta=theta_r, reference_v=np.zeros_like(time),
                  reference_w=np.zeros_like(time))
    error = tracking_error(run)
    assert error.method == 'interpolated'
    # Samples outside the reference's time span (the first) are not extrapolated.
    assert error.time.size == time.size - 1
    # Chord error of linear interpolation on a circle of radius ~2.7 m: h^2 / (8 r).
    chord = (math.hypot(SPEED, YAW_RATE) * STEP) ** 2 / (8.0 * 2.69)
    assert np.max(error.position_error) < 2.0 * chord
    assert np.max(np.abs(error.heading_error)) < 1e-12
    summary = summarize(run)
    assert summary['pairing'] == 'interpolated'
    assert summary['time_to_1cm_s'] == 0.0


def test_missing_topics_give_empty_arrays_and_none():
    run = decaying_run()
    only_odom = RunData(**{name: getattr(run, name) for name in (
        'odom_time', 'odom_x', 'odom_y', 'odom_theta', 'odom_v', 'odom_w')})
    assert only_odom.has_odom and not only_odom.has_reference and not only_odom.has_torque
    summary = summarize(only_odom)
    assert summary['steps'] == 4001
    assert summary['pairing'] == 'none'
    for key in ('final_position_error_m', 'rms_position_error_m', 'time_to_1cm_s',
                'final_heading_error_rad', 'max_abs_torque_nm'):
        assert summary[key] is None
    empty = summarize(RunData())
    assert empty['steps'] == 0 and empty['sim_duration_s'] is None
    assert empty['finite'] is True


def test_mismatched_array_lengths_are_refused():
    with pytest.raises(ValueError, match='odom'):
        RunData(odom_time=[0.0, 1.0], odom_x=[0.0])


def test_diverged_run_is_not_finite():
    run = decaying_run(duration=0.1)
    run.odom_x[-5:] = np.nan
    summary = summarize(run)
    assert summary['finite'] is False
    assert math.isnan(summary['final_position_error_m'])
    assert summary['time_to_1cm_s'] is None


def test_fit_circle_finds_the_reference_circle():
    x, y, _ = circle_reference(np.linspace(0.0, 2.0 * math.pi, 500))
    x_centre, y_centre, radius, residual = fit_circle(x, y)
    # Point c, 1 m ahead of an axle on a 2.5 m circle centred at (0, 2.5), circles (-1, 2.5).
    np.testing.assert_allclose([x_centre, y_centre, radius],
                               [-1.0, 2.5, math.hypot(2.5, 1.0)], atol=1e-9)
    assert residual < 1e-9
    assert fit_circle([0.0, 1.0, 2.0], [0.0, 1.0, 2.0]) is None


# Figures ---------------------------------------------------------------------------------

ALL_FIGURES = ['fig3_reference_path.png', 'fig4_tracking_path.png', 'fig5_velocity.png',
               'position_error.png', 'wheel_torques.png']


def _is_png(path):
    return path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_make_figures_writes_every_png(tmp_path):
    from tiny_decoupling.tools.plot import make_figures

    written = make_figures(decaying_run(duration=2.0), tmp_path / 'figures')
    assert [path.name for path in written] == ALL_FIGURES
    assert all(path.is_file() and _is_png(path) for path in written)


def test_make_figures_skips_figures_without_data(tmp_path, caplog):
    from tiny_decoupling.tools.plot import make_figures

    run = decaying_run(duration=1.0, with_torque=False)
    cart_only = RunData(**{name: getattr(run, name) for name in (
        'odom_time', 'odom_x', 'odom_y', 'odom_theta', 'odom_v', 'odom_w')})
    with caplog.at_level(logging.WARNING, logger='tiny_decoupling.tools.plot'):
        written = make_figures(cart_only, tmp_path)
    assert [path.name for path in written] == ['fig5_velocity.png']
    assert sorted(path.name for path in tmp_path.iterdir()) == ['fig5_velocity.png']
    for name in set(ALL_FIGURES) - {'fig5_velocity.png'}:
        assert f'skipped {name}' in caplog.text
    assert make_figures(RunData(), tmp_path / 'empty') == []


# Bags ------------------------------------------------------------------------------------

def _odometry(stamp_ns, x, y, theta, v, w):
    from nav_msgs.msg import Odometry

    message = Odometry()
    message.header.stamp.sec, message.header.stamp.nanosec = divmod(int(stamp_ns), 10 ** 9)
    message.header.frame_id = 'odom'
    message.child_frame_id = 'base_link'
    message.pose.pose.position.x, message.pose.pose.position.y = float(x), float(y)
    message.pose.pose.orientation.z = math.sin(theta / 2.0)
    message.pose.pose.orientation.w = math.cos(theta / 2.0)
    message.twist.twist.linear.x, message.twist.twist.angular.z = float(v), float(w)
    message.twist.twist.linear.y = float(w)  # d w with d = 1 m
    return message


def _torques(tau_right, tau_left):
    from std_msgs.msg import Float64MultiArray

    return Float64MultiArray(data=[float(tau_right), float(tau_left)])


def lockstep_messages(run, namespace='', drop_last_torques=0):
    """
    (topic, message, log_time_ns) of a run in the order a lockstep recorder logs them.

    Each step logs odom, reference, then the torque that answers it; the log clock is an
    unrelated wall clock that starts at 1.7e18 ns.
    """
    wall_ns = 1_700_000_000 * 10 ** 9
    count = run.odom_time.size
    for k in range(count):
        stamp_ns = int(round(run.odom_time[k] * 1e9))
        log_ns = wall_ns + 3 * k * 200_000
        yield (resolve_topic(namespace, 'odom'), _odometry(
            stamp_ns, run.odom_x[k], run.odom_y[k], run.odom_theta[k], run.odom_v[k],
            run.odom_w[k]), log_ns)
        yield (resolve_topic(namespace, 'reference'), _odometry(
            stamp_ns, run.reference_x[k], run.reference_y[k], run.reference_theta[k],
            run.reference_v[k], run.reference_w[k]), log_ns + 1000)
        if k < count - drop_last_torques:
            yield (resolve_topic(namespace, 'wheel_torques'),
                   _torques(run.tau_right[k], run.tau_left[k]), log_ns + 2000)
        yield ('/clock', None, log_ns + 3000)


def write_bag(bag_dir, messages):
    """Write (topic, message, log_time_ns) tuples as a rosbag2 bag through bags.writer."""
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    from tiny_decoupling.bags.writer import BagWriter

    with BagWriter(bag_dir) as writer:
        for topic, message, log_ns in messages:
            if message is None:
                message = Clock()
                message.clock.sec, message.clock.nanosec = divmod(log_ns, 10 ** 9)
            if topic not in writer.topics:
                package = type(message).__module__.split('.')[0]
                writer.add_topic(topic, f'{package}/msg/{type(message).__name__}')
            writer.write(topic, serialize_message(message), log_ns)
    return bag_dir


def write_plain_mcap(path, messages, chunk_size=4096):
    """Write (topic, message, log_time_ns) tuples with the mcap library alone, no metadata."""
    from mcap.writer import Writer
    from rclpy.serialization import serialize_message

    channels = {}
    with open(path, 'wb') as stream:
        writer = Writer(stream, chunk_size=chunk_size)
        writer.start(profile='ros2', library='test_analysis')
        for topic, message, log_ns in messages:
            if message is None:
                continue
            if topic not in channels:
                package = type(message).__module__.split('.')[0]
                schema = writer.register_schema(
                    name=f'{package}/msg/{type(message).__name__}', encoding='ros2msg',
                    data=b'')
                channels[topic] = writer.register_channel(
                    topic=topic, message_encoding='cdr', schema_id=schema)
            writer.add_message(channels[topic], log_time=log_ns,
                               data=serialize_message(message), publish_time=log_ns)
        writer.finish()
    return path


# The arrays of a run a bag holds.
FIELDS = ('odom_time', 'odom_x', 'odom_y', 'odom_theta', 'odom_v', 'odom_w', 'reference_time',
          'reference_x', 'reference_y', 'reference_theta', 'reference_v', 'reference_w',
          'torque_time', 'tau_right', 'tau_left')


@pytest.fixture(scope='module')
def small_run():
    return decaying_run(duration=0.2, initial_error=0.5, time_constant=0.05)


@pytest.mark.parametrize('namespace', ['', '/cart1'])
def test_load_run_reads_back_a_bag(tmp_path, small_run, namespace):
    from tiny_decoupling.tools.analysis import load_run

    bag_dir = write_bag(tmp_path / 'run', lockstep_messages(small_run, namespace))
    run = load_run(bag_dir, namespace=namespace)
    for name in FIELDS:
        np.testing.assert_allclose(getattr(run, name), getattr(small_run, name), atol=1e-9,
                                   err_msg=name)
    expected, loaded = summarize(small_run), summarize(run)
    assert loaded['pairing'] == 'stamp'
    for key in ('steps', 'paired_samples', 'time_to_1cm_s', 'final_position_error_m'):
        np.testing.assert_allclose(loaded[key], expected[key], rtol=1e-9, atol=1e-12)
    # Another namespace sees nothing.
    other = load_run(bag_dir, namespace='/cart9')
    assert not (other.has_odom or other.has_reference or other.has_torque)
    assert any('no usable messages on /cart9/odom' in note for note in other.notes)


def test_load_run_reads_any_frame_ids_and_array_layout(tmp_path, small_run):
    """The in-place reader follows frame ids that change length and a filled-in layout."""
    from std_msgs.msg import MultiArrayDimension

    from tiny_decoupling.tools.analysis import load_run

    def varied():
        for index, (topic, message, log_ns) in enumerate(lockstep_messages(small_run)):
            if topic in ('/odom', '/reference'):
                message.header.frame_id = 'map' + 'x' * (index % 7)
                message.child_frame_id = 'c' * (index % 5)
            elif topic == '/wheel_torques':
                message.layout.dim = [MultiArrayDimension(label='wheel', size=2, stride=2)]
                message.layout.data_offset = index % 3
            yield topic, message, log_ns

    run = load_run(write_bag(tmp_path / 'varied', varied()))
    for name in FIELDS:
        np.testing.assert_allclose(getattr(run, name), getattr(small_run, name), atol=1e-9,
                                   err_msg=name)


def test_load_run_reads_through_rclpy_what_the_cdr_reader_refuses(tmp_path, small_run,
                                                                  monkeypatch):
    from tiny_decoupling.tools import analysis

    bag_dir = write_bag(tmp_path / 'run', lockstep_messages(small_run))
    in_place = analysis.load_run(bag_dir)

    def refuse(*_):
        raise ValueError('not a plain CDR message')
    monkeypatch.setattr(analysis.OdometryReader, 'read', refuse)
    monkeypatch.setattr(analysis, 'read_float64_array', refuse)
    through_rclpy = analysis.load_run(bag_dir)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(through_rclpy, name), getattr(in_place, name),
                                      err_msg=name)


def test_torques_are_timed_by_log_time_when_counts_differ(tmp_path, small_run):
    from tiny_decoupling.tools.analysis import load_run

    # The run was cut short: the last three odom messages were never answered.
    run = load_run(write_bag(tmp_path / 'cut', lockstep_messages(small_run,
                                                                 drop_last_torques=3)))
    assert run.torque_time.size == small_run.odom_time.size - 3
    np.testing.assert_allclose(run.torque_time, small_run.odom_time[:-3], atol=1e-12)
    assert any('last odom logged before' in note for note in run.notes)


def test_load_run_with_missing_topic(tmp_path, small_run):
    from tiny_decoupling.tools.analysis import load_run

    messages = [item for item in lockstep_messages(small_run)
                if item[0] != '/wheel_torques']
    run = load_run(write_bag(tmp_path / 'no_torques', messages))
    assert run.has_odom and run.has_reference and not run.has_torque
    assert any('/wheel_torques' in note for note in run.notes)
    assert summarize(run)['max_abs_torque_nm'] is None


def test_plot_main_writes_figures_next_to_the_bag(tmp_path, small_run, capsys):
    from tiny_decoupling.tools.plot import main

    bag_dir = write_bag(tmp_path / 'run', lockstep_messages(small_run, '/cart1'))
    assert main([str(bag_dir), '--namespace', '/cart1']) == 0
    printed = capsys.readouterr().out.split()
    assert [Path(line).name for line in printed] == ALL_FIGURES
    assert all(Path(line).parent == tmp_path for line in printed)


def test_plot_main_fails_on_a_bag_without_usable_data(tmp_path, small_run, capsys):
    from tiny_decoupling.tools.plot import main

    clock_only = [item for item in lockstep_messages(small_run) if item[0] == '/clock']
    bag_dir = write_bag(tmp_path / 'clock_only', clock_only)
    assert main([str(bag_dir), '--out', str(tmp_path / 'figures')]) == 1
    message = capsys.readouterr().err.strip().splitlines()
    assert len(message) == 1 and 'no usable data' in message[0]
    assert not (tmp_path / 'figures').exists()


def test_plot_main_says_in_one_line_where_it_cannot_write(tmp_path, small_run, capsys):
    """An --out that is a file, or below one: it used to end in a traceback."""
    from tiny_decoupling.tools.plot import main

    bag_dir = write_bag(tmp_path / 'bag', lockstep_messages(small_run))
    a_file = tmp_path / 'a_file'
    a_file.write_text('x')
    for out, why in ((a_file, 'File exists'), (a_file / 'figures', 'Not a directory')):
        assert main([str(bag_dir), '--out', str(out)]) == 1
        assert capsys.readouterr().err == f'plot: cannot write {out}: {why}\n'


def test_plot_main_fails_on_a_missing_bag(tmp_path, capsys):
    from tiny_decoupling.tools.plot import main

    assert main([str(tmp_path / 'nothing_here')]) == 1
    assert 'plot:' in capsys.readouterr().err


def test_load_run_reads_a_plain_mcap_bag_cut_short(tmp_path, small_run):
    from tiny_decoupling.tools.analysis import load_run
    from tiny_decoupling.tools.plot import make_figures

    bag_dir = tmp_path / 'killed'
    bag_dir.mkdir()
    path = write_plain_mcap(bag_dir / 'killed_0.mcap', lockstep_messages(small_run))
    complete = load_run(bag_dir)
    assert complete.odom_time.size == small_run.odom_time.size
    # A writer killed mid-run: the file ends inside a chunk, with no summary or footer.
    data = path.read_bytes()
    path.write_bytes(data[:len(data) * 6 // 10])
    run = load_run(bag_dir)
    assert 0 < run.odom_time.size < small_run.odom_time.size
    np.testing.assert_allclose(run.odom_x, small_run.odom_x[:run.odom_time.size])
    summary = summarize(run)
    assert summary['steps'] == run.odom_time.size
    assert summary['paired_samples'] == min(run.odom_time.size, run.reference_time.size)
    assert len(make_figures(run, tmp_path / 'figures')) == 5
