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
"""

import argparse
import json
import os
from pathlib import Path
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time

from tiny_decoupling.nodes.composition import command, create_node, NodeSpec, run_nodes, stop_processes
from tiny_decoupling.nodes.lifetime import child_environment, end_with_parent, StopSignals

PAPER = 'paper.yaml'
LOOP_KINDS = ('floor', 'bytes floor', 'lean', 'package')
COMPOSITIONS = ('processes', 'composed')
RAN = re.compile(r'ran (\d+) steps in ([0-9.]+) s wall time')


def config_path(name):
    """
    A config file of the package: from the source tree, the share/ of the Python prefix it is
    installed in (pip, as ``make`` installs it), or the ament index (colcon).
    """
    installed = Path(sys.prefix, 'share', 'tiny_decoupling')
    for root in (Path(__file__).resolve().parents[1], installed):
        if (root / 'config' / name).is_file():
            return str(root / 'config' / name)
    from ament_index_python.packages import get_package_share_directory
    return os.path.join(get_package_share_directory('tiny_decoupling'), 'config', name)


# -- the floor ------------------------------------------------------------------------------

def floor_node(spec, steps, context=None, kind='bytes floor'):
    """
    A bare rclpy node in the place of ``spec``: same name, namespace, topics, subscriptions
    and start gate as the package's node, forwarding prepared messages, counting instead of
    reading stamps. A clock-owning plant completes ``node.done`` with its seconds a step.

    ``kind`` is one of:

    - ``'floor'``: bare rclpy nodes as they are usually written, taking and publishing
      message objects, in the three-hop shape of a step (plant -> /clock -> reference ->
      controller -> plant: the reference answers each tick for that tick);
    - ``'bytes floor'``: the least rclpy and DDS cost for the package's own shape: raw
      subscriptions, bytes, the reference a step ahead (two hops);
    - ``'lean'``: the bytes floor doing the least a Python node must: read each message it
      gets, compute (the plant's RK4 period, the reference's sample, the law) and pack what
      it sends; still no checks, stamps or anything else the package's nodes do.
    """
    import rclpy.node
    from nav_msgs.msg import Odometry
    from rclpy.task import Future
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from tiny_decoupling.bags.cdr import (
        ClockWriter, Float64PairWriter, JointStateWriter, OdometryReader, OdometryWriter,
        read_float64_array, read_stamp)
    from tiny_decoupling.core.control import PaperLaw, reference_acceleration, world_velocity
    from tiny_decoupling.nodes.messages import CONTROL_QOS, make_odometry, planar_state
    from tiny_decoupling.core.model import CartIntegrator, CartParameters
    from tiny_decoupling.nodes.runtime import StartGate
    from tiny_decoupling.core.trajectory import Circle, ReferenceSample

    class FloorNode(rclpy.node.Node):
        def create_wall_timer(self, period, callback):
            return self.create_timer(period, callback)

    node = FloorNode(spec.kind, namespace=spec.namespace or None, context=context,
                     cli_args=spec.node_arguments)
    node.done = Future()
    parameters = spec.parameters
    typed, work = kind == 'floor', kind == 'lean'
    count = {'step': 0, 'torque': 0, 'clock': 0, 'odom': 0, 'reference': 0, 'answered': 0}

    def subscribe(msg_type, topic, callback):
        return node.create_subscription(msg_type, topic, callback, CONTROL_QOS, raw=not typed)

    cart = CartParameters()
    if spec.kind == 'plant':
        odometry_writer, clock_writer = OdometryWriter('odom', 'base_link'), ClockWriter()
        joints_writer = JointStateWriter('', ['right_wheel_joint', 'left_wheel_joint'])
        if typed:
            odometry = make_odometry('odom', 'base_link')
            joints = JointState(name=['right_wheel_joint', 'left_wheel_joint'],
                                position=[0.0] * 2, velocity=[0.0] * 2, effort=[0.0] * 2)
            clock = Clock()
        else:
            odometry = odometry_writer.pack(0, (0.0, 0.0, 0.0), (0.0,) * 3)
            joints = joints_writer.pack(0, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
            clock = clock_writer.pack(0)
        integrator, plant = CartIntegrator(cart), {'state': (0.1, 1.0, 0.0, 0.0, 0.0)}
        read_reference = OdometryReader().read
        odometry_publisher = node.create_publisher(Odometry, 'odom', CONTROL_QOS)
        joint_publisher = node.create_publisher(JointState, 'joint_states', CONTROL_QOS)

        def integrate(data):
            if work:
                torque = read_float64_array(data)
                plant['state'] = integrator.step(plant['state'], (torque[0], torque[1]), 1e-3)
            on_torque()
        subscribe(Float64MultiArray, 'wheel_torques', integrate)
        followers = {topic: 0 for topic in parameters.get('follower_topics', [])}
        for topic in followers:
            subscribe(Odometry, topic, lambda data, topic=topic: on_follower(topic))
        owner = parameters.get('publish_clock', True)

        watching = []

        def watch_reference():
            # As the plant: reference is read from the first torque on.
            if not watching:
                watching.append(subscribe(
                    Odometry, 'reference', read_reference if work else lambda data: None))

        def publish_state(clock_publisher=None):
            if not work:
                odometry_publisher.publish(odometry)
                if clock_publisher is not None:
                    clock_publisher.publish(clock)
                joint_publisher.publish(joints)
                return
            x, y, theta, v, w = plant['state']
            stamp = count['step'] * 1_000_000
            odometry_publisher.publish(odometry_writer.pack(
                stamp, (x, y, theta), (v, cart.com_offset * w, w)))
            if clock_publisher is not None:
                clock_publisher.publish(clock_writer.pack(stamp))
            joint_publisher.publish(joints_writer.pack(stamp, (0.0, 0.0), (v, w), (0.0, 0.0)))

        if owner:
            clock_publisher = node.create_publisher(Clock, '/clock', CONTROL_QOS)

            def try_step():
                # Step k + 1 once the torque of step k and every follower's odom k are in.
                k = count['step']
                if count['torque'] > k and all(n > k for n in followers.values()):
                    count['step'] += 1
                    if count['step'] == steps:
                        node.done.set_result((time.monotonic() - count['start']) / steps)
                    else:
                        publish_state(clock_publisher)

            def on_torque():
                watch_reference()
                count['torque'] += 1
                try_step()

            def on_follower(topic):
                followers[topic] += 1
                try_step()

            def start():
                count['start'] = time.monotonic()
                publish_state(clock_publisher)
            needs = [(clock_publisher, 1 + len(followers)), (odometry_publisher, 1)]
        else:
            def try_publish():
                # Step k when /clock has reached it and the torque of step k - 1 is in.
                k = count['step']
                if count['clock'] > k and count['torque'] >= k and k < steps:
                    count['step'] += 1
                    publish_state()

            def on_torque():
                watch_reference()
                count['torque'] += 1
                try_publish()

            def on_clock():
                count['clock'] += 1
                try_publish()

            def start():
                subscribe(Clock, '/clock', lambda data: on_clock())
            needs = [(odometry_publisher, 2)]
    elif spec.kind == 'reference':
        reference_writer, circle = OdometryWriter('odom', 'reference'), Circle()
        reference = (make_odometry('odom', 'reference') if typed
                     else reference_writer.pack(0, (0.0, 0.0, 0.0), (0.0,) * 3))
        reference_publisher = node.create_publisher(Odometry, 'reference', CONTROL_QOS)

        def publish_reference(tick, ahead):
            if work:
                stamp = read_stamp(tick) + 1_000_000 * ahead
                sample = circle.sample(stamp * 1e-9)
                reference_publisher.publish(reference_writer.pack(stamp, sample.pose,
                                                                  sample.twist))
            else:
                reference_publisher.publish(reference)

        def on_clock(data):
            # As the reference node: the first tick answered for itself, the second for
            # itself and a step ahead, every later one a step ahead.
            count['clock'] += 1
            if typed:  # three hops: each tick answered for itself
                publish_reference(data, False)
                return
            publish_reference(data, count['clock'] > 1)
            if count['clock'] == 2:
                publish_reference(data, False)

        def start():
            subscribe(Clock, '/clock', on_clock)
        needs = [(reference_publisher, parameters.get('reference_subscribers', 1))]
    else:
        command_writer, law = Float64PairWriter(), PaperLaw(cart, 1000.0, 100.0)
        command_message = (Float64MultiArray(data=[0.0, 0.0]) if typed
                           else command_writer.pack(0.0, 0.0))
        torque_publisher = node.create_publisher(Float64MultiArray, 'wheel_torques',
                                                 CONTROL_QOS)
        readers = {'odom': OdometryReader().read, 'reference': OdometryReader().read}
        latest = {'odom': None, 'reference': None, 'sample': None}

        def read(topic, data):
            stamp, pose, twist = latest[topic] = planar_state(*readers[topic](data))
            if topic == 'reference':
                previous = latest['sample']
                latest['sample'] = ReferenceSample(pose, twist, reference_acceleration(
                    pose, twist, previous and previous.twist, 1e-3))

        def answer(topic, data):
            count[topic] += 1
            if work:
                read(topic, data)
            if count['answered'] < count['odom'] <= count['reference']:
                count['answered'] += 1
                if not work:
                    torque_publisher.publish(command_message)
                    return
                _, pose, twist = latest['odom']
                torque = law.torque(pose, world_velocity(pose, twist), latest['sample'])
                torque_publisher.publish(command_writer.pack(*torque))

        def start():
            subscribe(Odometry, 'odom', lambda data: answer('odom', data))
            subscribe(Odometry, 'reference', lambda data: answer('reference', data))
        needs = [(torque_publisher, 1)]
    node.gate = StartGate(node, needs, start)
    return node


def floor_process(spec_json, steps, kind):
    """The body of one floor (or lean) process; a clock owner prints its microseconds a step."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from tiny_decoupling.nodes.session import make_executor
    spec = NodeSpec.from_json(spec_json)
    end_with_parent()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = floor_node(spec, steps, kind=kind)
    executor = make_executor()
    executor.add_node(node)
    try:
        # The clock owner ends by itself; the others run until SIGTERM.
        deadline = time.monotonic() + 600.0
        while not node.done.done() and time.monotonic() < deadline:
            executor.spin_until_future_complete(node.done, timeout_sec=0.5)
        if node.done.done():
            print(f'{node.done.result() * 1e6:.2f}', flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        executor.remove_node(node)
        executor.shutdown(timeout_sec=5.0)
        node.destroy_node()
        rclpy.try_shutdown()


# -- the measurements -----------------------------------------------------------------------

def _owner_last(specs):
    """The clock-owning plant is the last node of a run; start it last."""
    assert specs[-1].kind == 'plant' and specs[-1].parameters.get('publish_clock', True)
    return specs


def in_processes(kind, carts, steps, environment):
    """Microseconds a step of a run whose nodes are each a process of their own."""
    params = config_path(PAPER)
    specs = _owner_last(run_nodes(carts, duration=steps * 1e-3))
    processes = []
    with tempfile.TemporaryDirectory() as logs:
        try:
            for index, spec in enumerate(specs):
                if kind != 'package':
                    arguments = [sys.executable, '-m', 'tiny_decoupling.bench.lockstep', '--floor-node',
                                 json.dumps(spec.__dict__), '--steps', str(steps),
                                 '--floor-kind', kind]
                else:
                    arguments = command(spec, params) + ['--log-level', 'warn'] * (
                        index < len(specs) - 1)
                log = open(os.path.join(logs, f'{index}.log'), 'w+')
                processes.append((subprocess.Popen(arguments, env=environment, stdout=log,
                                                   stderr=subprocess.STDOUT), log))
            owner, log = processes[-1]
            owner.wait(timeout=900)
            log.seek(0)
            output = log.read()
        finally:
            stop_processes(processes, signal.SIGTERM, timeout=20)
    if kind != 'package':
        return float(output.strip().splitlines()[-1])
    # The plant logs 'ran N steps in T s wall time (...)': its own measure, from the first
    # step to the last, without the start-up.
    match = RAN.search(output)
    if match is None:
        raise RuntimeError(f'the plant did not finish: {output[-500:]}')
    return float(match.group(2)) / int(match.group(1)) * 1e6


def composed(kind, carts, steps):
    """Microseconds a step of a run composed in this process on one EventsExecutor."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from tiny_decoupling.nodes.session import make_executor
    params = config_path(PAPER)
    specs = _owner_last(run_nodes(carts, duration=steps * 1e-3))
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    nodes = []
    executor = make_executor(context)
    try:
        for spec in specs:
            node = (create_node(spec, params, context) if kind == 'package'
                    else floor_node(spec, steps, context, kind))
            nodes.append(node)
            executor.add_node(node)
        owner = nodes[-1]
        deadline = time.monotonic() + 900.0
        while not owner.done.done():
            if time.monotonic() > deadline:
                raise RuntimeError(f'{kind} of {carts} carts composed did not finish')
            executor.spin_until_future_complete(owner.done, timeout_sec=1.0)
        seconds = owner.wall_time / steps if kind == 'package' else owner.done.result()
    finally:
        executor.shutdown(timeout_sec=5.0)
        for node in nodes:
            node.destroy_node()
        context.try_shutdown()
    return seconds * 1e6


def math_core(steps):
    """
    Microseconds of the math of one control period, no ROS: what the nodes compute each
    step (the reference sample, the law with its world velocity, one RK4 period).
    """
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


def paper_run(composition, environment):
    """
    The real-time factor of sim's 20 s paper run, recorded, and its final error; or None and
    sim's last line when the run failed.
    """
    with tempfile.TemporaryDirectory() as out:
        arguments = [sys.executable, '-m', 'tiny_decoupling.tools.sim', '--params-file',
                     config_path(PAPER), '--duration', '20', '--out', out]
        log = open(Path(out, 'sim.log'), 'w+')
        process = subprocess.Popen(arguments + ['--in-process'] * (composition == 'composed'),
                                   env=environment, stdout=subprocess.DEVNULL, stderr=log)
        try:
            process.wait(timeout=900)
            log.seek(0)
            errors = log.read()
        finally:
            # Interrupted, sim too is asked to stop: it stops its nodes and closes its bag.
            stop_processes([(process, log)], signal.SIGTERM, timeout=30)
        if process.returncode != 0:
            return None, errors.strip().splitlines()[-1]
        summary = json.loads(Path(out, 'summary.json').read_text())
    return summary['real_time_factor'], summary['final_position_error_m']


def fleet_steps(steps, carts):
    """Steps of a run of ``carts`` carts: fewer for bigger fleets, 500 at least."""
    return max(500, steps // carts)


def measure(options, environment):
    """Every measurement, ``options.repeat`` times interleaved; returns the raw runs."""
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


def table(runs, carts_list):
    """Rows of medians: one a fleet size and composition, then the math core and paper runs."""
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


def print_report(rows, runs, options):
    """The table as text."""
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
          'nodes with raw bytes in the package\'s two-hop shape)')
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


def main(args=None):
    """Command line of ``bench``."""
    parser = argparse.ArgumentParser(prog='bench', description=__doc__.split('\n\n')[0])
    parser.add_argument('--steps', type=int, default=5000, help='lockstep steps of one cart')
    parser.add_argument('--repeat', type=int, default=3, help='runs of each measurement')
    parser.add_argument('--carts', type=int, nargs='+', default=[1, 2, 4, 8, 16],
                        help='fleet sizes (1: the single cart)')
    parser.add_argument('--no-paper', dest='paper', action='store_false',
                        help='skip the 20 s paper runs through sim')
    parser.add_argument('--out', help='write the results as JSON here')
    parser.add_argument('--floor-node', help=argparse.SUPPRESS)
    parser.add_argument('--floor-kind', default='bytes floor', choices=LOOP_KINDS[:3],
                        help=argparse.SUPPRESS)
    options = parser.parse_args(args)
    # A stop signal raises KeyboardInterrupt; the finally blocks stop the processes.
    signals = StopSignals(interrupt=True)
    if options.floor_node:
        floor_process(options.floor_node, options.steps, options.floor_kind)
        return 0
    if 1 not in options.carts:
        options.carts.insert(0, 1)  # the fleet's per-cart cost is against one cart's
    domain = str(220 + os.getpid() % 10)
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=domain)
    environment = child_environment()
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
    raise SystemExit(main())
