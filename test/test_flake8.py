"""The package passes ament_flake8, with ament's own settings and plugins."""

from pathlib import Path

from ament_flake8.main import main_with_errors
import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
CHECKED = ['tiny_decoupling', 'test', 'setup.py']


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8(monkeypatch):
    monkeypatch.chdir(REPOSITORY)
    rc, errors = main_with_errors(argv=CHECKED)
    assert rc == 0, f'Found {len(errors)} code style errors / warnings:\n' + '\n'.join(errors)
