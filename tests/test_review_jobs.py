"""The job runner: work in a low-priority thread, progress, one job at a time, paused while driving."""

from __future__ import annotations

import os
import sys
import threading
import time

import pytest

from rolle import realtime
from rolle.errors import UserError
from rolle.jobs import JobBusy, Jobs


def wait_for(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.01)


def stepper(steps: int, release: threading.Event | None = None, seen: dict | None = None):
    """Work of `steps` steps that reports progress; waits for `release` before finishing."""

    def work(job):
        if seen is not None:
            seen["thread"] = threading.current_thread()
            if sys.platform.startswith("linux"):
                seen["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        for i in range(steps):
            job.gate()
            job.report(i + 1, steps)
            if seen is not None:
                seen["steps"] = i + 1
        if release is not None:
            release.wait(10)
        return {"steps": steps}

    return work


def test_a_job_runs_in_its_own_thread_and_ends_done_with_its_result():
    jobs, seen = Jobs(), {}
    job = jobs.start("score", ("run", "m.onnx"), stepper(4, seen=seen))
    wait_for(lambda: jobs.get(job.id)["state"] != "running")
    body = jobs.get(job.id)
    assert body == {
        "job": job.id,
        "kind": "score",
        "state": "done",
        "progress": 1.0,
        "paused": False,
        "result": {"steps": 4},
    }
    assert seen["thread"] is not threading.current_thread()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
@pytest.mark.parametrize(("loop_realtime", "nice"), [(False, 19), (True, 10)])
def test_the_job_thread_runs_at_the_background_priority_and_the_caller_keeps_its_own(
    monkeypatch, loop_realtime, nice
):
    # the lowest beside a normal control loop; nice 10 beside a real-time one
    monkeypatch.setattr(realtime, "held", lambda: loop_realtime)
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    jobs, seen = Jobs(), {}
    job = jobs.start("score", ("r",), stepper(1, seen=seen))
    wait_for(lambda: jobs.get(job.id)["state"] == "done")
    assert seen["nice"] == nice
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine


def test_progress_is_visible_while_the_job_runs():
    release = threading.Event()
    jobs = Jobs()
    job = jobs.start("score", ("r",), stepper(4, release))
    wait_for(lambda: jobs.get(job.id)["progress"] == 1.0)
    assert jobs.get(job.id)["state"] == "running" and "result" not in jobs.get(job.id)
    release.set()
    wait_for(lambda: jobs.get(job.id)["state"] == "done")


def test_the_same_job_asked_again_while_it_runs_is_that_job_and_another_is_busy():
    release = threading.Event()
    jobs = Jobs()
    first = jobs.start("score", ("r", "m"), stepper(1, release))
    assert jobs.start("score", ("r", "m"), stepper(1)) is first
    with pytest.raises(JobBusy, match="a score job is running"):
        jobs.start("score", ("other", "m"), stepper(1))
    release.set()
    wait_for(lambda: jobs.get(first.id)["state"] == "done")
    second = jobs.start("score", ("other", "m"), stepper(1))
    assert second.id != first.id


def test_a_job_waits_while_it_may_not_run_and_carries_on_when_it_may():
    allowed = threading.Event()
    jobs, seen = Jobs(), {"steps": 0}
    job = jobs.start("score", ("r",), stepper(3, seen=seen), may_run=allowed.is_set)
    wait_for(lambda: jobs.get(job.id)["paused"])
    time.sleep(0.3)
    assert seen["steps"] == 0 and jobs.get(job.id)["state"] == "running"
    allowed.set()
    wait_for(lambda: jobs.get(job.id)["state"] == "done")
    assert seen["steps"] == 3 and jobs.get(job.id)["paused"] is False


def test_a_user_error_ends_the_job_with_its_message():
    def work(job):
        raise UserError("m.onnx is not a valid ONNX file")

    jobs = Jobs()
    job = jobs.start("score", ("r",), work)
    wait_for(lambda: jobs.get(job.id)["state"] != "running")
    assert jobs.get(job.id)["state"] == "error"
    assert jobs.get(job.id)["error"] == "m.onnx is not a valid ONNX file"


def test_a_bug_in_a_job_is_an_error_state_not_a_dead_daemon():
    def work(job):
        return 1 / 0

    jobs = Jobs()
    job = jobs.start("score", ("r",), work)
    wait_for(lambda: jobs.get(job.id)["state"] != "running")
    assert jobs.get(job.id)["error"].startswith("internal error: ZeroDivisionError")
    assert jobs.start("score", ("r",), stepper(1)).id != job.id  # the runner still works


def test_closing_stops_a_paused_job_and_refuses_new_ones():
    jobs = Jobs()
    job = jobs.start("score", ("r",), stepper(3), may_run=lambda: False)
    wait_for(lambda: jobs.get(job.id)["paused"])
    jobs.close()
    assert jobs.get(job.id)["state"] == "error" and "shutting down" in jobs.get(job.id)["error"]
    with pytest.raises(JobBusy):
        jobs.start("score", ("r",), stepper(1))


def test_only_the_newest_finished_jobs_are_kept():
    jobs = Jobs(keep=2)
    ids = []
    for i in range(4):
        job = jobs.start("score", (i,), stepper(1))
        wait_for(lambda job=job: jobs.get(job.id)["state"] == "done")
        ids.append(job.id)
    assert [jobs.get(i) is not None for i in ids] == [False, True, True, True]
