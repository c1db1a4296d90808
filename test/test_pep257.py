"""The package's docstrings pass ament_pep257 (in a fresh interpreter, as test_flake8)."""

from pathlib import Path
import subprocess
import sys

import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
CHECKED = ['tiny_decoupling', 'test', 'setup.py']


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    result = subprocess.run([sys.executable, '-m', 'ament_pep257.main', *CHECKED],
                            cwd=REPOSITORY, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f'Found code style errors / warnings:\n{result.stdout}'
