"""The control loop's thread at a real-time priority, where the system allows it.

A `drive` reaches the PCA9685 on the event loop's thread. Under Linux's fair scheduler
that thread waits its turn whenever every core is busy: in the simulator the renderer,
the model's process and the viewers' encoder all wake at each frame, and a drive that
arrives then waited up to a whole slice of theirs. That was the tail of the control
latency: p99 1.9-2.7 ms, against 0.75-1.0 ms with the loop at SCHED_FIFO
(bench/control_latency.py --sender-process, the README's row). A real-time thread runs as
soon as it wakes, ahead of every normal one, as robotics stacks run their control loops
(openpilot's controls).

Only the loop's thread takes it, at the lowest real-time priority (1), with
SCHED_RESET_ON_FORK: the threads and processes it starts afterwards (the camera's, the
thread pool, the model's sandbox, a training job) are normal ones again. The kernel keeps
5% of each second for normal threads even if the loop ever spun (sched_rt_runtime_us).

It is allowed to root, to CAP_SYS_NICE and under RLIMIT_RTPRIO >= 1 (the systemd unit
that `rolle install-service` writes sets `LimitRTPRIO=1`). Anywhere else the call is
refused and the daemon runs as before. `[hw] realtime = false` turns it off.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger("rolle.realtime")

PRIORITY = 1

Saved = tuple[int, os.sched_param]


def take(priority: int = PRIORITY) -> Saved | None:
    """SCHED_FIFO at `priority` for the calling thread, its children reset to normal.
    Returns what to give back to `give_back`, or None where it is not allowed (nothing
    changed)."""
    if not hasattr(os, "SCHED_FIFO"):
        return None
    saved = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except OSError as exc:
        log.debug("no real-time priority for the control loop: %s", exc)
        return None
    return saved


def give_back(saved: Saved | None) -> None:
    """The calling thread's policy as it was before `take`."""
    if saved is not None:
        os.sched_setscheduler(0, *saved)
