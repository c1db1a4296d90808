"""
Figures of a recorded run: the paper's figures 3 to 5, the position error and the torques.

``plot BAG [--out DIR] [--namespace NS] [--summary]`` reads a bag with
`tiny_decoupling.tools.analysis.load_run` and writes PNGs next to it. Figures are drawn on
`matplotlib.figure.Figure` objects with the Agg canvas, so no display and no pyplot state
are involved.
"""

import argparse
import json
import logging
import os
from pathlib import Path
import sys

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
import numpy as np

from tiny_decoupling.core.metrics import SETTLE_THRESHOLD_M, settling_time, tracking_metrics
from tiny_decoupling.nodes.lifetime import StopSignals
from tiny_decoupling.tools.analysis import (
    fit_circle, load_run, RunData, summarize, tracking_error)


LOGGER = logging.getLogger(__name__)

DPI = 120
CART_COLOR = 'tab:blue'
REFERENCE_COLOR = 'tab:orange'
RIGHT_COLOR = 'tab:green'
LEFT_COLOR = 'tab:purple'
# Times are plotted from the run's first sample (which is t = 0 of sim time in lockstep).
TIME_LABEL = 'time since first sample [s]'


def _new_figure(width, height, rows=1, columns=1, **options):
    figure = Figure(figsize=(width, height), dpi=DPI, layout='constrained')
    FigureCanvasAgg(figure)
    return figure, figure.subplots(rows, columns, **options)


def _finish(axes, title=None):
    axes.grid(True, alpha=0.4)
    if title:
        axes.set_title(title)
    if axes.get_legend_handles_labels()[0]:
        axes.legend(loc='best', framealpha=0.9)


def _mark_start(axes, x, y, color, label, marker, size=9):
    finite = np.flatnonzero(np.isfinite(x) & np.isfinite(y))
    if finite.size:
        k = finite[0]
        axes.plot(x[k], y[k], marker=marker, color=color, markersize=size, linestyle='none',
                  markeredgecolor='black', label=f'{label} start ({x[k]:.2f}, {y[k]:.2f}) m',
                  zorder=5)


def _title_suffix(run):
    source = Path(run.source) if run.source else None
    # sim writes <run>/bag/: the run's name says more than 'bag'.
    name = '' if source is None else source.parent.name if source.name == 'bag' else source.name
    parts = (name, run.namespace.strip('/'))
    label = ' '.join(part for part in parts if part)
    return f'\n{label}' if label else ''


def figure_reference_path(run: RunData) -> Figure:
    """Draw paper fig. 3: the reference cart's x-y path."""
    figure, axes = _new_figure(6.5, 6.0)
    x, y = run.reference_x, run.reference_y
    axes.plot(x, y, color=REFERENCE_COLOR, linewidth=1.8, label='reference cart (point c)')
    _mark_start(axes, x, y, REFERENCE_COLOR, 'reference', 's')
    speed = np.nanmedian(run.reference_v)
    yaw_rate = np.nanmedian(run.reference_w)
    lines = [f'median v_r = {speed:.3g} m/s, w_r = {yaw_rate:.3g} rad/s']
    circle = fit_circle(x, y)
    if circle is not None and circle[3] < 0.01 * circle[2]:
        x_centre, y_centre, radius, residual = circle
        lines += [f'fitted circle: centre ({x_centre:.3f}, {y_centre:.3f}) m,',
                  f'radius {radius:.3f} m (rms residual {residual:.1e} m)']
    axes.set_aspect('equal', adjustable='datalim')
    axes.set_xlabel('x [m]')
    axes.set_ylabel('y [m]')
    _finish(axes, 'Fig. 3: reference trajectory' + _title_suffix(run))
    _legend_with_notes(axes, lines)
    return figure


def _legend_with_notes(axes, lines):
    # Notes go into the legend's title, which matplotlib keeps clear of the data.
    legend = axes.legend(loc='best', framealpha=0.9, title='\n'.join(lines),
                         title_fontsize=8)
    legend.get_title().set_multialignment('left')


def _convergence_window(run, error):
    """Return the box of both paths from the start until the cart has converged, or None."""
    settle = settling_time(error.time, error.position_error, SETTLE_THRESHOLD_M)
    if settle is None:
        return None
    settled = error.time[0] + settle
    t_end = settled + 0.1 * (settled - run.start_time) + 1e-9
    cart = run.odom_time <= t_end
    reference = run.reference_time <= t_end
    xs = np.concatenate([run.odom_x[cart], run.reference_x[reference]])
    ys = np.concatenate([run.odom_y[cart], run.reference_y[reference]])
    finite = np.isfinite(xs) & np.isfinite(ys)
    if np.count_nonzero(finite) < 2:
        return None
    xs, ys = xs[finite], ys[finite]
    span = max(np.ptp(xs), np.ptp(ys), 1e-3)
    centre = (0.5 * (xs.min() + xs.max()), 0.5 * (ys.min() + ys.max()))
    half = 0.6 * span
    return (centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half)


def _draw_paths(axes, run, marker_size):
    # The reference is dashed on top of the cart, so both show where they coincide.
    axes.plot(run.odom_x, run.odom_y, color=CART_COLOR, linewidth=2.2, label='cart', zorder=2)
    axes.plot(run.reference_x, run.reference_y, color=REFERENCE_COLOR, linewidth=1.5,
              linestyle=(0, (5, 4)), label='reference cart', zorder=3)
    _mark_start(axes, run.reference_x, run.reference_y, REFERENCE_COLOR, 'reference', 's',
                marker_size)
    _mark_start(axes, run.odom_x, run.odom_y, CART_COLOR, 'cart', 'o', marker_size)
    axes.set_xlabel('x [m]')
    axes.set_ylabel('y [m]')


def figure_tracking_path(run: RunData) -> Figure:
    """
    Draw paper fig. 4: the cart's path from its start onto the reference path.

    When the start transient is small next to the whole path, a second panel zooms on it.
    """
    window = _convergence_window(run, tracking_error(run))
    xs = np.concatenate([run.odom_x, run.reference_x])
    ys = np.concatenate([run.odom_y, run.reference_y])
    finite = np.isfinite(xs) & np.isfinite(ys)
    full_span = max(np.ptp(xs[finite]), np.ptp(ys[finite])) if finite.any() else 0.0
    zoom = window is not None and (window[1] - window[0]) < 0.3 * full_span
    figure, panels = _new_figure(12.0 if zoom else 6.5, 6.0, 1, 2 if zoom else 1, squeeze=False)
    axes = panels[0, 0]
    _draw_paths(axes, run, 9)
    axes.set_aspect('equal', adjustable='datalim')
    _finish(axes, 'Fig. 4: cart tracking the reference' + _title_suffix(run))
    if zoom:
        detail = panels[0, 1]
        _draw_paths(detail, run, 11)
        detail.set_xlim(window[0], window[1])
        detail.set_ylim(window[2], window[3])
        detail.set_aspect('equal', adjustable='box')
        _finish(detail, 'start, zoomed until the error stays below 1 cm')
        axes.indicate_inset_zoom(detail, edgecolor='gray')
    return figure


def figure_velocity(run: RunData) -> Figure:
    """Draw paper fig. 5: the cart's v and w over time, the reference's dashed."""
    figure, (speed_axes, rate_axes) = _new_figure(7.5, 6.0, rows=2, sharex=True)
    t0 = run.start_time
    speed_axes.plot(run.odom_time - t0, run.odom_v, color=CART_COLOR, label='cart v')
    rate_axes.plot(run.odom_time - t0, run.odom_w, color=CART_COLOR, label='cart w')
    if run.has_reference:
        speed_axes.plot(run.reference_time - t0, run.reference_v, color=REFERENCE_COLOR,
                        linestyle='--', linewidth=2.0, label='reference v_r')
        rate_axes.plot(run.reference_time - t0, run.reference_w, color=REFERENCE_COLOR,
                       linestyle='--', linewidth=2.0, label='reference w_r')
    speed_axes.set_ylabel('forward speed v [m/s]')
    rate_axes.set_ylabel('yaw rate w [rad/s]')
    rate_axes.set_xlabel(TIME_LABEL)
    _finish(speed_axes, 'Fig. 5: cart velocity' + _title_suffix(run))
    _finish(rate_axes)
    return figure


def figure_position_error(run: RunData, settle_threshold_m: float = SETTLE_THRESHOLD_M) -> Figure:
    """Draw the position error |p_r - p| over time on a log scale, with the threshold."""
    figure, axes = _new_figure(7.5, 4.5)
    error = tracking_error(run)
    t0 = run.start_time
    shown = np.where(error.position_error > 0.0, error.position_error, np.nan)
    axes.semilogy(error.time - t0, shown, color=CART_COLOR, label='|p_r - p|')
    axes.axhline(settle_threshold_m, color='tab:red', linestyle=':', linewidth=1.5,
                 label=f'{settle_threshold_m * 100:g} cm')
    metrics = tracking_metrics(error.time, error.position_error,
                               settle_threshold_m=settle_threshold_m)
    settle = metrics['time_to_1cm_s']
    if settle is not None:
        axes.axvline(error.time[0] - t0 + settle, color='gray', linestyle='--', linewidth=1.0,
                     label=f'below {settle_threshold_m * 100:g} cm from {settle:.3f} s')
    lines = [f'final error {metrics["final_position_error_m"]:.3g} m',
             f'rms over the run {metrics["rms_position_error_m"]:.3g} m',
             f'{error.time.size} samples paired by {error.method}']
    not_finite = np.flatnonzero(~np.isfinite(error.position_error))
    if not_finite.size:
        lines.append(f'not finite from {error.time[not_finite[0]] - t0:.3f} s')
    axes.set_xlabel(TIME_LABEL)
    axes.set_ylabel('position error [m]')
    _finish(axes, 'Position error of point c' + _title_suffix(run))
    _legend_with_notes(axes, lines)
    return figure


def figure_wheel_torques(run: RunData) -> Figure:
    """Draw the right and left wheel torque commands over time."""
    figure, axes = _new_figure(7.5, 4.5)
    t0 = run.start_time
    axes.plot(run.torque_time - t0, run.tau_right, color=RIGHT_COLOR, linewidth=1.2,
              label='tau_right')
    axes.plot(run.torque_time - t0, run.tau_left, color=LEFT_COLOR, linewidth=1.2,
              linestyle='--', label='tau_left')
    magnitude = np.abs(np.concatenate([run.tau_right, run.tau_left]))
    magnitude = magnitude[np.isfinite(magnitude)]
    if magnitude.size and np.max(magnitude) > 20.0 * max(np.median(magnitude), 1e-300):
        # A start transient dwarfs the steady torques, which a linear scale would flatten:
        # logarithmic over the top three decades, linear below.
        top = int(np.ceil(np.log10(np.max(magnitude))))
        linear_below = 10.0 ** (top - 3)
        axes.set_yscale('symlog', linthresh=linear_below, linscale=0.5)
        decades = [10.0 ** k for k in range(top - 3, top + 1)]
        axes.set_yticks([-value for value in reversed(decades)] + [0.0] + decades)
        axes.set_title(f'symlog scale, linear within +/- {linear_below:g} N m', fontsize=8,
                       loc='right')
    axes.set_xlabel(TIME_LABEL)
    axes.set_ylabel('wheel torque [N m]')
    _finish(axes, 'Wheel torque commands' + _title_suffix(run))
    if magnitude.size:
        _legend_with_notes(axes, [f'max |tau| = {np.max(magnitude):.3g} N m'])
    return figure


# File name -> (data the figure needs, function drawing it from a RunData).
FIGURES = {
    'fig3_reference_path.png': (('reference',), figure_reference_path),
    'fig4_tracking_path.png': (('odom', 'reference'), figure_tracking_path),
    'fig5_velocity.png': (('odom',), figure_velocity),
    'position_error.png': (('odom', 'reference', 'pairs'), figure_position_error),
    'wheel_torques.png': (('torque',), figure_wheel_torques),
}


def _missing(run, needs):
    available = {'odom': run.has_odom, 'reference': run.has_reference, 'torque': run.has_torque}
    missing = [name for name in needs if name != 'pairs' and not available[name]]
    if not missing and 'pairs' in needs and tracking_error(run).time.size == 0:
        missing.append('cart and reference samples that overlap in time')
    return missing


def make_figures(run: RunData, out_dir: str | os.PathLike) -> list[Path]:
    """
    Write the figures of a run as PNGs; skip (and log) those whose data is missing.

    Parameters
    ----------
    run : RunData
        The run.
    out_dir : str or os.PathLike
        Directory for the PNGs, created if needed.

    Returns
    -------
    list of pathlib.Path
        The files written, in the order of `FIGURES`.

    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (needs, draw) in FIGURES.items():
        missing = _missing(run, needs)
        if missing:
            LOGGER.warning('skipped %s: no %s', name, ', no '.join(missing))
            continue
        path = out_dir / name
        draw(run).savefig(path, dpi=DPI)
        written.append(path)
    return written


def _topics_hint(bag_dir):
    """Return the names of the bag's topics, to help choose --namespace; '' if unreadable."""
    from mcap.exceptions import McapError

    from tiny_decoupling.bags.reader import read_metadata

    try:
        entries = read_metadata(bag_dir).get('topics_with_message_count') or []
    except (OSError, ValueError, LookupError, McapError):
        return ''
    names = sorted(entry['topic_metadata']['name'] for entry in entries)
    return f' (the bag has {", ".join(names)})' if names else ' (the bag has no topics)'


def main(argv: list[str] | None = None) -> int:
    """
    Run ``plot BAG [--out DIR] [--namespace NS] [--summary]`` on ``argv``; return the exit code.

    ``argv`` holds the arguments without the program name (None: ``sys.argv[1:]``). The exit
    code is 0, or 1 when the bag cannot be read or holds no usable data.
    """
    parser = argparse.ArgumentParser(
        prog='plot', description='Draw the figures of a recorded tiny_decoupling run.')
    parser.add_argument('bag', type=Path, help='rosbag2 bag directory of the run')
    parser.add_argument('--out', type=Path, default=None,
                        help="directory for the PNGs (default: the bag's parent directory)")
    parser.add_argument('--namespace', default='',
                        help="namespace of the cart's topics, e.g. /cart1 (default: none)")
    parser.add_argument('--summary', action='store_true',
                        help='also print the run summary as JSON')
    options = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format='%(message)s', stream=sys.stderr)
    # A stop signal raises KeyboardInterrupt: plot stops where it is, with exit code 0.
    signals = StopSignals(interrupt=True)
    try:
        return _plot(options)
    except KeyboardInterrupt:
        print(f'plot: stopped by {signals.requested}', file=sys.stderr)
        return 0


def _plot(options):
    """Draw the figures that ``options`` ask for; return the exit code."""
    from mcap.exceptions import McapError

    try:
        run = load_run(options.bag, namespace=options.namespace)
    except (OSError, ValueError, McapError) as error:
        print(f'plot: cannot read {options.bag}: {error}', file=sys.stderr)
        return 1
    if not (run.has_odom or run.has_reference or run.has_torque):
        print(f'plot: no usable data in {options.bag}: {"; ".join(run.notes)}'
              f'{_topics_hint(options.bag)}', file=sys.stderr)
        return 1
    for note in run.notes:
        LOGGER.info('note: %s', note)
    out_dir = options.out if options.out is not None else options.bag.resolve().parent
    try:
        figures = make_figures(run, out_dir)
    except OSError as error:  # a file, a read-only disk, /proc: said before a figure is drawn
        print(f'plot: cannot write {out_dir}: {error.strerror}', file=sys.stderr)
        return 1
    for path in figures:
        print(path)
    if options.summary:
        print(json.dumps(summarize(run), indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
