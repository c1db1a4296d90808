"""
The layers of the package, as docs/architecture.md draws them, hold in the code.

``core`` is numpy and floats only and ``bags`` reads and writes bags without ROS: each of
their modules imports in a fresh interpreter without loading rclpy. Every import of the
package points down the layers (core, bags, nodes, tools, bench), and package.xml declares
every package the code imports.
"""

import ast
import json
import os
from pathlib import Path
import subprocess
import sys
import xml.etree.ElementTree as ElementTree

import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
PACKAGE = REPOSITORY / 'tiny_decoupling'
LAYERS = ['core', 'bags', 'nodes', 'tools', 'bench']
# Python modules that are not ROS packages -> the rosdep key package.xml names them by.
ROSDEP_KEYS = {'numpy': 'python3-numpy', 'yaml': 'python3-yaml',
               'matplotlib': 'python3-matplotlib', 'mcap': 'python3-mcap-pip',
               'pytest': 'python3-pytest'}


def modules(layer):
    """Return the dotted names of the modules of one layer."""
    return sorted(f'tiny_decoupling.{layer}.{path.stem}'
                  for path in (PACKAGE / layer).glob('*.py') if path.stem != '__init__')


def imports(path):
    """Return the top-level names and the package modules that ``path`` imports."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module)
    return names


# Imports each module named on its command line in a fresh fork of an interpreter that has
# loaded numpy only (one interpreter start for them all), and prints, a JSON line a module,
# the ROS modules it loaded, or the error it raised.
FORKED_IMPORTS = """
import json, os, sys, traceback
import numpy
for module in sys.argv[1:]:
    read, write = os.pipe()
    child = os.fork()
    if child == 0:
        os.close(read)
        try:
            __import__(module)
            found = {'loaded': sorted(m for m in sys.modules if m.split('.')[0] in
                                      ('rclpy', 'rosidl_runtime_py', 'rpyutils'))}
        except BaseException:
            found = {'error': traceback.format_exc()}
        os.write(write, json.dumps(found).encode())
        os._exit(0)
    os.close(write)
    with os.fdopen(read) as stream:
        found = json.loads(stream.read() or '{"error": "the child said nothing"}')
    _, status = os.waitpid(child, 0)
    if status:
        found = {'error': f'the child ended with status {status}'}
    print(json.dumps({module: found}), flush=True)
"""
ROS_FREE = modules('core') + modules('bags')


@pytest.fixture(scope='module')
def fresh_imports():
    """Return {module: what importing it in a fresh interpreter loaded} of ROS_FREE."""
    result = subprocess.run([sys.executable, '-c', FORKED_IMPORTS, *ROS_FREE], cwd=REPOSITORY,
                            capture_output=True, text=True, timeout=120,
                            env=dict(os.environ, OPENBLAS_NUM_THREADS='1'))
    assert result.returncode == 0, result.stderr
    found = {}
    for line in result.stdout.splitlines():
        found.update(json.loads(line))
    return found


@pytest.mark.parametrize('module', ROS_FREE)
def test_core_and_bags_modules_import_without_rclpy(fresh_imports, module):
    found = fresh_imports[module]
    assert 'error' not in found, found.get('error')
    assert not found['loaded'], found['loaded']


@pytest.mark.parametrize('layer', LAYERS)
def test_every_import_points_down_the_layers(layer):
    allowed = LAYERS[:LAYERS.index(layer) + 1]
    upward = []
    for path in (PACKAGE / layer).glob('*.py'):
        for name in imports(path):
            parts = name.split('.')
            if parts[0] == 'tiny_decoupling' and len(parts) > 1 and parts[1] in LAYERS:
                if parts[1] not in allowed:
                    upward.append(f'{path.relative_to(REPOSITORY)} imports {name}')
    assert not upward, '\n'.join(upward)


def test_core_imports_numpy_and_the_standard_library_only():
    foreign = []
    for path in (PACKAGE / 'core').glob('*.py'):
        for name in imports(path):
            top = name.split('.')[0]
            if top not in ('numpy', 'tiny_decoupling') and top not in sys.stdlib_module_names:
                foreign.append(f'{path.name} imports {name}')
            elif name.startswith('tiny_decoupling.') and not name.startswith(
                    'tiny_decoupling.core'):
                foreign.append(f'{path.name} imports {name}')
    assert not foreign, '\n'.join(foreign)


def test_package_xml_declares_every_package_the_code_imports():
    root = ElementTree.parse(REPOSITORY / 'package.xml').getroot()
    declared = {element.text for element in root if element.tag in ('exec_depend', 'depend')}
    # The pytest plugin is loaded by pytest only: what it imports is a test dependency.
    tested = declared | {element.text for element in root if element.tag == 'test_depend'}
    missing = set()
    for path in PACKAGE.rglob('*.py'):
        for name in imports(path):
            top = name.split('.')[0]
            if top in sys.stdlib_module_names or top == 'tiny_decoupling':
                continue
            if ROSDEP_KEYS.get(top, top) not in (tested if path.stem == 'testing' else declared):
                missing.add(top)
    assert not missing, f'package.xml does not declare {sorted(missing)}'
