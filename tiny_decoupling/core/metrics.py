"""
How well a cart tracked its reference, in the numbers every report of a run gives.

:func:`tracking_metrics` reduces a run's position error of point c (and its heading error
and wheel torques) to those numbers, under the names ``summary.json`` gives them: a
recorded run's summary (:func:`tiny_decoupling.tools.analysis.summarize`) and the table of
``compare`` (:func:`tiny_decoupling.tools.compare.measure`) both take them from here.
numpy only.
"""

import numpy as np

__all__ = ['SETTLE_THRESHOLD_M', 'settling_time', 'tracking_metrics']

# The position error a cart must get below, and stay below, to be said to track, m.
SETTLE_THRESHOLD_M = 0.01


def settling_time(time: np.ndarray, error: np.ndarray, threshold: float) -> float | None:
    """
    Return the first time after which an error stays below a threshold to the series' end.

    Parameters
    ----------
    time : array_like
        Sample times, increasing, s.
    error : array_like
        Non-negative error at those times; NaN counts as not below the threshold.
    threshold : float
        Threshold, same unit as the error.

    Returns
    -------
    float or None
        Time since ``time[0]`` in s: 0.0 if every sample is below the threshold, None if the
        last one is not (or the series is empty). Otherwise, with j the last sample not
        below the threshold, the crossing between samples j and j + 1, linearly
        interpolated in the error (sample j + 1 itself if error j is not finite).

    """
    time = np.asarray(time, dtype=float)
    error = np.asarray(error, dtype=float)
    if error.size == 0:
        return None
    below = error < threshold  # False for NaN
    if not below[-1]:
        return None
    above = np.flatnonzero(~below)
    if above.size == 0:
        return 0.0
    j = int(above[-1])
    fraction = 1.0  # not interpolable (error j is NaN or infinite): take sample j + 1
    if np.isfinite(error[j]):
        fraction = (error[j] - threshold) / (error[j] - error[j + 1])
    return float(time[j] + fraction * (time[j + 1] - time[j]) - time[0])


def tracking_metrics(time: np.ndarray, position_error: np.ndarray, torque: np.ndarray = (),
                     heading_error: np.ndarray | None = None,
                     settle_threshold_m: float = SETTLE_THRESHOLD_M) -> dict:
    """
    Reduce a run's errors and torques to the numbers that say whether the cart tracked.

    ``position_error`` is |p_r - p| of point c at ``time`` (s, increasing), m, NaN where the
    cart's state is; ``heading_error``, if known, theta_r - theta wrapped to (-pi, pi] at the
    same times, rad; ``torque`` every wheel torque command of the run, any shape, N m.

    Returns
    -------
    dict
        ``final_position_error_m``
            |p_r - p| at the last sample, m.
        ``final_heading_error_rad``
            The heading error at the last sample, rad; None without ``heading_error``.
        ``rms_position_error_m``
            sqrt(mean |p_r - p|^2) over every sample, start transient included, m.
        ``tail_rms_position_error_m``
            The same over the samples in the second half of the time span
            (t >= (t_first + t_last) / 2): the steady-state error, m.
        ``max_position_error_m``
            Largest |p_r - p|, m.
        ``time_to_1cm_s``
            :func:`settling_time` of the position error with ``settle_threshold_m`` (m):
            seconds since the first sample after which the error stays below it to the end;
            None if it never does.
        ``settle_threshold_m``
            The threshold used, m.
        ``max_abs_torque_nm``
            Largest |tau| of either wheel, N m; None without torques.

        The errors are None when there are no samples.

    """
    time = np.asarray(time, dtype=float)
    error = np.asarray(position_error, dtype=float)
    torque = np.abs(np.asarray(torque, dtype=float))
    metrics = dict.fromkeys(('final_position_error_m', 'final_heading_error_rad',
                             'rms_position_error_m', 'tail_rms_position_error_m',
                             'max_position_error_m', 'time_to_1cm_s'))
    if error.size:
        tail = time >= 0.5 * (time[0] + time[-1])
        metrics.update({
            'final_position_error_m': float(error[-1]),
            'final_heading_error_rad': (None if heading_error is None
                                        else float(np.asarray(heading_error)[-1])),
            'rms_position_error_m': float(np.sqrt(np.mean(error ** 2))),
            'tail_rms_position_error_m': float(np.sqrt(np.mean(error[tail] ** 2))),
            'max_position_error_m': float(np.max(error)),
            'time_to_1cm_s': settling_time(time, error, settle_threshold_m),
        })
    metrics['settle_threshold_m'] = float(settle_threshold_m)
    metrics['max_abs_torque_nm'] = float(np.max(torque)) if torque.size else None
    return metrics
