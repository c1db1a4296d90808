"""
The package passes ament_flake8, with ament's own settings and plugins.

flake8 checks files in forked processes, and a fork of a process that has run rclpy's
threads (the suite's earlier tests) can deadlock: the check runs in a fresh interpreter.
"""

from pathlib import Path
import subprocess
import sys

import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
CHECKED = ['tiny_decoupling', 'test', 'setup.py']


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    result = subprocess.run([sys.executable, '-m', 'ament_flake8.main', *CHECKED],
                            cwd=REPOSITORY, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f'Found code style errors / warnings:\n{result.stdout}'
