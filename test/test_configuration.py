"""
Configuration a node or sim cannot run with is refused in one line; what it ignores is named.

A params file that cannot be read, a ``-p`` without a value, a sim run that could not start
or end: one line on stderr that names the file, the argument or the parameter, exit code 2,
no traceback. A params file section meant for no node and a parameter a node does not
declare are warned about by name. An integer given to a float parameter stays a double.
"""

import os
from pathlib import Path
import subprocess
import sys

import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient

from tiny_decoupling import EXECUTABLES
from tiny_decoupling.nodes.composition import node_parameters, read_params_file, section_matches
from tiny_decoupling.nodes.controller import ControllerNode
from tiny_decoupling.nodes.plant import PlantNode
from tiny_decoupling.nodes.runtime import ConfigurationError
from tiny_decoupling.nodes.session import (
    configuration_warnings, parse_ros_arguments, undeclared_parameters)
from tiny_decoupling.tools import sim

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config'

# Every form of section key rcl knows, each setting a parameter named after it.
ALL_KEYS = {
    '/**': 'all', '/**/plant': 'any_plant', '/cart1/*': 'cart1_any', '/*/plant': 'one_deep',
    'plant': 'bare', '/plant': 'root', 'cart1/plant': 'relative', '/cart1/plant': 'full',
    '/**/cart1/plant': 'deep_cart1', '/cart1/controller': 'other_node',
}


def write(path, text):
    path.write_text(text)
    return path


def write_keys(path, keys):
    return write(path, ''.join(f'{key}:\n  ros__parameters:\n    {name}: 1\n    order: {name}\n'
                               for key, name in keys.items()))


def test_params_file_sections_are_read_as_rcl_reads_them(tmp_path):
    path = write(tmp_path / 'nested.yaml',
                 'cart1:\n  plant:\n    ros__parameters:\n      gains: {k0: 1.0, k1: 2.0}\n'
                 '/**:\n  ros__parameters:\n    use_sim_time: true\n')
    assert read_params_file(path) == [('/cart1/plant', {'gains.k0': 1.0, 'gains.k1': 2.0}),
                                      ('/**', {'use_sim_time': True})]
    assert read_params_file(write(tmp_path / 'empty.yaml', '# nothing yet\n')) == []


@pytest.mark.parametrize('key, name, matches', [
    ('/**', '/a/b/plant', True), ('/**/plant', '/plant', True), ('/*/plant', '/plant', False),
    ('/*/plant', '/cart1/plant', True), ('plant', '/cart1/plant', False),
    ('/cart1/*', '/cart1/plant', True), ('/cart1/*', '/cart1/a/plant', False),
    ('/**/cart1/plant', '/a/cart1/plant', True), ('/cart1/plant', '/cart2/plant', False),
])
def test_section_keys_match_node_names(key, name, matches):
    assert section_matches(key, name) is matches


@pytest.mark.parametrize('namespace', [None, '/cart1', '/a/b', '/a/cart1'])
def test_node_parameters_are_what_rclpy_gives_the_node(ros_context, tmp_path, namespace):
    """
    Merge the sections of every key form in order, as rclpy applies them (later wins).

    Beyond rclpy, the root namespace's section of a name is for that name in every namespace.
    """
    root = {key: name for key, name in ALL_KEYS.items() if key in ('plant', '/plant')}
    path = write_keys(tmp_path / 'params.yaml', ALL_KEYS if namespace is None else {
        key: name for key, name in ALL_KEYS.items() if key not in root})
    node = Node('plant', namespace=namespace, context=ros_context,
                cli_args=['--ros-args', '--params-file', str(path)])
    try:
        given = {name: parameter.value for name, parameter in node._parameter_overrides.items()}
        assert node_parameters(path, node.get_fully_qualified_name()) == given
        assert len(given) >= 3  # 'all', 'order' and at least one more section
    finally:
        node.destroy_node()
    if namespace is not None:
        path = write_keys(tmp_path / 'fleet.yaml', {'/**': 'all', **root})
        assert node_parameters(path, f'{namespace}/plant') == {
            'all': 1, 'bare': 1, 'root': 1, 'order': 'root'}


@pytest.mark.parametrize('text, words', [
    (None, 'No such file or directory'),
    ('plant:\n  ros__parameters:\n    mass: [1\n', 'invalid YAML at line 4'),
    ('3\n', 'not a mapping of node names to ros__parameters (it is a number)'),
    ('- plant\n', 'not a mapping of node names to ros__parameters (it is a list)'),
    ('plant:\n  mass: 3.0\n', "'mass' (under /plant) is a number outside any ros__parameters"),
    ('plant:\n  ros__parameters:\n', "ros__parameters of '/plant' is not a mapping"),
    (b'plant:\n  ros__parameters:\n    frame_id: "\xff"\n', 'not UTF-8 text (invalid start byte)'),
    ('plant:\n  ros__parameters:\n    x: ' + '[' * 3000 + ']' * 3000 + '\n', 'nested too deeply'),
    ('{a: ' * 3000 + '1' + '}' * 3000 + '\n', 'nested too deeply'),
    # What only rcl refuses, said without its source locations.
    ('plant:\n  ros__parameters:\n    joints: [1, a]\n', 'Sequence should be of same type'),
])
def test_bad_params_files_are_refused_in_one_line(tmp_path, text, words):
    path = tmp_path / 'params.yaml'
    if isinstance(text, bytes):
        path.write_bytes(text)
    elif text is not None:
        path.write_text(text)
    with pytest.raises(ConfigurationError) as error:
        parse_ros_arguments(['node', '--ros-args', '--params-file', str(path)])
    message = str(error.value)
    assert words in message and f'params file {path}: ' in message
    assert '\n' not in message and '/project/src' not in message


@pytest.mark.parametrize('arguments, message', [
    (['-p'], '-p needs NAME:=VALUE after it'),
    (['-p', 'mass:='], "-p mass:=: no value after ':=' (an empty string is mass:='')"),
    (['--param', 'plant:mass:='], "--param plant:mass:=: no value after ':='"),
    (['-p', 'mass'], '-p mass: not NAME:=VALUE'),
    (['-p', ':=1.0'], '-p :=1.0: not NAME:=VALUE'),
    (['--params-file'], '--params-file needs a file after it'),
    (['-r', 'odom'], "Couldn't parse remap rule: '-r odom'."),
])
def test_bad_ros_arguments_are_refused_in_one_line(arguments, message):
    with pytest.raises(ConfigurationError) as error:
        parse_ros_arguments(['node', '--out', 'x', '--ros-args', *arguments])
    assert str(error.value).startswith(message) and '\n' not in str(error.value)


def test_good_ros_arguments_pass_and_give_the_params_files():
    argv = ['recorder', '--all', '--ros-args', '-p', 'use_sim_time:=true', '--params-file',
            str(CONFIG / 'paper.yaml'), '--', '--out', 'bag']
    assert parse_ros_arguments(argv) == (['recorder', '--all', '--out', 'bag'],
                                         [str(CONFIG / 'paper.yaml')])


def test_integers_given_to_float_parameters_stay_doubles(ros_context, executor, peer):
    """`-p k0:=1000` at start; set_parameters and `ros2 param set /controller k0 1000` later."""
    controller = ControllerNode(context=ros_context,
                                cli_args=['--ros-args', '-p', 'k0:=1000', '-p', 'mass:=12',
                                          '-p', 'reference_buffer:=32'])
    executor.add_node(controller)
    for name, value in (('k0', 1000.0), ('mass', 12.0)):
        assert controller.get_parameter(name).type_ == Parameter.Type.DOUBLE
        assert controller.get_parameter(name).value == value
    assert controller.configuration.law.k0 == 1000.0
    # An integer parameter stays an integer.
    assert controller.get_parameter('reference_buffer').type_ == Parameter.Type.INTEGER
    assert controller.set_parameters([Parameter('k0', value=2000)])[0].successful
    assert controller.get_parameter('k0').type_ == Parameter.Type.DOUBLE
    assert controller.configuration.law.k0 == 2000.0
    # What `ros2 param set /controller k0 1000` sends: an INTEGER over the service.
    client = AsyncParameterClient(peer.node, '/controller')
    peer.spin_until(client.services_are_ready, what="the controller's parameter services")
    future = client.set_parameters([Parameter('k0', value=1000)])
    peer.spin_until(future.done, what='the answer to set_parameters')
    assert future.result().results[0].successful
    assert controller.get_parameter('k0').type_ == Parameter.Type.DOUBLE
    assert controller.get_parameter('k0').value == 1000.0


def test_unknown_parameters_and_sections_are_warned_by_name(ros_context, tmp_path):
    path = write(tmp_path / 'typos.yaml',
                 'plantt:\n  ros__parameters:\n    mass: 3.0\n'
                 'plant:\n  ros__parameters:\n    masss: 3.0\n'
                 'reference:\n  ros__parameters:\n    shape: circle\n'
                 '/cart2/plant:\n  ros__parameters:\n    mass: 3.0\n'
                 'hardware:\n  ros__parameters:\n    port: 1\n'
                 '/**:\n  ros__parameters:\n    qos_depth: 10\n')
    plant = PlantNode(context=ros_context, cli_args=[
        '--ros-args', '--params-file', str(path), '-p', 'mas:=3.0', '-p', 'zzz:=1'])
    try:
        assert undeclared_parameters(plant) == ['mas', 'masss', 'zzz']
        assert configuration_warnings(plant, [str(path)]) == [
            "unknown parameter 'mas' for /plant (not declared; ignored); did you mean 'mass'?",
            "unknown parameter 'masss' for /plant (not declared; ignored); did you mean 'mass'?",
            "unknown parameter 'zzz' for /plant (not declared; ignored)",
            f"params file {path}: section '/plantt' names no node of tiny_decoupling "
            "(ignored); did you mean 'plant'?",
            f"params file {path}: section '/hardware' names no node of tiny_decoupling "
            '(ignored)',
        ]
        assert plant.get_parameter('mass').value == 10.0  # what the user may have meant, not
    finally:
        plant.destroy_node()


@pytest.mark.parametrize('params_file, namespace, warned', [
    ('paper.yaml', None, []),
    ('paper.yaml', '/cart1', ["section '/plant' is not for this node, /cart1/plant"]),
    ('chase.yaml', '/cart1', []),
    ('fleet.yaml', '/cart1', []),
])
def test_a_shared_params_file_warns_only_of_this_nodes_section_elsewhere(
        ros_context, params_file, namespace, warned):
    path = str(CONFIG / params_file)
    plant = PlantNode(context=ros_context, namespace=namespace,
                      cli_args=['--ros-args', '--params-file', path])
    try:
        assert configuration_warnings(plant, [path]) == [
            f'params file {path}: {words} (ignored)' for words in warned]
    finally:
        plant.destroy_node()


def test_sim_warns_of_what_its_nodes_ignore(tmp_path):
    path = write(tmp_path / 'typos.yaml',
                 'plantt:\n  ros__parameters:\n    mass: 3.0\n'
                 '/**:\n  ros__parameters:\n    qos_dept: 10\n'
                 '/cart1/plant:\n  ros__parameters:\n    mass: 3.0\n')
    nodes = '(/reference, /controller, /plant; ignored)'
    assert sim.configuration_warnings(path) == [
        f"params file {path}: section '/plantt' applies to none of the nodes of the run "
        f"{nodes}; did you mean 'plant'?",
        f"params file {path}: section '/cart1/plant' applies to none of the nodes of the run "
        f"{nodes}; did you mean 'plant'?",
    ] + [f"params file {path}: unknown parameter 'qos_dept' for /{kind} (not declared; "
         "ignored); did you mean 'qos_depth'?" for kind in ('reference', 'controller', 'plant')]
    assert sim.configuration_warnings(CONFIG / 'paper.yaml') == []


def test_sim_refuses_a_run_that_could_not_start_or_end(tmp_path):
    paper = CONFIG / 'paper.yaml'
    slow = write(tmp_path / 'slow.yaml', 'plant:\n  ros__parameters:\n    control_period: 0.01\n')
    bad = write(tmp_path / 'bad.yaml', 'plant:\n  ros__parameters:\n    control_period: fast\n')
    a_file = write(tmp_path / 'a_file', '')
    (tmp_path / 'thesis' / 'bag').mkdir(parents=True)
    thesis = write(tmp_path / 'thesis' / 'bag' / 'thesis.tex', 'four years')
    for arguments, message in [
            ((paper, 0.0004, tmp_path / 'out'), '--duration 0.0004 s is shorter than one '
             'control period of the plant (0.001 s): the run would have no step'),
            ((slow, 0.005, tmp_path / 'out'), '--duration 0.005 s is shorter than one control '
             'period of the plant (0.01 s)'),
            ((bad, 1.0, tmp_path / 'out'), f'params file {bad}: plant: control_period must be a '
             "number, got 'fast'"),
            ((paper, float('nan'), tmp_path / 'out'), '--duration must be a positive number'),
            ((paper, 1e308, tmp_path / 'out'), '--duration must be at most 1e+09 s (the '
             'longest run a plant takes), got 1e+308'),
            ((paper, 1.0, ''), '--out must name a directory (an empty one writes here)'),
            ((paper, 1.0, thesis.parents[1]), f'--out {thesis.parents[1]}: {thesis.parent} '
             'holds what is no bag (thesis.tex): not replaced; give another --out'),
            ((paper, 1.0, a_file), f'--out {a_file}: is a file, not a directory'),
            ((paper, 1.0, a_file / 'run'), f'--out {a_file / "run"}: cannot write there: Not a '
             'directory')]:
        with pytest.raises(ConfigurationError) as error:
            sim.check_configuration(*arguments)
        assert str(error.value).startswith(message)
    assert thesis.read_text() == 'four years'
    assert sim.check_configuration(paper, 0.001, tmp_path / 'out') == []
    assert (tmp_path / 'out').is_dir() and not any((tmp_path / 'out').iterdir())


@pytest.fixture(scope='module')
def bad_files(tmp_path_factory):
    directory = tmp_path_factory.mktemp('bad')
    return {'missing': directory / 'missing.yaml',
            'broken': write(directory / 'broken.yaml', 'plant:\n  ros__parameters: [1\n'),
            'scalar': write(directory / 'scalar.yaml', '20.0\n'),
            'a_file': write(directory / 'a_file', ''),
            'out': directory / 'out'}


REFUSALS = [
    ('plant_node', ['--ros-args', '--params-file', '{missing}'],
     'error: params file {missing}: No such file or directory'),
    ('controller_node', ['--ros-args', '--params-file', '{broken}'],
     'error: params file {broken}: invalid YAML at line 3'),
    ('reference_node', ['--ros-args', '-p', 'shape:='], "error: -p shape:=: no value after ':='"),
    ('recorder', ['--all', '--out', '{out}', '--ros-args', '-p'],
     'error: -p needs NAME:=VALUE after it'),
    ('sim', ['--params-file', '{broken}', '--out', '{out}'],
     'sim: params file {broken}: invalid YAML at line 3'),
    ('sim', ['--params-file', '{scalar}', '--out', '{out}'],
     'sim: params file {scalar}: not a mapping of node names to ros__parameters'),
    ('sim', ['--params-file', str(CONFIG / 'paper.yaml'), '--out', '{a_file}/run'],
     'sim: --out {a_file}/run: cannot write there: Not a directory'),
    ('sim', ['--params-file', str(CONFIG / 'paper.yaml'), '--duration', '0.0004', '--out',
             '{out}'], 'sim: --duration 0.0004 s is shorter than one control period'),
]


@pytest.fixture(scope='module')
def refusals(bad_files):
    """
    Run ``python -m <module> arguments`` of every refusal; their stderr lines and exit codes.

    The processes run side by side: each spends a second starting Python and rclpy, and what
    one refuses does not depend on another.
    """
    started = {(module, tuple(arguments)): subprocess.Popen(
        [sys.executable, '-m', EXECUTABLES[module],
         *[argument.format(**bad_files) for argument in arguments]],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO))) for module, arguments, _ in REFUSALS}
    results = {}
    try:
        for key, process in started.items():
            stderr = process.communicate(timeout=60)[1]
            lines = [line for line in stderr.splitlines() if line.strip()]
            results[key] = lines, process.returncode
    finally:
        for process in started.values():
            if process.poll() is None:
                process.kill()
                process.wait()
    return results


@pytest.mark.parametrize('module, arguments, words', REFUSALS)
def test_configuration_errors_are_one_line_and_exit_2(bad_files, refusals, module, arguments,
                                                      words):
    lines, code = refusals[(module, tuple(arguments))]
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith(words.format(**bad_files)), lines
    assert 'Traceback' not in lines[0]
    assert not bad_files['out'].exists()  # refused before anything was written
