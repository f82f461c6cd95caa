"""The sandbox process: one model, loaded and run here and nowhere else.

    python -m rolle.sandbox.worker SPEC_JSON

Started by `rolle.sandbox.client` with three inherited descriptors (the request pipe,
the reply pipe, the shared buffer). In order, before the model is opened:

1. it dies with the daemon (PR_SET_PDEATHSIG), is the kernel's first choice if memory
   runs out (oom_score_adj 1000), ignores SIGINT and SIGTERM (its life is the daemon's
   to end), and takes the niceness asked for (a scoring job's: rolle.realtime.background_nice);
2. after its imports, it may map only `memory_mb` more (RLIMIT_AS): a model that asks
   for more gets an allocation error here, never memory from the daemon;
3. it validates the model (the all-zero input and camera-like frames) within
   `timeout_s` by the clock, and sends the validator's report.

Then it answers requests until its request pipe closes. Each gets `cpu_s` of CPU time
per frame (ITIMER_PROF, whose signal ends the process): a model that loops is ended by
the kernel even if the daemon were too busy to notice. A memory error is fatal: the
worker says so and exits, since onnxruntime's state after one is not to be trusted.
"""

from __future__ import annotations

import json
import os
import signal
import sys


def _die_with_parent(parent: int) -> None:
    """Linux: SIGKILL when the process (thread) that started us ends; elsewhere the
    closed request pipe ends us instead, once the model answers."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the daemon ended before the line above
        os._exit(0)


def _harden(spec: dict) -> None:
    _die_with_parent(spec["parent"])
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        with open("/proc/self/oom_score_adj", "w") as f:
            f.write("1000")
    except OSError:
        pass
    if spec.get("nice"):  # a niceness to be at, not to add: the parent may be niced already
        os.nice(max(0, min(int(spec["nice"]), 19) - os.nice(0)))


def main() -> int:
    spec = json.loads(sys.argv[1])
    _harden(spec)
    from rolle.sandbox.serve import Worker  # numpy, onnxruntime and OpenCV, at last

    worker = Worker(spec)
    if not worker.start(spec):
        return 0
    return worker.serve()


if __name__ == "__main__":
    sys.exit(main())
