"""The ``full_optimisation`` tests (tests/conftest.py), run at XLA's default optimisation level in a
pytest process of their own, while the rest of the suite compiles at `conftest.FAST_COMPILE`."""

import os
import pathlib
import re
import subprocess
import sys

import pytest
from conftest import FULL_OPTIMISATION

TESTS = pathlib.Path(__file__).resolve().parent
MARK = "pytest.mark.full_optimisation"


def marked_files() -> list[pathlib.Path]:
    """The test files that mark a test ``full_optimisation`` (this one names the mark only)."""
    here = pathlib.Path(__file__).name
    return sorted(p for p in TESTS.glob("test_*.py") if p.name != here and MARK in p.read_text())


@pytest.mark.skipif(FULL_OPTIMISATION, reason="the marked tests run in this process already")
def test_marked_tests_pass_at_full_optimisation():
    files = marked_files()
    assert files, f"no test file uses {MARK}"
    env = dict(os.environ, DEPTHCACHE_TEST_XLA="full")
    command = [sys.executable, "-m", "pytest", "-m", "full_optimisation", "-n", "0"]
    run = subprocess.run(
        [*command, *map(str, files)], cwd=TESTS.parent, env=env, capture_output=True, text=True
    )
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    summary = run.stdout.strip().splitlines()[-1]
    passed = re.search(r"(\d+) passed", summary)
    assert passed and "skipped" not in summary, summary
