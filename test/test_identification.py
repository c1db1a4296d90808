"""
identify: a cart's mass, inertia and friction from its recorded torques and wheel motion.

The unit tests drive the plant's own model (CartIntegrator, with its actuator lag and Coulomb
friction, measured by CartSensors' encoders and noisy rates) open loop with known torques, so
the truth is known and each run takes a fraction of a second. The bag tests write the same
data as joint_states, odom and wheel_torques with the package's writer and run the
executable's main; one test runs sim (the whole real cart's chain, closed loop) and
identifies its bag.
"""

import math
from pathlib import Path
import struct

import numpy as np
import pytest
from sim_runs import sim_summary
from tiny_decoupling.bags.cdr import Float64PairWriter, JointStateWriter, OdometryWriter
from tiny_decoupling.bags.indexed import read_topic_messages
from tiny_decoupling.bags.reader import read_messages
from tiny_decoupling.bags.writer import BagWriter
from tiny_decoupling.core.identification import (
    CART, Geometry, identify, NotIdentifiable, PARAMETERS, parameters_document, WheelRecord)
from tiny_decoupling.core.model import CartIntegrator, CartParameters
from tiny_decoupling.core.sensors import CartSensors, SimulatedCart
from tiny_decoupling.core.windowed_fit import BLOCK
from tiny_decoupling.nodes.composition import node_parameters
from tiny_decoupling.nodes.controller import PARAMETERS as CONTROLLER_PARAMETERS
from tiny_decoupling.nodes.plant import PARAMETERS as PLANT_PARAMETERS
from tiny_decoupling.nodes.runtime import CART_PARAMETERS
from tiny_decoupling.tools.identify import JointStateReader, main, read_joint_state, write_params
import yaml

REPO = Path(__file__).resolve().parents[1]
# config/real_cart.yaml's cart and its friction.
CART_PARAMS = CartParameters(mass=30.0, inertia=2.2, wheel_radius=0.1, half_track=0.25,
                             com_offset=0.2)
GEOMETRY = Geometry(0.1, 0.25, 0.2)
FRICTION = (3.0, 0.3)
COULOMB = 0.15
# (m, J, b_v, b_w, tau_c) of that cart.
TRUTH = np.array([30.0, 2.2 - 30.0 * 0.2 ** 2, 3.0, 0.3, COULOMB])
REAL = {'ticks': 4096, 'noise': 0.05, 'lag': 0.01, 'coulomb': COULOMB}
IDEAL = {'ticks': 0, 'noise': 0.0, 'lag': 0.0, 'coulomb': 0.0}
WHEELS = ('right_wheel_joint', 'left_wheel_joint')


def commands(duration, rate, seed=0, turning=True, constant=False):
    """Return the torques (right, left) to send at ``rate``: multisines of force and moment."""
    time = np.arange(int(round(duration * rate))) / rate
    if constant:
        return np.column_stack([np.full(time.size, 1.2), np.full(time.size, 1.0)])
    rng = np.random.default_rng(seed)
    frequencies = np.array([0.13, 0.29, 0.53, 0.97, 1.7, 2.9])
    phases = rng.uniform(0.0, 2.0 * math.pi, (2, frequencies.size))
    waves = np.sin(2.0 * math.pi * frequencies[None, :, None] * time[None, None, :]
                   + phases[:, :, None]).sum(axis=1)
    force = 15.0 + 40.0 * waves[0]
    moment = 4.0 * waves[1] if turning else np.zeros_like(time)
    rho, half_track = CART_PARAMS.wheel_radius, CART_PARAMS.half_track
    return np.column_stack([0.5 * rho * (force + moment / half_track),
                            0.5 * rho * (force - moment / half_track)])


def drive(duration=20.0, rate=100.0, ticks=4096, noise=0.05, lag=0.01, coulomb=COULOMB,
          seed=1, turning=True, constant=False, period=1e-3):
    """
    Drive the plant's model open loop and measure it as the plant's joint_states do.

    Returns (time, positions, velocities, efforts, commands): efforts are the torques
    applied at each sample (after the lag; without one, the command held until then, as
    the plant reports it), commands the torque held over each interval that starts there.
    """
    per_sample = int(round(1.0 / (rate * period)))
    sent = commands(duration, rate, seed, turning, constant).tolist()
    integrator = CartIntegrator(CART_PARAMS, 1, FRICTION, lag, coulomb)
    cart = SimulatedCart((0.0, 0.0, 0.0, 0.0, 0.0), integrator,
                         CartSensors(CART_PARAMS, 'c', ticks, noise, seed))
    rows = []
    for index, command in enumerate(sent):
        _, _, positions, rates = cart.sensors.measure(cart.state, cart.wheel_angles)
        effort = integrator.applied if lag else (tuple(sent[index - 1]) if index else (0, 0))
        rows.append((index / rate, *positions, *rates, *effort))
        for _ in range(per_sample):
            cart.advance(command, period)
    table = np.array(rows)
    return table[:, 0], table[:, 1:3], table[:, 3:5], table[:, 5:7], np.array(sent)


def joint_record(use='positions', **options):
    time, positions, velocities, efforts, _ = drive(**options)
    given = {'positions': positions} if use == 'positions' else {'velocities': velocities}
    return WheelRecord.from_joint_states(time, efforts, **given)


def errors_of(identification, truth=TRUTH):
    """Return the relative error of (m, J, b_v, b_w, tau_c) and each in standard errors."""
    error = identification.fit.estimate[:CART] - truth
    return error / truth, error / identification.fit.standard_error[:CART]


@pytest.fixture(scope='module')
def real_cart():
    """Twenty seconds of the real cart: encoder ticks, noisy rates, motor lag, Coulomb."""
    return identify(joint_record(**REAL), GEOMETRY)


def test_an_ideal_cart_is_identified_exactly():
    identification = identify(joint_record(**IDEAL, duration=10.0), GEOMETRY)
    estimate = identification.fit.estimate
    truth = np.append(TRUTH[:4], 0.0)
    assert np.allclose(estimate[:4], truth[:4], rtol=1e-3)
    assert abs(estimate[4]) < 1e-3
    # Torques held from one sample to the next: the trapezoid of the samples is half an
    # interval late, and the torques' timing says so.
    assert estimate[5] == pytest.approx(-0.005, abs=2e-4)
    assert max(identification.validation.nrmse) < 0.005


def test_the_real_cart_is_identified_within_its_standard_errors(real_cart):
    relative, in_errors = errors_of(real_cart)
    assert np.all(np.abs(relative[:2]) < 0.01), relative  # m and J within 1 %
    assert np.all(np.abs(relative[2:]) < 0.1), relative  # the friction within 10 %
    assert np.all(np.abs(in_errors) < 3.0), in_errors
    assert max(real_cart.validation.nrmse) < 0.02
    inertia, inertia_error = real_cart.inertia
    assert inertia == pytest.approx(2.2, rel=0.01)
    assert 0.0 < inertia_error < 0.05


def test_rates_alone_identify_the_cart_too():
    relative, in_errors = errors_of(identify(joint_record('velocities', **REAL), GEOMETRY))
    assert np.all(np.abs(relative[:2]) < 0.01) and np.all(np.abs(relative[2:]) < 0.15)
    assert np.all(np.abs(in_errors) < 3.0), in_errors


def test_odometry_and_commands_identify_the_cart():
    time, positions, _, _, sent = drive(**dict(REAL, lag=0.0))
    rho, half_track = GEOMETRY.wheel_radius, GEOMETRY.half_track
    rates = np.diff(positions, axis=0) / np.diff(time)[:, None]
    # Odometry's twist at a sample: the rates of the interval before, as odometry_node has it.
    rates = np.vstack([rates[:1], rates])
    v, w = 0.5 * rho * (rates[:, 0] + rates[:, 1]), 0.5 * rho * (rates[:, 0] - rates[:, 1])
    record = WheelRecord.from_twist(time, v, w / half_track, time, sent, GEOMETRY)
    identification = identify(record, GEOMETRY)
    relative, _ = errors_of(identification)
    assert np.all(np.abs(relative[:2]) < 0.02) and np.all(np.abs(relative[2:]) < 0.2), relative
    # The twist of the interval before a sample is half an interval late.
    assert identification.fit.estimate[5] == pytest.approx(0.005, abs=0.002)


def test_standard_errors_cover_the_truth_over_seeds():
    """Over several runs, the estimates' errors are about one standard error, not many."""
    scores = []
    for seed in range(4):
        _, in_errors = errors_of(identify(joint_record(**REAL, duration=10.0, seed=seed + 10),
                                          GEOMETRY))
        scores.append(in_errors)
    rms = np.sqrt(np.mean(np.square(scores), axis=0))
    assert np.all(rms < 2.0), rms


def test_a_bump_is_left_out_of_the_fit():
    time, positions, _, efforts, _ = drive(**REAL)
    bumped = efforts.copy()
    bumped[800:803] += 20.0  # a torque the wheels never got, for 30 ms at t = 8 s
    identification = identify(WheelRecord.from_joint_states(time, bumped, positions=positions),
                              GEOMETRY)
    assert any(7.5 <= start <= 8.0 for start in identification.fit.outliers)
    relative, _ = errors_of(identification)
    assert np.all(np.abs(relative[:2]) < 0.01) and np.all(np.abs(relative[2:]) < 0.1)


def test_a_cart_that_does_not_turn_is_refused():
    with pytest.raises(NotIdentifiable, match='no turning in the bag: J and b_w are not '
                       'identifiable'):
        identify(joint_record(**REAL, turning=False), GEOMETRY)


def test_constant_torques_are_refused():
    with pytest.raises(NotIdentifiable, match='not identifiable'):
        identify(joint_record(**REAL, constant=True), GEOMETRY)


def test_too_few_samples_are_refused():
    with pytest.raises(NotIdentifiable, match='too few samples'):
        identify(joint_record(**REAL, duration=0.3), GEOMETRY)


def test_no_torque_is_refused():
    time, positions, _, efforts, _ = drive(**REAL, duration=5.0)
    record = WheelRecord.from_joint_states(time, np.zeros_like(efforts), positions=positions)
    with pytest.raises(NotIdentifiable, match='no torques'):
        identify(record, GEOMETRY)


def test_a_gap_in_the_data_is_not_fitted_across():
    time, positions, _, efforts, _ = drive(**REAL)
    keep = (time < 6.0) | (time > 6.5)  # half a second of messages lost
    record = WheelRecord.from_joint_states(time[keep], efforts[keep], positions=positions[keep])
    identification = identify(record, GEOMETRY)
    relative, _ = errors_of(identification)
    assert np.all(np.abs(relative[:2]) < 0.01), relative


def test_a_record_is_cleaned_and_checked():
    time, positions, _, efforts, _ = drive(**REAL, duration=1.0)
    positions[10] = np.nan
    shuffled = np.r_[np.arange(50, 100), np.arange(50), 3]  # out of order, one stamp twice
    record = WheelRecord.from_joint_states(time[shuffled], efforts[shuffled],
                                           positions=positions[shuffled])
    assert record.time.size == 99 and np.all(np.diff(record.time) > 0.0)
    with pytest.raises(ValueError, match='positions or velocities'):
        WheelRecord.from_joint_states(time, efforts)
    with pytest.raises(ValueError, match='stamps'):
        WheelRecord.from_joint_states(time[:-1], efforts, positions=positions)
    with pytest.raises(ValueError, match='wheel_radius'):
        Geometry(wheel_radius=0.0)
    with pytest.raises(ValueError, match='fit_fraction'):
        identify(record, GEOMETRY, fit_fraction=1.0)


def test_the_geometry_defaults_are_the_parameters_defaults():
    defaults = {spec.name: spec.default for spec in CART_PARAMETERS}
    geometry = Geometry()
    assert (geometry.wheel_radius, geometry.half_track, geometry.com_offset) == (
        defaults['wheel_radius'], defaults['half_track'], defaults['com_offset'])


def test_the_params_document_is_what_the_nodes_declare(real_cart, tmp_path):
    path = tmp_path / 'cart.yaml'
    path.write_text(yaml.safe_dump(parameters_document(real_cart)))
    for node, table in (('plant', PLANT_PARAMETERS), ('controller', CONTROLLER_PARAMETERS)):
        values = node_parameters(str(path), node)
        specs = {spec.name: spec for spec in table}
        assert set(values) == {'mass', 'inertia', 'wheel_radius', 'half_track', 'com_offset',
                               'linear_friction', 'angular_friction', 'coulomb_friction'}
        for name, value in values.items():
            assert specs[name].coerce(value) == pytest.approx(value)
    values = node_parameters(str(path), 'plant')
    assert values['inertia'] == pytest.approx(real_cart.inertia[0])
    assert values['mass'] == pytest.approx(real_cart.fit.estimate[0])


def test_the_block_is_shorter_than_a_window():
    identification = identify(joint_record(**REAL, duration=4.0), GEOMETRY)
    assert identification.fit.block <= min(BLOCK, identification.fit.window / 3.0) + 1e-9
    assert identification.fit.windows >= 18  # 20 windows, at most 10 % of them outliers


# The bag: joint_states, odom and wheel_torques as the plant and controller publish them.

def write_bag(directory, time, positions, velocities, efforts, sent, joint_names=WHEELS,
              with_efforts=True):
    joint_writer = JointStateWriter('', list(joint_names))
    odometry, torque = OdometryWriter('odom', 'base_link'), Float64PairWriter()
    rho, half_track = GEOMETRY.wheel_radius, GEOMETRY.half_track
    with BagWriter(directory) as writer:
        writer.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
        writer.add_topic('/odom', 'nav_msgs/msg/Odometry')
        writer.add_topic('/wheel_torques', 'std_msgs/msg/Float64MultiArray')
        previous = positions[0]
        for index, stamp in enumerate(time):
            stamp_ns = int(round(stamp * 1e9))
            effort = efforts[index] if with_efforts else (0.0, 0.0)
            writer.write('/joint_states', joint_writer.pack(
                stamp_ns, positions[index], velocities[index], effort), stamp_ns)
            rates = (positions[index] - previous) / (time[1] - time[0])
            previous = positions[index]
            twist = (0.5 * rho * (rates[0] + rates[1]), 0.0,
                     0.5 * rho * (rates[0] - rates[1]) / half_track)
            writer.write('/odom', odometry.pack(stamp_ns, (0.0, 0.0, 0.0), twist), stamp_ns + 1)
            writer.write('/wheel_torques', torque.pack(*sent[index]), stamp_ns + 2)


GEOMETRY_ARGUMENTS = ['--wheel-radius', '0.1', '--half-track', '0.25', '--com-offset', '0.2']


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    directory = tmp_path_factory.mktemp('identify') / 'bag'
    write_bag(directory, *drive(**REAL))
    return directory


def test_an_output_that_cannot_be_written_is_refused_before_the_fit(tmp_path, capsys):
    """It used to be found after the fit, in a traceback; the bag is not even read."""
    a_file = tmp_path / 'a_file'
    a_file.write_text('x')
    missing = tmp_path / 'no_bag'
    for option, path, why in (('--out', tmp_path, 'is a directory'),
                              ('--out', a_file / 'cart.yaml', 'is a file, not a directory'),
                              ('--plot', a_file / 'v.png', 'is a file, not a directory')):
        assert main([str(missing), *GEOMETRY_ARGUMENTS, option, str(path)]) == 2
        assert capsys.readouterr().err == f'identify: {option} {path}: {why}\n'


def test_identify_prints_the_table_and_writes_the_params_and_the_plot(bag, tmp_path, capsys):
    out, plot = tmp_path / 'cart.yaml', tmp_path / 'validation.png'
    code = main([str(bag), *GEOMETRY_ARGUMENTS, '--out', str(out), '--plot', str(plot)])
    printed = capsys.readouterr().out
    assert code == 0
    assert 'joint_states of right_wheel_joint and left_wheel_joint' in printed
    assert 'rates from the wheel positions, torques from the efforts' in printed
    for _, symbol, _ in PARAMETERS:
        assert f'| {symbol} (' in printed
    assert 'NRMSE (RMS error / range of the measured)' in printed
    document = yaml.safe_load(out.read_text())
    assert set(document) == {'plant', 'controller'}
    assert document['plant']['ros__parameters']['mass'] == pytest.approx(30.0, rel=0.01)
    assert plot.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_identify_finds_the_joints_by_name_in_any_order(tmp_path, capsys):
    time, positions, velocities, efforts, sent = drive(**REAL, duration=10.0)
    # Another joint first, and the wheels swapped: left, right.
    names = ('caster', 'left', 'right')
    padded = [np.column_stack([np.zeros(len(time)), a[:, 1], a[:, 0]])
              for a in (positions, velocities, efforts)]
    write_bag(tmp_path / 'bag', time, *padded, sent, joint_names=names)
    assert main([str(tmp_path / 'bag'), *GEOMETRY_ARGUMENTS, '--joints', 'right', 'left']) == 0
    assert 'joint_states of right and left' in capsys.readouterr().out


def test_identify_takes_odom_and_wheel_torques_without_efforts(tmp_path, capsys):
    write_bag(tmp_path / 'bag', *drive(**dict(REAL, lag=0.0), duration=15.0),
              with_efforts=False)
    assert main([str(tmp_path / 'bag'), *GEOMETRY_ARGUMENTS]) == 0
    printed = capsys.readouterr().out
    assert 'odom and wheel_torques' in printed and 'efforts are all zero' in printed


def test_identify_refuses_a_bag_without_turning_in_one_line(tmp_path, capsys):
    write_bag(tmp_path / 'bag', *drive(**REAL, duration=10.0, turning=False))
    assert main([str(tmp_path / 'bag'), *GEOMETRY_ARGUMENTS]) == 2
    error = capsys.readouterr().err
    assert error.count('\n') == 1
    assert error.startswith('identify: refused: no turning in the bag: J and b_w are not '
                            'identifiable')


def test_identify_refuses_a_bag_without_torques(tmp_path, capsys):
    with BagWriter(tmp_path / 'bag') as writer:
        writer.add_topic('/odom', 'nav_msgs/msg/Odometry')
        writer.write('/odom', OdometryWriter('odom', 'base_link').pack(0, (0, 0, 0), (0, 0, 0)),
                     0)
    assert main([str(tmp_path / 'bag')]) == 2
    error = capsys.readouterr().err
    assert error.startswith('identify: refused: no torques: no joint_states')
    assert 'no wheel_torques' in error


def test_identify_says_when_there_is_no_bag(tmp_path, capsys):
    assert main([str(tmp_path / 'nothing')]) == 1
    assert 'cannot read' in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main([str(tmp_path / 'nothing'), '--wheel-radius', '-1'])
    assert exit_info.value.code == 2


def test_joint_states_are_read_from_their_bytes():
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    message = JointState()
    message.header.stamp.sec, message.header.stamp.nanosec = 12, 345
    message.header.frame_id = 'base'
    message.name = ['a', 'wheel_b']
    message.position, message.velocity, message.effort = [1.0, 2.0], [], [0.5, -0.5]
    assert read_joint_state(serialize_message(message)) == (
        12_000_000_345, ('a', 'wheel_b'), (1.0, 2.0), (), (0.5, -0.5))
    packed = JointStateWriter('', list(WHEELS)).pack(7, (1.0, 2.0), (3.0, 4.0), (5.0, 6.0))
    assert read_joint_state(packed) == (7, WHEELS, (1.0, 2.0), (3.0, 4.0), (5.0, 6.0))
    # Big-endian, as a CDR reader must take it too.
    big = b'\x00\x00\x00\x00' + struct.pack('>iII', 0, 9, 1) + b'\x00'
    big += b'\x00' * 3 + struct.pack('>I', 1) + struct.pack('>I', 2) + b'r\x00'
    big += b'\x00' * 2 + struct.pack('>I', 1) + struct.pack('>d', 1.5)
    big += struct.pack('>I', 0) + struct.pack('>I', 1) + struct.pack('>d', -2.0)
    assert read_joint_state(big) == (9, ('r',), (1.5,), (), (-2.0,))
    with pytest.raises(ValueError):
        read_joint_state(b'\x00\x01\x00\x00\x01')
    # One reader for a stream of them: alike ones read through the layout of the first.
    other = JointStateWriter('', ['left_wheel_joint', 'right_wheel_joint']).pack(
        8, (1.0, 2.0), (3.0, 4.0), (5.0, 6.0))
    again = JointStateWriter('', list(WHEELS)).pack(9, (0.5,) * 2, (1.5,) * 2, (2.5,) * 2)
    stream = [packed, again, other, serialize_message(message), big, packed]
    reader = JointStateReader()
    assert [reader.read(data) for data in stream] == [read_joint_state(data) for data in stream]


def test_a_sim_run_of_the_real_cart_is_identified(tmp_path):
    """The whole chain closed loop, the controller's model 30 % off: identify its bag."""
    document = yaml.safe_load((REPO / 'config' / 'real_cart.yaml').read_text())
    document['reference']['ros__parameters'].update(shape='figure_eight', size=1.5, period=8.0)
    controller = document['controller']['ros__parameters']
    for name in ('mass', 'inertia', 'linear_friction', 'angular_friction', 'coulomb_friction'):
        controller[name] *= 1.3
    params = tmp_path / 'cart.yaml'
    params.write_text(yaml.safe_dump(document))
    sim_summary(params, 10, tmp_path / 'run', '--in-process')
    identified = tmp_path / 'identified.yaml'
    assert main([str(tmp_path / 'run' / 'bag'), *GEOMETRY_ARGUMENTS, '--out',
                 str(identified)]) == 0
    values = yaml.safe_load(identified.read_text())['plant']['ros__parameters']
    assert values['mass'] == pytest.approx(30.0, rel=0.05)
    assert values['inertia'] == pytest.approx(2.2, rel=0.05)
    assert values['linear_friction'] == pytest.approx(3.0, rel=0.2)


def test_the_indexed_reader_reads_what_the_reader_reads(bag, tmp_path):
    topics = ['/joint_states', '/wheel_torques']
    assert list(read_topic_messages(bag, topics)) == list(read_messages(bag, topics))
    # A bag split into files, one of them cut short (no summary: read_messages reads it).
    time, positions, velocities, efforts, sent = drive(**REAL, duration=3.0)
    split = tmp_path / 'split'
    joint_writer = JointStateWriter('', list(WHEELS))
    with BagWriter(split, max_bagfile_size=20000, chunk_size=4096) as writer:
        writer.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
        writer.add_topic('/wheel_torques', 'std_msgs/msg/Float64MultiArray')
        for index, stamp in enumerate(time):
            stamp_ns = int(round(stamp * 1e9))
            writer.write('/joint_states', joint_writer.pack(
                stamp_ns, positions[index], velocities[index], efforts[index]), stamp_ns)
            writer.write('/wheel_torques', Float64PairWriter().pack(*sent[index]), stamp_ns)
    files = sorted(split.glob('*.mcap'))
    assert len(files) > 2
    expected = list(read_messages(split, topics))
    assert list(read_topic_messages(split, topics)) == expected
    assert list(read_topic_messages(split, topics[:1])) == [
        message for message in expected if message[0] == topics[0]]
    files[-1].write_bytes(files[-1].read_bytes()[:-200])
    assert list(read_topic_messages(split, topics)) == list(read_messages(split, topics))


def test_the_params_file_is_replaced_whole_or_not_at_all(real_cart, tmp_path, monkeypatch):
    """A stop (or a failure) while identify writes --out leaves the old file as it was."""
    out = tmp_path / 'cart.yaml'
    write_params(real_cart, out)
    written = out.read_text()
    assert yaml.safe_load(written)['plant']['ros__parameters']
    out.write_text('# the previous cart\n')

    def stopped(*_):
        raise KeyboardInterrupt
    monkeypatch.setattr('os.replace', stopped)
    with pytest.raises(KeyboardInterrupt):
        write_params(real_cart, out)
    assert out.read_text() == '# the previous cart\n'
    assert sorted(path.name for path in tmp_path.iterdir()) == ['cart.yaml']
    monkeypatch.undo()
    write_params(real_cart, out)
    assert out.read_text() == written
