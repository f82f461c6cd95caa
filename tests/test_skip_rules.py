"""tests/conftest.py's rule for skips that a missing system package causes.

A throwaway test file runs in a pytest of its own with conftest.py loaded as a plugin:
one test skipped for a missing Debian package, one skipped for another reason, one that
passes. Without CI the skip stays a skip, listed in one line at the end; with CI=true it
fails and names the package.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent

TESTS = """
import pytest

@pytest.mark.skipif(True, reason="/usr/bin/frobnicate is missing (apt-get install frobnicator)")
def test_needs_a_package():
    pass

def test_skips_itself_for_a_package():
    pytest.skip("needs the widget (apt install widget-tools)")

@pytest.mark.skipif(True, reason="this machine has a GPU")
def test_skipped_for_another_reason():
    pass

def test_passes():
    pass
"""


def run(tmp_path, ci: str | None) -> subprocess.CompletedProcess:
    (tmp_path / "test_throwaway.py").write_text(TESTS)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")])
    if ci is not None:
        env["CI"] = ci
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "conftest",
         "test_throwaway.py"],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120,
    )  # fmt: skip


def test_a_person_without_the_packages_gets_skips_named_in_one_line_at_the_end(tmp_path):
    done = run(tmp_path, None)
    assert done.returncode == 0, done.stdout
    assert "1 passed, 3 skipped" in done.stdout
    (line,) = [x for x in done.stdout.splitlines() if "missing system packages" in x]
    assert line.startswith(
        "skipped for missing system packages: frobnicator (1 test), widget-tools (1 test); "
        "install them with sudo apt-get install frobnicator widget-tools"
    )


@pytest.mark.parametrize("ci", ["true", "1"])
def test_in_ci_a_skip_for_a_missing_package_fails_and_names_it(tmp_path, ci):
    done = run(tmp_path, ci)
    assert done.returncode == 1, done.stdout
    # A skip mark acts in set-up (an error), pytest.skip() in the test (a failure).
    assert "1 failed, 1 passed, 1 skipped, 1 error" in done.stdout
    assert "CI=true: a missing system dependency is a failure, not a skip: " in done.stdout
    assert "(scripts/test.sh installs frobnicator)" in done.stdout
    assert "(scripts/test.sh installs widget-tools)" in done.stdout
    assert "failed (CI=true) for missing system packages: frobnicator" in done.stdout


def test_ci_false_is_not_ci(tmp_path):
    assert run(tmp_path, "false").returncode == 0
