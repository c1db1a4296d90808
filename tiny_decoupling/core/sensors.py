"""
What a real cart's sensors make of its motion: the plant's odometry and joint states.

A cart under ros2_control reports its wheels through encoders, which count whole ticks, and
rates that are noisy; its messages come some time after the measurement they carry, stamped
with the measurement's time. :class:`CartSensors` measures the simulated cart as such
sensors would (each effect off by default, the noise seeded, so runs repeat exactly), and
:class:`DelayLine` (wall time) and :class:`LockstepDelay` (lockstep steps) hold measurements
back. The odometry stays exact: the truth at its stamp, of point c or of the axle centre
(REP-105 ``base_link``). :class:`SimulatedCart` is what the plant node runs: the cart's
true motion (:class:`~tiny_decoupling.core.model.CartIntegrator`) with its wheel angles, and
its sensors. No ROS here.
"""

from collections import deque
import math
import random
from typing import Any, Deque, Optional, Sequence, Tuple

from tiny_decoupling.core.frames import from_point_c, POINTS
from tiny_decoupling.core.model import CartIntegrator, CartParameters

__all__ = ['CartSensors', 'delay_in_periods', 'DelayLine', 'LockstepDelay', 'quantize',
           'SimulatedCart']


def quantize(angle: float, ticks: int) -> float:
    """
    Return ``angle`` (rad) as an encoder of ``ticks`` ticks a revolution counts it.

    The count is the floor of the angle in ticks: a wheel that has not yet turned a whole
    tick further reads the tick before. ``ticks`` 0 is an exact encoder.
    """
    if ticks <= 0:
        return angle
    tick = 2.0 * math.pi / ticks
    return math.floor(angle / tick) * tick


class CartSensors:
    """
    Measure the cart as its odometry and wheel sensors report it.

    Parameters
    ----------
    cart : CartParameters
        The cart measured.
    odom_point : str
        What the odometry describes: ``c`` (the paper's point c, twist (v, d w, w)) or
        ``axle`` (REP-105 base_link at the axle centre, twist (v, 0, w)).
    encoder_resolution : int
        Encoder ticks per wheel revolution; 0: exact wheel angles.
    velocity_noise : float
        Standard deviation of the Gaussian noise on each wheel rate, rad/s.
    seed : int
        Seed of the noise: the same seed gives the same noise.

    """

    def __init__(self, cart: CartParameters, odom_point: str = 'c', encoder_resolution: int = 0,
                 velocity_noise: float = 0.0, seed: int = 0) -> None:
        if odom_point not in POINTS:
            raise ValueError(f'odom_point must be one of {", ".join(POINTS)}, got {odom_point!r}')
        self.odom_point = odom_point
        self._random = random.Random(seed)
        self.configure(cart, encoder_resolution, velocity_noise)

    def configure(self, cart: CartParameters, encoder_resolution: int,
                  velocity_noise: float) -> None:
        """Measure with changed dimensions, resolution or noise; the noise's sequence goes on."""
        if not (isinstance(encoder_resolution, int) and encoder_resolution >= 0):
            raise ValueError(f'encoder_resolution must be an integer >= 0, got '
                             f'{encoder_resolution!r}')
        if not (math.isfinite(velocity_noise) and velocity_noise >= 0.0):
            raise ValueError(f'joint_velocity_noise must be a finite number >= 0, got '
                             f'{velocity_noise!r}')
        self.cart = cart
        self.encoder_resolution = encoder_resolution
        self.velocity_noise = float(velocity_noise)
        self._dimensions = (cart.com_offset, cart.half_track, cart.wheel_radius)
        self._exact = self.odom_point == 'c' and not encoder_resolution and not velocity_noise

    def measure(self, state: Sequence[float], wheel_angles: Sequence[float]) -> Tuple[
            Tuple[float, float, float], Tuple[float, float, float], Sequence[float],
            Tuple[float, float]]:
        """
        Return the odometry's pose and twist and the (right, left) wheel positions and rates.

        ``state`` is the true (x, y, theta, v, w) of point c, ``wheel_angles`` the true
        angles. The odometry is exact; the positions are what the encoders count (with an
        exact encoder, ``wheel_angles`` itself), the rates the true ones plus the noise (one
        draw per wheel and measurement).
        """
        x, y, theta, v, w = state
        d, r, rho = self._dimensions
        if self._exact:  # the paper's cart, measured as it is: as fast as it can be
            return (x, y, theta), (v, d * w, w), wheel_angles, ((v + r * w) / rho,
                                                                (v - r * w) / rho)
        if self.odom_point == 'c':
            pose, twist = (x, y, theta), (v, d * w, w)
        else:
            pose, twist = from_point_c(self.odom_point, (x, y, theta), (v, d * w, w), d)
        ticks = self.encoder_resolution
        positions = ((quantize(wheel_angles[0], ticks), quantize(wheel_angles[1], ticks))
                     if ticks else wheel_angles)
        noise = self.velocity_noise
        if noise > 0.0:
            gauss = self._random.gauss
            rates = ((v + r * w) / rho + gauss(0.0, noise), (v - r * w) / rho + gauss(0.0, noise))
        else:
            rates = ((v + r * w) / rho, (v - r * w) / rho)
        return pose, twist, positions, rates


class SimulatedCart:
    """
    The cart as the plant simulates it: its true state and wheel angles, and its sensors.

    Parameters
    ----------
    initial_state : sequence of float
        (x, y, theta, v, w) at the start, of point c; the wheel angles start at 0.
    integrator : CartIntegrator
        Its dynamics and drivetrain.
    sensors : CartSensors
        Its sensors.

    Attributes
    ----------
    state : tuple of float
        The true (x, y, theta, v, w) now.
    wheel_angles : list of float
        The true (right, left) wheel angles now, rad.

    """

    def __init__(self, initial_state: Sequence[float], integrator: CartIntegrator,
                 sensors: CartSensors) -> None:
        self.state = tuple(initial_state)
        self.wheel_angles = [0.0, 0.0]
        self.integrator = integrator
        self.sensors = sensors

    def drive_with(self, integrator: CartIntegrator, command: Sequence[float]) -> None:
        """Integrate with ``integrator`` from now on; the motors' torque goes on as it is."""
        integrator.applied = self.integrator.applied_torque(command)
        self.integrator = integrator

    def advance(self, command: Sequence[float], period: float) -> Tuple[float, ...]:
        """Integrate ``period`` s with ``command`` (right, left) held; return the new state."""
        before = self.state
        after = self.state = self.integrator.step(before, command, period)
        cart = self.integrator.params
        rho, half_track = cart.wheel_radius, cart.half_track
        # Trapezoid on the wheel rates (v +/- R w) / rho: exact under a torque that is held
        # and applied as it is (v and w are then linear in time).
        v_mean, w_mean = 0.5 * (before[3] + after[3]), 0.5 * (before[4] + after[4])
        angles = self.wheel_angles
        angles[0] += period * (v_mean + half_track * w_mean) / rho
        angles[1] += period * (v_mean - half_track * w_mean) / rho
        return after


def delay_in_periods(delay: float, period: float) -> int:
    """Return a sensor delay of ``delay`` s in control periods of ``period`` s (ValueError)."""
    periods = delay / period
    if not (math.isfinite(periods) and periods >= 0.0
            and abs(periods - round(periods)) <= 1e-6 * max(1.0, periods)):
        raise ValueError(f'sensor_delay must be a whole number of control periods in lockstep '
                         f'({period:g} s), got {delay!r}')
    return int(round(periods))


class DelayLine:
    """
    Measurements held back until they are ``delay_ns`` old, on a clock that runs on its own.

    :meth:`push` each measurement with its stamp; :meth:`due` gives the newest that has
    become old enough, once (older ones not yet given are dropped, as a sensor that publishes
    at a fixed rate drops what it could not send), or None.
    """

    def __init__(self, delay_ns: int) -> None:
        if delay_ns < 0:
            raise ValueError(f'the delay must be >= 0, got {delay_ns!r} ns')
        self.delay_ns = int(delay_ns)
        self._held: Deque[Tuple[int, Any]] = deque()

    def __len__(self) -> int:
        """Return how many measurements are held."""
        return len(self._held)

    def push(self, stamp_ns: int, measurement: Any) -> None:
        """Hold ``measurement``, taken at ``stamp_ns``."""
        self._held.append((stamp_ns, measurement))

    def due(self, now_ns: int) -> Optional[Any]:
        """Return the newest measurement taken at or before ``now_ns - delay_ns``, or None."""
        latest = now_ns - self.delay_ns
        held = self._held
        measurement = None
        while held and held[0][0] <= latest:
            measurement = held.popleft()[1]
        return measurement


class LockstepDelay:
    """
    Measurements of a lockstep plant, each published ``delay`` control periods after it is made.

    A step publishes every ``per_step`` control periods the measurement made ``delay`` periods
    before: the plant makes one at each period index i that :meth:`measures_at` (i + delay a
    multiple of per_step) and hands it to :meth:`push`, and each step publishes what
    :meth:`publish` gives. A step waits for the controller's answer to what it publishes, and
    the controller answers a stamp once, so every published step must carry a measurement
    newer than the last; before ``delay`` has passed there is none that old. The delay is
    therefore built up: while it is not reached, a step publishes the oldest measurement held
    only if the step before published none, so a step that publishes nothing (and waits for
    nothing) never follows another; then each step publishes the measurement of ``delay``
    periods before. Every measurement is published once, in order, stamped with its time.
    """

    def __init__(self, delay: int, per_step: int) -> None:
        if delay < 0 or per_step < 1:
            raise ValueError(f'the delay must be >= 0 periods and a step >= 1 period, got '
                             f'{delay!r} and {per_step!r}')
        self.delay, self.per_step = int(delay), int(per_step)
        # Held at a step besides the one it publishes, once the delay is reached.
        self._in_flight = self.delay // self.per_step
        self._held: Deque[Any] = deque()
        self._published_last = False  # whether the previous step published a measurement

    def measures_at(self, index: int) -> bool:
        """Say whether a measurement is taken at control period ``index``."""
        return (index + self.delay) % self.per_step == 0

    def push(self, measurement: Any) -> None:
        """Hold a measurement taken now."""
        self._held.append(measurement)

    def publish(self) -> Optional[Any]:
        """Return the measurement this step publishes, or None (it publishes none)."""
        held = self._held
        if held and (len(held) > self._in_flight or not self._published_last):
            self._published_last = True
            return held.popleft()
        self._published_last = False
        return None
