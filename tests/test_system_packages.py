"""scripts/system_packages.sh (the README's test command's first step) against stand-ins.

dpkg-query, apt-cache, apt-get, id and sudo are small scripts on PATH that answer as a
fresh Debian 12 does, with outputs long enough that a reader quitting early would kill
the writer with SIGPIPE (the bug that once made every package look missing), and log
what they were asked. Nothing is installed.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "system_packages.sh"
PACKAGES = [
    "python3",
    "python3-venv",
    "chromium",
    "gcc-avr",
    "avr-libc",
    "arduino-core-avr",
    "simavr",
    "libsimavr-dev",
    "systemd",
    "make",
    "gcc",
    "mosquitto",
    "openssl",
]
LONG = 20_000  # lines after the one that matters: far more than a pipe's buffer

STANDINS = {
    # dpkg-query -W -f='${Status}\n' PKG: the status, then a long tail.
    "dpkg-query": f"""
pkg=${{@: -1}}
echo "dpkg-query $*" >> "$LOG"
if grep -qx "$pkg" "$FAKE/installed"; then
  echo "install ok installed"
  exec seq -f "install ok installed %g" {LONG}  # dies of SIGPIPE if the reader quits early
fi
echo "dpkg-query: no packages found matching $pkg" >&2
exit 1
""",
    # apt-cache policy PKG: the candidate near the top, then a long version table.
    "apt-cache": f"""
pkg=$2
echo "apt-cache $*" >> "$LOG"
if grep -qx "$pkg" "$FAKE/available"; then
  printf '%s:\\n  Installed: (none)\\n  Candidate: 1.2-3\\n  Version table:\\n' "$pkg"
  exec seq -f "     1.2-%g 500 http://deb.debian.org/debian bookworm/main amd64 Packages" {LONG}
fi
""",
    "apt-get": """
echo "apt-get $*" >> "$LOG"
if [ "$1" = install ] && [ -e "$FAKE/broken" ]; then
  echo "E: Sub-process /usr/bin/dpkg returned an error code (1)"
  exit 100
fi
""",
    "id": 'cat "$FAKE/uid"',
    "sudo": """
echo "sudo $*" >> "$LOG"
exec env "$@"
""",
}


def run(tmp_path, *, installed=(), missing=(), uid=0, sudo=False, broken=False):
    """The script with stand-ins; (exit code, stdout, stderr, the stand-ins' log lines)."""
    fake, bin_ = tmp_path / "fake", tmp_path / "bin"
    fake.mkdir()
    bin_.mkdir()
    (fake / "installed").write_text("".join(f"{p}\n" for p in installed))
    (fake / "available").write_text("".join(f"{p}\n" for p in PACKAGES if p not in missing))
    (fake / "uid").write_text(f"{uid}\n")
    if broken:
        (fake / "broken").touch()
    log = tmp_path / "log"
    log.touch()
    for name, body in STANDINS.items():
        if name == "sudo" and not sudo:
            continue
        path = bin_ / name
        path.write_text(f"#!/bin/bash\n{body}")
        path.chmod(0o755)
    for tool in ("env", "grep", "seq", "cat", "tail"):
        (bin_ / tool).symlink_to(shutil.which(tool))
    env = {"PATH": str(bin_), "FAKE": str(fake), "LOG": str(log), "HOME": str(tmp_path)}
    done = subprocess.run(
        [shutil.which("bash"), str(SCRIPT)], capture_output=True, text=True, env=env, timeout=120
    )
    return done.returncode, done.stdout, done.stderr, log.read_text().splitlines()


def installs(log: list[str]) -> list[str]:
    return [line for line in log if line.startswith("apt-get install")]


def test_a_fresh_machine_gets_every_package_despite_long_outputs(tmp_path):
    code, out, err, log = run(tmp_path)
    assert code == 0, err
    (line,) = installs(log)
    assert line.split()[-len(PACKAGES) :] == PACKAGES
    assert "apt-get update -qq" in log
    assert "has no package" not in err
    assert f"installing Debian packages: {' '.join(PACKAGES)}" in out


def test_a_package_the_distribution_really_lacks_is_named_and_the_rest_installed(tmp_path):
    code, _out, err, log = run(tmp_path, missing=("libsimavr-dev",))
    assert code == 0
    assert err.strip() == (
        "this distribution has no package libsimavr-dev: the tests that need it are skipped"
    )
    (line,) = installs(log)
    assert "libsimavr-dev" not in line.split() and "simavr" in line.split()


def test_nothing_is_installed_or_updated_when_everything_is_there(tmp_path):
    code, out, err, log = run(tmp_path, installed=PACKAGES, uid=1000)
    assert code == 0 and out == "" and err == ""
    assert not [line for line in log if line.startswith(("apt-get", "sudo"))]


def test_without_root_it_installs_through_sudo(tmp_path):
    code, _out, err, log = run(tmp_path, installed=PACKAGES[:-1], uid=1000, sudo=True)
    assert code == 0, err
    assert any(line.startswith("sudo apt-get update") for line in log)
    assert any(
        line.startswith("sudo env DEBIAN_FRONTEND=noninteractive apt-get install") for line in log
    )
    assert installs(log)[0].split()[-1] == "openssl"


def test_without_root_and_without_sudo_it_says_so_once_and_goes_on(tmp_path):
    code, _out, err, log = run(tmp_path, installed=("python3",), uid=1000)
    assert code == 0
    (line,) = err.splitlines()
    assert line.startswith("not root and no sudo: cannot install python3-venv chromium")
    assert "skipped" in line
    assert not [x for x in log if x.startswith("apt-get")]


def test_a_failed_install_is_said_and_the_tests_go_on(tmp_path):
    code, _out, err, _log = run(tmp_path, broken=True)
    assert code == 0
    assert "E: Sub-process /usr/bin/dpkg returned an error code (1)" in err
    assert err.splitlines()[-1].startswith("installing python3 python3-venv chromium")
    assert err.splitlines()[-1].endswith("failed: the tests that need them are skipped")


@pytest.mark.skipif(shutil.which("apt-cache") is None, reason="not a Debian machine")
def test_the_real_apt_cache_output_is_read_whole_under_pipefail():
    """On this machine, the check agrees with apt-cache itself for a package it has."""
    done = subprocess.run(
        [
            shutil.which("bash"),
            "-c",
            f"set -euo pipefail; source <(sed -n '/^installed()/,/^}}/p;/^has_candidate()/,/^}}/p' {SCRIPT}); "
            "installed bash && echo INSTALLED",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.stdout.strip() == "INSTALLED", done.stderr
