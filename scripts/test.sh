#!/usr/bin/env bash
# The README's test command: installs everything the test suite needs, then runs it.
# Extra arguments go to pytest. CI runs exactly this (.ci/run).
#
# System packages (Debian, Ubuntu), through apt-get as root or with sudo: Python's venv
# module, Chromium for the browser tests, the AVR toolchain and simavr for the Pilot
# firmware, systemd for systemd-analyze, Mosquitto for the MQTT bridge's tests, openssl
# for its TLS certificates. A package the distribution lacks, or one nobody here may
# install (not root, no sudo), is named, and the tests that need it are skipped: listed
# in one line at the end. With CI=true such a skip fails the run instead (tests/conftest.py).
#
# Python packages go into a virtual environment: $PYTHON's if set (a venv's python),
# else the active one ($VIRTUAL_ENV), else .venv/ in this clone, made here. Current
# Debian and Ubuntu refuse pip installs into their own Python (PEP 668), and the clone's
# .venv/ is the same one the README's first command makes.
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/system_packages.sh

if [ -n "${PYTHON:-}" ]; then
  PY=$PYTHON
elif [ -n "${VIRTUAL_ENV:-}" ]; then
  PY=$VIRTUAL_ENV/bin/python
else
  [ -x .venv/bin/python ] || python3 -m venv .venv
  PY=.venv/bin/python
fi
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "RollE needs Python 3.11 or newer; $PY is $("$PY" -V 2>&1)" >&2
  exit 2
fi
PIP=("$PY" -m pip install --quiet --disable-pip-version-check)

# PyTorch for the training tests: the CPU build from PyTorch's own index (a bare "torch"
# on Linux would pull several GB of CUDA); if that index does not answer within seconds,
# a CPU build from the configured index, else a stop that says how to get one
# (scripts/install_torch.py). A torch that is already there stays.
if ! "$PY" -c "import torch" 2>/dev/null; then
  "$PY" scripts/install_torch.py
fi
"${PIP[@]}" -e ".[dev,train]"
"$PY" -m ruff check rolle tests bench
# Types: the car, the hardware and the data work ([tool.mypy] in pyproject.toml).
"$PY" -m mypy
exec "$PY" -m pytest -q "$@"
