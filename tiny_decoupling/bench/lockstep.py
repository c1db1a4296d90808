"""
Measure the lockstep loop against the middleware floor, in the same run on the same machine.

    bench [--steps 5000] [--repeat 3] [--carts 1 2 4 8 16] [--no-paper] [--out bench.json]

For each fleet size (1 is the single cart) the run's nodes, as :mod:`.composition` lays
them out, are measured in separate processes and composed in one process on one
EventsExecutor, each time against two floors of the same node names, topics, subscriptions,
start gates and waits (a plant steps on its torque and, for the clock owner, on every
follower's odometry), prepared messages and nothing parsed or computed. The floor is bare
rclpy nodes as they are usually written, message objects in and out, in the three-hop
shape of a step (plant -> reference -> controller -> plant). The bytes floor is the least
rclpy and DDS can cost for the package's own design: raw bytes, the reference a step ahead
(two hops). For one cart the lean loop sits above the bytes floor: its nodes doing the
least any Python nodes must (read every message, compute, pack), so the table tells what
Python costs the loop from what the package's own checks and features cost. Also measured:
the math core alone (one control period of plant integration and control law, no ROS), and
the paper's 20 s run through ``sim``, recorded, in processes and composed.
Medians of ``--repeat`` runs, interleaved; on a shared 2-core machine quote the ratios.
Asserts nothing. SIGINT, SIGTERM or SIGHUP stop it: its processes are stopped, nothing is
written, exit code 0; they end by themselves if bench is killed outright.

``bench --realtime`` measures the real-time loop's wake-up jitter instead (see
:mod:`.realtime`).
"""

import argparse
import json
import os
from pathlib import Path
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

from tiny_decoupling.bench.sim_run import run_sim
from tiny_decoupling.nodes.composition import (
    config_path, create_node, NodeSpec, run_nodes, stop_processes)
from tiny_decoupling.nodes.lifetime import isolated_environment, StopSignals

# rclpy is imported where a node runs, not above: bench's own process starts its first
# processes at once, and the floors' modules import it.
PAPER = 'paper.yaml'
LOOP_KINDS = ('floor', 'bytes floor', 'lean', 'package')  # the floors, then the package
COMPOSITIONS = ('processes', 'composed')
RUN_TIMEOUT = 900.0  # s of wall time a loop's run may take
NODE_TIMEOUT = 600.0  # s a node's process runs at most


def loop_node(spec: NodeSpec, kind: str, steps: int, context: Any) -> Any:
    """Return the node of ``spec`` in a loop of ``kind``: the package's own, or a floor's."""
    if kind == 'package':
        return create_node(spec, config_path(PAPER), context)
    from tiny_decoupling.bench.floor import floor_node
    return floor_node(spec, steps, context, kind)


def _is_clock_owner(spec: NodeSpec) -> bool:
    return spec.kind == 'plant' and spec.parameters.get('publish_clock', True)


def _loop_specs(carts: int, steps: int) -> List[NodeSpec]:
    """Return the nodes of a loop; the clock-owning plant is the last, started last."""
    specs = run_nodes(carts, duration=steps * 1e-3)
    assert _is_clock_owner(specs[-1])
    return specs


def node_process(spec_json: str, steps: int, kind: str) -> int:
    """
    Run one node of a loop as its own process; return the exit code.

    The clock owner ends once done and prints its result as one JSON line, ``{"steps": N,
    "wall_time_s": T}``: its own measure from its first step to its last, without the
    start-up. The other nodes run until SIGTERM, logging warnings only.
    """
    from rclpy.task import Future

    from tiny_decoupling.nodes.session import ros_session
    spec = NodeSpec.from_json(spec_json)
    owner = _is_clock_owner(spec)
    quiet = None if owner else ['bench', '--ros-args', '--log-level', 'warn']
    with ros_session(quiet) as session:
        node = session.add(loop_node(spec, kind, steps, session.context))
        # Slices of half a second: the stop signal's KeyboardInterrupt is raised between them.
        session.spin_until_done(getattr(node, 'done', Future()), timeout=NODE_TIMEOUT,
                                slice_sec=0.5)
        if owner and node.wall_time is not None:
            print(json.dumps({'steps': steps, 'wall_time_s': node.wall_time}), flush=True)
    return 0


def in_processes(kind: str, carts: int, steps: int, environment: Dict[str, str]) -> float:
    """Return microseconds a step of a run whose nodes are each a process of their own."""
    specs = _loop_specs(carts, steps)
    processes = []
    with tempfile.TemporaryDirectory() as logs:
        try:
            for index, spec in enumerate(specs):
                log = open(os.path.join(logs, f'{index}.log'), 'w+')
                # The clock owner's stdout is its result, the others' goes to their logs.
                processes.append((subprocess.Popen(
                    [sys.executable, '-m', 'tiny_decoupling.bench.lockstep', '--loop-node',
                     spec.to_json(), '--steps', str(steps), '--loop-kind', kind],
                    env=environment, stderr=log, text=True,
                    stdout=subprocess.PIPE if spec is specs[-1] else log), log))
            owner, log = processes[-1]
            output, _ = owner.communicate(timeout=RUN_TIMEOUT)
            log.seek(0)
            errors = log.read()
        finally:
            stop_processes(processes, signal.SIGTERM, timeout=20)
    if not output:
        raise RuntimeError(f'the {kind} plant did not finish: {errors[-500:]}')
    run = json.loads(output)
    return run['wall_time_s'] / run['steps'] * 1e6


def composed(kind: str, carts: int, steps: int) -> float:
    """Return microseconds a step of a run composed in this process on one EventsExecutor."""
    from tiny_decoupling.nodes.session import ros_session
    specs = _loop_specs(carts, steps)
    with ros_session() as session:
        nodes = [session.add(loop_node(spec, kind, steps, session.context)) for spec in specs]
        if not session.spin_until_done(nodes[-1].done, timeout=RUN_TIMEOUT, slice_sec=1.0):
            raise RuntimeError(f'{kind} of {carts} carts composed did not finish')
        return nodes[-1].wall_time / steps * 1e6


def math_core(steps: int) -> float:
    """Return microseconds of a control period's math, no ROS: sample, law, one RK4 period."""
    from tiny_decoupling.core.control import PaperLaw, world_velocity
    from tiny_decoupling.core.model import CartIntegrator, CartParameters
    from tiny_decoupling.core.trajectory import Circle
    cart = CartParameters()
    law, integrator, reference = PaperLaw(cart, 1000.0, 100.0), CartIntegrator(cart), Circle()
    state, d = (0.1, 1.0, 0.0, 0.0, 0.0), cart.com_offset
    start = time.perf_counter()
    for k in range(steps):
        sample = reference.sample(k * 1e-3)
        x, y, theta, v, w = state
        torque = law.torque((x, y, theta), world_velocity((x, y, theta), (v, d * w, w)), sample)
        state = integrator.step(state, torque, 1e-3)
    return (time.perf_counter() - start) / steps * 1e6


def paper_run(composition: str, environment: Dict[str, str]) -> Tuple[Optional[float], Any]:
    """
    Run sim's 20 s paper run, recorded, in processes or composed.

    Returns its real-time factor and final error, or None and sim's last line if it failed.
    """
    with tempfile.TemporaryDirectory() as out:
        run = run_sim(config_path(PAPER), 20.0, Path(out), environment,
                      *['--in-process'] * (composition == 'composed'), timeout=RUN_TIMEOUT)
    if run.exit_code != 0:
        return None, run.last_error
    return run.summary['real_time_factor'], run.summary['final_position_error_m']


def fleet_steps(steps: int, carts: int) -> int:
    """Return the steps of a run of ``carts`` carts: fewer for bigger fleets, 500 at least."""
    return max(500, steps // carts)


def measure(options: argparse.Namespace, environment: Dict[str, str]) -> Dict[str, Any]:
    """Take every measurement, ``options.repeat`` times interleaved; return the raw runs."""
    runs = {'loops': {}, 'math core': [], 'paper': {}}
    for _ in range(options.repeat):
        for carts in options.carts:
            steps = fleet_steps(options.steps, carts)
            for composition in COMPOSITIONS:
                for kind in LOOP_KINDS:
                    if kind == 'lean' and carts != 1:
                        continue  # what Python costs the loop, for one cart
                    value = (in_processes(kind, carts, steps, environment)
                             if composition == 'processes' else composed(kind, carts, steps))
                    runs['loops'].setdefault(f'{carts} {composition} {kind}', []).append(value)
                    print(f'  {carts:2} carts {composition:9} {kind:7} {value:9.1f} us a step',
                          file=sys.stderr, flush=True)
        runs['math core'].append(math_core(options.steps))
    if options.paper:
        for composition in COMPOSITIONS:
            for _ in range(options.repeat):
                rtf, outcome = paper_run(composition, environment)
                if rtf is None:
                    runs['paper'].setdefault(composition, []).append({'failed': outcome})
                    print(f'  paper run {composition:9} failed: {outcome}', file=sys.stderr)
                    continue
                runs['paper'].setdefault(composition, []).append(
                    {'real_time_factor': rtf, 'final_position_error_m': outcome})
                print(f'  paper run {composition:9} real-time factor {rtf:.2f}',
                      file=sys.stderr, flush=True)
    return runs


def table(runs: Dict[str, Any], carts_list: Sequence[int]) -> List[Dict[str, Any]]:
    """Return rows of medians, one a fleet size and composition."""
    rows = []
    single = {}
    for carts in carts_list:
        for composition in COMPOSITIONS:
            floor, bytes_floor, package = (
                statistics.median(runs['loops'][f'{carts} {composition} {kind}'])
                for kind in ('floor', 'bytes floor', 'package'))
            per_cart = package / carts
            single.setdefault(composition, per_cart)
            rows.append({
                'carts': carts, 'composition': composition, 'floor_us_per_step': floor,
                'bytes_floor_us_per_step': bytes_floor, 'us_per_step': package,
                'steps_per_s': 1e6 / package, 'real_time_factor_1khz': 1e3 / package,
                'vs_floor': package / floor, 'vs_bytes_floor': package / bytes_floor,
                'us_per_cart_step': per_cart, 'per_cart_vs_single': per_cart / single[
                    composition]})
            lean = runs['loops'].get(f'{carts} {composition} lean')
            if lean:
                rows[-1].update(lean_us_per_step=statistics.median(lean),
                                lean_vs_bytes_floor=statistics.median(lean) / bytes_floor)
    return rows


def print_report(rows: List[Dict[str, Any]], runs: Dict[str, Any],
                 options: argparse.Namespace) -> None:
    """Print the table, the lean loop, the math core and the paper runs as text."""
    print(f'{"carts":>5} {"nodes in":10} {"floor us":>9} {"bytes us":>9} {"us/step":>9} '
          f'{"steps/s":>8} {"RTF@1kHz":>8} {"vs floor":>8} {"vs bytes":>8} {"us/cart":>8} '
          f'{"vs 1 cart":>9}')
    for row in rows:
        print(f'{row["carts"]:5} {row["composition"]:10} {row["floor_us_per_step"]:9.1f} '
              f'{row["bytes_floor_us_per_step"]:9.1f} {row["us_per_step"]:9.1f} '
              f'{row["steps_per_s"]:8.0f} {row["real_time_factor_1khz"]:8.2f} '
              f'{row["vs_floor"]:8.2f} {row["vs_bytes_floor"]:8.2f} '
              f'{row["us_per_cart_step"]:8.1f} {row["per_cart_vs_single"]:9.2f}')
    print('(floor: bare rclpy nodes with message objects, three hops a step; bytes: bare '
          "nodes with raw bytes in the package's two-hop shape)")
    for row in rows:
        if 'lean_us_per_step' in row:
            print(f'lean loop, 1 cart, {row["composition"]}: {row["lean_us_per_step"]:.1f} us a '
                  f'step, {row["lean_vs_bytes_floor"]:.2f}x the bytes floor (the package: '
                  f'{row["vs_bytes_floor"]:.2f}x)')
    core = statistics.median(runs['math core'])
    print(f'math core: {core:.1f} us a control period (plant integration and control law)')
    for row in rows:
        if row['carts'] == 1:
            print(f'  {core / row["us_per_step"]:.1%} of a 1-cart step, {row["composition"]}')
    for composition, results in runs['paper'].items():
        done = [result['real_time_factor'] for result in results if 'failed' not in result]
        failed = len(results) - len(done)
        rtf = f'real-time factor {statistics.median(done):.2f}' if done else 'no run finished'
        print(f'paper run (sim, 20 s at 1 kHz, recorded), {composition}: {rtf}'
              + (f', {failed} of {len(results)} runs failed' if failed else ''))
    print(f'(medians of {options.repeat} runs; {options.steps} steps for one cart, '
          f'{options.steps} / carts, at least 500, for fleets)')


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``bench`` on ``argv`` (no program name; None: ``sys.argv[1:]``); return 0."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if '--realtime' in argv:
        from tiny_decoupling.bench import realtime
        return realtime.main([argument for argument in argv if argument != '--realtime'])
    parser = argparse.ArgumentParser(prog='bench', description=__doc__.split('\n\n')[0])
    parser.add_argument('--realtime', action='store_true',
                        help='measure the real-time wake-up jitter instead, against '
                        'cyclictest and a bare rclpy timer (bench --realtime --help)')
    parser.add_argument('--steps', type=int, default=5000, help='lockstep steps of one cart')
    parser.add_argument('--repeat', type=int, default=3, help='runs of each measurement')
    parser.add_argument('--carts', type=int, nargs='+', default=[1, 2, 4, 8, 16],
                        help='fleet sizes (1: the single cart)')
    parser.add_argument('--no-paper', dest='paper', action='store_false',
                        help='skip the 20 s paper runs through sim')
    parser.add_argument('--out', help='write the results as JSON here')
    # One node of a loop in a process of its own (internal).
    parser.add_argument('--loop-node', help=argparse.SUPPRESS)
    parser.add_argument('--loop-kind', default='bytes floor', choices=LOOP_KINDS,
                        help=argparse.SUPPRESS)
    options = parser.parse_args(argv)
    # A stop signal raises KeyboardInterrupt; the finally blocks stop the processes.
    signals = StopSignals(interrupt=True)
    if options.loop_node:
        return node_process(options.loop_node, options.steps, options.loop_kind)
    if 1 not in options.carts:
        options.carts.insert(0, 1)  # the fleet's per-cart cost is against one cart's
    environment = isolated_environment(220 + os.getpid() % 10)
    try:
        runs = measure(options, environment)
    except KeyboardInterrupt:
        print(f'bench: stopped by {signals.requested}; nothing written', file=sys.stderr)
        return 0
    rows = table(runs, options.carts)
    print_report(rows, runs, options)
    if options.out:
        with open(options.out, 'w') as stream:
            json.dump({'steps': options.steps, 'repeat': options.repeat, 'rows': rows,
                       'runs': runs}, stream, indent=2)
    return 0


if __name__ == '__main__':
    sys.exit(main())
