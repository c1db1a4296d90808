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

A path that turns back on itself (its smoothed direction turns by more than CUSP_ANGLE
within CUSP_LENGTH of its length, as at a cusp or a hairpin too tight to drive) is cut
there into parts, each smoothed on its own (:func:`path_splines`): a cart drives each part
to rest, turns on the spot and drives the next. The work is bounded: a path longer than
MAX_LENGTH, of more than MAX_POINTS points or with more than MAX_PARTS parts is refused.

When a new path replaces the old one mid-way, :class:`Blend` joins the reference's current
pose, heading and curvature to the new curve over a distance, so that neither the pose nor
the velocities jump. No ROS here.
"""

import math
from typing import List, Sequence, Tuple

import numpy as np

__all__ = ['Blend', 'cell_of', 'CUSP_ANGLE', 'CUSP_LENGTH', 'MAX_LENGTH', 'MAX_PARTS',
           'MAX_POINTS', 'path_points', 'path_spline', 'path_splines', 'Spline', 'SPACING']

SPACING = 0.02  # m between the spline's knots
MAX_KNOTS = 200_000
MIN_LENGTH = 1e-3  # m: a shorter path is no path
# A longer path (m), or one of more points, is refused: the reference publishes nothing while
# it plans, and planning costs some 0.15 to 0.3 ms a metre on a shared 2-core machine (the
# speed profile's passes run in plain Python), so that the longest plan takes 15 to 30 ms,
# well within a controller's input timeout of 0.1 s. (A planner can be given nearer goals;
# 10,000 points are 1 cm apart.) Each part of a path that turns back adds some 3 ms.
MAX_LENGTH = 100.0
MAX_POINTS = 10_000
# A turn by more than CUSP_ANGLE within CUSP_LENGTH (m) of the smoothed path is a turn back:
# a hairpin of radius below about 2.4 cm, or a cusp (radius 0), where the heading would flip.
CUSP_ANGLE = math.radians(120.0)
CUSP_LENGTH = 0.05
MAX_PARTS = 4  # the parts a path is cut into at its turns back, at most
# Gaussian kernels longer than this many taps are applied through the FFT.
_DIRECT_TAPS = 257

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
        If there are more than MAX_POINTS points, a coordinate is not finite or beyond
        MAX_COORDINATE, fewer than two distinct points remain, or the path is shorter than
        MIN_LENGTH or longer than MAX_LENGTH.

    """
    if hasattr(points, '__len__') and len(points) > MAX_POINTS:  # before reading them all
        raise ValueError(f'path has {len(points)} points, more than {MAX_POINTS}: send them '
                         f'{MAX_LENGTH / MAX_POINTS * 100:g} cm apart or more')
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
    length = float(np.hypot(*np.diff(array, axis=0).T).sum())
    if length < MIN_LENGTH:
        raise ValueError(f'path is shorter than {MIN_LENGTH:g} m')
    if length > MAX_LENGTH:
        raise ValueError(f'path is {length:.6g} m long, longer than {MAX_LENGTH:g} m: send '
                         'the part ahead (a planner can be given nearer goals)')
    return array


def _lengths(points: np.ndarray) -> np.ndarray:
    """Return the length of the polyline ``points`` up to each of them."""
    return np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))))


def _resampled(points: np.ndarray, spacing: float) -> np.ndarray:
    """Return the polyline of ``points`` sampled every ``spacing`` m (about) of its length."""
    lengths = _lengths(points)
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
    # Relative to the first point: the rounding of a long convolution then scales with the
    # path's size, not with its distance from the origin.
    origin = points[0]
    relative = points - origin
    if len(kernel) <= _DIRECT_TAPS:
        # Point reflection about each end: the end stays put, a straight end stays straight.
        padded = np.pad(relative, ((reach, reach), (0, 0)), mode='reflect', reflect_type='odd')
        smoothed = np.column_stack([np.convolve(column, kernel, mode='valid')
                                    for column in padded.T])
    else:
        # A wide kernel (a large smoothing): the same, by the FFT of one period. The point
        # reflections about both ends extend the path's departure from the line through its
        # ends (zero at both) to an odd function of period 2 n, and the line stays a line.
        cells = len(points) - 1
        line = relative[-1] * (np.arange(cells + 1) / cells)[:, None]
        departure = relative - line
        period = np.concatenate((departure, -departure[-2:0:-1]))
        wrapped = np.bincount(offsets % (2 * cells), kernel, 2 * cells)  # the kernel, periodic
        smoothed = line + np.fft.irfft(np.fft.rfft(period, axis=0)
                                       * np.fft.rfft(wrapped)[:, None],
                                       2 * cells, axis=0)[:cells + 1]
    smoothed += origin
    smoothed[0], smoothed[-1] = points[0], points[-1]
    return smoothed


def _solve_tridiagonal(lower: np.ndarray, diagonal: np.ndarray, upper: np.ndarray,
                       rhs: np.ndarray) -> np.ndarray:
    """
    Return x of lower[i] x[i-1] + diagonal[i] x[i] + upper[i] x[i+1] = rhs[:, i].

    By cyclic reduction: the odd rows, each combined with its two neighbours, are a system
    of half the size in the odd unknowns; the even unknowns follow from them. Each level is
    a few array operations, so the whole costs O(n) in numpy, not n steps of Python. Stable
    for a diagonally dominant matrix (as a spline's is); lower[0] and upper[-1] are unused.
    ``rhs`` has a row of n values for each system of the same matrix.
    """
    size = len(diagonal)
    if size == 1:
        return rhs / diagonal[0]
    if size % 2 == 0:  # an odd size: every odd row has two neighbours
        lower, diagonal, upper = (np.append(array, value) for array, value in
                                  ((lower, 0.0), (diagonal, 1.0), (upper, 0.0)))
        rhs = np.concatenate((rhs, np.zeros((len(rhs), 1))), axis=1)
    # Contiguous copies of the even and odd rows: arithmetic on strided views is slower.
    lower_even, lower_odd = lower[::2].copy(), lower[1::2].copy()
    diagonal_even, diagonal_odd = diagonal[::2].copy(), diagonal[1::2].copy()
    upper_even, upper_odd = upper[::2].copy(), upper[1::2].copy()
    rhs_even, rhs_odd = rhs[:, ::2].copy(), rhs[:, 1::2].copy()
    lower_even[0] = upper_even[-1] = 0.0
    before = -lower_odd / diagonal_even[:-1]
    after = -upper_odd / diagonal_even[1:]
    odd = _solve_tridiagonal(
        before * lower_even[:-1],
        diagonal_odd + before * upper_even[:-1] + after * lower_even[1:],
        after * upper_even[1:],
        rhs_odd + before * rhs_even[:, :-1] + after * rhs_even[:, 1:])
    padded = np.zeros((len(rhs), odd.shape[1] + 2))
    padded[:, 1:-1] = odd
    solution = np.empty_like(rhs)
    solution[:, ::2] = (rhs_even - lower_even * padded[:, :-1]
                        - upper_even * padded[:, 1:]) / diagonal_even
    solution[:, 1::2] = odd
    return solution[:, :size]


def cell_of(edges: np.ndarray, value: float, hint: int) -> int:
    """
    Return i with edges[i] <= value < edges[i + 1], within 0..len(edges) - 2.

    Cell ``hint`` and the next are tried first: a curve or a plan is sampled forwards in
    small steps, and a look-up in an array costs more than two comparisons.
    """
    last = len(edges) - 2
    for cell in (hint, hint + 1):
        if cell <= last and edges.item(cell) <= value and (
                cell == last or value < edges.item(cell + 1)):
            return cell
    return max(min(int(np.searchsorted(edges, value, side='right')) - 1, last), 0)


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
        self.points = points
        self._cell = 0  # the cell of the latest u evaluated, where the next is looked for first
        # Each cell's (a, b, c, d) of x, then of y: by coefficient for arrays of u, and a row
        # to read at once for one u.
        self._columns = self._cells(knots, points)
        self._rows = np.ascontiguousarray(self._columns.T)
        # The value and slope of x and y at either end, for the straight continuations.
        h = float(knots[-1] - knots[-2])
        last = self._rows[-1].tolist()
        self._starts = [(self._rows[0, 4 * k].item(), self._rows[0, 4 * k + 1].item())
                        for k in (0, 1)]
        self._ends = [(a + h * (b + h * (c + h * d)), b + h * (2.0 * c + 3.0 * h * d))
                      for a, b, c, d in (last[:4], last[4:])]

    @staticmethod
    def _cells(knots: np.ndarray, values: np.ndarray) -> np.ndarray:
        """
        Return the cubic (a, b, c, d) of each cell of x, then of y: an (8, cells) array.

        The cell's cubic is a + b t + c t^2 + d t^3, t = u - u_i.
        """
        h = np.diff(knots)
        columns = np.ascontiguousarray(values.T)
        slopes = np.diff(columns, axis=1) / h
        second = np.zeros_like(columns)
        if len(h) > 1:
            # The natural spline's second derivatives M_1..M_{n-1}, M_0 = M_n = 0.
            second[:, 1:-1] = _solve_tridiagonal(h[:-1], 2.0 * (h[:-1] + h[1:]), h[1:],
                                                 6.0 * np.diff(slopes, axis=1))
        cells = np.empty((8, len(h)))
        for k in (0, 1):
            m = second[k]
            cells[4 * k:4 * k + 4] = (columns[k, :-1],
                                      slopes[k] - h * (2.0 * m[:-1] + m[1:]) / 6.0,
                                      0.5 * m[:-1], (m[1:] - m[:-1]) / (6.0 * h))
        return cells

    def evaluate(self, u: float) -> Derivatives:
        """Return (x, y) and their first three derivatives at u."""
        out = [0.0] * 8
        if u <= 0.0 or u >= self.length:
            for k in (0, 1):
                if u <= 0.0:
                    value, slope = self._starts[k]
                    out[k], out[2 + k] = value + slope * u, slope
                else:
                    value, slope = self._ends[k]
                    out[k], out[2 + k] = value + slope * (u - self.length), slope
            return tuple(out)
        i = self._cell = cell_of(self.knots, u, self._cell)
        t = u - self.knots.item(i)
        row = self._rows[i].tolist()
        for k in (0, 1):
            a, b, c, d = row[4 * k:4 * k + 4]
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
        out = np.empty((8, len(u)))
        for k in (0, 1):
            a, b, c, d = (np.take(column, i) for column in self._columns[4 * k:4 * k + 4])
            out[k] = a + t * (b + t * (c + t * d))
            out[2 + k] = b + t * (2.0 * c + 3.0 * d * t)
            out[4 + k] = 2.0 * c + 6.0 * d * t
            out[6 + k] = 6.0 * d
        # Before the start and past the end (few points, if any): the straight lines.
        below, above = np.flatnonzero(u <= 0.0), np.flatnonzero(u >= self.length)
        for k in (0, 1):
            for where, (value, slope), at in ((below, self._starts[k], 0.0),
                                              (above, self._ends[k], self.length)):
                if len(where):
                    out[k, where] = value + slope * (u[where] - at)
                    out[2 + k, where] = slope
                    out[4 + k, where] = out[6 + k, where] = 0.0
        return out

    def closest(self, x: float, y: float, tolerance: float = 0.1) -> Tuple[float, float]:
        """
        Return the parameter u of the curve's point nearest (x, y), and the distance.

        Of the points within ``tolerance`` m of the nearest distance, the first along the
        curve is taken (then the local minimum after it), so that on a path that comes back
        near itself the part nearer its start wins.
        """
        points = self.points  # the curve at its knots
        distances = np.hypot(points[:, 0] - x, points[:, 1] - y)
        index = int(np.argmax(distances <= distances.min() + tolerance))
        rising = np.flatnonzero(np.diff(distances[index:]) >= 0.0)
        index += int(rising[0]) if len(rising) else len(distances) - 1 - index
        best_u, best = float(self.knots[index]), float(distances[index])
        # Refine on the chords on either side of the knot.
        for j in (index - 1, index):
            if 0 <= j < len(self.knots) - 1:
                start = points[j]
                chord = points[j + 1] - start
                share = float(np.clip(np.dot((x, y) - start, chord) / np.dot(chord, chord),
                                      0.0, 1.0))
                u = float(self.knots[j] + share * (self.knots[j + 1] - self.knots[j]))
                point = self.evaluate(u)
                distance = math.hypot(point[0] - x, point[1] - y)
                if distance < best:
                    best_u, best = u, distance
        return best_u, best


def _checked_smoothing(smoothing: float) -> float:
    if not (math.isfinite(smoothing) and smoothing >= 0.0):
        raise ValueError(f'path_smoothing must be a finite number >= 0, got {smoothing!r}')
    return float(smoothing)


def _smooth_polyline(points: np.ndarray, smoothing: float, spacing: float) -> np.ndarray:
    """Return the points of a path resampled and smoothed, every ``spacing`` m or so."""
    spacing = max(spacing, float(_lengths(points)[-1]) / MAX_KNOTS)
    return _smoothed(_resampled(points, spacing), smoothing, spacing)


def _spline_of(smoothed: np.ndarray) -> Spline:
    keep = np.concatenate(([True], np.hypot(*np.diff(smoothed, axis=0).T) > 1e-9))
    return Spline(smoothed[keep])


def path_spline(points: Sequence[Sequence[float]], smoothing: float,
                spacing: float = SPACING) -> Spline:
    """
    Return the smooth curve of a path's points: resampled, smoothed and splined.

    ``smoothing`` (m) is the standard deviation of the Gaussian along the path; 0 smooths
    nothing (the spline then passes through the resampled polyline, corners and all).
    Raises ValueError as :func:`path_points` does. The curve is one piece, turns back and
    all (see :func:`path_splines`).
    """
    smoothing = _checked_smoothing(smoothing)
    return _spline_of(_smooth_polyline(path_points(points), smoothing, spacing))


def _turns_back(smoothed: np.ndarray, step: float) -> List[int]:
    """
    Return the indices of the points of ``smoothed`` where it turns back, in order.

    A point turns back where the directions of two chords within CUSP_LENGTH of each other
    (about: ``step`` m of the raw path apart each) are more than CUSP_ANGLE apart; of each
    run of such points, the one of the sharpest turn.
    """
    chords = np.diff(smoothed, axis=0)
    lengths = np.hypot(*chords.T)
    directions = np.divide(chords, lengths[:, None], out=np.zeros_like(chords),
                           where=lengths[:, None] > 0.0)
    reach = max(int(math.ceil(CUSP_LENGTH / step - 1e-9)), 1)
    between = np.zeros(len(smoothed), dtype=bool)
    for apart in range(1, min(reach, len(chords) - 1) + 1):
        back = np.flatnonzero((directions[:-apart] * directions[apart:]).sum(axis=1)
                              < math.cos(CUSP_ANGLE))
        for offset in range(1, apart + 1):  # the points between chords k and k + apart
            between[back + offset] = True
    if not between.any():
        return []
    turn = np.zeros(len(smoothed))
    before, after = directions[:-1], directions[1:]
    turn[1:-1] = np.abs(np.arctan2(before[:, 0] * after[:, 1] - before[:, 1] * after[:, 0],
                                   (before * after).sum(axis=1)))
    edges = np.flatnonzero(np.diff(np.concatenate(([False], between, [False])).astype(int)))
    return [int(first + np.argmax(turn[first:last]))
            for first, last in zip(edges[::2], edges[1::2])]


def _cut(points: np.ndarray, at: Sequence[float]) -> List[np.ndarray]:
    """Return the polyline ``points`` cut at the lengths ``at`` (increasing, inside it)."""
    lengths = _lengths(points)
    ends = [float(length) for length in at]
    cuts = np.column_stack([np.interp(ends, lengths, points[:, k]) for k in (0, 1)])
    pieces, previous, first = [], points[:1], 0
    for length, point in zip(ends, cuts):
        last = int(np.searchsorted(lengths, length, side='left'))
        pieces.append(np.concatenate((previous, points[first:last], [point])))
        previous, first = [point], int(np.searchsorted(lengths, length, side='right'))
    pieces.append(np.concatenate((previous, points[first:])))
    return pieces


def path_splines(points: Sequence[Sequence[float]], smoothing: float,
                 spacing: float = SPACING) -> List[Spline]:
    """
    Return the smooth curves of a path's parts: cut where it turns back, each smoothed.

    A path is cut where its smoothed curve turns back on itself (see CUSP_ANGLE), there
    being no curve a cart can drive forwards there; each part is then resampled, smoothed
    and splined alone as by :func:`path_spline` (and cut again if it turns back still).
    Parts shorter than MIN_LENGTH are left out.

    Raises
    ------
    ValueError
        As :func:`path_points` does, or if the path has more than MAX_PARTS parts.

    """
    smoothing = _checked_smoothing(smoothing)
    pending, splines = [path_points(points)], []
    while pending:
        part = pending.pop(0)
        lengths = _lengths(part)
        smoothed = _smooth_polyline(part, smoothing, spacing)
        backs = _turns_back(smoothed, float(lengths[-1]) / (len(smoothed) - 1))
        if not backs:
            splines.append(_spline_of(smoothed))
            continue
        at = np.linspace(0.0, float(lengths[-1]), len(smoothed))[backs]
        if len(splines) + len(pending) + len(backs) + 1 > MAX_PARTS:
            x, y = (np.interp(at[0], lengths, part[:, k]) for k in (0, 1))
            raise ValueError(f'path turns back on itself more than {MAX_PARTS - 1} times '
                             f'(first at ({x:.3f}, {y:.3f})): send it in parts')
        pieces = [piece for piece in _cut(part, at)
                  if float(_lengths(piece)[-1]) >= MIN_LENGTH]
        pending[:0] = pieces
    return splines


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
        size = len(_BASIS[0])
        # Column 2 order + k: the order-th derivative of coordinate k, in powers of
        # tau = u / length; and the same in powers of u, highest first, for one u at a time.
        self._matrix = np.zeros((size, 8))
        self._derivatives = [[], []]
        for k in (0, 1):
            derivative = sum(start[order][k] * self.length ** order * _BASIS[order]
                             for order in range(4))
            for order in range(4):
                if order:
                    derivative = derivative[1:] * np.arange(1, len(derivative))
                in_tau = derivative / self.length ** order
                self._matrix[:len(in_tau), 2 * order + k] = in_tau
                in_u = in_tau / self.length ** np.arange(len(in_tau))
                self._derivatives[k].append(in_u[::-1].tolist())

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
        if inside.any():
            tau = u[inside] / self.length
            out[:, inside] += (np.vander(tau, len(self._matrix), increasing=True)
                               @ self._matrix).T
        return out
