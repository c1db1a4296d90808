"""The nodes of a run as data: one cart, fleets, command lines and composed nodes."""

from pathlib import Path
import re
import signal
import subprocess

import numpy as np
import pytest
from tiny_decoupling.core.closed_loop import run_closed_loop
from tiny_decoupling.core.control import PaperLaw
from tiny_decoupling.core.model import CartParameters
from tiny_decoupling.core.trajectory import Circle
from tiny_decoupling.nodes.composition import (
    command, create_node, node_parameters, NodeSpec, run_nodes, stop_processes)

REPO = Path(__file__).resolve().parents[1]
PAPER = str(REPO / 'config' / 'paper.yaml')
FINAL_STATE = re.compile(r'final state x=(\S+) y=(\S+) theta=(\S+) v=(\S+) w=(\S+)')


def paper_state(duration):
    """Return the paper run's state after ``duration`` s, from the math core alone."""
    cart = CartParameters()
    result = run_closed_loop(cart, PaperLaw(cart, 1000.0, 100.0), Circle(),
                             (0.1, 1.0, 0.0, 0.0, 0.0), 1e-3, duration + 1e-3)
    return result.state[-1]


def test_one_cart_is_three_nodes_in_the_root_namespace():
    nodes = run_nodes(1, duration=2.0, qos_depth=5)
    assert [spec.name for spec in nodes] == ['/reference', '/controller', '/plant']
    assert all(spec.parameters['qos_depth'] == 5 and not spec.remaps for spec in nodes)
    assert nodes[-1].parameters['duration'] == 2.0
    assert 'duration' not in nodes[0].parameters


def test_a_fleet_shares_one_reference_and_the_first_plant_owns_the_clock():
    nodes = run_nodes(3)
    by_name = {spec.name: spec for spec in nodes}
    assert list(by_name) == ['/reference', '/cart0/controller', '/cart1/controller',
                             '/cart2/controller', '/cart1/plant', '/cart2/plant', '/cart0/plant']
    assert by_name['/reference'].parameters == {'reference_subscribers': 3}
    assert by_name['/cart0/plant'].parameters == {
        'follower_topics': ['/cart1/odom', '/cart2/odom']}
    assert by_name['/cart2/plant'].parameters == {'publish_clock': False}
    for name, spec in by_name.items():
        if name != '/reference':
            assert spec.remaps == (('reference', '/reference'),)
    with pytest.raises(ValueError):
        run_nodes(0)


def test_params_file_keys_merge_from_general_to_specific(tmp_path):
    path = tmp_path / 'params.yaml'
    path.write_text('/**:\n  ros__parameters: {a: 1, b: 1, c: 1, d: 1}\n'
                    '/**/plant:\n  ros__parameters: {b: 2, c: 2, d: 2}\n'
                    'plant:\n  ros__parameters: {c: 3, d: 3}\n'
                    '/cart1/plant:\n  ros__parameters: {d: 4}\n')
    assert node_parameters(path, '/cart1/plant') == {'a': 1, 'b': 2, 'c': 3, 'd': 4}
    assert node_parameters(path, '/cart2/plant') == {'a': 1, 'b': 2, 'c': 3, 'd': 3}
    assert node_parameters(path, '/controller') == {'a': 1, 'b': 1, 'c': 1, 'd': 1}


def test_command_line_carries_namespace_remaps_and_parameters():
    spec = NodeSpec('plant', '/cart1', {'publish_clock': False, 'follower_topics': ['/x']},
                    (('reference', '/reference'),))
    arguments = command(spec, PAPER)
    assert arguments[1:6] == ['-m', 'tiny_decoupling.executables', 'plant_node', '--ros-args',
                              '-r']
    assert arguments[6:9] == ['__ns:=/cart1', '-r', 'reference:=/reference']
    assert 'publish_clock:=false' in arguments and 'follower_topics:=["/x"]' in arguments
    assert 'mass:=10.0' in arguments and 'initial_pose:=[0.1, 1.0, 0.0]' in arguments


def test_composed_fleet_runs_every_cart_in_one_lockstep(ros_context, executor, spin_until):
    """Three carts on one executor, each exactly the paper's run."""
    steps = 300
    nodes = [create_node(spec, PAPER, ros_context) for spec in run_nodes(3, duration=0.3)]
    plants = [node for node in nodes if node.get_name() == 'plant']
    assert [plant.get_namespace() for plant in plants] == ['/cart1', '/cart2', '/cart0']
    for node in nodes:
        executor.add_node(node)
    spin_until(lambda: all(plant.done.done() for plant in plants), timeout=60.0,
               what='the fleet finishing')
    assert [plant.step_index for plant in plants] == [steps] * 3
    expected = paper_state(0.3)
    for plant in plants:
        np.testing.assert_allclose(plant.state, expected, rtol=1e-6, atol=1e-8)


def test_fleet_in_separate_processes(tmp_path):
    """Two carts, five processes started from their command lines, each the paper's run."""
    logs, processes = [], []
    try:
        for index, spec in enumerate(run_nodes(2, duration=0.5)):
            logs.append(tmp_path / f'{index}.log')
            log = open(logs[-1], 'w')
            processes.append((subprocess.Popen(command(spec, PAPER), stdout=log,
                                               stderr=subprocess.STDOUT), log))
        for plant, _ in processes[-2:]:
            assert plant.wait(timeout=90) == 0
    finally:
        stop_processes(processes, signal.SIGINT, timeout=20)
    expected = paper_state(0.5)
    for log in logs[-2:]:
        final = [float(value) for value in FINAL_STATE.search(log.read_text()).groups()]
        np.testing.assert_allclose(final, expected, atol=1e-4)  # the log prints 4 decimals


def test_config_fleet_yaml_is_the_two_cart_fleet():
    """config/fleet.yaml, as README starts it by hand, is what run_nodes(2) lays out."""
    fleet = REPO / 'config' / 'fleet.yaml'
    for spec in run_nodes(2):
        values = node_parameters(fleet, spec.name)
        assert {name: values.get(name) for name in spec.parameters} == spec.parameters
        if spec.kind != 'reference':
            assert spec.remaps == (('reference', '/reference'),)
    paper = node_parameters(PAPER, 'plant')
    cart = node_parameters(fleet, '/cart1/plant')
    assert {name: cart[name] for name in ('mass', 'inertia', 'initial_pose')} == {
        name: paper[name] for name in ('mass', 'inertia', 'initial_pose')}
