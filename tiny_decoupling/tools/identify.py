"""
Identify a cart's mass, inertia and friction from a recorded bag.

    identify BAG [--out FILE.yaml] [--wheel-radius RHO --half-track R --com-offset D]
        [--joints RIGHT LEFT] [--namespace NS] [--plot FILE.png]

reads any rosbag2 MCAP bag, fits the model of :mod:`tiny_decoupling.core.identification`
to the first 70 % of it and simulates the identified cart open loop over the rest. The motion
and torques come from ``joint_states`` (sensor_msgs/JointState, as ros2_control's
joint_state_broadcaster records it: the wheel joints found by name, their positions or
velocities, and their efforts, the torques applied), or, without efforts there, from
``odom`` (v = twist.linear.x, w = twist.angular.z) with the commands on ``wheel_torques``
(Float64MultiArray [tau_r, tau_l]). It prints each parameter with its standard error and the
validation's NRMSE; ``--out`` writes a params file with ``plant`` and ``controller``
sections, ``--plot`` the measured and predicted v and w over the validation. Data that
cannot identify a parameter is refused with the reason on stderr, exit code 2.
"""

import argparse
import math
import os
from pathlib import Path
import struct
import sys
import time
from typing import List, Optional, Sequence, Tuple

import numpy as np

from tiny_decoupling.bags.bag_file import cannot_write_in, write_replacing
from tiny_decoupling.bags.indexed import read_topic_messages
from tiny_decoupling.core.identification import (
    Geometry, Identification, identify, NotIdentifiable, parameters_document, WheelRecord)
from tiny_decoupling.nodes.lifetime import StopSignals
from tiny_decoupling.nodes.runtime import CART_PARAMETERS
from tiny_decoupling.tools.analysis import resolve_topic, run_from_messages
import yaml

JOINT_STATE_TYPE = 'sensor_msgs/msg/JointState'
JOINT_STATES = 'joint_states'
WHEELS = ('right_wheel_joint', 'left_wheel_joint')
GEOMETRY = ('wheel_radius', 'half_track', 'com_offset')
DEFAULTS = {spec.name: spec.default for spec in CART_PARAMETERS if spec.name in GEOMETRY}

# (stamp ns, names, positions, velocities, efforts) of a JointState.
JointStateFields = Tuple[int, Tuple[str, ...], Tuple[float, ...], Tuple[float, ...],
                         Tuple[float, ...]]


class Refused(Exception):
    """The bag cannot be identified from; the message is the one-line reason."""


def read_joint_state(data: bytes) -> JointStateFields:
    """
    Return the fields of a serialized sensor_msgs/JointState, or raise ValueError.

    Plain CDR of either byte order is read in place; anything else through rclpy.
    """
    return JointStateReader().read(data)


class JointStateReader:
    """
    Read serialized sensor_msgs/JointState messages, fast when they are laid out alike.

    A joint_state_broadcaster sends the same frame id and joint names in every message, so
    after the first, a message of the same length and the same bytes up to its arrays is
    read with one struct laid out once.
    """

    def __init__(self) -> None:
        # (length, where the arrays start, the bytes before them, their struct, counts).
        self._layout: Optional[Tuple[int, int, bytes, struct.Struct, Tuple[int, ...]]] = None
        self._names: Tuple[str, ...] = ()

    def read(self, data: bytes) -> JointStateFields:
        """Return (stamp ns, names, positions, velocities, efforts), or raise ValueError."""
        layout = self._layout
        if layout is not None and len(data) == layout[0] and data[:2] == layout[2][:2] \
                and data[12:layout[1]] == layout[2][12:]:
            sec, nanosec = _STAMPS[data[1]].unpack_from(data, 4)
            if sec < 0 or nanosec >= 1_000_000_000:
                raise ValueError('joint state stamp is not a time')
            values = layout[3].unpack_from(data, layout[1])
            first, second = 1 + layout[4][0], 2 + layout[4][0] + layout[4][1]
            return (sec * 1_000_000_000 + nanosec, self._names, values[1:first],
                    values[first + 1:second], values[second + 1:])
        if len(data) >= 8 and data[0] == 0 and data[1] in (0, 1):
            try:
                fields, start, arrays = _read_cdr_joint_state(data, '<' if data[1] else '>')
            except (struct.error, UnicodeDecodeError, ValueError):
                pass
            else:
                self._names = fields[1]
                self._layout = (len(data), start, bytes(data[:start]),
                                _arrays_struct('<' if data[1] else '>', start, arrays),
                                tuple(count for _, count, _ in arrays))
                return fields
        from sensor_msgs.msg import JointState

        from tiny_decoupling.nodes.messages import deserialized
        message = deserialized(data, JointState)
        stamp = message.header.stamp
        return (stamp.sec * 1_000_000_000 + stamp.nanosec, tuple(message.name),
                tuple(message.position), tuple(message.velocity), tuple(message.effort))


_STAMPS = {0: struct.Struct('>iI'), 1: struct.Struct('<iI')}


def _arrays_struct(order: str, start: int, arrays) -> struct.Struct:
    """Return the struct of a JointState's three arrays from ``start``: counts and doubles."""
    layout, cursor = order, start
    for count_at, count, values_at in arrays:
        layout += f'{count_at - cursor}xI{values_at - count_at - 4}x{count}d'
        cursor = values_at + 8 * count
    return struct.Struct(layout)


def _read_cdr_joint_state(data: bytes, order: str):
    """Return the fields, where the arrays start and (count at, count, values at) of each."""
    sec, nanosec = struct.unpack_from(order + 'iI', data, 4)
    if sec < 0 or nanosec >= 1_000_000_000:
        raise ValueError('joint state stamp is not a time')

    def align(offset, size):
        return offset + (-(offset - 4)) % size

    def count_at(offset):
        offset = align(offset, 4)
        (count,) = struct.unpack_from(order + 'I', data, offset)
        if count > len(data):
            raise ValueError('joint state is malformed')
        return count, offset + 4

    length, offset = count_at(12)  # header.frame_id
    offset += length
    count, offset = count_at(offset)
    names = []
    for _ in range(count):
        length, offset = count_at(offset)
        names.append(data[offset:offset + length - 1].decode())
        offset += length
    start = offset
    values, arrays = [], []
    for _ in range(3):
        count, offset = count_at(offset)
        counted = offset - 4
        if count:
            offset = align(offset, 8)
        values.append(struct.unpack_from(f'{order}{count}d', data, offset))
        arrays.append((counted, count, offset))
        offset += 8 * count
    return (sec * 1_000_000_000 + nanosec, tuple(names), *values), start, arrays


def joint_state_record(messages, joints: Sequence[str]) -> Tuple[Optional[WheelRecord], str]:
    """
    Return the wheel record of joint states, or None and why it cannot be made.

    A message without both joints, or without their efforts, is passed over; the positions
    are used when every message used has them, else the velocities.
    """
    stamps, efforts, positions, velocities = [], [], [], []
    seen = skipped = 0
    names, indices = None, None
    reader = JointStateReader()
    for data in messages:
        seen += 1
        try:
            stamp, message_names, position, velocity, effort = reader.read(data)
        except ValueError:
            skipped += 1
            continue
        if message_names != names:
            names = message_names
            indices = (tuple(names.index(joint) for joint in joints)
                       if all(joint in names for joint in joints) else None)
        if indices is None or len(effort) != len(names):
            skipped += 1
            continue
        stamps.append(stamp)
        efforts.append([effort[i] for i in indices])
        positions.append([position[i] for i in indices] if len(position) == len(names) else None)
        velocities.append([velocity[i] for i in indices] if len(velocity) == len(names)
                          else None)
    if not stamps:
        why = (f'no joint_states of {" and ".join(joints)} with efforts' if seen
               else 'no joint_states')
        return None, f'{why} ({seen} messages)'
    time_s = np.asarray(stamps, dtype=np.int64) * 1e-9
    if all(p is not None for p in positions):
        record = WheelRecord.from_joint_states(time_s, np.array(efforts), positions=positions)
    elif all(v is not None for v in velocities):
        record = WheelRecord.from_joint_states(time_s, np.array(efforts), velocities=velocities)
    else:
        return None, 'joint_states without positions or velocities of both wheels'
    note = f' ({skipped} of {seen} messages passed over)' if skipped else ''
    return record, f'joint_states of {" and ".join(joints)}: {record.description}{note}'


def load_record(bag: str, geometry: Geometry, joints: Sequence[str],
                namespace: str = '') -> Tuple[WheelRecord, str]:
    """
    Return the wheel record of a bag and what it was made of, or raise Refused.

    Joint states with efforts first; else the odometry with the torque commands.
    """
    joint_states = [data for _, type_name, _, data in read_topic_messages(
        bag, [resolve_topic(namespace, JOINT_STATES)]) if type_name == JOINT_STATE_TYPE]
    record, why = joint_state_record(joint_states, joints)
    if record is not None and np.any(record.torques != 0.0):
        return record, why
    if record is not None:
        why = f'joint_states of {" and ".join(joints)} whose efforts are all zero'
    others = read_topic_messages(bag, [resolve_topic(namespace, name)
                                       for name in ('odom', 'wheel_torques')])
    run = run_from_messages(others, namespace, source=bag)
    if run.has_odom and run.has_torque:
        record = WheelRecord.from_twist(run.odom_time, run.odom_v, run.odom_w, run.torque_time,
                                        np.column_stack([run.tau_right, run.tau_left]),
                                        geometry)
        return record, (f'odom and wheel_torques ({why}): {record.description}; the commands '
                        "stand for the torques applied, without the motors' lag")
    missing = ' and '.join(name for name, present in (
        ('odom', run.has_odom), ('wheel_torques', run.has_torque)) if not present)
    raise Refused(f'no torques: {why}, and no {missing} to identify from')


def format_report(identification: Identification, source: str, record: WheelRecord) -> str:
    """Return the report identify prints: the data, the table and the validation."""
    fit, validation = identification.fit, identification.validation
    steps = np.diff(record.time)
    first, last = identification.fitted_time
    lines = [f'data: {source}',
             f'{record.time.size} samples at {1.0 / float(np.median(steps)):.4g} Hz over '
             f'{record.time[-1] - record.time[0]:.4g} s',
             f'fitted {first - record.time[0]:.4g} to {last - record.time[0]:.4g} s: '
             f'{fit.windows} windows of {fit.window:.3g} s, blocks of {fit.block:.3g} s; '
             f'condition number {fit.condition:.3g}, residual autocorrelation '
             f'{fit.autocorrelation:+.2f}']
    if fit.outliers:
        lines.append(f'left out as outliers: {len(fit.outliers)} window(s), starting at '
                     + ', '.join(f'{start:.4g}' for start in fit.outliers) + ' s')
    lines += ['',
              '| parameter | estimate | standard error | unit |',
              '|---|---:|---:|---|']
    for name, unit, value, error in identification.table():
        lines.append(f'| {name} | {value:.6g} | {error:.3g} | {unit} |')
    lines += ['',
              f'validation {last - record.time[0]:.4g} to {record.time[-1] - record.time[0]:.4g}'
              f' s, open loop from its measured start: NRMSE (RMS error / range of the '
              f'measured) v {validation.nrmse[0]:.2%}, w {validation.nrmse[1]:.2%}']
    return '\n'.join(lines) + '\n'


def write_params(identification: Identification, path: Path) -> None:
    """Write the identified cart as a ROS 2 params file (plant and controller sections)."""
    text = ('# The cart identified from a recorded bag by identify (plant: the cart as it is; '
            'controller: its model).\n'
            + yaml.safe_dump(parameters_document(identification), sort_keys=False))
    path.parent.mkdir(parents=True, exist_ok=True)
    write_replacing(path, text)  # the old file or the new one, whole


def plot_validation(identification: Identification, path: Path, title: str) -> None:
    """Draw the measured and predicted v and w over the validation segment to a PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    validation = identification.validation
    figure = Figure(figsize=(9.0, 6.0), dpi=120, layout='constrained')
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, 1, sharex=True)
    start = identification.fitted_time[0]
    for index, (name, unit) in enumerate((('v', 'm/s'), ('w', 'rad/s'))):
        ax = axes[index]
        ax.plot(validation.time - start, validation.measured[:, index], color='tab:blue',
                linewidth=1.2, label=f'measured {name}')
        ax.plot(validation.time - start, validation.predicted[:, index], color='tab:orange',
                linewidth=1.2, linestyle='--',
                label=f'predicted {name} (NRMSE {validation.nrmse[index]:.2%})')
        ax.set_ylabel(f'{name} [{unit}]')
        ax.grid(True, alpha=0.4)
        ax.legend(loc='best', framealpha=0.9)
    axes[-1].set_xlabel("time since the bag's first sample [s]")
    axes[0].set_title(f'identified cart, open loop from the recorded torques\n{title}')
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)


def _positive(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f'must be a finite number > 0, got {text}')
    return value


def _not_negative(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f'must be a finite number >= 0, got {text}')
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='identify', description="Estimate a differential-drive cart's mass, inertia "
        'and friction from a recorded bag; validate the estimate open loop on the last 30 %.')
    parser.add_argument('bag', help='rosbag2 bag directory (or .mcap file)')
    parser.add_argument('--out', type=Path, help='write the identified cart as a ROS 2 params '
                        'file (plant and controller sections)')
    parser.add_argument('--wheel-radius', type=_positive, default=DEFAULTS['wheel_radius'],
                        help=f'rho, m (default {DEFAULTS["wheel_radius"]:g})')
    parser.add_argument('--half-track', type=_positive, default=DEFAULTS['half_track'],
                        help=f'R, half the distance between the wheels, m (default '
                        f'{DEFAULTS["half_track"]:g})')
    parser.add_argument('--com-offset', type=_not_negative, default=DEFAULTS['com_offset'],
                        help=f'd, point c ahead of the axle, m, for I = J + m d^2 (default '
                        f'{DEFAULTS["com_offset"]:g})')
    parser.add_argument('--joints', nargs=2, metavar=('RIGHT', 'LEFT'), default=list(WHEELS),
                        help=f'the wheel joints in joint_states (default {" ".join(WHEELS)})')
    parser.add_argument('--namespace', default='', help="namespace of the cart's topics")
    parser.add_argument('--plot', type=Path, help='draw measured and predicted v and w over '
                        'the validation to this PNG')
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """
    Run ``identify BAG ...``; return the exit code.

    0: identified; 1: the bag cannot be read; 2: bad arguments, or data refused (the reason
    in one line on stderr).
    """
    options = _parser().parse_args(argv)
    for option, path in (('--out', options.out), ('--plot', options.plot)):
        # Said before the fit, not after it.
        why = ('is a directory' if path is not None and path.is_dir() else
               None if path is None else cannot_write_in(path.parent))
        if why is not None:
            print(f'identify: {option} {path}: {why}', file=sys.stderr)
            return 2
    # A stop signal raises KeyboardInterrupt: identify stops where it is, with exit code 0,
    # and what it has written is whole (write_params replaces the file in one step).
    signals = StopSignals(interrupt=True)
    try:
        return _identify(options)
    except KeyboardInterrupt:
        print(f'identify: stopped by {signals.requested}', file=sys.stderr)
        return 0


def _identify(options: argparse.Namespace) -> int:
    """Identify the cart of ``options.bag`` and write what ``options`` ask for."""
    geometry = Geometry(options.wheel_radius, options.half_track, options.com_offset)
    started = time.perf_counter()
    try:
        record, source = load_record(options.bag, geometry, options.joints, options.namespace)
        identification = identify(record, geometry)
    except (Refused, NotIdentifiable) as error:
        print(f'identify: refused: {error}', file=sys.stderr)
        return 2
    except (OSError, ValueError) as error:
        print(f'identify: cannot read {options.bag}: {error}'.splitlines()[0], file=sys.stderr)
        return 1
    elapsed = time.perf_counter() - started
    print(format_report(identification, source, record), end='')
    print(f'took {elapsed:.2f} s')
    if options.out is not None:
        write_params(identification, options.out)
        print(f'wrote {options.out}')
    if options.plot is not None:
        plot_validation(identification, options.plot, os.fspath(options.bag))
        print(f'wrote {options.plot}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
