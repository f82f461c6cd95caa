#!/usr/bin/env bash
# The Debian (or Ubuntu) packages the test suite needs, installed when they are missing:
# scripts/test.sh runs this first. Through apt-get as root, else with sudo; neither, or
# a package the distribution lacks, is said in one line, and the tests that need it are
# skipped (tests/conftest.py lists them at the end; with CI=true they fail instead).
# Not Debian (no apt-get): nothing to do here. tests/test_system_packages.py runs this
# against stand-ins for dpkg-query, apt-cache and apt-get.
set -euo pipefail

APT_PACKAGES=(python3 python3-venv chromium gcc-avr avr-libc arduino-core-avr simavr libsimavr-dev systemd make gcc mosquitto openssl)

# No pipes into `grep -q` here: under pipefail, grep's early exit kills the writer with
# SIGPIPE and the whole test fails (every package looked missing). Outputs are captured.
installed() {
  local status
  status=$(dpkg-query -W -f='${Status}\n' "$1" 2>/dev/null) || return 1
  [[ $status == *"install ok installed"* ]]
}
has_candidate() {
  local policy
  policy=$(apt-cache policy "$1" 2>/dev/null) || return 1
  [[ $policy =~ Candidate:\ [^\(] ]]
}

if command -v apt-get >/dev/null 2>&1 && command -v dpkg-query >/dev/null 2>&1; then
  missing=()
  for pkg in "${APT_PACKAGES[@]}"; do
    installed "$pkg" || missing+=("$pkg")
  done
  SUDO=()
  if [ ${#missing[@]} -gt 0 ] && [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then
      SUDO=(sudo)
    else
      echo "not root and no sudo: cannot install ${missing[*]}; the tests that need them are skipped (listed at the end)" >&2
      missing=()
    fi
  fi
  if [ ${#missing[@]} -gt 0 ]; then
    "${SUDO[@]}" apt-get update -qq || echo "apt-get update failed: the package lists may be old" >&2
    found=()
    for pkg in "${missing[@]}"; do
      if has_candidate "$pkg"; then
        found+=("$pkg")
      else
        echo "this distribution has no package $pkg: the tests that need it are skipped" >&2
      fi
    done
    if [ ${#found[@]} -gt 0 ]; then
      echo "installing Debian packages: ${found[*]}"
      if ! log=$("${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${found[@]}" 2>&1); then
        printf '%s\n' "$log" | tail -n 20 >&2
        echo "installing ${found[*]} failed: the tests that need them are skipped" >&2
      fi
    fi
  fi
fi
