"""
How each imperfection of a real cart grows the tracking error: one sim run per effect.

    python -m tiny_decoupling.bench.effects [--params-file config/real_cart.yaml]
        [--duration 20] [--json out.json]

Every run is the params file's cart (default ``config/real_cart.yaml``) with the plant's
imperfections all off but one: encoder ticks, joint velocity noise, sensor delay, actuator
lag, Coulomb friction; then all of them, as the file has them; then all of them with a
controller that does not compensate friction, and with longer and longer sensor delays
(to see what the gains tolerate: the controller's delay_margin). Each runs the whole chain
(plant, odometry_node, reference, controller) in lockstep, and its row is the ground
truth's errors from ``summary.json`` and the odometry's drift. Prints a markdown table.
"""

import argparse
import json
import os
from pathlib import Path
import sys
import tempfile
from typing import Any, Dict, List, Optional, Sequence, Tuple

from tiny_decoupling.bench.sim_run import run_sim
from tiny_decoupling.nodes.composition import config_path
from tiny_decoupling.nodes.lifetime import isolated_environment
import yaml

# The plant's imperfections and the value that switches each off.
EFFECTS = {
    'encoder_resolution': 0,
    'joint_velocity_noise': 0.0,
    'sensor_delay': 0.0,
    'actuator_time_constant': 0.0,
    'coulomb_friction': 0.0,
}
COLUMNS = (('final_position_error_m', 'final error (mm)', 1e3),
           ('tail_rms_position_error_m', 'tail RMS (mm)', 1e3),
           ('time_to_1cm_s', 'to 1 cm (s)', 1.0),
           ('max_abs_torque_nm', 'max torque (N m)', 1.0),
           ('odometry_drift_m', 'odometry drift (mm)', 1e3))


# The controller's model of the cart's friction, compensated for (FRICTION_MODEL).
FRICTION_MODEL = ('linear_friction', 'angular_friction', 'coulomb_friction')
# Sensor delays (s) of the sweep that finds how much delay the gains tolerate.
DELAYS = (0.03, 0.05, 0.07, 0.09)
# The paper's gains (section V), which tolerate 14.6 ms of loop delay.
PAPER_GAINS = (1000.0, 100.0)


def variants(document: Dict[str, Any]) -> List[Tuple[str, Dict[str, Any]]]:
    """
    Return (name, params document) of each run.

    They are the ideal cart, each effect alone, all of them, all of them with a controller
    that does not compensate friction, all of them with the sensors later and later, with
    the paper's gains, and with diff_drive_controller's rolling mean of the odometry's twist.
    """
    plant = document['plant']['ros__parameters']
    controller = document['controller']['ros__parameters']
    ideal = dict(plant, **EFFECTS)
    # The controller knows the Coulomb friction of the cart it drives, none on an ideal one.
    knowing = dict(controller, coulomb_friction=0.0)
    runs = [('none (ideal sensors and motors)', ideal, knowing)]
    runs += [(f'{name} = {plant[name]}', dict(ideal, **{name: plant[name]}),
              controller if name == 'coulomb_friction' else knowing)
             for name in EFFECTS if plant.get(name, EFFECTS[name]) != EFFECTS[name]]
    runs.append(('all of them', plant, controller))
    runs.append(('all, no friction model in the controller', plant,
                 dict(controller, **dict.fromkeys(FRICTION_MODEL, 0.0))))
    runs += [(f'all, sensor_delay = {delay}', dict(plant, sensor_delay=delay), controller)
             for delay in DELAYS]
    runs.append((f"all, the paper's gains k0 = {PAPER_GAINS[0]:g}, k1 = {PAPER_GAINS[1]:g}",
                 plant, dict(controller, k0=PAPER_GAINS[0], k1=PAPER_GAINS[1])))
    variants = [(name, dict(document, plant={'ros__parameters': values},
                            controller={'ros__parameters': model}))
                for name, values, model in runs]
    # All of them, with diff_drive_controller's default rolling mean of the twist (its lag).
    odometry = document.get('odometry', {}).get('ros__parameters', {})
    variants.append(('all, velocity_rolling_window_size = 10', dict(document, odometry={
        'ros__parameters': dict(odometry, velocity_rolling_window_size=10)})))
    return variants


def table(rows: List[Tuple[str, Any]]) -> str:
    """Return the markdown table of the runs' summaries (a failed run: its reason)."""
    lines = ['| effect | ' + ' | '.join(title for _, title, _ in COLUMNS) + ' |',
             '|---|' + '---:|' * len(COLUMNS)]
    for name, summary in rows:
        if isinstance(summary, str):
            lines.append(f'| {name} | {summary} |' + ' |' * (len(COLUMNS) - 1))
            continue
        cells = [('—' if summary.get(key) is None else f'{summary[key] * scale:.3g}')
                 for key, _, scale in COLUMNS]
        lines.append(f'| {name} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the effects one by one; print the table; return the exit code."""
    parser = argparse.ArgumentParser(prog='effects', description=__doc__.split('\n\n')[0])
    parser.add_argument('--params-file', default=config_path('real_cart.yaml'))
    parser.add_argument('--duration', type=float, default=20.0, help='sim time per run (s)')
    parser.add_argument('--json', help='also write the summaries to this file')
    options = parser.parse_args(argv)
    with open(options.params_file) as stream:
        document = yaml.safe_load(stream)
    environment = isolated_environment(200 + os.getpid() % 10)  # DDS domains end at 232
    rows, failures = [], 0
    with tempfile.TemporaryDirectory() as scratch:
        for index, (name, variant) in enumerate(variants(document)):
            params = Path(scratch, f'{index}.yaml')
            params.write_text(yaml.safe_dump(variant))
            run = run_sim(params, options.duration, Path(scratch, str(index)), environment,
                          '--in-process', timeout=600.0)
            summary = run.summary
            if run.exit_code != 0:
                # A run the plant stopped as diverged is a result; anything else a failure.
                diverged = summary is not None and summary.get('diverged')
                summary = run.last_error.removeprefix('sim: run stopped: ')
                if not diverged:
                    failures += 1
            rows.append((name, summary))
            print(f'{name}: done', file=sys.stderr, flush=True)
    print(table(rows))
    if options.json:
        Path(options.json).write_text(json.dumps(dict(rows), indent=2) + '\n')
    return 1 if failures else 0


if __name__ == '__main__':
    sys.exit(main())
