"""
Compare tracking laws on several carts and references: the math core only, no ROS.

The project's question is whether the paper's law holds for physical carts (I > m d^2) and
whether the io_linearization law does. `default_configurations` lists the runs that answer
it: every law on the paper's cart, on physical carts and on a small cart, for every
reference shape, with and without feed-forward; then a model-mismatch row (the controller's
mass and inertia 10 % off the plant's, plant friction on) and a torque-limit row.
`run_comparison` runs them with `tiny_decoupling.core.closed_loop.run_closed_loop`, in parallel
processes, and reduces each run to a few numbers.

``compare [--out DIR] [--duration S] [--quick]`` writes ``DIR/comparison.md`` (a Markdown
table), ``DIR/comparison.json`` and ``DIR/comparison_error.png`` (position error against
time, one line per run) and prints the table. SIGINT, SIGTERM or SIGHUP stop it once the
runs under way are done (the others are dropped): nothing is written, exit code 0.
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
import json
import math
import os
from pathlib import Path
import signal
import sys
import time

import numpy as np

from tiny_decoupling.tools.analysis import settling_time
from tiny_decoupling.core.closed_loop import run_closed_loop
from tiny_decoupling.core.control import LAWS
from tiny_decoupling.nodes.lifetime import end_with_parent, STOP_SIGNALS, StopSignals
from tiny_decoupling.core.model import CartParameters
from tiny_decoupling.core.trajectory import make_reference


# Carts, by name. The small cart is 25 kg with a yaw inertia of I - m d^2 = 1.75 kg m^2
# about its axle, i.e. about 0.65 m across: a half track R of 0.25 m fits it, 0.5 m does not.
CARTS = {
    'paper': CartParameters(mass=10.0, inertia=5.0, wheel_radius=0.05, half_track=0.5,
                            com_offset=1.0),
    'inertia_10.5': CartParameters(mass=10.0, inertia=10.5, wheel_radius=0.05, half_track=0.5,
                                   com_offset=1.0),
    'inertia_15': CartParameters(mass=10.0, inertia=15.0, wheel_radius=0.05, half_track=0.5,
                                 com_offset=1.0),
    'inertia_50': CartParameters(mass=10.0, inertia=50.0, wheel_radius=0.05, half_track=0.5,
                                 com_offset=1.0),
    'small': CartParameters(mass=25.0, inertia=4.0, wheel_radius=0.05, half_track=0.25,
                            com_offset=0.3),
}

# Reference shapes, by name: the values given to `make_reference` (the reference cart's
# com_offset is the tracked cart's, so that the reference is a motion that cart can make).
# Both start with point c at the origin, heading 0: the figure eight's axle leaves its
# crossing at pi/4 in its own frame, so that frame is turned by -pi/4.
REFERENCES = {
    'circle': {'linear_velocity': 2.5, 'angular_velocity': 1.0, 'initial_pose': (0.0, 0.0, 0.0)},
    'figure_eight': {'size': 2.0, 'period': 20.0, 'initial_pose': (0.0, 0.0, -math.pi / 4.0)},
}

# Error threshold of the time-to-1-cm metric, m.
SETTLE_THRESHOLD = 0.01

# Duration of ``compare --quick``, s: long enough for the outcomes of the 20 s table to show
# (the paper's law on the paper's cart gets below 1 cm for good after 4.0 s along the figure
# eight; on the cart with I = 15 it crosses the 5 m bound after 5.0 s), except one: the
# paper's law on the cart with I = 50 along the figure eight crosses it only after 14.1 s.
QUICK_DURATION = 6.0

# At most this many samples of each error series are kept for the plot.
PLOT_SAMPLES = 4000


@dataclass(frozen=True)
class Settings:
    """
    What every run of a comparison shares.

    Attributes
    ----------
    period : float
        Control period, s (the torque is held over it).
    duration : float
        Simulated time of each run, s.
    k0, k1 : float
        Position and velocity gains, 1/s^2 and 1/s.
    start_offset : tuple of float
        The cart's start pose (x, y, theta) in the frame of the reference's start pose; the
        cart starts at rest.
    max_position_error : float
        A run whose position error exceeds this stops and is reported diverged, m.
    substeps : int
        RK4 steps of the plant per control period.
    """

    period: float = 1e-3
    duration: float = 20.0
    k0: float = 1000.0
    k1: float = 100.0
    start_offset: tuple = (0.1, 1.0, 0.0)
    max_position_error: float = 5.0
    substeps: int = 1


@dataclass(frozen=True)
class Configuration:
    """
    One run of the comparison.

    Attributes
    ----------
    law : str
        A key of `tiny_decoupling.core.control.LAWS`.
    cart : str
        A key of `CARTS`: the plant.
    reference : str
        A key of `REFERENCES`.
    feedforward : bool
        Whether the law adds the reference's acceleration.
    model_error : tuple of float
        Relative error of the controller's (mass, inertia) against the plant's: (0.1, -0.1)
        gives the controller a mass 10 % high and an inertia 10 % low.
    friction : tuple of float
        The plant's viscous friction (b_v, b_w), N s/m and N m s; the controller ignores it.
    max_torque : float
        Limit of each wheel's torque, N m (0: none).
    group : str
        'matrix' for the runs of the main table, else what the row is for.
    """

    law: str
    cart: str
    reference: str
    feedforward: bool
    model_error: tuple = (0.0, 0.0)
    friction: tuple = (0.0, 0.0)
    max_torque: float = 0.0
    group: str = 'matrix'

    @property
    def conditions(self):
        """What differs from the ideal run, in words ('' if nothing)."""
        parts = []
        if any(self.model_error):
            parts.append('model m {:+.0%}, I {:+.0%}'.format(*self.model_error))
        if any(self.friction):
            parts.append('friction b_v {:g} N s/m, b_w {:g} N m s'.format(*self.friction))
        if self.max_torque:
            parts.append(f'torque limit {self.max_torque:g} N m')
        return '; '.join(parts)


@dataclass
class Outcome:
    """
    The result of one run, reduced.

    Attributes
    ----------
    configuration : Configuration
        What was run.
    metrics : dict
        See `measure`.
    time, position_error : numpy.ndarray
        The position error of point c (m) against time (s), thinned to at most
        `PLOT_SAMPLES` samples (the last one kept); for the plot.
    wall_time : float
        Wall time of the run, s.
    """

    configuration: Configuration
    metrics: dict
    time: np.ndarray
    position_error: np.ndarray
    wall_time: float


def default_configurations(references=tuple(REFERENCES)):
    """
    List the runs that answer the project's question.

    Parameters
    ----------
    references : sequence of str
        Reference shapes of the main matrix (keys of `REFERENCES`).

    Returns
    -------
    list of Configuration
        Every law x cart x reference x feed-forward (off, on), then the model-mismatch rows
        (io_linearization, circle: the controller's mass 10 % high and inertia 10 % low,
        which halves its I - m d^2 for the cart with I = 15 and flips its sign for the cart
        with I = 10.5; plant friction b_v = 2 N s/m, b_w = 1 N m s) and the torque-limit row
        (io_linearization on the cart with the largest torques, limited to 50 N m a wheel).
    """
    configurations = [
        Configuration(law, cart, reference, feedforward)
        for law in LAWS for cart in CARTS for reference in references
        for feedforward in (False, True)]
    mismatch = {'model_error': (0.1, -0.1), 'friction': (2.0, 1.0), 'group': 'model mismatch'}
    configurations += [
        Configuration('io_linearization', 'inertia_15', 'circle', True, **mismatch),
        Configuration('io_linearization', 'inertia_10.5', 'circle', True, **mismatch),
        Configuration('io_linearization', 'inertia_50', 'circle', True, max_torque=50.0,
                      group='torque limit'),
    ]
    return configurations


def build_reference(name, com_offset):
    """
    Build the reference cart of a comparison.

    Parameters
    ----------
    name : str
        A key of `REFERENCES`.
    com_offset : float
        d of the reference cart, m (that of the tracked cart).

    Returns
    -------
    object
        A reference with ``sample(t)`` returning a `tiny_decoupling.core.trajectory.ReferenceSample`.
    """
    return make_reference(name, com_offset=com_offset, **REFERENCES[name])


def start_state(reference, offset):
    """
    Place the cart at rest at ``offset`` from the reference's start: its (x, y, theta, v, w).

    Parameters
    ----------
    reference : object
        The reference cart.
    offset : tuple of float
        (x, y, theta) in the frame of the reference's pose at t = 0.

    Returns
    -------
    tuple of float
        The state.
    """
    x, y, theta = reference.sample(0.0).pose
    c, s = math.cos(theta), math.sin(theta)
    return (x + c * offset[0] - s * offset[1], y + s * offset[0] + c * offset[1],
            theta + offset[2], 0.0, 0.0)


def controller_model(plant, model_error):
    """
    Make the controller's model of a cart, its mass and inertia off by ``model_error``.

    Parameters
    ----------
    plant : CartParameters
        The true cart.
    model_error : tuple of float
        Relative error of (mass, inertia).

    Returns
    -------
    CartParameters
        The model.
    """
    return replace(plant, mass=plant.mass * (1.0 + model_error[0]),
                   inertia=plant.inertia * (1.0 + model_error[1]))


def measure(result, period, max_torque=0.0):
    """
    Reduce a closed-loop run to the numbers of the comparison.

    Parameters
    ----------
    result : tiny_decoupling.core.closed_loop.ClosedLoopResult
        The run.
    period : float
        Its control period, s.
    max_torque : float
        The run's torque limit, N m (0: none).

    Returns
    -------
    dict
        ``steps``
            Control periods run.
        ``stopped_at_s``
            Time at which a diverged run stopped (its first sample not recorded), s; None
            for a run that went to the end.
        ``final_position_error_m``
            Position error of point c at the last sample recorded, m (for a diverged run,
            the last one before it stopped).
        ``rms_position_error_m``
            RMS position error over every sample recorded, start transient included, m.
        ``time_to_1cm_s``
            First time after which the position error stays below 1 cm to the end
            (`tiny_decoupling.tools.analysis.settling_time`), s; None if it never does or the run
            diverged.
        ``peak_torque_nm``
            Largest |tau| of either wheel, N m.
        ``torque_limit_respected``
            Whether every torque sample is within ``max_torque``; None without a limit.
        ``saturated_fraction``
            Fraction of the steps with a wheel at the limit; None without a limit.
        ``diverged``, ``reason``
            Whether the run stopped early, and why.
        ``outcome``
            'tracks' (the error ends below 1 cm and stays there), 'does not track' (it
            does not, but the run went to the end) or 'diverged'.
    """
    error = result.position_error
    torque = np.abs(result.torque)
    steps = int(result.time.size)
    diverged = bool(result.diverged)
    settle = None if diverged else settling_time(result.time, error, SETTLE_THRESHOLD)
    if diverged:
        outcome = 'diverged'
    else:
        outcome = 'tracks' if settle is not None else 'does not track'
    limited = bool(max_torque)
    return {
        'steps': steps,
        'stopped_at_s': steps * period if diverged else None,
        'final_position_error_m': float(error[-1]) if steps else None,
        'rms_position_error_m': float(np.sqrt(np.mean(error ** 2))) if steps else None,
        'time_to_1cm_s': None if settle is None else float(settle),
        'peak_torque_nm': float(torque.max()) if steps else None,
        'torque_limit_respected': bool(np.all(torque <= max_torque)) if limited else None,
        'saturated_fraction': (float(np.mean(torque.max(axis=1) >= max_torque))
                               if limited and steps else None),
        'diverged': diverged,
        'reason': result.reason,
        'outcome': outcome,
    }


def run_configuration(configuration, settings=Settings()):
    """
    Run one configuration and measure it.

    Parameters
    ----------
    configuration : Configuration
        The run.
    settings : Settings
        What the runs share.

    Returns
    -------
    Outcome
        The measured run.
    """
    plant = CARTS[configuration.cart]
    model = controller_model(plant, configuration.model_error)
    law = LAWS[configuration.law](model, settings.k0, settings.k1, configuration.feedforward)
    reference = build_reference(configuration.reference, plant.com_offset)
    started = time.perf_counter()
    result = run_closed_loop(
        plant, law, reference, start_state(reference, settings.start_offset), settings.period,
        settings.duration, substeps=settings.substeps, friction=configuration.friction,
        max_torque=configuration.max_torque, max_position_error=settings.max_position_error)
    wall_time = time.perf_counter() - started
    error = result.position_error
    keep = _thinned(error.size, PLOT_SAMPLES)
    return Outcome(configuration, measure(result, settings.period, configuration.max_torque),
                   result.time[keep], error[keep], wall_time)


def _thinned(size, samples):
    """Indices of at most about ``samples`` evenly spaced samples of ``size``, the last kept."""
    if size == 0:
        return np.arange(0)
    stride = max(1, math.ceil(size / samples))
    return np.unique(np.append(np.arange(0, size, stride), size - 1))


def _run(arguments):
    return run_configuration(*arguments)


def _start_worker(parent):
    """
    Set up a worker process: the parent alone answers the stop signals (Ctrl-C reaches the
    whole process group), and the worker dies with it; it has nothing to close.
    """
    for number in STOP_SIGNALS:
        signal.signal(number, signal.SIG_IGN)
    end_with_parent(parent, signal.SIGKILL)


def default_jobs():
    """Count the CPUs this process may use: the default number of processes."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def run_comparison(configurations, settings=Settings(), jobs=None):
    """
    Run configurations, in parallel processes when ``jobs`` > 1.

    Parameters
    ----------
    configurations : sequence of Configuration
        The runs.
    settings : Settings
        What the runs share.
    jobs : int or None
        Processes to use; None: `default_jobs`. 1 runs everything in this process.

    Returns
    -------
    list of Outcome
        In the order of ``configurations``.
    """
    jobs = default_jobs() if jobs is None else max(1, int(jobs))
    tasks = [(configuration, settings) for configuration in configurations]
    if jobs == 1 or len(tasks) < 2:
        return [_run(task) for task in tasks]
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), initializer=_start_worker,
                               initargs=(os.getpid(),))
    try:
        return list(pool.map(_run, tasks))
    finally:
        # Interrupted, the runs not started are dropped; those under way end first.
        pool.shutdown(cancel_futures=True)


def _number(value, unit_width=3):
    return '—' if value is None else f'{value:.{unit_width}g}'


def describe_settings(settings):
    """
    Say in one line what every run of the comparison shares.

    Parameters
    ----------
    settings : Settings
        The settings.

    Returns
    -------
    str
        The line.
    """
    x, y, theta = settings.start_offset
    return (f'Settings: control period {settings.period * 1e3:g} ms, {settings.duration:g} s '
            f'per run, k0 = {settings.k0:g}, k1 = {settings.k1:g}; reference cart starting at '
            f'the origin heading 0, the cart at ({x:g}, {y:g}, {theta:g}) from it at rest; '
            f'plant RK4 with {settings.substeps} step(s) a period; a run stops as diverged when '
            f'its position error exceeds {settings.max_position_error:g} m.')


def _cart_label(name):
    cart = CARTS[name]
    return (f'{name} (m {cart.mass:g}, I {cart.inertia:g}, d {cart.com_offset:g}, '
            f'R {cart.half_track:g})')


def _outcome_text(metrics):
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


def markdown_table(outcomes, settings):
    """
    Format the comparison as Markdown: a title, the settings and one table row per run.

    Parameters
    ----------
    outcomes : sequence of Outcome
        The runs.
    settings : Settings
        What they share.

    Returns
    -------
    str
        The Markdown text, ending with a newline.
    """
    lines = [
        '# Tracking laws compared',
        '',
        describe_settings(settings),
        '',
        '| # | law | cart | I − m d² [kg m²] | reference | feed-forward | conditions '
        '| final error [m] | RMS error [m] | time to 1 cm [s] | peak abs torque [N m] '
        '| outcome |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|',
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
            _outcome_text(metrics),
        ]) + ' |')
    lines += [
        '',
        'final and RMS errors are of point c over the whole run; time to 1 cm is the first '
        'time after which the error stays below 1 cm to the end; "does not track": the run '
        'went to the end but its error did not settle below 1 cm. I − m d² ≤ 0 is no '
        'physical cart (the mass matrix is not positive definite).',
    ]
    return '\n'.join(lines) + '\n'


def comparison_json(outcomes, settings, wall_time=None, jobs=None):
    """
    Collect the comparison into a JSON-serialisable dict.

    Parameters
    ----------
    outcomes : sequence of Outcome
        The runs.
    settings : Settings
        What they share.
    wall_time : float or None
        Wall time of the whole comparison, s.
    jobs : int or None
        Processes it ran in.

    Returns
    -------
    dict
        ``settings``, ``wall_time_s``, ``jobs`` and ``runs``: per run its configuration,
        the plant's and the controller's parameters, its metrics (see `measure`) and its
        own wall time.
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
    return {'settings': asdict(settings), 'settle_threshold_m': SETTLE_THRESHOLD,
            'wall_time_s': wall_time, 'jobs': jobs, 'runs': runs}


def figure_errors(outcomes, settings):
    """
    Plot the position error against time, log scale, one line per run.

    One panel per law and reference for the main matrix, one for the other rows. Colour
    says the cart, a solid line feed-forward on, a dashed one off; lines are drawn widest
    first, so runs whose errors coincide stay visible. A cross marks where a diverged run
    stopped, and each panel lists its diverged runs.

    Parameters
    ----------
    outcomes : sequence of Outcome
        The runs.
    settings : Settings
        What they share (for the title).

    Returns
    -------
    matplotlib.figure.Figure
        The figure, on an Agg canvas.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    matrix = [outcome for outcome in outcomes if outcome.configuration.group == 'matrix']
    others = [outcome for outcome in outcomes if outcome.configuration.group != 'matrix']
    laws = list(dict.fromkeys(outcome.configuration.law for outcome in matrix))
    references = list(dict.fromkeys(outcome.configuration.reference for outcome in matrix))
    rows = len(laws) + (1 if others else 0)
    columns = max(2, len(references))
    figure = Figure(figsize=(6.0 * columns, 3.3 * rows + 1.3), dpi=100, layout='constrained')
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, columns, sharex=True, sharey=True, squeeze=False)
    cart_names = list(CARTS)
    colors = dict(zip(cart_names, ('tab:red', 'tab:blue', 'tab:green', 'tab:purple',
                                   'tab:orange')))
    widths = dict(zip(cart_names, np.linspace(3.4, 1.0, len(cart_names))))
    floor = 1e-15

    def draw(panel, outcome, diverged_notes, **style):
        configuration = outcome.configuration
        error = np.maximum(outcome.position_error, floor)
        panel.plot(outcome.time, error, color=colors[configuration.cart],
                   linewidth=widths[configuration.cart], **style)
        if outcome.metrics['diverged'] and error.size:
            panel.plot(outcome.time[-1], error[-1], marker='x', markersize=10,
                       markeredgewidth=2.2, color=colors[configuration.cart],
                       linestyle='none', clip_on=False, zorder=5)
            feedforward = 'on' if configuration.feedforward else 'off'
            diverged_notes.append(Line2D(
                [], [], color=colors[configuration.cart], marker='x', markeredgewidth=2,
                linestyle='none', label=f'{configuration.cart}, feed-forward {feedforward}: '
                f'{outcome.metrics["stopped_at_s"]:.3g} s'))

    def note(panel, diverged_notes):
        # A legend of the diverged runs, where it hides the fewest lines.
        if diverged_notes:
            panel.legend(handles=diverged_notes, loc='best', fontsize=8, title_fontsize=8,
                         title='diverged, stopped at', framealpha=0.9)

    for row, law in enumerate(laws):
        for column in range(columns):
            panel = axes[row, column]
            if column >= len(references):
                panel.set_visible(False)
                continue
            reference = references[column]
            diverged_notes = []
            # Widest (first cart) first, so narrower lines stay visible on top of it.
            for outcome in matrix:
                configuration = outcome.configuration
                if (configuration.law, configuration.reference) == (law, reference):
                    draw(panel, outcome, diverged_notes,
                         linestyle='-' if configuration.feedforward else '--')
            note(panel, diverged_notes)
            panel.set_title(f'law {law}, reference {reference}', fontsize=10)
    if others:
        panel = axes[-1, 0]
        handles = []
        for index, outcome in enumerate(others):
            configuration, metrics = outcome.configuration, outcome.metrics
            style = ('-', '-.', ':')[index % 3]
            draw(panel, outcome, [], linestyle=style)
            stopped = (f', diverged at {metrics["stopped_at_s"]:.3g} s' if metrics['diverged']
                       else '')
            handles.append(Line2D(
                [], [], color=colors[configuration.cart], linestyle=style, linewidth=2,
                label=f'{configuration.law} on {configuration.cart}{stopped}:\n'
                f'{configuration.conditions}'))
        panel.set_title('model mismatch and torque limit (feed-forward on, circle)', fontsize=10)
        # The legend of these rows goes into the empty panel beside them.
        legend_panel = axes[-1, 1]
        legend_panel.set_axis_off()
        legend_panel.legend(handles=handles, loc='center left', fontsize=8.5, frameon=False)
        for extra in axes[-1, 2:]:
            extra.set_visible(False)
    for panel in axes.flat:
        if not panel.get_visible() or not panel.axison:
            continue
        panel.set_yscale('log')
        panel.set_ylim(floor, 50.0)
        panel.set_xlim(0.0, settings.duration)
        panel.set_yticks([10.0 ** k for k in range(-15, 2, 3)])
        panel.axhline(SETTLE_THRESHOLD, color='grey', linewidth=0.9, linestyle=':')
        panel.axhline(settings.max_position_error, color='black', linewidth=0.9, linestyle=':')
        panel.grid(True, alpha=0.4)
        panel.tick_params(labelbottom=True, labelleft=True)
        panel.set_xlabel('time [s]')
        panel.set_ylabel('position error [m]')
    handles = [Line2D([], [], color=colors[name], linewidth=2.5, label=_cart_label(name))
               for name in cart_names]
    handles += [
        Line2D([], [], color='black', linestyle='-', label='feed-forward on'),
        Line2D([], [], color='black', linestyle='--', label='feed-forward off'),
        Line2D([], [], color='black', marker='x', linestyle='none', markeredgewidth=2,
               label='diverged: the run stopped here'),
        Line2D([], [], color='grey', linestyle=':',
               label=f'1 cm; {settings.max_position_error:g} m divergence bound'),
        Line2D([], [], linestyle='none',
               label='carts drawn widest (red) to narrowest (orange): coinciding runs overlap'),
    ]
    figure.legend(handles=handles, loc='outside lower center', ncol=3, fontsize=9,
                  frameon=False)
    x, y, theta = settings.start_offset
    figure.suptitle(
        f'Position error of point c (below {floor:g} m drawn at {floor:g} m): '
        f'{settings.period * 1e3:g} ms period, k0 = {settings.k0:g}, k1 = {settings.k1:g}, '
        f'start at rest ({x:g} m, {y:g} m, {theta:g} rad) from the reference', fontsize=11)
    return figure


def write_comparison(outcomes, settings, out_dir, wall_time=None, jobs=None):
    """
    Write comparison.md, comparison.json and comparison_error.png into a directory.

    Parameters
    ----------
    outcomes : sequence of Outcome
        The runs.
    settings : Settings
        What they share.
    out_dir : str or os.PathLike
        The directory, created if needed.
    wall_time : float or None
        Wall time of the comparison, s (reported in the Markdown and the JSON).
    jobs : int or None
        Processes it ran in.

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
    return paths, text


def main(args=None):
    """Command line: ``compare [--out DIR] [--duration S] [--quick] [--jobs N]``."""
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
    options = parser.parse_args(args)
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
    settings = Settings(duration=duration)
    jobs = options.jobs or default_jobs()
    started = time.perf_counter()
    try:
        outcomes = run_comparison(default_configurations(), settings, jobs)
    except KeyboardInterrupt:
        print(f'compare: stopped by {signals.requested}; nothing written', file=sys.stderr)
        return 0
    wall_time = time.perf_counter() - started
    paths, text = write_comparison(outcomes, settings, options.out, wall_time, jobs)
    print(text, end='')
    for path in paths:
        print(f'wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
