"""Background jobs (scoring a run) in a worker thread, with progress, one at a time.

A job never runs on the event loop. Its thread runs at the priority of background work
(on Linux niceness is per thread): nice 10 while the control loop is real-time, else the
lowest, nice 19 (rolle.realtime.background_nice), so a person driving keeps the control
latency they had. Between steps a job calls `gate()`, which waits for as long as
`may_run()` says no (the car is driving autonomously: nothing may slow the model's
frame loop) and raises `Cancelled` once the runner closes. The web server polls
`get(job_id)`; nothing here knows about HTTP.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

from rolle import realtime
from rolle.errors import UserError

log = logging.getLogger("rolle.jobs")

KEEP = 8  # finished jobs remembered, newest first out last
PAUSE_POLL_S = 0.1


class JobBusy(Exception):
    """Another job is running; one at a time keeps the second core for the car."""


class Cancelled(Exception):
    """The runner is closing."""


@dataclass
class Job:
    id: str
    kind: str
    key: tuple
    may_run: Callable[[], bool]
    state: str = "running"  # running | done | error | cancelled
    progress: float = 0.0
    paused: bool = False
    result: dict | None = None
    error: str | None = None
    started: float = field(default_factory=time.time)
    finished: float | None = None
    detail: dict = field(default_factory=dict)  # a kind's own live fields (a training's loss)
    cancelled: bool = False
    _stop: threading.Event = field(default_factory=threading.Event)

    def report(self, done: int, total: int) -> None:
        self.progress = 1.0 if total <= 0 else min(1.0, done / total)

    def stopping(self) -> bool:
        """The runner is closing (work that waits on something else should give up)."""
        return self._stop.is_set()

    def gate(self) -> None:
        """Between two steps: wait while the job may not run; Cancelled when closing."""
        while not self._stop.is_set() and not self.may_run():
            self.paused = True
            self._stop.wait(PAUSE_POLL_S)
        self.paused = False
        if self._stop.is_set():
            raise Cancelled

    def as_dict(self) -> dict:
        body = {
            "job": self.id,
            "kind": self.kind,
            "state": self.state,
            "progress": round(self.progress, 4),
            "paused": self.paused,
        }
        body.update(self.detail)
        if self.result is not None:
            body["result"] = self.result
        if self.error is not None:
            body["error"] = self.error
        return body


class Jobs:
    def __init__(self, keep: int = KEEP) -> None:
        self.keep = keep
        self._jobs: OrderedDict[str, Job] = OrderedDict()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self.closed = False

    def start(
        self,
        kind: str,
        key: tuple,
        work: Callable[[Job], dict],
        may_run: Callable[[], bool] = lambda: True,
    ) -> Job:
        """Run `work(job)` in a new low-priority thread. The same `key` while it runs: that job.

        JobBusy if a different job is still running.
        """
        with self._lock:
            if self.closed:
                raise JobBusy("the daemon is stopping")
            for job in self._jobs.values():
                if job.state == "running":
                    if job.kind == kind and job.key == key:
                        return job
                    raise JobBusy(f"a {job.kind} job is running; wait for it to finish")
            job = Job(uuid.uuid4().hex[:12], kind, key, may_run)
            self._jobs[job.id] = job
            finished = [j for j in self._jobs.values() if j.state != "running"]
            for old in finished[: max(0, len(finished) - self.keep)]:
                del self._jobs[old.id]
            thread = threading.Thread(
                target=self._run, args=(job, work), name=f"job-{kind}-{job.id}", daemon=True
            )
            self._threads = [t for t in self._threads if t.is_alive()] + [thread]
        thread.start()
        return job

    def get(self, job_id: str) -> dict | None:
        with self._lock:
            job = self._jobs.get(job_id)
        return None if job is None else job.as_dict()

    def running(self, kind: str | None = None) -> dict | None:
        """The running job (of `kind`, if given), or None."""
        with self._lock:
            for job in self._jobs.values():
                if job.state == "running" and kind in (None, job.kind):
                    return job.as_dict()
        return None

    def cancel(self, job_id: str) -> dict | None:
        """Stop a running job at its next step (a finished one stays as it ended); None if unknown."""
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            return None
        if job.state == "running":
            job.cancelled = True
            job._stop.set()
        return job.as_dict()

    def _run(self, job: Job, work: Callable[[Job], dict]) -> None:
        _lower_priority(realtime.background_nice())  # decided as each job starts
        try:
            job.gate()
            result = work(job)
        except Cancelled:
            if job.cancelled:
                job.error, job.state = "cancelled", "cancelled"
            else:
                job.error, job.state = "stopped: the daemon is shutting down", "error"
        except UserError as exc:  # a model that does not load, a run that cannot be read
            job.error, job.state = str(exc), "error"
            if getattr(exc, "code", None):  # a Refused: programs act on its code
                job.detail["code"] = exc.code
        except Exception as exc:  # a bug: say so on the page and in the log, keep the car
            log.exception("%s job %s failed", job.kind, job.id)
            job.error, job.state = f"internal error: {type(exc).__name__}: {exc}", "error"
        else:
            job.result, job.progress, job.state = result, 1.0, "done"
        finally:
            job.paused = False
            job.finished = time.time()

    def close(self, timeout: float = 5.0) -> None:
        """Stop every job at its next step and wait for the threads."""
        with self._lock:
            self.closed = True
            jobs, threads = list(self._jobs.values()), list(self._threads)
        for job in jobs:
            job._stop.set()
        deadline = time.monotonic() + timeout
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))


def _lower_priority(nice: int) -> None:
    """This thread only (Linux niceness is per thread); elsewhere the process is left alone."""
    if nice <= 0 or not sys.platform.startswith("linux"):
        return
    try:
        tid = threading.get_native_id()
        current = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, max(current, nice))
    except OSError:
        pass
