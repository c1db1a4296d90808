"""
Reference carts: where the target is at time t, how fast it moves, and how it accelerates.

A reference sample is the target's pose q_r = (x, y, theta), its twist in its own frame
(v_x, v_y, w) as a REP-105 odometry twist, and its world-frame acceleration q_ddot_r (for
feed-forward). Every reference is a cart of the same kind as the tracked one, so its motion
obeys the no-side-slip constraint exactly. Shapes: :class:`Circle` (the paper's),
:class:`Line`, :class:`FigureEight` and :class:`Sinusoid`, the last three built on
:class:`AxleCurve` (any smooth curve of the axle); :func:`make_reference` builds one by
name from parameter values. No ROS here.
"""

from dataclasses import dataclass, fields
from functools import cached_property, partial
import math
from typing import NamedTuple

__all__ = ['AxleCurve', 'Circle', 'FigureEight', 'Line', 'make_reference', 'new_sample',
           'ReferenceSample', 'SHAPES', 'Sinusoid']

_TWO_PI = 2.0 * math.pi


class ReferenceSample(NamedTuple):
    """One sample of the reference cart (a named tuple: made at every step, kept cheap)."""

    pose: tuple          # (x, y, theta) in m, m, rad
    twist: tuple         # (v_x, v_y, w) in the reference's frame, m/s, m/s, rad/s
    acceleration: tuple  # (x_ddot, y_ddot, theta_ddot) in the world frame


# new_sample((pose, twist, acceleration)) is ReferenceSample(pose, twist, acceleration) made
# as a tuple is, without the named tuple's __new__ in Python: a sample is made at every step.
new_sample = partial(tuple.__new__, ReferenceSample)


@dataclass(frozen=True)
class Circle:
    """
    The paper's reference cart: constant forward speed v and yaw rate w (a line if w = 0).

    The reference is a cart of the same kind as the tracked one: its pose is that of its
    point c, ``com_offset`` ahead of its axle, so its motion obeys the same no-side-slip
    constraint. The axle centre runs on a circle of radius v/w (paper fig. 3: v = 2.5 m/s,
    w = 1 rad/s, radius 2.5 m); point c on a concentric circle of radius sqrt((v/w)^2 + d^2).
    """

    linear_velocity: float = 2.5
    angular_velocity: float = 1.0
    initial_pose: tuple = (0.0, 0.0, 0.0)
    com_offset: float = 1.0

    # Checked by make_reference only: a Circle built directly takes what it always took.
    _limits = {'com_offset': '>= 0'}

    @cached_property
    def _constants(self) -> tuple:
        """Return what :meth:`sample` needs that does not change with t (the fields are frozen)."""
        x0, y0, th0 = self.initial_pose
        v, w, d = self.linear_velocity, self.angular_velocity, self.com_offset
        turning = abs(w) > 1e-12
        return (th0, w, d, v, turning, x0 - d * math.cos(th0), y0 - d * math.sin(th0),
                v / w if turning else 0.0, math.sin(th0), math.cos(th0), (v, d * w, w),
                -v * w, d * w * w, v * w, x0, y0)

    def sample(self, t: float) -> ReferenceSample:
        """Return the reference at time t (s)."""
        (th0, w, d, v, turning, ax0, ay0, radius, s0, c0, twist, minus_vw, dww, vw, x0,
         y0) = self._constants
        th = th0 + w * t
        c, s = math.cos(th), math.sin(th)
        # Axle centre, then point c ahead of it.
        if turning:
            ax = ax0 + radius * (s - s0)
            ay = ay0 - radius * (c - c0)
        else:
            ax = x0 - d * c + v * t * c
            ay = y0 - d * s + v * t * s
        return new_sample(((ax + d * c, ay + d * s, th), twist,
                           (minus_vw * s - dww * c, vw * c - dww * s, 0.0)))


def _as_pose(value) -> tuple:
    """Return ``initial_pose`` as a tuple of 3 finite floats, or raise ValueError."""
    try:
        pose = tuple(float(item) for item in value)
    except (TypeError, ValueError):
        pose = ()
    if len(pose) != 3 or not all(map(math.isfinite, pose)):
        raise ValueError(f'initial_pose must be 3 finite numbers [x, y, theta], got {value!r}')
    return pose


class AxleCurve:
    """
    A reference cart whose axle centre runs along a smooth curve a(t): the building block.

    A subclass defines :meth:`axle`, the curve a(t) = (a_x, a_y) in a local frame with its
    analytic first, second and third time derivatives, and has the fields ``initial_pose``
    and ``com_offset``. From them :meth:`sample` derives the cart that drives along the
    curve without side slip (the no-side-slip constraint A(q) q_dot = 0 holds exactly):

    - heading theta = atan2(a_dot) (of -a_dot when :attr:`reversing`), speed
      v = |a_dot| (negative when reversing), yaw rate w = (a_dot x a_ddot) / |a_dot|^2 and
      theta_ddot = ((a_dot x a_dddot) - 2 w (a_dot . a_ddot)) / |a_dot|^2;
    - point c = a + d (cos theta, sin theta), twist (v, d w, w) in the cart's frame, and
      world-frame acceleration (c_ddot, theta_ddot) with c_ddot = a_ddot +
      d (-w^2 (cos theta, sin theta) + theta_ddot (-sin theta, cos theta)).

    Placement: ``initial_pose`` = (x0, y0, theta0) rotates the local frame by theta0 and
    shifts it so that point c is at (x0, y0) at t = 0. The heading at t = 0 is theta0 plus
    the local initial heading atan2(a_dot(0)), so theta0 is the initial heading only for
    curves that start along the local x axis (a line, or any curve with a_dot_y(0) = 0 and
    a_dot_x(0) > 0 forward, < 0 reversing).

    The heading is continuous in t (it is not wrapped, and may grow without bound for a
    curve that keeps turning): it is atan2 of the curve's velocity plus the multiple of
    2 pi that is nearest to a tracked estimate. The estimate integrates the yaw rate from
    t = 0 in small steps (each turning by at most about pi/8), snapping to the exact atan2
    after every step, so no error accumulates. When the curve's velocity is periodic,
    a_dot(t + P) = a_dot(t) with P = :attr:`velocity_period`, this is done once, over one
    period, into a table of the unwrapped heading on a grid fine enough that the heading
    moves by less than pi/2 within a cell; a sample then costs one table look-up, and the
    heading gains the curve's whole turning (a multiple of 2 pi) every period. Curves without
    a periodic velocity (:attr:`velocity_period` None) are tracked from t = 0 on every
    call, which costs time proportional to t.

    The curve must be regular: curves with a_dot = 0 somewhere are not allowed, since the
    heading and w are undefined where the axle stops (a cart cannot pivot there and keep to
    the curve). :meth:`sample` raises ValueError where it meets such a point.
    """

    #: Drive the curve backwards: the heading is that of -a_dot and v < 0.
    reversing = False
    #: P with a_dot(t + P) = a_dot(t), s, or None if the velocity is not periodic.
    velocity_period = None

    _STEP_TURN = math.pi / 8.0   # heading change aimed at per tracking step, rad
    _CELL_TURN = math.pi / 2.0   # largest heading excursion allowed within a table cell, rad
    _MAX_CELLS = 1 << 20

    def axle(self, t: float) -> tuple:
        """
        Return the axle centre and its derivatives at time t (s), in the curve's local frame.

        Returns
        -------
        tuple of float
            (a_x, a_y, a_x_dot, a_y_dot, a_x_ddot, a_y_ddot, a_x_dddot, a_y_dddot) in m and
            m/s^k.

        """
        raise NotImplementedError

    def sample(self, t: float) -> ReferenceSample:
        """Return the reference at time t (s)."""
        ax, ay, acx, acy, v, angle, w, theta_ddot = self._driving(t)
        origin_x, origin_y, start_x, start_y, cos0, sin0, theta0 = self._placement
        d = self.com_offset
        ax, ay = ax - start_x, ay - start_y
        theta = theta0 + self._continuous_heading(t, angle)
        c, s = math.cos(theta), math.sin(theta)
        return ReferenceSample(
            # Axle centre in the world, then point c ahead of it.
            pose=(origin_x + cos0 * ax - sin0 * ay + d * c,
                  origin_y + sin0 * ax + cos0 * ay + d * s, theta),
            twist=(v, d * w, w),
            # c_ddot = a_ddot + d (-w^2 (cos, sin) + theta_ddot (-sin, cos)).
            acceleration=(cos0 * acx - sin0 * acy - d * (w * w * c + theta_ddot * s),
                          sin0 * acx + cos0 * acy + d * (theta_ddot * c - w * w * s),
                          theta_ddot),
        )

    # The heading, made continuous.

    def _driving(self, t):
        """
        Return (a_x, a_y, a_x_ddot, a_y_ddot, v, heading angle, w, theta_ddot) at t, locally.

        The heading angle is the atan2 of the driving direction, w = (a_dot x a_ddot) /
        |a_dot|^2 and theta_ddot = ((a_dot x a_dddot) - 2 w (a_dot . a_ddot)) / |a_dot|^2.
        """
        ax, ay, vx, vy, acx, acy, jx, jy = self.axle(t)
        speed_sq = vx * vx + vy * vy
        if not speed_sq > 0.0:
            raise ValueError(f'the axle of {type(self).__name__} stops at t = {t!r} s: its '
                             'heading is undefined there (curves with a_dot = 0 are not allowed)')
        w = (vx * acy - vy * acx) / speed_sq
        theta_ddot = ((vx * jy - vy * jx) - 2.0 * w * (vx * acx + vy * acy)) / speed_sq
        if self.reversing:
            return ax, ay, acx, acy, -math.sqrt(speed_sq), math.atan2(-vy, -vx), w, theta_ddot
        return ax, ay, acx, acy, math.sqrt(speed_sq), math.atan2(vy, vx), w, theta_ddot

    def _heading_rates(self, t):
        """Return (atan2 of the driving direction, w, theta_ddot) at t, in the local frame."""
        return self._driving(t)[5:]

    def _track(self, t_start, heading, t_end, max_step):
        """
        Return the continuous heading at t_end, from its value at t_start, and its excursion.

        Steps of at most ``max_step`` s, each short enough that the heading predicted from w
        and theta_ddot turns by about _STEP_TURN at most; after each step the heading is
        the exact atan2 on the branch nearest to the prediction.
        """
        t, excursion = t_start, 0.0
        _, w, theta_ddot = self._heading_rates(t)
        start = heading
        direction = 1.0 if t_end >= t_start else -1.0
        while direction * (t_end - t) > 0.0:
            step = min(direction * (t_end - t), max_step,
                       self._STEP_TURN / max(abs(w), 1e-300),
                       math.sqrt(self._STEP_TURN / max(abs(theta_ddot), 1e-300)))
            t = t_end if step >= direction * (t_end - t) else t + direction * step
            predicted = heading + direction * step * (w + 0.5 * direction * step * theta_ddot)
            angle, w, theta_ddot = self._heading_rates(t)
            heading = angle + _TWO_PI * round((predicted - angle) / _TWO_PI)
            excursion = max(excursion, abs(heading - start))
        return heading, excursion

    @cached_property
    def _heading_table(self):
        """(period, cells, unwrapped heading at the cell edges, turning per period)."""
        period = self.velocity_period
        cells = 64
        while True:
            cell = period / cells
            table = [self._heading_rates(0.0)[0]]
            for i in range(cells):
                heading, excursion = self._track(i * cell, table[-1], (i + 1) * cell, cell)
                if excursion > self._CELL_TURN:
                    break
                table.append(heading)
            else:
                return period, cells, tuple(table), table[-1] - table[0]
            if cells >= self._MAX_CELLS:
                raise ValueError(f'{type(self).__name__} turns too fast to track its heading')
            cells *= 4

    def _continuous_heading(self, t, angle):
        """Return ``angle`` (the atan2 of the driving direction at t) plus k 2 pi."""
        if self.velocity_period is None:
            estimate = self._track(0.0, self._heading_rates(0.0)[0], t, 1.0)[0]
        else:
            period, cells, table, turning = self._heading_table
            laps = math.floor(t / period)
            index = min(int((t - laps * period) / period * cells), cells - 1)
            estimate = table[index] + laps * turning
        return angle + _TWO_PI * round((estimate - angle) / _TWO_PI)

    @cached_property
    def _placement(self):
        """Return where the local frame's axle start goes in the world, and its rotation."""
        x0, y0, theta0 = self.initial_pose
        start_x, start_y = self.axle(0.0)[:2]
        heading = theta0 + self._continuous_heading(0.0, self._heading_rates(0.0)[0])
        d = self.com_offset
        return (x0 - d * math.cos(heading), y0 - d * math.sin(heading), start_x, start_y,
                math.cos(theta0), math.sin(theta0), theta0)


@dataclass(frozen=True)
class Line(AxleCurve):
    """
    A cart driving straight at constant speed: a(t) = (v t, 0) in the local frame.

    The heading stays theta0 (``initial_pose[2]``). A negative ``linear_velocity`` drives
    the cart backwards along that heading (v < 0; the heading does not flip by pi).
    """

    linear_velocity: float = 2.5
    initial_pose: tuple = (0.0, 0.0, 0.0)
    com_offset: float = 1.0

    _limits = {'linear_velocity': '!= 0', 'com_offset': '>= 0'}
    velocity_period = 1.0  # a_dot is constant: any period will do

    def __post_init__(self):
        _validate(self)

    @property
    def reversing(self) -> bool:
        """Say whether the cart drives backwards (``linear_velocity`` < 0)."""
        return self.linear_velocity < 0.0

    def axle(self, t: float) -> tuple:
        """Return a(t) = (v t, 0) and its derivatives; see :meth:`AxleCurve.axle`."""
        v = self.linear_velocity
        return (v * t, 0.0, v, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class FigureEight(AxleCurve):
    """
    A figure eight: the axle runs on a lemniscate of Gerono, one lap per ``period``.

    a(t) = (size sin(W t), (size / 2) sin(2 W t)), W = 2 pi / period, so the eight is
    2 size wide and size high in its local frame, crosses itself at the local origin and
    closes after one period (the heading turns by -3 pi / 2 and back: no net turning). At
    t = 0 the axle is at the crossing, heading pi/4 in the local frame, so the start
    heading is theta0 + pi/4.
    """

    size: float = 2.0
    period: float = 20.0
    initial_pose: tuple = (0.0, 0.0, 0.0)
    com_offset: float = 1.0

    _limits = {'size': '> 0', 'period': '> 0', 'com_offset': '>= 0'}

    def __post_init__(self):
        _validate(self)

    @property
    def velocity_period(self) -> float:
        """Return the period of the velocity: one lap."""
        return self.period

    def axle(self, t: float) -> tuple:
        """Return the lemniscate and its derivatives; see :meth:`AxleCurve.axle`."""
        rate = _TWO_PI / self.period
        a = self.size
        s1, c1 = math.sin(rate * t), math.cos(rate * t)
        s2, c2 = math.sin(2.0 * rate * t), math.cos(2.0 * rate * t)
        return (a * s1, 0.5 * a * s2,
                a * rate * c1, a * rate * c2,
                -a * rate ** 2 * s1, -2.0 * a * rate ** 2 * s2,
                -a * rate ** 3 * c1, -4.0 * a * rate ** 3 * c2)


@dataclass(frozen=True)
class Sinusoid(AxleCurve):
    """
    A slalom: the axle runs on a(t) = (v t, amplitude sin(2 pi t / period)).

    The axle advances at ``linear_velocity`` along the local x axis and swings
    ``amplitude`` to either side; its speed is |a_dot| >= |v|. At t = 0 it heads
    atan2(2 pi amplitude / period, v) in the local frame. A negative ``linear_velocity``
    drives the cart backwards along the curve (v < 0, heading that of -a_dot).
    """

    linear_velocity: float = 1.0
    amplitude: float = 0.5
    period: float = 5.0
    initial_pose: tuple = (0.0, 0.0, 0.0)
    com_offset: float = 1.0

    _limits = {'linear_velocity': '!= 0', 'amplitude': '>= 0', 'period': '> 0',
               'com_offset': '>= 0'}

    def __post_init__(self):
        _validate(self)

    @property
    def reversing(self) -> bool:
        """Say whether the cart drives backwards (``linear_velocity`` < 0)."""
        return self.linear_velocity < 0.0

    @property
    def velocity_period(self) -> float:
        """Return the period of the velocity: ``period``."""
        return self.period

    def axle(self, t: float) -> tuple:
        """Return the sinusoid and its derivatives; see :meth:`AxleCurve.axle`."""
        rate = _TWO_PI / self.period
        a = self.amplitude
        s, c = math.sin(rate * t), math.cos(rate * t)
        return (self.linear_velocity * t, a * s,
                self.linear_velocity, a * rate * c,
                0.0, -a * rate ** 2 * s,
                0.0, -a * rate ** 3 * c)


SHAPES = ('circle', 'line', 'figure_eight', 'sinusoid')
_CLASSES = dict(zip(SHAPES, (Circle, Line, FigureEight, Sinusoid)))
_CONDITIONS = {'> 0': lambda x: x > 0.0, '>= 0': lambda x: x >= 0.0, '!= 0': lambda x: x != 0.0}


def _checked(shape_class, values, limits):
    """Return ``values`` of a shape's fields as floats (and a pose tuple), or raise ValueError."""
    checked = {}
    for name, value in values.items():
        if name == 'initial_pose':
            checked[name] = _as_pose(value)
            continue
        condition = limits.get(name)
        try:
            number = float(value)
        except (TypeError, ValueError):
            number = math.nan
        if not (math.isfinite(number) and (condition is None or _CONDITIONS[condition](number))):
            suffix = f' {condition}' if condition else ''
            raise ValueError(f'{name} of {shape_class.__name__} must be a finite number{suffix}, '
                             f'got {value!r}')
        checked[name] = number
    return checked


def _validate(shape):
    """Check a new shape's fields and store them as plain floats and a pose tuple."""
    values = {field.name: getattr(shape, field.name) for field in fields(shape)}
    for name, value in _checked(type(shape), values, shape._limits).items():
        object.__setattr__(shape, name, value)


def make_reference(shape: str, /, **values) -> Circle | Line | FigureEight | Sinusoid:
    """
    Build a reference cart by shape name from parameter values.

    Parameters
    ----------
    shape : str
        One of :data:`SHAPES`: 'circle' (:class:`Circle`: linear_velocity,
        angular_velocity, initial_pose, com_offset), 'line' (:class:`Line`:
        linear_velocity, initial_pose, com_offset), 'figure_eight' (:class:`FigureEight`:
        size, period, initial_pose, com_offset) or 'sinusoid' (:class:`Sinusoid`:
        linear_velocity, amplitude, period, initial_pose, com_offset).
    **values
        The shape's parameters. Keys the shape does not take are ignored, so a node can
        pass all its parameter values (including ``shape`` itself); parameters not given
        take the class's defaults.

    Returns
    -------
    Circle, Line, FigureEight or Sinusoid

    Raises
    ------
    ValueError
        For an unknown shape, or naming the parameter that is not finite or out of range:
        size > 0, period > 0, amplitude >= 0, com_offset >= 0, linear_velocity != 0 for a
        line or sinusoid, initial_pose 3 finite numbers.

    """
    if shape not in SHAPES:
        raise ValueError(f'shape must be one of {", ".join(SHAPES)}, got {shape!r}')
    shape_class = _CLASSES[shape]
    given = {field.name: values[field.name] for field in fields(shape_class)
             if field.name in values}
    return shape_class(**_checked(shape_class, given, shape_class._limits))
