"""
The simulated cart made not ideal: encoders, noisy rates, late sensors, lagging motors, friction.

Each effect alone against its analytic expectation, in the math core without ROS, then
through the plant node in this process: N control periods a lockstep step, a delayed plant's
stamps, the axle's odometry, and a loop that runs with them all.
"""

import math
import random
import statistics
import time

from nav_msgs.msg import Odometry
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from tiny_decoupling.core.model import CartIntegrator, CartParameters, wheel_friction
from tiny_decoupling.core.sensors import (
    CartSensors, delay_in_periods, DelayLine, LockstepDelay, quantize, SimulatedCart)
from tiny_decoupling.nodes.messages import ns_from_time, planar_from_odometry
from tiny_decoupling.nodes.plant import PlantNode
from tiny_decoupling.nodes.qos import CONTROL_QOS
from tiny_decoupling.nodes.runtime import ConfigurationError

# A cart of a real size (I > m d^2), as config/real_cart.yaml has it.
CART = CartParameters(mass=30.0, inertia=2.2, wheel_radius=0.1, half_track=0.25,
                      com_offset=0.2)
CART_VALUES = {'mass': 30.0, 'inertia': 2.2, 'wheel_radius': 0.1, 'half_track': 0.25,
               'com_offset': 0.2}
PERIOD = 1e-3


# The math core.

@pytest.mark.parametrize('ticks', [1, 7, 1024, 4096])
def test_encoder_positions_are_whole_ticks_counted_down(ticks):
    tick = 2.0 * math.pi / ticks
    for angle in np.linspace(-20.0, 20.0, 2001):
        counted = quantize(angle, ticks)
        count = counted / tick
        assert count == pytest.approx(round(count), abs=1e-9)
        # Floored: an encoder reads the last tick it has passed, backwards too.
        assert -1e-12 <= angle - counted < tick + 1e-12
    assert quantize(1.234, 0) == 1.234


def test_velocity_noise_has_its_standard_deviation_and_repeats_with_its_seed():
    def rates(seed, samples=20000):
        sensors = CartSensors(CART, velocity_noise=0.05, seed=seed)
        return np.array([sensors.measure((0.0, 0.0, 0.0, 1.0, 0.4), (0.0, 0.0))[3]
                         for _ in range(samples)])
    truth = np.array([(1.0 + 0.25 * 0.4) / 0.1, (1.0 - 0.25 * 0.4) / 0.1])
    noise = rates(3) - truth
    # 20000 draws a wheel: the standard error of the std is 0.05 / sqrt(40000) = 2.5e-4.
    assert noise.std(axis=0) == pytest.approx([0.05, 0.05], abs=1.5e-3)
    assert noise.mean(axis=0) == pytest.approx([0.0, 0.0], abs=1.5e-3)
    assert abs(np.corrcoef(noise.T)[0, 1]) < 0.03  # the wheels' noises are independent
    np.testing.assert_array_equal(rates(3, 100), rates(3, 100))
    assert not np.array_equal(rates(3, 100), rates(4, 100))
    # Without noise the rates are exact, and the seed draws nothing.
    assert CartSensors(CART).measure((0.0, 0.0, 0.0, 1.0, 0.4), (0.0, 0.0))[3] == tuple(truth)


def test_odometry_of_the_axle_is_point_c_moved_back_by_d():
    state = (1.0, 2.0, 0.7, 0.8, -0.3)
    pose, twist, _, _ = CartSensors(CART, 'axle').measure(state, (0.0, 0.0))
    d = CART.com_offset
    assert pose == pytest.approx((1.0 - d * math.cos(0.7), 2.0 - d * math.sin(0.7), 0.7))
    assert twist == (0.8, 0.0, -0.3)
    pose, twist, _, _ = CartSensors(CART, 'c').measure(state, (0.0, 0.0))
    assert pose == (1.0, 2.0, 0.7) and twist == (0.8, d * -0.3, -0.3)
    with pytest.raises(ValueError, match='odom_point'):
        CartSensors(CART, 'wheel')


@pytest.mark.parametrize('substeps', [1, 4])
def test_a_torque_step_through_the_actuator_lag_rises_as_one_minus_exp(substeps):
    lag, torque = 0.02, 1.5
    integrator = CartIntegrator(CART, substeps, actuator_time_constant=lag)
    state = (0.0, 0.0, 0.0, 0.0, 0.0)
    for k in range(1, 101):
        state = integrator.step(state, (torque, torque), PERIOD)
        t = k * PERIOD
        rise = 1.0 - math.exp(-t / lag)
        assert integrator.applied == pytest.approx((torque * rise, torque * rise), rel=1e-12)
        # m v_dot = 2 tau (1 - exp(-t/T)) / rho: v = 2 tau (t - T (1 - exp(-t/T))) / (rho m).
        v = 2.0 * torque * (t - lag * rise) / (CART.wheel_radius * CART.mass)
        assert state[3] == pytest.approx(v, rel=1e-6)
        assert state[4] == 0.0
    assert integrator.applied_torque((9.0, 9.0)) == integrator.applied
    # Without a lag the wheels get the command itself.
    assert CartIntegrator(CART).applied_torque((9.0, -9.0)) == (9.0, -9.0)


def test_coulomb_friction_stops_a_coasting_cart_in_m_v0_rho_over_2_tau():
    v0, tau_c = 1.2, 0.15
    integrator = CartIntegrator(CART, coulomb_friction=tau_c)
    state, steps = (0.0, 0.0, 0.0, v0, 0.0), 0
    while state[3] != 0.0:
        previous = state
        state = integrator.step(state, (0.0, 0.0), PERIOD)
        steps += 1
        assert 0.0 <= state[3] < previous[3]  # slower every step, never backwards
    stop = CART.mass * v0 * CART.wheel_radius / (2.0 * tau_c)  # 12 s
    assert steps * PERIOD == pytest.approx(stop, abs=PERIOD)
    assert state[0] == pytest.approx(0.5 * v0 * stop, rel=1e-4)
    # At rest it stays at rest, exactly: no creep and no chatter, under no torque or under
    # one less than the friction; more than the friction moves it.
    for torque in ((0.0, 0.0), (0.1, 0.1), (0.14, -0.12), (-0.149, 0.0)):
        for _ in range(1000):
            assert integrator.step(state, torque, PERIOD) == state
    for _ in range(1000):
        state = integrator.step(state, (0.2, 0.2), PERIOD)
    # m v_dot = 2 (0.2 - 0.15) / rho = 1 N: 1/30 m/s after 1 s.
    assert state[3] == pytest.approx(1.0 / 30.0, rel=1e-9) and state[4] == 0.0


def test_coulomb_friction_stops_a_spin_and_never_speeds_the_cart_up():
    tau_c, w0 = 0.15, 0.5
    integrator = CartIntegrator(CART, coulomb_friction=tau_c)
    state, steps = (0.0, 0.0, 0.0, 0.0, w0), 0
    while state[4] != 0.0:
        state = integrator.step(state, (0.0, 0.0), PERIOD)
        steps += 1
    # (I - m d^2) w_dot = R (f_r - f_l) / rho = -2 R tau_c / rho.
    stop = CART.reduced_inertia * w0 * CART.wheel_radius / (2.0 * CART.half_track * tau_c)
    assert steps * PERIOD == pytest.approx(stop, abs=PERIOD)
    rng = np.random.default_rng(11)
    for v, w in rng.normal(size=(20, 2)):
        state = (0.0, 0.0, 0.0, float(v), float(w))
        energy = []
        for _ in range(3000):
            energy.append(0.5 * (CART.mass * state[3] ** 2 + CART.reduced_inertia * state[4] ** 2))
            state = integrator.step(state, (0.0, 0.0), PERIOD)
        assert all(later <= earlier for earlier, later in zip(energy, energy[1:]))


def test_wheel_friction_decides_slide_stick_and_reversal():
    m, j, rho, r = CART.mass, CART.reduced_inertia, CART.wheel_radius, CART.half_track
    same, cross = (1 / m + r * r / j) / rho ** 2, (1 / m - r * r / j) / rho ** 2
    h, limit = 1e-3, 0.5
    # Turning on: full friction against each wheel.
    assert wheel_friction((3.0, -2.0), (3.0, -2.0), same, cross, limit, h) == (
        -limit, limit, False, False)
    # At rest under less than the friction: held exactly where the torque would move it.
    f_r, f_l, stuck_r, stuck_l = wheel_friction(
        (0.0, 0.0), (h * same * 0.3, h * cross * 0.3), same, cross, limit, h)
    assert (f_r, f_l) == pytest.approx((-0.3, 0.0), abs=1e-12) and stuck_r and stuck_l
    # A wheel that would cross zero within the step ends it at rest, by less than the limit.
    f_r, f_l, stuck_r, stuck_l = wheel_friction(
        (1e-4, 1e-4), (1e-4, 1e-4), same, cross, limit, h)
    assert stuck_r and stuck_l and abs(f_r) < limit and abs(f_l) < limit
    # Driven hard the other way, a wheel reverses within the step, friction against its new
    # direction.
    f_r, f_l, stuck_r, stuck_l = wheel_friction(
        (1e-3, 1e-3), (-1.0, -1.0), same, cross, limit, h)
    assert (f_r, f_l, stuck_r, stuck_l) == (limit, limit, False, False)


def lockstep_schedule(delay, per_step, steps):
    """Return what each of ``steps`` lockstep steps publishes: the index it was taken at."""
    schedule, published = LockstepDelay(delay, per_step), []
    for index in range(steps * per_step + 1):
        if schedule.measures_at(index):
            schedule.push(index)
        if index % per_step == 0:
            published.append(schedule.publish())
    return published


@pytest.mark.parametrize('delay, per_step', [(0, 1), (0, 10), (3, 1), (4, 10), (14, 10),
                                             (20, 10), (1, 3)])
def test_lockstep_delay_builds_up_then_publishes_each_measurement_its_delay_late(
        delay, per_step):
    published = lockstep_schedule(delay, per_step, 40)
    steady = [k for k, index in enumerate(published) if index == k * per_step - delay]
    assert steady, published
    # Under way, each step publishes the measurement of delay periods before.
    assert steady == list(range(steady[0], len(published)))
    # Building up: never two steps in a row without one, and none later than 2 delay (plus a
    # step, when the delay is not whole steps).
    assert all(a is not None or b is not None for a, b in zip(published, published[1:]))
    assert steady[0] * per_step <= 2 * delay + per_step
    # Each measurement published once, in order, never before it was taken.
    kept = [index for index in published if index is not None]
    assert kept == sorted(set(kept))
    assert all(index <= k * per_step for k, index in enumerate(published) if index is not None)


def test_lockstep_delay_of_whole_steps_and_of_less_than_a_step():
    assert lockstep_schedule(3, 1, 10) == [0, None, 1, None, 2, None, 3, 4, 5, 6, 7]
    # 4 ms at 10 ms steps: nothing at 0; then the measurement of 6, 16, 26 ms.
    assert lockstep_schedule(4, 10, 4) == [None, 6, 16, 26, 36]


def test_delay_line_gives_the_newest_measurement_old_enough():
    line = DelayLine(5)
    for stamp in (0, 2, 4, 6, 8):
        line.push(stamp, f'm{stamp}')
    assert line.due(4) is None
    assert line.due(5) == 'm0'
    assert line.due(5) is None  # given once
    assert line.due(11) == 'm6' and len(line) == 1  # m2 and m4 were too late: dropped
    assert delay_in_periods(0.004, 0.001) == 4 and delay_in_periods(0.03, 0.01) == 3
    with pytest.raises(ValueError, match='sensor_delay must be a whole number of control'):
        delay_in_periods(0.0025, 0.001)


def test_simulated_cart_counts_the_wheel_angles_and_keeps_the_lag_on_a_new_drivetrain():
    integrator = CartIntegrator(CART, actuator_time_constant=0.01)
    cart = SimulatedCart((0.0, 0.0, 0.0, 0.5, 0.2), integrator, CartSensors(CART))
    for _ in range(100):
        cart.advance((0.0, 0.0), PERIOD)
    # Under no torque (the lag's torque starts at zero) v and w hold: the wheels turn at
    # (v +- R w) / rho for 0.1 s.
    assert cart.wheel_angles == pytest.approx([0.1 * (0.5 + 0.05) / 0.1,
                                               0.1 * (0.5 - 0.05) / 0.1], rel=1e-12)
    for _ in range(10):
        cart.advance((1.0, -1.0), PERIOD)
    applied = cart.integrator.applied
    cart.drive_with(CartIntegrator(CART, actuator_time_constant=0.05), (1.0, -1.0))
    assert cart.integrator.applied == applied
    cart.drive_with(CartIntegrator(CART), (1.0, -1.0))
    assert cart.integrator.applied_torque((1.0, -1.0)) == (1.0, -1.0)


# The plant node, in this process.

class PlantBench:
    """A plant on the test's executor, its odom, joint_states and /clock heard, fed torques."""

    def __init__(self, ros_context, executor, topic_probe, spin_until, **values):
        overrides = [Parameter('max_position_error', value=0.0)]
        overrides += [Parameter(name, value=value) for name, value in values.items()]
        self.plant = PlantNode(context=ros_context, parameter_overrides=overrides)
        executor.add_node(self.plant)
        self.odom = topic_probe('odom', Odometry)
        self.joints = topic_probe('joint_states', JointState)
        self.clock = topic_probe('/clock', Clock)
        self.torques = topic_probe.node.create_publisher(
            Float64MultiArray, 'wheel_torques', CONTROL_QOS)
        self.spin_until = spin_until
        # Per published step: the odom's stamp, the plant's time and true state then.
        self.steps = []
        spin_until(lambda: len(self.odom) == 1 and len(self.joints) == 1
                   and self.torques.get_subscription_count() == 1, what='step 0')
        self._take()

    def _take(self):
        plant = self.plant
        self.steps.append((ns_from_time(self.odom.last.header.stamp), plant.sim_time_ns,
                           plant.state))

    def answer(self, torque):
        """Answer the step published last with ``torque``; wait for the next one."""
        count = len(self.odom)
        self.torques.publish(Float64MultiArray(data=list(torque)))
        self.spin_until(lambda: len(self.odom) > count and len(self.joints) > count,
                        what=f'the step after {count}')
        self._take()


@pytest.fixture
def plant_bench(ros_context, executor, topic_probe, spin_until):
    """Return a factory of PlantBench of a plant with the given parameter values."""
    return lambda **values: PlantBench(ros_context, executor, topic_probe, spin_until,
                                       **values)


def test_a_lockstep_step_of_n_control_periods(plant_bench):
    """publish_rate 100 Hz at a 1 ms control period: 10 integration periods per torque."""
    bench = plant_bench(publish_rate=100.0, **CART_VALUES)
    integrator, state = CartIntegrator(CART), (0.1, 1.0, 0.0, 0.0, 0.0)
    torques = [(0.5 * k, 0.3 - 0.1 * k) for k in range(6)]
    for k, torque in enumerate(torques, 1):
        bench.answer(torque)
        for _ in range(10):
            state = integrator.step(state, torque, PERIOD)
        assert bench.plant.step_index == 10 * k
        assert bench.plant.state == state  # the same periods, the same arithmetic
    assert [ns_from_time(message.clock) for message in bench.clock.messages] == [
        10_000_000 * k for k in range(len(torques) + 1)]
    assert [stamp for stamp, _, _ in bench.steps] == [
        10_000_000 * k for k in range(len(torques) + 1)]
    # The wheels turned through all ten periods of each step.
    _, _, _, v, w = state
    assert bench.joints.last.velocity.tolist() == pytest.approx(
        [(v + 0.25 * w) / 0.1, (v - 0.25 * w) / 0.1], rel=1e-12)


def test_a_delayed_plant_publishes_each_measurement_at_its_stamp_d_later(plant_bench):
    """sensor_delay 3 ms: odom and joint_states of t - 3 ms, stamped t - 3 ms, at /clock t."""
    delay_steps, torque = 3, (0.8, 0.4)
    bench = plant_bench(sensor_delay=0.003, **CART_VALUES)
    for _ in range(12):
        bench.answer(torque)
    # The truth of the cart under the torque held from t = 0 (each step is answered with it,
    # and the steps without a measurement hold it).
    integrator, truth = CartIntegrator(CART), [(0.1, 1.0, 0.0, 0.0, 0.0)]
    for _ in range(30):
        truth.append(integrator.step(truth[-1], torque, PERIOD))
    stamps = [stamp for stamp, _, _ in bench.steps]
    published_at = [now for _, now, _ in bench.steps]
    # Building up: 0 at 0, 1 ms at 2 ms, 2 ms at 4 ms; then 3 ms late at every step.
    assert stamps[:3] == [0, 1_000_000, 2_000_000]
    assert published_at[:3] == [0, 2_000_000, 4_000_000]
    assert all(now - stamp == delay_steps * 1_000_000
               for stamp, now in zip(stamps[3:], published_at[3:]))
    assert all(b - a == 1_000_000 for a, b in zip(stamps, stamps[1:]))
    # Each odom is the truth at its stamp; joint_states carry the same stamp.
    for message, stamp in zip(bench.odom.messages, stamps):
        got_stamp, pose, twist = planar_from_odometry(message)
        x, y, theta, v, w = truth[stamp // 1_000_000]
        assert got_stamp == stamp
        assert pose == pytest.approx((x, y, theta), abs=1e-12)
        assert twist == pytest.approx((v, CART.com_offset * w, w), abs=1e-12)
    assert [ns_from_time(m.header.stamp) for m in bench.joints.messages] == stamps
    # /clock ticked every step, the steps without a measurement too, and the plant's own
    # state is the truth now.
    assert [ns_from_time(m.clock) for m in bench.clock.messages] == [
        1_000_000 * k for k in range(published_at[-1] // 1_000_000 + 1)]
    assert bench.plant.state == pytest.approx(truth[published_at[-1] // 1_000_000], abs=1e-12)


def test_a_delay_of_less_than_a_step_ticks_the_clock_at_each_measurement(plant_bench):
    """100 Hz steps of 10 ms, 4 ms late: odom of 6, 16, 26 ms at 10, 20, 30 ms."""
    bench = plant_bench(publish_rate=100.0, sensor_delay=0.004, **CART_VALUES)
    for _ in range(4):
        bench.answer((0.5, 0.5))
    ms = 1_000_000
    assert [(stamp, now) for stamp, now, _ in bench.steps] == [
        (6 * ms, 10 * ms), (16 * ms, 20 * ms), (26 * ms, 30 * ms), (36 * ms, 40 * ms),
        (46 * ms, 50 * ms)]
    # Step 0 had no measurement yet: /clock only, and on at once. Each measurement's time
    # is a tick too, for the reference of its stamp.
    assert [ns_from_time(m.clock) // ms for m in bench.clock.messages] == [
        0, 6, 10, 16, 20, 26, 30, 36, 40, 46, 50]
    # No torque came before the first measurement went out: the first step held none.
    integrator, state = CartIntegrator(CART), (0.1, 1.0, 0.0, 0.0, 0.0)
    for k in range(46):
        state = integrator.step(state, (0.5, 0.5) if k >= 10 else (0.0, 0.0), PERIOD)
    _, pose, twist = planar_from_odometry(bench.odom.last)
    assert pose == pytest.approx(state[:3], abs=1e-12) and twist[0] == pytest.approx(state[3])


def test_plant_odometry_of_the_axle(plant_bench):
    bench = plant_bench(odom_point='axle', **CART_VALUES)
    for _ in range(5):
        bench.answer((1.0, 0.2))
    d = CART.com_offset
    for message, (_, _, (x, y, theta, v, w)) in zip(bench.odom.messages, bench.steps):
        _, pose, twist = planar_from_odometry(message)
        assert pose == pytest.approx((x - d * math.cos(theta), y - d * math.sin(theta), theta),
                                     abs=1e-12)
        assert twist == pytest.approx((v, 0.0, w), abs=1e-12)
    assert bench.steps[-1][2][4] != 0.0  # it turned


def test_plant_joint_states_of_encoders_noise_and_a_lagging_motor(plant_bench):
    """Ticks, seeded noise and the applied torque as effort, against their expectation."""
    ticks, noise, lag, seed = 512, 0.2, 0.005, 42
    bench = plant_bench(encoder_resolution=ticks, joint_velocity_noise=noise,
                        actuator_time_constant=lag, seed=seed, initial_velocity=[1.0, 0.5],
                        **CART_VALUES)
    angles = [list(bench.plant.cart.wheel_angles)]
    for _ in range(20):
        bench.answer((3.0, 1.0))
        angles.append(list(bench.plant.cart.wheel_angles))
    tick, draws = 2.0 * math.pi / ticks, random.Random(seed)
    for k, (message, (_, _, state), angle) in enumerate(
            zip(bench.joints.messages, bench.steps, angles)):
        for position, exact in zip(message.position, angle):
            assert position / tick == pytest.approx(round(position / tick), abs=1e-9)
            assert 0.0 <= exact - position < tick + 1e-12
        v, w = state[3], state[4]
        expected = [(v + 0.25 * w) / 0.1 + draws.gauss(0.0, noise),
                    (v - 0.25 * w) / 0.1 + draws.gauss(0.0, noise)]
        assert message.velocity.tolist() == pytest.approx(expected, abs=1e-12)
        rise = 1.0 - math.exp(-k * PERIOD / lag)
        assert message.effort.tolist() == pytest.approx([3.0 * rise, 1.0 * rise], abs=1e-12)
    assert bench.joints.messages[-1].position[0] > 10 * tick  # the wheels turned


@pytest.mark.parametrize('values, words', [
    ({'sensor_delay': 0.0025}, 'sensor_delay must be a whole number of control periods'),
    ({'sensor_delay': 0.002, 'publish_clock': False}, 'sensor_delay in lockstep needs'),
    ({'sensor_delay': 0.002, 'follower_topics': ['/b/odom']}, 'sensor_delay in lockstep'),
    ({'coulomb_friction': -1.0}, 'coulomb_friction'),
    ({'actuator_time_constant': math.nan}, 'actuator_time_constant'),
    ({'odom_point': 'wheel'}, 'odom_point must be one of c, axle'),
])
def test_effects_out_of_range_are_refused_with_their_name(ros_context, values, words):
    with pytest.raises(ConfigurationError, match=words):
        PlantNode(context=ros_context, parameter_overrides=[
            Parameter(name, value=value) for name, value in values.items()])


def test_a_lagging_motor_set_at_run_time_starts_from_the_torque_applied(plant_bench):
    bench = plant_bench(**CART_VALUES)
    bench.answer((2.0, 2.0))
    assert bench.plant.set_parameters([
        Parameter('actuator_time_constant', value=0.01),
        Parameter('coulomb_friction', value=0.1)])[0].successful
    bench.answer((0.0, 0.0))
    rise = math.exp(-PERIOD / 0.01)
    assert bench.joints.last.effort.tolist() == pytest.approx([2.0 * rise, 2.0 * rise])


@pytest.mark.parametrize('delay', [0.004, 0.02])
def test_a_loop_of_a_real_cart_with_every_effect_runs_and_tracks(cart_loop, delay):
    """100 Hz joint states, late, ticks, noise, lag, friction: no stall, no divergence."""
    duration = 3.0
    plant = dict(CART_VALUES, initial_pose=[0.1, -0.1, 0.0], publish_rate=100.0,
                 sensor_delay=delay, encoder_resolution=4096, joint_velocity_noise=0.05,
                 actuator_time_constant=0.01, coulomb_friction=0.15, linear_friction=3.0,
                 angular_friction=0.3, seed=1, max_position_error=1.0)
    controller = dict(CART_VALUES, law='io_linearization', k0=25.0, k1=10.0, feedforward=True)
    reference = {'linear_velocity': 0.8, 'angular_velocity': 0.4, 'com_offset': 0.2}
    loop = cart_loop(overrides={'plant': plant, 'controller': controller,
                                'reference': reference}, duration=duration)
    started = time.monotonic()
    summary = loop.run(duration)
    node = loop.nodes['plant']
    assert node.done.result() == 'finished' and not summary['diverged']
    assert node.step_index == 3000
    # 300 steps of 10 ms, each of a measurement of its own: those of the last steps were
    # still on their way at the end.
    stamps = np.unique(loop.samples.odom_time)
    late = math.ceil(delay / 0.01 - 1e-9)
    first = late * 0.01 - delay
    np.testing.assert_allclose(stamps, first + 0.01 * np.arange(300 - late), atol=1e-9)
    assert len(loop.samples.torque_time) >= 299 - late
    assert summary['final_position_error_m'] < 0.05
    assert time.monotonic() - started < 30.0


def test_realtime_sensor_delay_publishes_measurements_that_old(
        ros_context, executor, topic_probe, spin_until):
    delay = 0.05
    executor.add_node(PlantNode(context=ros_context, parameter_overrides=[
        Parameter('mode', value='realtime'), Parameter('publish_rate', value=200.0),
        Parameter('sensor_delay', value=delay)]))
    node = topic_probe.node
    received = []
    node.create_subscription(Odometry, 'odom', lambda message: received.append(
        (node.get_clock().now().nanoseconds, ns_from_time(message.header.stamp))), CONTROL_QOS)
    torques = node.create_publisher(Float64MultiArray, 'wheel_torques', CONTROL_QOS)
    spin_until(lambda: torques.get_subscription_count() == 1, what='the plant on torques')
    spin_until(lambda: len(received) >= 20, what='20 delayed odometry messages')
    ages = [(now - stamp) * 1e-9 for now, stamp in received]
    assert min(ages) >= delay
    assert statistics.median(ages) < delay + 0.05  # late by the delay, not by much more
    assert all(b > a for (_, a), (_, b) in zip(received, received[1:]))
