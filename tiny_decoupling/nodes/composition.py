"""
The nodes of a lockstep run as data, started as processes or composed in this one.

One cart is a plant, a reference and a controller in the root namespace (/odom, /reference,
/wheel_torques, ...). A fleet of N carts has a plant and a controller in each of /cart0 ...
/cart<N-1> and one reference in the root namespace that every cart tracks: /cart0's plant
owns /clock and each step waits for the other plants, which follow its clock. The same
description gives the command lines of separate processes (``ros2 run`` style, as a user
would type them) and the node objects of a composed run on one executor.
"""

from dataclasses import dataclass, field
import difflib
import json
import os
from pathlib import Path
import re
import subprocess
import sys
import time
from typing import Any, Callable, Dict, Iterable, List, Optional, Tuple

from tiny_decoupling import EXECUTABLES
import yaml

# The topics of a one-cart run with one message each control step.
STEP_TOPICS = ('/clock', '/odom', '/joint_states', '/reference', '/wheel_torques')


def config_path(name: str) -> str:
    """
    Return the path of a config file of the package (``paper.yaml``).

    From the source tree, the share/ of the Python prefix it is installed in (pip, as
    ``make`` installs it), or the ament index (colcon).
    """
    installed = Path(sys.prefix, 'share', 'tiny_decoupling')
    for root in (Path(__file__).resolve().parents[2], installed):
        if (root / 'config' / name).is_file():
            return str(root / 'config' / name)
    from ament_index_python.packages import get_package_share_directory
    return os.path.join(get_package_share_directory('tiny_decoupling'), 'config', name)


@dataclass(frozen=True)
class NodeSpec:
    """One node of a run: its kind, namespace, parameter overrides and remappings."""

    kind: str
    namespace: str = ''
    parameters: Dict[str, Any] = field(default_factory=dict)
    remaps: Tuple[Tuple[str, str], ...] = ()  # (from, to) topic pairs

    @property
    def name(self) -> str:
        """Return the fully qualified node name."""
        return f'{self.namespace}/{self.kind}'

    @property
    def remap_arguments(self) -> List[str]:
        """Return the remappings as ROS arguments: ['-r', 'from:=to', ...]."""
        return [argument for source, target in self.remaps
                for argument in ('-r', f'{source}:={target}')]

    @property
    def node_arguments(self) -> Optional[List[str]]:
        """Return ``cli_args`` for a node created in this process (None when there is none)."""
        return ['--ros-args', *self.remap_arguments] if self.remaps else None

    def to_json(self) -> str:
        """Return the spec as JSON, for :meth:`from_json`."""
        return json.dumps(self.__dict__)

    @staticmethod
    def from_json(text: str) -> 'NodeSpec':
        """Return the spec of ``spec.to_json()``."""
        fields = json.loads(text)
        return NodeSpec(**dict(fields, remaps=tuple(map(tuple, fields['remaps']))))


def run_nodes(carts: int = 1, duration: Optional[float] = None, odometry: bool = False,
              **parameters: Any) -> List[NodeSpec]:
    """
    Return the nodes of a run of ``carts`` carts.

    ``parameters`` are given to every node, and the plants stop after ``duration`` seconds
    of sim time if it is given. The reference node is listed first and the clock-owning plant
    last, the order in which they are best started. With ``odometry`` (one cart), an
    odometry node turns the plant's joint_states into the odom the controller reads, as on
    a real cart, and the plant's exact odometry goes to ``ground_truth``.
    """
    if carts < 1:
        raise ValueError('a run needs at least one cart')
    if odometry and carts != 1:
        raise ValueError('a run with an odometry node has one cart')
    if duration is not None:
        return [NodeSpec(spec.kind, spec.namespace, dict(spec.parameters, duration=duration)
                         if spec.kind == 'plant' else spec.parameters, spec.remaps)
                for spec in run_nodes(carts, odometry=odometry, **parameters)]
    if carts == 1 and odometry:
        return [NodeSpec('reference', '', dict(parameters)),
                NodeSpec('controller', '', dict(parameters)),
                # Odometry has no mode: it answers each joint state, on any clock.
                NodeSpec('odometry', '', dict(
                    {name: value for name, value in parameters.items() if name != 'mode'},
                    odom_subscribers=1)),
                NodeSpec('plant', '', dict(parameters, odom_subscribers=0,
                                           joint_state_subscribers=1),
                         (('odom', 'ground_truth'),))]
    if carts == 1:
        return [NodeSpec(kind, '', dict(parameters))
                for kind in ('reference', 'controller', 'plant')]
    namespaces = [f'/cart{index}' for index in range(carts)]
    shared = (('reference', '/reference'),)
    nodes = [NodeSpec('reference', '', dict(parameters, reference_subscribers=carts))]
    nodes += [NodeSpec('controller', namespace, dict(parameters), shared)
              for namespace in namespaces]
    nodes += [NodeSpec('plant', namespace, dict(parameters, publish_clock=False), shared)
              for namespace in namespaces[1:]]
    nodes.append(NodeSpec('plant', namespaces[0], dict(
        parameters, follower_topics=[f'{namespace}/odom' for namespace in namespaces[1:]]),
        shared))
    return nodes


# The names of the package's nodes, as they appear in the sections of a params file.
NODE_NAMES = ('plant', 'reference', 'controller', 'odometry', 'recorder', 'replay')
# The class of each kind of node a run has, in the module EXECUTABLES gives its executable.
NODE_CLASSES = {'plant': 'PlantNode', 'reference': 'ReferenceNode',
                'controller': 'ControllerNode', 'odometry': 'OdometryNode'}


class ParamsFileError(ValueError):
    """A params file that cannot be read; the message is one line that names the file."""


def read_params_file(params_file: str) -> List[Tuple[str, Dict[str, Any]]]:
    """
    Return the sections of a ROS 2 params file as rcl reads them: [(node key, {name: value})].

    A node key is the node name the file gives, with the namespaces of nested mappings joined
    and a leading ``/`` (``plant``, ``cart1: {plant: ...}`` and ``/cart1/plant`` are
    ``/plant``, ``/cart1/plant`` and ``/cart1/plant``); nested parameters are dotted names
    (``group: {gain: 1}`` is ``group.gain``). The sections are in file order, the order in
    which rclpy applies them. Raises ParamsFileError for a file that cannot be opened, is not
    YAML, or is not a mapping of node names to ``ros__parameters`` mappings (an empty file has
    no sections).
    """
    try:
        with open(params_file, encoding='utf-8') as stream:  # as rcl reads it
            document = yaml.safe_load(stream)
    except OSError as error:
        raise ParamsFileError(f'params file {params_file}: {error.strerror}') from None
    except UnicodeDecodeError as error:
        raise ParamsFileError(
            f'params file {params_file}: not UTF-8 text ({error.reason})') from None
    except RecursionError:
        raise ParamsFileError(f'params file {params_file}: nested too deeply') from None
    except yaml.YAMLError as error:
        mark = getattr(error, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        problem = getattr(error, 'problem', None) or str(error).splitlines()[0]
        raise ParamsFileError(
            f'params file {params_file}: invalid YAML{where}: {problem}') from None
    if document is None:
        return []
    if not isinstance(document, dict):
        raise ParamsFileError(
            f'params file {params_file}: not a mapping of node names to ros__parameters '
            f'(it is {_kind(document)})')
    sections = []

    def walk(namespace: str, mapping: Dict[str, Any]) -> None:
        for key, value in mapping.items():
            if key == 'ros__parameters':
                if not isinstance(value, dict):
                    raise ParamsFileError(
                        f'params file {params_file}: ros__parameters of '
                        f'{namespace or "/"!r} is not a mapping of names to values')
                sections.append((namespace or '/', _dotted(value)))
            elif isinstance(value, dict):
                walk(namespace + '/' + str(key).strip('/'), value)
            else:
                raise ParamsFileError(
                    f'params file {params_file}: {key!r} '
                    f'({f"under {namespace}" if namespace else "at the top level"}) '
                    f'is {_kind(value)} outside any ros__parameters')
    try:
        walk('', document)
    except RecursionError:
        raise ParamsFileError(f'params file {params_file}: nested too deeply') from None
    return sections


def _kind(value: Any) -> str:
    """Say what a YAML value is, in words."""
    if value is None:
        return 'empty'
    return {bool: 'a boolean', int: 'a number', float: 'a number', str: 'a string',
            list: 'a list'}.get(type(value), 'a ' + type(value).__name__)


def _dotted(parameters: Dict[str, Any], prefix: str = '') -> Dict[str, Any]:
    """Flatten nested parameters as rcl names them: {'group.gain': 1} for {group: {gain: 1}}."""
    flat = {}
    for name, value in parameters.items():
        if isinstance(value, dict):
            flat.update(_dotted(value, f'{prefix}{name}.'))
        else:
            flat[f'{prefix}{name}'] = value
    return flat


def section_matches(key: str, node_name: str) -> bool:
    """
    Tell whether the params file section ``key`` applies to the node ``node_name``.

    ``node_name`` is fully qualified; rclpy decides so: ``*`` stands for one name of the
    path, ``**`` for any number of them (none too).
    """
    pattern = ''.join({'**': '(/[^/]+)*', '*': '/[^/]+'}.get(token, '/' + re.escape(token))
                      for token in key.strip('/').split('/'))
    return re.fullmatch(pattern, node_name) is not None


def closest_name(name: str, names: Iterable[str]) -> Optional[str]:
    """Return the one of ``names`` that ``name`` most likely misspells, or None."""
    matches = difflib.get_close_matches(name, sorted(names), n=1)
    return matches[0] if matches else None


def node_parameters(params_file: str, node_name: str) -> Dict[str, Any]:
    """
    Return the ros__parameters for ``node_name`` in a ROS 2 params file.

    ``node_name`` is fully qualified, or bare for the root namespace. Every section that
    applies to the node is merged in file order, as rclpy merges them. Raises
    ParamsFileError for a file that cannot be read.

    One addition to rclpy's rules: the section of the node of that name in the root
    namespace (``plant:``) applies in any namespace too, so that one cart's file configures
    every cart of a fleet (bench's fleets run from config/paper.yaml).
    """
    node_name = node_name if node_name.startswith('/') else '/' + node_name
    root_name = '/' + node_name.rsplit('/', 1)[-1]
    merged = {}
    for key, parameters in read_params_file(params_file):
        if key == root_name or section_matches(key, node_name):
            merged.update(parameters)
    return merged


def command(spec: NodeSpec, params_file: str) -> List[str]:
    """Return the command line that starts ``spec`` as its own process."""
    # Through the entry points' module, as the installed executables start.
    arguments = [sys.executable, '-m', 'tiny_decoupling.executables', f'{spec.kind}_node',
                 '--ros-args']
    if spec.namespace:
        arguments += ['-r', f'__ns:={spec.namespace}']
    arguments += spec.remap_arguments
    # The params file's values for this node, then the run's own (JSON is YAML for -p).
    values = dict(node_parameters(params_file, spec.name), **spec.parameters)
    for name, value in values.items():
        arguments += ['-p', f'{name}:={json.dumps(value)}']
    return arguments


def stop_processes(processes: Iterable[Tuple[subprocess.Popen, Any]], signum: int,
                   timeout: float, spin: Optional[Callable[[], None]] = None) -> None:
    """
    Send ``signum`` to each running process of ``processes`` ((Popen, log file) pairs).

    Waits up to ``timeout`` seconds for them all, kills those that hang, and closes the
    logs. ``spin``, if given, is called over and over while waiting (an executor's
    ``spin_once`` with a short timeout: a recorder that takes the processes' last messages).
    """
    processes = list(processes)
    for process, _ in processes:
        if process.poll() is None:
            process.send_signal(signum)
    deadline = time.monotonic() + timeout
    for process, log in processes:
        while spin is not None and process.poll() is None and time.monotonic() < deadline:
            spin()
        try:
            process.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        log.close()


def create_node(spec: NodeSpec, params_file: str, context: Any) -> Any:
    """Return the package's node of ``spec`` in this process, on ``context``."""
    from rclpy.parameter import Parameter

    import importlib

    module = importlib.import_module(EXECUTABLES[f'{spec.kind}_node'])
    node_class = NODE_CLASSES[spec.kind]
    node_class = getattr(module, node_class)
    values = dict(node_parameters(params_file, spec.name), **spec.parameters)
    return node_class(
        context=context, namespace=spec.namespace or None, cli_args=spec.node_arguments,
        parameter_overrides=[Parameter(name, value=value) for name, value in values.items()])
