"""The slow marker's rule (tests/slow_marker.py, applied by conftest.py): a test that requests a trained-model
fixture without the marker fails before the model is trained, so that ``pytest -m "not slow"`` cannot start
training one. Checked on a throwaway test folder run with this suite's conftest.py as a plugin."""

import os
import re
import subprocess
import sys
from pathlib import Path

from slow_marker import TRAINED_MODEL_FIXTURES

TESTS = Path(__file__).resolve().parent

OFFENDERS = '''
import pytest


@pytest.fixture
def hmm_model():  # stands in for conftest.py's: the rule goes by the fixture's name
    return "model"


@pytest.fixture
def model_dir(hmm_model):
    return hmm_model


def test_direct(hmm_model):
    pass


def test_through_a_fixture(model_dir):
    pass


@pytest.mark.slow
def test_marked(hmm_model):
    pass


def test_no_model():
    pass
'''

MODULE_MARKED = '''
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture
def trained():
    return "model"


def test_module_marked(trained):
    pass
'''


def _pytest(folder, *args):
    (folder / "pytest.ini").write_text("[pytest]\nmarkers =\n    slow: slow\n")
    r = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:xdist", "-p", "no:cacheprovider", "-p", "conftest",
                        "-c", str(folder / "pytest.ini"), "--rootdir", str(folder), "-q", "-rE", *args, str(folder)],
                       capture_output=True, text=True, cwd=folder, timeout=300,
                       env=dict(os.environ, PYTHONPATH=str(TESTS)))
    return r.returncode, r.stdout + r.stderr


def test_an_unmarked_test_that_requests_a_trained_model_fails(tmp_path):
    (tmp_path / "test_offenders.py").write_text(OFFENDERS)
    (tmp_path / "test_module_marked.py").write_text(MODULE_MARKED)
    rc, out = _pytest(tmp_path)
    assert rc == 1, out
    assert re.search(r"\b3 passed, 2 errors\b", out), out
    assert "test_offenders.py::test_direct requests the trained-model fixture hmm_model but is not marked slow" in out
    assert "test_offenders.py::test_through_a_fixture requests the trained-model fixture hmm_model" in out
    assert "test_marked" not in out.split("short test summary")[-1] and "test_module_marked" not in out


def test_every_listed_fixture_is_defined():
    """A name in the list that no test defines would make the rule check nothing."""
    source = "\n".join(p.read_text() for p in TESTS.glob("*.py"))
    for name in TRAINED_MODEL_FIXTURES:
        assert re.search(rf"@pytest\.fixture[^\n]*\ndef {name}\(", source), name
