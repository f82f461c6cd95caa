"""A worker process that must not outlive the daemon that started it.

The daemon's children (a training, a model's sandbox, the run-log reader) are stopped by
the daemon when it ends cleanly. A daemon that is SIGKILLed or OOM-killed cannot do
that, so on Linux each child asks the kernel for SIGKILL when its parent dies
(PR_SET_PDEATHSIG). A child whose parent died before it asked exits at once.

A child started as a command (`python -m rolle train`) learns its parent's pid from
$ROLLE_PARENT_PID, set by `child_env`, and calls `die_with_parent` first thing. With
`child_env(background=True)` ($ROLLE_CHILD_NICE) it also takes the priority of work that
must give way to the car, before it starts any thread: `rolle.realtime.background_nice()`,
decided by the parent when it starts the child. That is nice 10 while the daemon's control
loop runs at SCHED_FIFO, and SCHED_IDLE (below nice 19: it runs only on a core nobody
else wants) where it does not (`background_priority`).
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Mapping

from rolle import realtime

ENV = "ROLLE_PARENT_PID"
NICE_ENV = "ROLLE_CHILD_NICE"
PR_SET_PDEATHSIG = 1


def child_env(environ: Mapping[str, str] = os.environ, background: bool = False) -> dict[str, str]:
    """The environment for a child that is to die with this process (and, with
    `background`, to run at the priority of background work: `background_priority`)."""
    env = {**environ, ENV: str(os.getpid())}
    if background:
        env[NICE_ENV] = str(realtime.background_nice())
    else:
        env.pop(NICE_ENV, None)
    return env


def background_priority(nice: int) -> None:
    """This process, and the threads it starts from now on, at `nice` or lower priority:
    at realtime.LOWEST_NICE, Linux's SCHED_IDLE (nice 19 elsewhere, or where the policy
    is refused). A priority already lower is kept."""
    if nice >= realtime.LOWEST_NICE:
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            return
        except (AttributeError, OSError):
            pass
    try:
        os.nice(max(0, min(nice, realtime.LOWEST_NICE) - os.nice(0)))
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
    `background_priority` at the niceness $ROLLE_CHILD_NICE names, if it names one."""
    value = environ.get(ENV, "").strip()
    if value.isdigit():
        die_with_parent(int(value))
    nice = environ.get(NICE_ENV, "").strip()
    if nice.isdigit():
        background_priority(int(nice))
