"""
Compare tracking laws on several carts and references: the math core only, no ROS.

``compare [--out DIR] [--duration S] [--quick] [--jobs N]`` runs the configurations of
`tiny_decoupling.tools.comparison` and writes ``DIR/comparison.md`` (a Markdown table),
``DIR/comparison.json``, ``DIR/comparison_error.png`` (position error against time, one
line per run) and ``DIR/comparison_<reference>.png`` (a reference's runs, the laws side by
side, ideal and on the real cart), and prints the table. SIGINT, SIGTERM or SIGHUP stop it
once the runs under way are done (the others are dropped): nothing is written, exit code 0.
"""

import argparse
from collections.abc import Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict
import json
import math
import os
from pathlib import Path
import sys
import textwrap
import time

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
import numpy as np

from tiny_decoupling.bags.bag_file import cannot_write_in
from tiny_decoupling.core.control import delay_margin
from tiny_decoupling.core.metrics import SETTLE_THRESHOLD_M
from tiny_decoupling.nodes.lifetime import StopSignals
from tiny_decoupling.tools.comparison import (
    CARTS, controller_model, default_configurations, default_jobs, describe_imperfections,
    Outcome, REAL_CART, REFERENCES, REFUSED, run_comparison, Settings)


# Duration of ``compare --quick``, s: long enough for the outcomes of the 20 s table to show
# (the paper's law on the paper's cart gets below 1 cm for good after 4.0 s along the figure
# eight; on the cart with I = 15 it crosses the 5 m bound after 5.0 s), except one: the
# paper's law on the cart with I = 50 along the figure eight crosses it only after 14.1 s.
QUICK_DURATION = 6.0

# How the figure draws a cart's runs: colour, and lines widest (first cart) to narrowest.
_CART_COLORS = dict(zip(CARTS, ('tab:red', 'tab:blue', 'tab:green', 'tab:purple', 'tab:orange')))
_CART_WIDTHS = dict(zip(CARTS, np.linspace(3.4, 1.0, len(CARTS))))
# Errors below this are drawn at it, on the figure's log scale, m.
_FLOOR = 1e-15


def _number(value, unit_width=3):
    return '—' if value is None else f'{value:.{unit_width}g}'


def describe_settings(settings: Settings) -> str:
    """Say in one line what every run of the comparison shares."""
    x, y, theta = settings.start_offset
    return (f'Settings: control period {settings.period * 1e3:g} ms, {settings.duration:g} s '
            f'per run, k0 = {settings.k0:g}, k1 = {settings.k1:g}; reference cart starting at '
            f'the origin heading 0, the cart at ({x:g}, {y:g}, {theta:g}) from it at rest; '
            f'plant RK4 with {settings.substeps} step(s) a period; a run stops as diverged when '
            f'its position error exceeds {settings.max_position_error:g} m. The PD of these '
            f'gains tolerates {delay_margin(settings.k0, settings.k1) * 1e3:.3g} ms of loop '
            f'delay (control.delay_margin).')


def _delay_text(metrics):
    """Return the tolerated delay's cell: in ms, '≥' for a bound, '' if not measured."""
    if 'tolerated_delay_s' not in metrics:
        return ''
    if metrics['tolerated_delay_s'] is None:
        return 'none (no tracking)'
    return f'{metrics["tolerated_delay_bound"]}{metrics["tolerated_delay_s"] * 1e3:.3g}'


def _cart_label(name):
    cart = CARTS[name]
    return (f'{name} (m {cart.mass:g}, I {cart.inertia:g}, d {cart.com_offset:g}, '
            f'R {cart.half_track:g})')


def _outcome_text(metrics):
    if metrics['outcome'] == 'refused':
        return f'refused: {metrics["reason"][len(REFUSED):]}'
    if metrics['diverged']:
        return f'diverged at {metrics["stopped_at_s"]:.3g} s: {metrics["reason"]}'
    return metrics['outcome']


def _conditions_text(outcome):
    text = outcome.configuration.conditions
    respected = outcome.metrics['torque_limit_respected']
    if respected is not None:
        text += (f' (every sample within it: {"yes" if respected else "NO"}; a wheel at the '
                 f'limit in {outcome.metrics["saturated_fraction"]:.1%} of the steps)')
    return text or '—'


def markdown_table(outcomes: Sequence[Outcome], settings: Settings) -> str:
    """Format the comparison as Markdown: a title, the settings and one table row per run."""
    lines = [
        '# Tracking laws compared',
        '',
        describe_settings(settings),
        '',
        '| # | law | cart | I − m d² [kg m²] | reference | feed-forward | conditions '
        '| final error [m] | RMS error [m] | time to 1 cm [s] | peak abs torque [N m] '
        '| RMS torque [N m] | sensor delay tolerated [ms] | outcome |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|---|---|',
    ]
    for index, outcome in enumerate(outcomes, start=1):
        configuration, metrics = outcome.configuration, outcome.metrics
        diverged = metrics['diverged']
        reduced = CARTS[configuration.cart].reduced_inertia
        lines.append('| ' + ' | '.join([
            str(index), configuration.law, _cart_label(configuration.cart),
            f'{reduced:g}' + ('' if reduced > 0 else ' (not physical)'),
            configuration.reference, 'on' if configuration.feedforward else 'off',
            _conditions_text(outcome),
            '—' if diverged else _number(metrics['final_position_error_m']),
            '—' if diverged else _number(metrics['rms_position_error_m']),
            'never' if metrics['time_to_1cm_s'] is None else f'{metrics["time_to_1cm_s"]:.3g}',
            _number(metrics['peak_torque_nm'], 4),
            _number(metrics['rms_torque_nm'], 4),
            _delay_text(metrics),
            _outcome_text(metrics),
        ]) + ' |')
    lines += [
        '',
        'final and RMS errors are of point c over the whole run; time to 1 cm is the first '
        'time after which the error stays below 1 cm to the end; "does not track": the run '
        'went to the end but its error did not settle below 1 cm. I − m d² ≤ 0 is no '
        'physical cart (the mass matrix is not positive definite). RMS torque: over both '
        "wheels' commands of every step. Sensor delay tolerated, on one row of each law and "
        "cart (the circle, feed-forward on, ideal and with the real cart's imperfections): "
        'the largest whole number of control periods of sensor delay, found by bisection up '
        f'to {settings.max_delay * 1e3:g} ms (≥: even that tracks), with which a '
        f'{min(settings.delay_duration, settings.duration):g} s run has its error below '
        '1 cm over its last fifth; the loop adds half a period of holding the torque to it. '
        f"Real cart: {describe_imperfections(REAL_CART)} (config/real_cart.yaml's plant, "
        "measured every control period), the controller reading the axle's odometry and "
        "compensating the friction at the reference's twist.",
    ]
    return '\n'.join(lines) + '\n'


def comparison_json(outcomes: Sequence[Outcome], settings: Settings,
                    wall_time: float | None = None, jobs: int | None = None) -> dict:
    """
    Collect the comparison into a JSON-serialisable dict.

    ``wall_time`` is that of the whole comparison, s, and ``jobs`` the processes it ran in.

    Returns
    -------
    dict
        ``settings``, ``wall_time_s``, ``jobs`` and ``runs``: per run its configuration,
        the plant's and the controller's parameters, its metrics (see
        `tiny_decoupling.tools.comparison.measure`) and its own wall time.

    """
    runs = []
    for outcome in outcomes:
        configuration = outcome.configuration
        plant = CARTS[configuration.cart]
        runs.append({
            **asdict(configuration),
            'conditions': configuration.conditions,
            'plant': asdict(plant),
            'plant_reduced_inertia': plant.reduced_inertia,
            'controller_model': asdict(controller_model(plant, configuration.model_error)),
            'reference_values': REFERENCES[configuration.reference],
            **outcome.metrics,
            'wall_time_s': outcome.wall_time,
        })
    return {'settings': asdict(settings), 'settle_threshold_m': SETTLE_THRESHOLD_M,
            'wall_time_s': wall_time, 'jobs': jobs, 'runs': runs}


def _draw_error(panel, outcome, **style):
    """Draw a run's position error; return the legend entry of where it diverged, or None."""
    configuration, metrics = outcome.configuration, outcome.metrics
    color = _CART_COLORS[configuration.cart]
    error = np.maximum(outcome.position_error, _FLOOR)
    panel.plot(outcome.time, error, color=color, linewidth=_CART_WIDTHS[configuration.cart],
               **style)
    if not (metrics['diverged'] and error.size):
        return None
    panel.plot(outcome.time[-1], error[-1], marker='x', markersize=10, markeredgewidth=2.2,
               color=color, linestyle='none', clip_on=False, zorder=5)
    feedforward = 'on' if configuration.feedforward else 'off'
    return Line2D([], [], color=color, marker='x', markeredgewidth=2, linestyle='none',
                  label=f'{configuration.cart}, feed-forward {feedforward}: '
                  f'{metrics["stopped_at_s"]:.3g} s')


def _draw_matrix(axes, matrix, laws, references):
    """Draw the main matrix: a panel per law (row) and reference (column)."""
    for row, law in enumerate(laws):
        for column, panel in enumerate(axes[row]):
            if column >= len(references):
                panel.set_visible(False)
                continue
            # Widest (first cart) first, so narrower lines stay visible on top of it.
            diverged = [_draw_error(panel, outcome,
                                    linestyle='-' if outcome.configuration.feedforward else '--')
                        for outcome in matrix if (outcome.configuration.law,
                                                  outcome.configuration.reference)
                        == (law, references[column])]
            diverged = [entry for entry in diverged if entry is not None]
            if diverged:  # a legend of the diverged runs, where it hides the fewest lines
                panel.legend(handles=diverged, loc='best', fontsize=8, title_fontsize=8,
                             title='diverged, stopped at', framealpha=0.9)
            panel.set_title(f'law {law}, reference {references[column]}', fontsize=10)


# Line styles of the laws where colour says the cart and each law has a line of its own.
_LAW_STYLES = ('-', '--', '-.', ':')


def _draw_others(axes, others):
    """Draw the rows outside the matrix in the last row's first panel, their legend beside."""
    panel = axes[-1, 0]
    handles = []
    laws = list(dict.fromkeys(outcome.configuration.law for outcome in others))
    for outcome in others:
        configuration, metrics = outcome.configuration, outcome.metrics
        style = _LAW_STYLES[laws.index(configuration.law) % len(_LAW_STYLES)]
        _draw_error(panel, outcome, linestyle=style)
        stopped = (f', diverged at {metrics["stopped_at_s"]:.3g} s' if metrics['diverged']
                   else '')
        handles.append(Line2D(
            [], [], color=_CART_COLORS[configuration.cart], linestyle=style, linewidth=2,
            label=f'{configuration.law} on {configuration.cart}{stopped}:\n'
            f'{configuration.conditions}'))
    panel.set_title('model mismatch and torque limit (feed-forward on, circle; line style: '
                    'law)', fontsize=10)
    legend_panel = axes[-1, 1]
    legend_panel.set_axis_off()
    legend_panel.legend(handles=handles, loc='center left', fontsize=8.5, frameon=False)
    for extra in axes[-1, 2:]:
        extra.set_visible(False)


def _figure_legend(settings):
    """Return the entries of the figure's legend: the carts, the styles and the bounds."""
    handles = [Line2D([], [], color=color, linewidth=2.5, label=_cart_label(name))
               for name, color in _CART_COLORS.items()]
    return handles + [
        Line2D([], [], color='black', linestyle='-', label='feed-forward on'),
        Line2D([], [], color='black', linestyle='--', label='feed-forward off'),
        Line2D([], [], color='black', marker='x', linestyle='none', markeredgewidth=2,
               label='diverged: the run stopped here'),
        Line2D([], [], color='grey', linestyle=':',
               label=f'1 cm; {settings.max_position_error:g} m divergence bound'),
        Line2D([], [], linestyle='none',
               label='carts drawn widest (red) to narrowest (orange): coinciding runs overlap'),
    ]


def _style_panels(axes, settings):
    """Give the visible error panels their log scale, bounds, grid and labels."""
    for panel in axes.flat:
        if not panel.get_visible() or not panel.axison:
            continue
        panel.set_yscale('log')
        panel.set_ylim(_FLOOR, 50.0)
        panel.set_xlim(0.0, settings.duration)
        panel.set_yticks([10.0 ** k for k in range(-15, 2, 3)])
        panel.axhline(SETTLE_THRESHOLD_M, color='grey', linewidth=0.9, linestyle=':')
        panel.axhline(settings.max_position_error, color='black', linewidth=0.9, linestyle=':')
        panel.grid(True, alpha=0.4)
        panel.tick_params(labelbottom=True, labelleft=True)
        panel.set_xlabel('time [s]')
        panel.set_ylabel('position error [m]')


def figure_reference(outcomes: Sequence[Outcome], settings: Settings, reference: str) -> Figure:
    """
    Plot one reference's position errors, the laws side by side; return the figure.

    A column per law; the first row its runs of the main matrix on every cart (a solid line
    feed-forward on, a dashed one off), the second, if there are any, its runs with the real
    cart's imperfections. Colour says the cart; a cross marks where a diverged run stopped,
    and each panel lists its diverged runs. The figure is on an Agg canvas.
    """
    mine = [outcome for outcome in outcomes if outcome.configuration.reference == reference]
    groups = [group for group in ('matrix', 'real cart')
              if any(outcome.configuration.group == group for outcome in mine)]
    laws = list(dict.fromkeys(outcome.configuration.law for outcome in mine
                              if outcome.configuration.group in groups))
    columns = max(1, len(laws))
    figure = Figure(figsize=(max(12.0, 4.6 * columns), 3.3 * len(groups) + 2.0), dpi=100,
                    layout='constrained')
    FigureCanvasAgg(figure)
    axes = figure.subplots(max(1, len(groups)), columns, sharex=True, sharey=True,
                           squeeze=False)
    for row, group in enumerate(groups):
        for column, law in enumerate(laws):
            panel = axes[row, column]
            diverged = [_draw_error(panel, outcome,
                                    linestyle='-' if outcome.configuration.feedforward else '--')
                        for outcome in mine if (outcome.configuration.law,
                                                outcome.configuration.group) == (law, group)]
            diverged = [entry for entry in diverged if entry is not None]
            if diverged:
                panel.legend(handles=diverged, loc='best', fontsize=7.5, title_fontsize=7.5,
                             title='diverged, stopped at', framealpha=0.9)
            where = 'ideal cart' if group == 'matrix' else "real cart's imperfections"
            panel.set_title(f'{law}: {where}', fontsize=10)
    _style_panels(axes, settings)
    figure.legend(handles=_figure_legend(settings), loc='outside lower center', ncol=3,
                  fontsize=8.5, frameon=False)
    figure.suptitle(
        f'Reference {reference}: position error of point c, law by law (below {_FLOOR:g} m '
        f'drawn at {_FLOOR:g} m)\n{_run_settings(settings)}'
        + ('' if len(groups) < 2 else '\n' + textwrap.fill(
            f'real cart: {describe_imperfections(REAL_CART)}; friction compensated, '
            'feed-forward on', 120)), fontsize=10)
    return figure


def figure_errors(outcomes: Sequence[Outcome], settings: Settings) -> Figure:
    """
    Plot the position error against time, log scale, one line per run; return the figure.

    One panel per law and reference for the main matrix, one for the other rows. Colour
    says the cart, a solid line feed-forward on, a dashed one off; lines are drawn widest
    first, so runs whose errors coincide stay visible. A cross marks where a diverged run
    stopped, and each panel lists its diverged runs. The figure is on an Agg canvas.
    """
    matrix = [outcome for outcome in outcomes if outcome.configuration.group == 'matrix']
    others = [outcome for outcome in outcomes
              if outcome.configuration.group in ('model mismatch', 'torque limit')]
    laws = list(dict.fromkeys(outcome.configuration.law for outcome in matrix))
    references = list(dict.fromkeys(outcome.configuration.reference for outcome in matrix))
    rows, columns = len(laws) + (1 if others else 0), max(2, len(references))
    figure = Figure(figsize=(6.0 * columns, 3.3 * rows + 1.3), dpi=100, layout='constrained')
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, columns, sharex=True, sharey=True, squeeze=False)
    _draw_matrix(axes, matrix, laws, references)
    if others:
        _draw_others(axes, others)
    _style_panels(axes, settings)
    figure.legend(handles=_figure_legend(settings), loc='outside lower center', ncol=3,
                  fontsize=9, frameon=False)
    figure.suptitle(
        f'Position error of point c (below {_FLOOR:g} m drawn at {_FLOOR:g} m): '
        f'{_run_settings(settings)}', fontsize=11)
    return figure


def _run_settings(settings: Settings) -> str:
    """Say what every run of a figure shares: the period, the gains and the start."""
    x, y, theta = settings.start_offset
    return (f'{settings.period * 1e3:g} ms period, k0 = {settings.k0:g}, k1 = {settings.k1:g}, '
            f'start at rest ({x:g} m, {y:g} m, {theta:g} rad) from the reference')


def write_comparison(outcomes: Sequence[Outcome], settings: Settings, out_dir: str | os.PathLike,
                     wall_time: float | None = None,
                     jobs: int | None = None) -> tuple[list[Path], str]:
    """
    Write comparison.md, comparison.json, comparison_error.png and a figure per reference.

    The figure of a reference (`figure_reference`) is ``comparison_<reference>.png``.

    ``out_dir`` is created if needed; ``wall_time`` (s) and ``jobs`` are reported in the
    Markdown and the JSON (see `comparison_json`).

    Returns
    -------
    tuple of (list of pathlib.Path, str)
        The files written, and the Markdown text.

    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    text = markdown_table(outcomes, settings)
    if wall_time is not None:
        text += (f'\n{len(outcomes)} runs in {wall_time:.1f} s of wall time '
                 f'({jobs or 1} process(es)).\n')
    paths = [out_dir / 'comparison.md', out_dir / 'comparison.json',
             out_dir / 'comparison_error.png']
    paths[0].write_text(text)
    paths[1].write_text(json.dumps(comparison_json(outcomes, settings, wall_time, jobs),
                                   indent=2) + '\n')
    figure_errors(outcomes, settings).savefig(paths[2])
    for reference in dict.fromkeys(outcome.configuration.reference for outcome in outcomes):
        paths.append(out_dir / f'comparison_{reference}.png')
        figure_reference(outcomes, settings, reference).savefig(paths[-1])
    return paths, text


def main(argv: list[str] | None = None) -> int:
    """
    Run ``compare [--out DIR] [--duration S] [--quick] [--jobs N]``; return the exit code.

    ``argv`` holds the arguments without the program name (None: ``sys.argv[1:]``). The exit
    code is 0 (also when stopped by a signal), 1 when a worker process dies, 2 for a bad
    value.
    """
    parser = argparse.ArgumentParser(
        prog='compare', description='Compare the tracking laws on several carts and '
        'references, without ROS; write a Markdown table, JSON and a plot of the errors.')
    parser.add_argument('--out', type=Path, default=Path('runs/compare'),
                        help='output directory (default: runs/compare)')
    parser.add_argument('--duration', type=float, default=None,
                        help=f'simulated time of each run, s (default: 20, or '
                        f'{QUICK_DURATION:g} with --quick)')
    parser.add_argument('--quick', action='store_true',
                        help=f'short runs ({QUICK_DURATION:g} s), for tests and a first look')
    parser.add_argument('--jobs', type=int, default=None,
                        help='processes to run in (default: the CPUs available)')
    options = parser.parse_args(argv)
    # A stop signal raises KeyboardInterrupt (see run_comparison for the workers).
    signals = StopSignals(interrupt=True)
    duration = options.duration
    if duration is None:
        duration = QUICK_DURATION if options.quick else Settings.duration
    if not (math.isfinite(duration) and duration > 0.0):
        print('compare: --duration must be a positive number of seconds', file=sys.stderr)
        return 2
    if options.jobs is not None and options.jobs < 1:
        print('compare: --jobs must be at least 1', file=sys.stderr)
        return 2
    why = cannot_write_in(options.out)  # said before the runs, not after them
    if why is not None:
        print(f'compare: --out {options.out}: {why}', file=sys.stderr)
        return 2
    settings = Settings(duration=duration)
    jobs = options.jobs or default_jobs()
    started = time.perf_counter()
    try:
        outcomes = run_comparison(default_configurations(), settings, jobs)
    except KeyboardInterrupt:
        print(f'compare: stopped by {signals.requested}; nothing written', file=sys.stderr)
        return 0
    except BrokenProcessPool:
        print('compare: a worker process ended abruptly (killed, or out of memory); '
              'nothing written', file=sys.stderr)
        return 1
    wall_time = time.perf_counter() - started
    paths, text = write_comparison(outcomes, settings, options.out, wall_time, jobs)
    print(text, end='')
    for path in paths:
        print(f'wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
