"""A worker process that must not outlive the daemon that started it.

The daemon's children (a training, a model's sandbox, the run-log reader) are stopped by
the daemon when it ends cleanly. A daemon that is SIGKILLed or OOM-killed cannot do
that, so on Linux each child asks the kernel for SIGKILL when its parent dies
(PR_SET_PDEATHSIG). A child whose parent died before it asked exits at once.

A child started as a command (`python -m rolle train`) learns its parent's pid from
$ROLLE_PARENT_PID, set by `child_env`, and calls `die_with_parent` first thing. With
`child_env(idle=True)` ($ROLLE_CHILD_IDLE=1) it also takes Linux's SCHED_IDLE policy
before it starts any thread, as the run-log reader does: below nice 19, it runs only on a
core nobody else wants. (On the 2-core development machine the control latency's p99
while a training job ran was about 5 ms with either; what is left there is the cores'
shared caches and memory, which no policy changes: bench/train_job.py.)
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Mapping

ENV = "ROLLE_PARENT_PID"
IDLE_ENV = "ROLLE_CHILD_IDLE"
PR_SET_PDEATHSIG = 1


def child_env(environ: Mapping[str, str] = os.environ, idle: bool = False) -> dict[str, str]:
    """The environment for a child that is to die with this process (and, with `idle`,
    to run at the idle scheduling policy)."""
    env = {**environ, ENV: str(os.getpid())}
    if idle:
        env[IDLE_ENV] = "1"
    else:
        env.pop(IDLE_ENV, None)
    return env


def idle_priority() -> None:
    """SCHED_IDLE for this process and the threads it starts from now on (Linux; nice 19
    elsewhere, or where the policy is refused)."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        try:
            os.nice(19 - os.nice(0))
        except OSError:
            pass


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
    """`die_with_parent` for the parent $ROLLE_PARENT_PID names, if it names one; and
    `idle_priority` when $ROLLE_CHILD_IDLE asks for it."""
    value = environ.get(ENV, "").strip()
    if value.isdigit():
        die_with_parent(int(value))
    if environ.get(IDLE_ENV) == "1":
        idle_priority()
