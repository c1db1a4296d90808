"""
Load a recorded run and measure how well the cart tracked the reference cart.

A run is a rosbag2 bag with the topics (under an optional namespace such as ``/cart1``)

- ``odom``, ``reference``: ``nav_msgs/msg/Odometry`` of the cart and of the reference cart,
  pose = (x, y, theta) of point c, twist in the child frame (``linear.x = v``,
  ``angular.z = w``), ``header.stamp`` = sim time of the step;
- ``wheel_torques``: ``std_msgs/msg/Float64MultiArray``, ``data = [tau_right, tau_left]``.

`load_run` turns it into a `RunData` of numpy arrays, `tracking_error` pairs the cart's
samples with the reference's, and `summarize` reduces a run to a few numbers, those of
`tiny_decoupling.core.metrics`. `load_run` reads the messages' CDR bytes in place
(:mod:`tiny_decoupling.bags.cdr`); only a message that reader does not take sends it to
rclpy, which it imports then.
"""

from dataclasses import dataclass, field
import math
import os
from pathlib import Path
from typing import Dict, Iterable, Tuple

import numpy as np

from tiny_decoupling.bags.cdr import OdometryReader, read_float64_array
from tiny_decoupling.core.control import wrap_angle
from tiny_decoupling.core.metrics import SETTLE_THRESHOLD_M, tracking_metrics

ODOM_TYPE = 'nav_msgs/msg/Odometry'
TORQUE_TYPE = 'std_msgs/msg/Float64MultiArray'

# Relative topic names, resolved under the namespace the caller chooses.
ODOM_TOPIC = 'odom'
REFERENCE_TOPIC = 'reference'
TORQUE_TOPIC = 'wheel_torques'

# Exact stamp pairing is used when at least this fraction of the cart's samples that lie
# inside the reference's time span have a reference sample with the very same stamp.
_EXACT_PAIRING_FRACTION = 0.5


def _empty():
    return np.empty(0, dtype=float)


@dataclass
class RunData:
    """
    Time series of one run; every array is empty where its topic is missing.

    Times are in seconds of the clock that stamped the messages (sim time in lockstep).
    Arrays of one group (odom, reference, torque) have the same length.

    Attributes
    ----------
    odom_time, odom_x, odom_y, odom_theta, odom_v, odom_w : numpy.ndarray
        The cart: header stamp in s, position of point c in m, heading in rad wrapped to
        (-pi, pi], forward speed v in m/s and yaw rate w in rad/s.
    reference_time, reference_x, reference_y, reference_theta, reference_v, reference_w
        The reference cart, same units.
    torque_time, tau_right, tau_left : numpy.ndarray
        Time in s the torque command belongs to, right and left wheel torques in N m.
        ``Float64MultiArray`` has no stamp: `load_run` gives the k-th command the stamp of the
        k-th odometry message (the one it answers in lockstep).
    source : str
        Where the run came from (bag directory), for titles and messages.
    namespace : str
        Namespace of the cart's topics in that bag ('' for the root).
    notes : list of str
        What the loader noticed: missing topics, how torques were timed, skipped messages.

    """

    odom_time: np.ndarray = field(default_factory=_empty)
    odom_x: np.ndarray = field(default_factory=_empty)
    odom_y: np.ndarray = field(default_factory=_empty)
    odom_theta: np.ndarray = field(default_factory=_empty)
    odom_v: np.ndarray = field(default_factory=_empty)
    odom_w: np.ndarray = field(default_factory=_empty)
    reference_time: np.ndarray = field(default_factory=_empty)
    reference_x: np.ndarray = field(default_factory=_empty)
    reference_y: np.ndarray = field(default_factory=_empty)
    reference_theta: np.ndarray = field(default_factory=_empty)
    reference_v: np.ndarray = field(default_factory=_empty)
    reference_w: np.ndarray = field(default_factory=_empty)
    torque_time: np.ndarray = field(default_factory=_empty)
    tau_right: np.ndarray = field(default_factory=_empty)
    tau_left: np.ndarray = field(default_factory=_empty)
    source: str = ''
    namespace: str = ''
    notes: list = field(default_factory=list)

    def __post_init__(self):
        for group in ('odom', 'reference', 'torque'):
            names = _GROUPS[group]
            for name in names:
                setattr(self, name, np.asarray(getattr(self, name), dtype=float).reshape(-1))
            lengths = {name: getattr(self, name).size for name in names}
            if len(set(lengths.values())) > 1:
                raise ValueError(f'{group} arrays differ in length: {lengths}')

    @property
    def has_odom(self) -> bool:
        """Say whether the run holds at least one sample of the cart."""
        return self.odom_time.size > 0

    @property
    def has_reference(self) -> bool:
        """Say whether the run holds at least one sample of the reference cart."""
        return self.reference_time.size > 0

    @property
    def has_torque(self) -> bool:
        """Say whether the run holds at least one wheel torque command."""
        return self.torque_time.size > 0

    @property
    def start_time(self) -> float:
        """Return the earliest time of any sample in s, or 0.0 for an empty run."""
        firsts = [t[0] for t in (self.odom_time, self.reference_time, self.torque_time)
                  if t.size]
        return float(min(firsts)) if firsts else 0.0


_GROUPS = {
    'odom': ('odom_time', 'odom_x', 'odom_y', 'odom_theta', 'odom_v', 'odom_w'),
    'reference': ('reference_time', 'reference_x', 'reference_y', 'reference_theta',
                  'reference_v', 'reference_w'),
    'torque': ('torque_time', 'tau_right', 'tau_left'),
}


@dataclass
class TrackingError:
    """
    The cart's error against the reference cart at paired samples, in time order.

    Attributes
    ----------
    time : numpy.ndarray
        Stamp of the cart's sample, s.
    position_error : numpy.ndarray
        Euclidean distance between the cart's and the reference's point c, m.
    heading_error : numpy.ndarray
        theta_r - theta wrapped to (-pi, pi], rad.
    method : str
        'stamp' (equal stamps), 'interpolated' (reference interpolated at the cart's stamps)
        or 'none' (nothing to pair).

    """

    time: np.ndarray
    position_error: np.ndarray
    heading_error: np.ndarray
    method: str


def yaw_from_quaternion(z: np.ndarray | float, w: np.ndarray | float) -> np.ndarray | float:
    """
    Return the heading theta = 2 atan2(z, w) of a planar pose, wrapped to (-pi, pi].

    ``z`` and ``w`` are the quaternion's components of a rotation about the z axis,
    (0, 0, sin(theta/2), cos(theta/2)).
    """
    return wrap_angle(2.0 * np.arctan2(z, w))


def resolve_topic(namespace: str, name: str) -> str:
    """
    Return the fully qualified name of a relative topic under a namespace.

    ``namespace`` is '' or '/' for the root, else e.g. '/cart1' or 'cart1' (slashes are
    normalised): 'odom' is then '/odom' or '/cart1/odom'.
    """
    parts = [part for part in namespace.split('/') if part]
    return '/' + '/'.join(parts + [name.strip('/')])


def tracking_error(run: RunData) -> TrackingError:
    """
    Pair the cart's samples with the reference's and compute the errors.

    Lockstep publishes both odometries with the same header stamp, so samples are paired
    by equal stamps. If too few stamps match (fewer than half of the cart's samples inside
    the reference's time span, e.g. a real cart on wall time), the reference is linearly
    interpolated at the cart's stamps inside its time span instead (heading unwrapped
    first); nothing is extrapolated. With nothing to pair, the errors are empty and the
    method is 'none'.
    """
    none = TrackingError(_empty(), _empty(), _empty(), 'none')
    if not (run.has_odom and run.has_reference):
        return none
    common, odom_index, reference_index = np.intersect1d(
        run.odom_time, run.reference_time, return_indices=True)
    inside = ((run.odom_time >= np.min(run.reference_time))
              & (run.odom_time <= np.max(run.reference_time)))
    if common.size and common.size >= _EXACT_PAIRING_FRACTION * np.count_nonzero(inside):
        method = 'stamp'
        time = common
        x_r = run.reference_x[reference_index]
        y_r = run.reference_y[reference_index]
        theta_r = run.reference_theta[reference_index]
    else:
        odom_index = np.flatnonzero(inside)
        if odom_index.size == 0:
            return none
        method = 'interpolated'
        # Sort the reference by time and drop repeated stamps before interpolating.
        reference_time, first = np.unique(run.reference_time, return_index=True)
        time = run.odom_time[odom_index]
        order = np.argsort(time, kind='stable')
        time, odom_index = time[order], odom_index[order]
        x_r = np.interp(time, reference_time, run.reference_x[first])
        y_r = np.interp(time, reference_time, run.reference_y[first])
        theta_r = np.interp(time, reference_time, np.unwrap(run.reference_theta[first]))
    position_error = np.hypot(x_r - run.odom_x[odom_index], y_r - run.odom_y[odom_index])
    heading_error = wrap_angle(theta_r - run.odom_theta[odom_index])
    return TrackingError(time, position_error, heading_error, method)


def fit_circle(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float, float] | None:
    """
    Fit a circle through planar points by least squares (the algebraic fit of Kasa).

    Solves 2 a x + 2 b y + c = x^2 + y^2 in the least-squares sense; the centre is (a, b)
    and the radius sqrt(c + a^2 + b^2).

    Parameters
    ----------
    x, y : array_like
        Point coordinates, m; at least three points not on one line.

    Returns
    -------
    tuple of float or None
        (x_centre, y_centre, radius, rms_residual), the residual being the rms of
        |distance to centre| - radius; None if the points do not determine a circle.

    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    finite = np.isfinite(x) & np.isfinite(y)
    x, y = x[finite], y[finite]
    if x.size < 3:
        return None
    design = np.column_stack([2.0 * x, 2.0 * y, np.ones_like(x)])
    solution, _, rank, _ = np.linalg.lstsq(design, x * x + y * y, rcond=None)
    if rank < 3:
        return None
    x_centre, y_centre, offset = solution
    radius_squared = offset + x_centre ** 2 + y_centre ** 2
    if not radius_squared > 0.0:
        return None
    radius = math.sqrt(radius_squared)
    residual = np.hypot(x - x_centre, y - y_centre) - radius
    return (float(x_centre), float(y_centre), radius,
            float(np.sqrt(np.mean(residual ** 2))))


def summarize(run: RunData, *, settle_threshold_m: float = SETTLE_THRESHOLD_M) -> dict:
    """
    Reduce a run to the numbers that say whether the cart tracked the reference.

    These are what sim writes to ``summary.json``. Errors are taken at the samples paired by
    `tracking_error` (equal stamps in lockstep); ``settle_threshold_m`` is the position error
    threshold of ``time_to_1cm_s``, m.

    Returns
    -------
    dict
        ``steps``
            Number of cart (odom) samples.
        ``sim_duration_s``
            Last minus first odom stamp, s; None without odom.
        ``paired_samples``, ``pairing``
            Number of cart/reference pairs and how they were paired ('stamp',
            'interpolated' or 'none').
        ``final_position_error_m`` ... ``max_abs_torque_nm``
            The metrics of `tiny_decoupling.core.metrics.tracking_metrics` of the paired
            samples and every torque command: None when nothing could be paired (or no
            torque was), NaN where the cart's state is NaN.
        ``torque_samples``
            Number of torque commands.
        ``finite``
            Whether every recorded state and torque is finite (False after a divergence).

    """
    error = tracking_error(run)
    return {
        'steps': int(run.odom_time.size),
        'sim_duration_s': float(run.odom_time[-1] - run.odom_time[0]) if run.has_odom else None,
        'paired_samples': int(error.time.size),
        'pairing': error.method,
        **tracking_metrics(error.time, error.position_error, (run.tau_right, run.tau_left),
                           error.heading_error, settle_threshold_m),
        'torque_samples': int(run.torque_time.size),
        'finite': all(bool(np.all(np.isfinite(getattr(run, name))))
                      for names in _GROUPS.values() for name in names),
    }


def _odometry_row(stamp_seconds, position, orientation, v_x, w):
    qx, qy, qz, qw = orientation
    # Yaw of the quaternion; 2 atan2(z, w) for a planar pose, tolerant of a slight tilt.
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return (stamp_seconds, position[0], position[1], yaw, v_x, w)


def _read_odometry(reader, data):
    """
    Return the row of a serialized Odometry.

    It is read in place (:mod:`tiny_decoupling.bags.cdr`), or through rclpy for anything
    the CDR reader does not take (another encapsulation, say).
    """
    try:
        stamp_ns, position, orientation, (v_x, _, w) = reader.read(data)
    except ValueError:
        from nav_msgs.msg import Odometry
        from rclpy.serialization import deserialize_message
        message = deserialize_message(data, Odometry)
        pose, twist, stamp = message.pose.pose, message.twist.twist, message.header.stamp
        q = pose.orientation
        return _odometry_row(stamp.sec + stamp.nanosec * 1e-9, (pose.position.x, pose.position.y),
                             (q.x, q.y, q.z, q.w), twist.linear.x, twist.angular.z)
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return _odometry_row(sec + nanosec * 1e-9, position, orientation, v_x, w)


def _read_torques(data):
    """Return the data of a serialized Float64MultiArray, read in place or through rclpy."""
    try:
        return read_float64_array(data)
    except ValueError:
        from rclpy.serialization import deserialize_message
        from std_msgs.msg import Float64MultiArray
        return tuple(deserialize_message(data, Float64MultiArray).data)


def _torque_times(odom_log_ns, odom_time, torque_log_ns, notes):
    """Time each torque command by the odometry message it answers."""
    count, odom_count = len(torque_log_ns), len(odom_log_ns)
    if count == odom_count:
        notes.append('torques timed by index: the k-th command has the stamp of the k-th odom')
        return np.asarray(odom_time, dtype=float)
    if odom_count == 0:
        notes.append('no odom: torques timed by their log time')
        return np.asarray(torque_log_ns, dtype=float) * 1e-9
    # The answer to odom k is logged after odom k and before odom k + 1.
    odom_log_ns = np.asarray(odom_log_ns)
    order = np.argsort(odom_log_ns, kind='stable')
    index = np.searchsorted(odom_log_ns[order], np.asarray(torque_log_ns), side='right') - 1
    notes.append(f'{count} torques for {odom_count} odom messages: each command has the '
                 'stamp of the last odom logged before it')
    return np.asarray(odom_time, dtype=float)[order][np.clip(index, 0, None)]


def _read_rows(messages, topics):
    """
    Sort a bag's messages into rows of each group (odom, reference, torque).

    Returns the rows, the log times of the odom and torque messages, and notes of the
    messages skipped and the topics without any.
    """
    rows = {'odom': [], 'reference': [], 'torque': []}
    log_ns = {'odom': [], 'torque': []}
    skipped = {}
    readers = {topic: OdometryReader() for topic, (group, _) in topics.items()
               if group != 'torque'}
    for topic, type_name, log_time_ns, data in messages:
        if topic not in topics:
            continue
        group, expected_type = topics[topic]
        if type_name != expected_type:
            skipped[topic] = f'type {type_name}, expected {expected_type}'
            continue
        if group == 'torque':
            values = _read_torques(data)
            if len(values) != 2:
                skipped[topic] = f'{len(values)} values, expected [tau_right, tau_left]'
                continue
            rows[group].append((values[0], values[1]))
        else:
            rows[group].append(_read_odometry(readers[topic], data))
        if group in log_ns:
            log_ns[group].append(log_time_ns)
    notes = [f'skipped messages on {topic}: {reason}' for topic, reason in skipped.items()]
    notes += [f'no usable messages on {topic}' for topic, (group, _) in topics.items()
              if not rows[group]]
    return rows, log_ns, notes


def load_run(bag_dir: str | os.PathLike, namespace: str = '',
             odom_topic: str = ODOM_TOPIC) -> RunData:
    """
    Read a run from a rosbag2 bag directory.

    A bag cut short gives the samples it holds. ``bag_dir`` holds metadata.yaml and the
    .mcap files; ``odom_topic`` is the cart's odometry (``ground_truth`` in a run whose
    controller reads an odometry node's estimate); for ``namespace`` and what is skipped,
    see :func:`run_from_messages`.
    """
    from tiny_decoupling.bags.reader import read_messages

    topics = _run_topics(namespace, odom_topic)
    return run_from_messages(read_messages(bag_dir, topics=list(topics)), namespace,
                             source=str(Path(bag_dir)), odom_topic=odom_topic)


def odometry_drift(estimate: RunData, truth: RunData) -> Dict[str, float | None]:
    """
    Return how far an odometry estimate of point c is from the truth, at equal stamps.

    Both runs' odom arrays describe point c. Returns ``odometry_drift_m`` (at the last
    common stamp) and ``max_odometry_drift_m``, None when no stamp is common.
    """
    _, mine, theirs = np.intersect1d(estimate.odom_time, truth.odom_time,
                                     return_indices=True)
    if not mine.size:
        return {'odometry_drift_m': None, 'max_odometry_drift_m': None}
    drift = np.hypot(estimate.odom_x[mine] - truth.odom_x[theirs],
                     estimate.odom_y[mine] - truth.odom_y[theirs])
    return {'odometry_drift_m': float(drift[-1]), 'max_odometry_drift_m': float(drift.max())}


def _run_topics(namespace: str, odom_topic: str = ODOM_TOPIC) -> Dict[str, Tuple[str, str]]:
    """Return the run's topics in ``namespace``: name -> (group, type name)."""
    return {
        resolve_topic(namespace, odom_topic): ('odom', ODOM_TYPE),
        resolve_topic(namespace, REFERENCE_TOPIC): ('reference', ODOM_TYPE),
        resolve_topic(namespace, TORQUE_TOPIC): ('torque', TORQUE_TYPE),
    }


def run_from_messages(messages: Iterable[Tuple[str, str, int, bytes]], namespace: str = '',
                      source: str = '', odom_topic: str = ODOM_TOPIC) -> RunData:
    """
    Make a run of serialized messages, as a bag holds them.

    Parameters
    ----------
    messages : iterable of (topic, type name, log time in ns, CDR bytes)
        In log-time order, as :func:`tiny_decoupling.bags.reader.read_messages` gives them;
        other topics are passed over.
    namespace : str
        Namespace of the cart's topics, '' for '/odom', '/cart1' for '/cart1/odom'.
    source : str
        Where the messages came from, for titles and messages.
    odom_topic : str
        The cart's odometry topic, relative to ``namespace``.

    Returns
    -------
    RunData
        The run. Missing topics give empty arrays (and a note); messages of an unexpected
        type or torque arrays of the wrong length are skipped with a note.

    """
    rows, log_ns, notes = _read_rows(messages, _run_topics(namespace, odom_topic))
    arrays = {}
    for group in ('odom', 'reference'):
        values = np.array(rows[group], dtype=float).reshape(-1, 6)
        values[:, 3] = wrap_angle(values[:, 3])
        arrays.update(zip(_GROUPS[group], values.T))
    torques = np.array(rows['torque'], dtype=float).reshape(-1, 2)
    arrays['tau_right'], arrays['tau_left'] = torques[:, 0], torques[:, 1]
    arrays['torque_time'] = (
        _torque_times(log_ns['odom'], arrays['odom_time'], log_ns['torque'], notes)
        if torques.size else _empty())
    return RunData(**arrays, source=source, namespace=namespace, notes=notes)
