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

Work that must give way to the car (the run-log reader, a scoring job, a training job)
asks `background_nice()` for its priority. While the loop holds SCHED_FIFO, the loop no
longer needs such work to be at the very bottom, so it runs at nice BACKGROUND_NICE: still
behind the camera and the model, but not starved by another program's busy loop (at
SCHED_IDLE the run view never loaded on a laptop that was compiling). Without the
real-time loop it keeps LOWEST_NICE, and a process SCHED_IDLE, which protects the loop's
latency the only way left (issue 26).
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger("rolle.realtime")

PRIORITY = 1
BACKGROUND_NICE = 10  # background work while the loop is real-time
LOWEST_NICE = 19  # and while it is not (a process: SCHED_IDLE as well)

_holders = 0  # threads of this process that hold the real-time priority through `take`
_holders_lock = threading.Lock()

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
    global _holders
    with _holders_lock:
        _holders += 1
    return saved


def give_back(saved: Saved | None) -> None:
    """The calling thread's policy as it was before `take`."""
    if saved is None:
        return
    global _holders
    try:
        os.sched_setscheduler(0, *saved)
    finally:
        with _holders_lock:
            _holders = max(0, _holders - 1)


def held() -> bool:
    """Whether a thread of this process holds the real-time priority (taken, not given back)."""
    return _holders > 0


def background_nice() -> int:
    """The niceness for work that must give way to the car, decided when it starts:
    BACKGROUND_NICE while the control loop is real-time, else LOWEST_NICE."""
    return BACKGROUND_NICE if held() else LOWEST_NICE
