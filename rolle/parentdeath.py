"""A worker process that must not outlive the daemon that started it.

The daemon's children (a training, a model's sandbox, the run-log reader) are stopped by
the daemon when it ends cleanly. A daemon that is SIGKILLed or OOM-killed cannot do
that, so on Linux each child asks the kernel for SIGKILL when its parent dies
(PR_SET_PDEATHSIG). A child whose parent died before it asked exits at once.

A child started as a command (`python -m rolle train`) learns its parent's pid from
$ROLLE_PARENT_PID, set by `child_env`, and calls `die_with_parent` first thing.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Mapping

ENV = "ROLLE_PARENT_PID"
PR_SET_PDEATHSIG = 1


def child_env(environ: Mapping[str, str] = os.environ) -> dict[str, str]:
    """The environment for a child that is to die with this process."""
    return {**environ, ENV: str(os.getpid())}


def die_with_parent(parent: int) -> None:
    """SIGKILL for this process when `parent` ends (Linux); exit now if it has already."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent ended before the line above took effect
        os._exit(1)


def from_env(environ: Mapping[str, str] = os.environ) -> None:
    """`die_with_parent` for the parent $ROLLE_PARENT_PID names, if it names one."""
    value = environ.get(ENV, "").strip()
    if value.isdigit():
        die_with_parent(int(value))
