"""The package's docstrings pass ament_pep257."""

from pathlib import Path

from ament_pep257.main import main
import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
CHECKED = ['tiny_decoupling', 'test', 'setup.py']


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257(monkeypatch):
    monkeypatch.chdir(REPOSITORY)
    rc = main(argv=CHECKED)
    assert rc == 0, 'Found code style errors / warnings'
