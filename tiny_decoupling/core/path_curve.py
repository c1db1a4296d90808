"""
The curve a path-following reference drives: a planner's poses made smooth, and joined.

A planner (Nav2's) sends dense poses, about 5 cm apart on a grid, with the grid's noise and
with corners. A cart cannot follow a corner with its axle (it would have to stop and turn on
the spot), so the curve it drives is made smooth first (:func:`path_spline`):

1. the polyline of the points is resampled every ``spacing`` m of its length;
2. smoothed with a Gaussian of standard deviation ``smoothing`` m along the length, the ends
   padded by point reflection, so the end points stay where they are and a straight end
   stays straight (a circle of radius r moves inwards by about smoothing^2 / (2 r));
3. interpolated by a natural cubic spline in the chord length (:class:`Spline`), which has
   a continuous curvature, zero at the ends, and continues straight beyond them.

When a new path replaces the old one mid-way, :class:`Blend` joins the reference's current
pose, heading and curvature to the new curve over a distance, so that neither the pose nor
the velocities jump. No ROS here.
"""

from bisect import bisect_right
import math
from typing import Sequence, Tuple

import numpy as np

__all__ = ['Blend', 'path_points', 'path_spline', 'Spline', 'SPACING']

SPACING = 0.02  # m between the spline's knots
MAX_KNOTS = 200_000
MIN_LENGTH = 1e-3  # m: a shorter path is no path

# The derivatives of a planar curve at one parameter value: (x, y, x', y', x'', y'', x''', y''').
Derivatives = Tuple[float, float, float, float, float, float, float, float]


# m: no map is larger; beyond it a path's times and curvatures overflow.
MAX_COORDINATE = 1e6


def path_points(points: Sequence[Sequence[float]]) -> np.ndarray:
    """
    Return the points of a path as an (n, 2) array, repeated points left out.

    Raises
    ------
    ValueError
        If a coordinate is not finite or beyond MAX_COORDINATE, or fewer than two distinct
        points remain, or the path is shorter than MIN_LENGTH.

    """
    try:
        array = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise ValueError('path points must be pairs of numbers (x, y)') from None
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f'path points must be pairs (x, y), got an array of shape {array.shape}')
    if not np.isfinite(array).all():
        raise ValueError('path has a non-finite coordinate')
    if np.abs(array).max(initial=0.0) > MAX_COORDINATE:
        raise ValueError(f'path has a position beyond {MAX_COORDINATE:g} m of the origin')
    if len(array) > 1:
        keep = np.concatenate(([True], np.hypot(*np.diff(array, axis=0).T) > 1e-9))
        array = array[keep]
    if len(array) < 2:
        raise ValueError(f'path needs two distinct points at least, got {len(array)}')
    if np.hypot(*np.diff(array, axis=0).T).sum() < MIN_LENGTH:
        raise ValueError(f'path is shorter than {MIN_LENGTH:g} m')
    return array


def _resampled(points: np.ndarray, spacing: float) -> np.ndarray:
    """Return the polyline of ``points`` sampled every ``spacing`` m (about) of its length."""
    lengths = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))))
    count = int(min(max(math.ceil(lengths[-1] / spacing), 1), MAX_KNOTS))
    at = np.linspace(0.0, lengths[-1], count + 1)
    return np.column_stack((np.interp(at, lengths, points[:, 0]),
                            np.interp(at, lengths, points[:, 1])))


def _smoothed(points: np.ndarray, smoothing: float, spacing: float) -> np.ndarray:
    """Return evenly spaced ``points`` convolved with a Gaussian of ``smoothing`` m."""
    if smoothing <= 0.0 or len(points) < 3:
        return points
    sigma = smoothing / spacing
    reach = int(math.ceil(5.0 * sigma))  # the tails beyond 5 sigma weigh 6e-7
    offsets = np.arange(-reach, reach + 1)
    kernel = np.exp(-0.5 * (offsets / sigma) ** 2)
    kernel /= kernel.sum()
    columns = []
    for column in points.T:
        # Point reflection about each end: the end stays put, a straight end stays straight.
        padded = np.pad(column, reach, mode='reflect', reflect_type='odd')
        columns.append(np.convolve(padded, kernel, mode='valid'))
    smoothed = np.column_stack(columns)
    smoothed[0], smoothed[-1] = points[0], points[-1]
    return smoothed


class Spline:
    """
    The natural cubic spline through points, in their chord length u: x(u), y(u).

    C2 everywhere (so the curvature is continuous), its second derivatives zero at both
    ends, and continued as straight lines beyond them (u < 0 and u > :attr:`length`), which
    keeps it C2 there too. |C'(u)| is 1 to within (spacing x curvature)^2 / 24 or so.
    """

    def __init__(self, points: np.ndarray) -> None:
        points = np.asarray(points, dtype=float)
        chords = np.hypot(*np.diff(points, axis=0).T)
        if len(points) < 2 or not (chords > 0.0).all():
            raise ValueError('a spline needs distinct consecutive points')
        knots = np.concatenate(([0.0], np.cumsum(chords)))
        self.length = float(knots[-1])
        self.knots = knots
        self._knots = knots.tolist()
        self._coefficients = [self._cells(knots, points[:, k]) for k in (0, 1)]
        # As plain floats for the sampling of one parameter value at a time.
        self._cell_lists = [tuple(array.tolist() for array in coefficients)
                            for coefficients in self._coefficients]

    @staticmethod
    def _cells(knots: np.ndarray, values: np.ndarray) -> Tuple[np.ndarray, ...]:
        """Return the cubic (a, b, c, d) of each cell: a + b t + c t^2 + d t^3, t = u - u_i."""
        h = np.diff(knots)
        slopes = np.diff(values) / h
        n = len(values) - 1
        second = np.zeros(n + 1)
        if n > 1:
            # Thomas algorithm for the natural spline's second derivatives M_1..M_{n-1}.
            lower, diagonal, upper = h[:-1], 2.0 * (h[:-1] + h[1:]), h[1:]
            rhs = 6.0 * np.diff(slopes)
            diag, right = diagonal.tolist(), rhs.tolist()
            low, up = lower.tolist(), upper.tolist()
            for i in range(1, n - 1):
                factor = low[i] / diag[i - 1]
                diag[i] -= factor * up[i - 1]
                right[i] -= factor * right[i - 1]
            solution = [0.0] * (n - 1)
            solution[-1] = right[-1] / diag[-1]
            for i in range(n - 3, -1, -1):
                solution[i] = (right[i] - up[i] * solution[i + 1]) / diag[i]
            second[1:-1] = solution
        a = values[:-1]
        b = slopes - h * (2.0 * second[:-1] + second[1:]) / 6.0
        c = 0.5 * second[:-1]
        d = (second[1:] - second[:-1]) / (6.0 * h)
        return a, b, c, d

    def _end(self, k: int) -> Tuple[float, float]:
        """Return the value and slope of coordinate k at u = length."""
        a, b, c, d = (array[-1] for array in self._cell_lists[k])
        h = self._knots[-1] - self._knots[-2]
        return a + h * (b + h * (c + h * d)), b + h * (2.0 * c + 3.0 * h * d)

    def evaluate(self, u: float) -> Derivatives:
        """Return (x, y) and their first three derivatives at u."""
        out = [0.0] * 8
        if u <= 0.0 or u >= self.length:
            for k in (0, 1):
                if u <= 0.0:
                    value, slope = self._cell_lists[k][0][0], self._cell_lists[k][1][0]
                    out[k], out[2 + k] = value + slope * u, slope
                else:
                    value, slope = self._end(k)
                    out[k], out[2 + k] = value + slope * (u - self.length), slope
            return tuple(out)
        i = min(bisect_right(self._knots, u) - 1, len(self._knots) - 2)
        t = u - self._knots[i]
        for k in (0, 1):
            a, b, c, d = (array[i] for array in self._cell_lists[k])
            out[k] = a + t * (b + t * (c + t * d))
            out[2 + k] = b + t * (2.0 * c + 3.0 * d * t)
            out[4 + k] = 2.0 * c + 6.0 * d * t
            out[6 + k] = 6.0 * d
        return tuple(out)

    def evaluate_many(self, u: np.ndarray) -> np.ndarray:
        """Return an (8, len(u)) array: :meth:`evaluate` at each u."""
        u = np.asarray(u, dtype=float)
        i = np.clip(np.searchsorted(self.knots, u, side='right') - 1, 0, len(self.knots) - 2)
        t = u - self.knots[i]
        out = np.zeros((8, len(u)))
        below, above = u <= 0.0, u >= self.length
        for k in (0, 1):
            a, b, c, d = (array[i] for array in self._coefficients[k])
            out[k] = a + t * (b + t * (c + t * d))
            out[2 + k] = b + t * (2.0 * c + 3.0 * d * t)
            out[4 + k] = 2.0 * c + 6.0 * d * t
            out[6 + k] = 6.0 * d
            first_a, first_b = self._cell_lists[k][0][0], self._cell_lists[k][1][0]
            end_value, end_slope = self._end(k)
            out[k, below] = first_a + first_b * u[below]
            out[2 + k, below] = first_b
            out[k, above] = end_value + end_slope * (u[above] - self.length)
            out[2 + k, above] = end_slope
            out[4 + k, below | above] = out[6 + k, below | above] = 0.0
        return out

    def closest(self, x: float, y: float, tolerance: float = 0.1) -> Tuple[float, float]:
        """
        Return the parameter u of the curve's point nearest (x, y), and the distance.

        Of the points within ``tolerance`` m of the nearest distance, the first along the
        curve is taken (then the local minimum after it), so that on a path that comes back
        near itself the part nearer its start wins.
        """
        values = self.evaluate_many(self.knots)
        distances = np.hypot(values[0] - x, values[1] - y)
        index = int(np.argmax(distances <= distances.min() + tolerance))
        while index + 1 < len(distances) and distances[index + 1] < distances[index]:
            index += 1
        best_u, best = float(self.knots[index]), float(distances[index])
        # Refine on the chords on either side of the knot.
        for j in (index - 1, index):
            if 0 <= j < len(self.knots) - 1:
                start = values[:2, j]
                chord = values[:2, j + 1] - start
                share = float(np.clip(np.dot((x, y) - start, chord) / np.dot(chord, chord),
                                      0.0, 1.0))
                u = float(self.knots[j] + share * (self.knots[j + 1] - self.knots[j]))
                point = self.evaluate(u)
                distance = math.hypot(point[0] - x, point[1] - y)
                if distance < best:
                    best_u, best = u, distance
        return best_u, best


def path_spline(points: Sequence[Sequence[float]], smoothing: float,
                spacing: float = SPACING) -> Spline:
    """
    Return the smooth curve of a path's points: resampled, smoothed and splined.

    ``smoothing`` (m) is the standard deviation of the Gaussian along the path; 0 smooths
    nothing (the spline then passes through the resampled polyline, corners and all).
    Raises ValueError as :func:`path_points` does.
    """
    if not (math.isfinite(smoothing) and smoothing >= 0.0):
        raise ValueError(f'path_smoothing must be a finite number >= 0, got {smoothing!r}')
    points = path_points(points)
    length = float(np.hypot(*np.diff(points, axis=0).T).sum())
    spacing = max(spacing, length / MAX_KNOTS)
    smoothed = _smoothed(_resampled(points, spacing), smoothing, spacing)
    keep = np.concatenate(([True], np.hypot(*np.diff(smoothed, axis=0).T) > 1e-9))
    return Spline(smoothed[keep])


def _hermite_basis(order: int) -> np.ndarray:
    """
    Return the Hermite basis of degree 2 order + 1 that takes derivatives 0..order at 0 to 0.

    Row j holds the coefficients (of tau^0, tau^1, ...) of the polynomial whose k-th
    derivative at tau = 0 is 1 for k = j and 0 for the other k <= order, and whose
    derivatives 0..order are all 0 at tau = 1.
    """
    degree = 2 * order + 1
    powers = np.arange(degree + 1)
    rows = []
    for point in (0.0, 1.0):
        for k in range(order + 1):
            # The k-th derivative of tau^n is n!/(n-k)! tau^(n-k): at 1 that factor, at 0
            # that factor for n = k only.
            falling = np.array([math.perm(int(n), k) for n in powers], dtype=float)
            rows.append(falling if point else falling * (powers == k))
    conditions = np.eye(degree + 1)[:, :order + 1]
    return np.linalg.solve(np.array(rows), conditions).T


# The septic basis: a join that matches position, heading, curvature and its rate.
_BASIS = _hermite_basis(3)


class Blend:
    """
    A curve that starts with given derivatives (to the third) and joins a spline.

    C(u) = P(origin + u) + e(u), where e is the septic (per coordinate) with e^(k)(0) =
    ``start[k]`` for k = 0..3 and e, e', e'', e''' zero at u = ``length``; beyond that C is
    P itself. So C is C3 where it starts and where it joins P, and from u = ``length`` on it
    is the spline P (and its straight continuation past the end of P).
    """

    def __init__(self, base: Spline, origin: float, start: Sequence[Sequence[float]],
                 length: float) -> None:
        self.base, self.origin, self.length = base, float(origin), float(length)
        scale = self.length ** -np.arange(len(_BASIS[0]))
        self._polynomials = []
        for k in (0, 1):
            coefficients = sum(start[order][k] * self.length ** order * _BASIS[order]
                               for order in range(4)) * scale
            self._polynomials.append(np.polynomial.Polynomial(coefficients))
        # Highest power first, for Horner's scheme in plain floats.
        self._derivatives = [[polynomial.deriv(order).coef.tolist()[::-1]
                              for order in range(4)] for polynomial in self._polynomials]

    def evaluate(self, u: float) -> Derivatives:
        """Return (x, y) and their first three derivatives at u."""
        out = list(self.base.evaluate(self.origin + u))
        if u < self.length:
            for k in (0, 1):
                for order, coefficients in enumerate(self._derivatives[k]):
                    value = 0.0
                    for coefficient in coefficients:
                        value = value * u + coefficient
                    out[2 * order + k] += value
        return tuple(out)

    def evaluate_many(self, u: np.ndarray) -> np.ndarray:
        """Return an (8, len(u)) array: :meth:`evaluate` at each u."""
        u = np.asarray(u, dtype=float)
        out = self.base.evaluate_many(self.origin + u)
        inside = u < self.length
        for k in (0, 1):
            for order in range(4):
                out[2 * order + k, inside] += self._polynomials[k].deriv(order)(u[inside])
        return out
