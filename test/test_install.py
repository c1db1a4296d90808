"""
Both install paths put every executable where `ros2 run` looks for it.

`ros2 run tiny_decoupling <exe>` finds the package's prefix through the ament index and runs
`<prefix>/lib/tiny_decoupling/<exe>`. A colcon workspace gets there through setup.cfg; a pip
install (the .venv of `make demo`) through the launchers installed as data files.
"""

import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

from tiny_decoupling import EXECUTABLES

REPO = Path(__file__).resolve().parents[1]
SOURCES = ['package.xml', 'setup.py', 'setup.cfg', 'resource', 'tiny_decoupling', 'config']


def copy_package(destination):
    """Copy what the package is built from into ``destination``."""
    destination.mkdir(parents=True)
    for name in SOURCES:
        source = REPO / name
        if source.is_dir():
            shutil.copytree(source, destination / name,
                            ignore=shutil.ignore_patterns('__pycache__'))
        else:
            shutil.copy2(source, destination / name)


def files_under(directory):
    """Return the paths of every file and folder under ``directory``, relative to it."""
    return sorted(path.relative_to(directory) for path in directory.rglob('*'))


def assert_ros2_run_layout(prefix):
    """Assert that ``prefix`` has the ament index entry, the shared files and every executable."""
    index = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'tiny_decoupling'
    assert index.is_file()
    assert (prefix / 'share' / 'tiny_decoupling' / 'package.xml').is_file()
    assert (prefix / 'share' / 'tiny_decoupling' / 'config' / 'paper.yaml').is_file()
    for name in EXECUTABLES:
        path = prefix / 'lib' / 'tiny_decoupling' / name
        assert path.is_file(), f'{path} is missing'
        assert os.access(path, os.X_OK), f'{path} is not executable'


def run_like_ros2_run(environment, executable, *arguments):
    """Resolve the package through the ament index, as ros2run does, and run ``executable``."""
    script = (
        'from ament_index_python.packages import get_package_prefix; '
        "print(get_package_prefix('tiny_decoupling'))")
    prefix = subprocess.run([sys.executable, '-c', script], env=environment, check=True,
                            capture_output=True, text=True).stdout.strip()
    path = Path(prefix) / 'lib' / 'tiny_decoupling' / executable
    return subprocess.run([str(path), *arguments], env=environment, capture_output=True,
                          text=True, timeout=60)


def test_colcon_build_installs_executables_where_ros2_run_looks(tmp_path):
    colcon = (shutil.which('colcon', path=str(Path(sys.executable).parent))
              or shutil.which('colcon'))
    if colcon is None:
        pytest.skip('colcon is not installed (pip install colcon-common-extensions)')
    source = tmp_path / 'src' / 'tiny_decoupling'
    copy_package(source)
    before = files_under(source)
    subprocess.run([colcon, 'build', '--event-handlers', 'console_direct-'], cwd=tmp_path,
                   check=True, capture_output=True, timeout=300)
    # The build writes into the workspace's build/ and install/, nothing into the source.
    assert files_under(source) == before
    prefix = tmp_path / 'install' / 'tiny_decoupling'
    assert_ros2_run_layout(prefix)
    # What `source install/setup.bash` sets up, then a real run of an executable.
    environment = dict(os.environ)
    environment['AMENT_PREFIX_PATH'] = os.pathsep.join(
        [str(prefix), environment.get('AMENT_PREFIX_PATH', sys.prefix)])
    environment['PYTHONPATH'] = os.pathsep.join(
        [str(next(prefix.glob('lib/python*/site-packages'))), environment.get('PYTHONPATH', '')])
    result = run_like_ros2_run(environment, 'plant_node', '--ros-args', '-p', 'mass:=-1.0')
    assert result.returncode == 2, result.stderr
    assert 'mass' in result.stderr and 'Traceback' not in result.stderr


def test_pip_install_puts_launchers_where_ros2_run_looks(tmp_path):
    """A non-editable pip install (what `make` does in .venv) into a fresh prefix."""
    build = tmp_path / 'source'
    copy_package(build)
    prefix = tmp_path / 'prefix'
    # --ignore-installed: without it pip would first uninstall the package from the running
    # environment (the .venv of make), to put it into the new prefix.
    subprocess.run([sys.executable, '-m', 'pip', 'install', '--quiet', '--no-deps',
                    '--ignore-installed', '--prefix', str(prefix), str(build)],
                   check=True, capture_output=True, timeout=300)
    assert_ros2_run_layout(prefix)
    environment = dict(os.environ)
    environment['AMENT_PREFIX_PATH'] = str(prefix)
    environment['PYTHONPATH'] = str(next(prefix.glob('lib/python*/site-packages')))
    # The launcher runs on the interpreter first on PATH, as in an activated venv.
    environment['PATH'] = os.pathsep.join([str(Path(sys.executable).parent),
                                           environment.get('PATH', '')])
    result = run_like_ros2_run(environment, 'controller_node', '--ros-args',
                               '-p', 'law:=magic')
    assert result.returncode == 2, result.stderr
    assert 'law must be one of' in result.stderr and 'Traceback' not in result.stderr
    # From a plain shell (`env -i`: no venv on PATH, no HOME for rcl's log directory), the
    # launcher runs on the Python that installed it. PYTHONPATH only because this prefix is
    # not that Python's own, as the .venv of make is.
    launcher = prefix / 'lib' / 'tiny_decoupling' / 'plant_node'
    assert launcher.read_text().startswith(f'#!{sys.executable}\n')
    result = subprocess.run(
        [str(launcher), '--ros-args', '-p', 'mass:=-1.0'], capture_output=True, text=True,
        timeout=60, env={'PATH': '/usr/bin:/bin', 'PYTHONPATH': environment['PYTHONPATH']})
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith('error: ') and 'mass' in lines[0]
