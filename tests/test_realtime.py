"""The control loop's thread at SCHED_FIFO where the system allows it (rolle/realtime.py):
that thread only, never the threads and processes it starts, given back at the end."""

from __future__ import annotations

import asyncio
import json
import os
import resource
import subprocess
import sys
import threading

import pytest

from rolle import realtime

ROOT_USER = hasattr(os, "geteuid") and os.geteuid() == 0
linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux's policies")
allowed = pytest.mark.skipif(
    not (ROOT_USER or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 1),
    reason="real-time scheduling needs root, CAP_SYS_NICE or RLIMIT_RTPRIO >= 1 here",
)
unprivileged = pytest.mark.skipif(not ROOT_USER, reason="dropping to another user needs root")

# A child that asks for priority 1 and then 2, as the user `nobody` under RLIMIT_RTPRIO = argv[1]:
# the service's case (LimitRTPRIO=1, no capabilities).
ASK = """
import json, os, resource, sys
hard = resource.getrlimit(resource.RLIMIT_RTPRIO)[1]
resource.setrlimit(resource.RLIMIT_RTPRIO, (int(sys.argv[1]), hard))
from rolle import realtime
os.setgroups([]); os.setgid(65534); os.setuid(65534)
got = [realtime.take(p) is not None for p in (1, 2)]
print(json.dumps([got, os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK]))
"""


def policy(tid: int = 0) -> int:
    return os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK


def in_thread(fn):
    """fn() on a thread of its own, so that the test's thread keeps its policy."""
    out = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join(10)
    return out[0]


@linux
@allowed
def test_the_loop_thread_takes_fifo_priority_1_and_gives_it_back():
    def take_then_give_back():
        saved = realtime.take()
        during = (policy(), os.sched_getparam(0).sched_priority)
        realtime.give_back(saved)
        return saved is not None, during, policy()

    assert in_thread(take_then_give_back) == (True, (os.SCHED_FIFO, 1), os.SCHED_OTHER)


@linux
@allowed
def test_threads_and_processes_it_starts_run_at_normal_priority():
    def take_then_start():
        saved = realtime.take()
        child_thread = in_thread(policy)
        child = subprocess.run(
            [sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        realtime.give_back(saved)
        return child_thread, int(child)

    assert in_thread(take_then_start) == (os.SCHED_OTHER, os.SCHED_OTHER)


@linux
@allowed
def test_background_work_is_niced_10_while_the_loop_is_real_time_and_19_otherwise():
    def take_then_ask():
        before = (realtime.held(), realtime.background_nice())
        saved = realtime.take()
        during = (realtime.held(), realtime.background_nice())
        realtime.give_back(saved)
        return before, during, (realtime.held(), realtime.background_nice())

    assert in_thread(take_then_ask) == ((False, 19), (True, 10), (False, 19))


def test_a_refused_policy_leaves_background_work_at_the_lowest(monkeypatch):
    def refused(*_a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refused)
    assert realtime.take() is None
    assert not realtime.held() and realtime.background_nice() == realtime.LOWEST_NICE


@linux
@unprivileged
@pytest.mark.parametrize(("limit", "granted"), [(0, [False, False]), (1, [True, False])])
def test_an_unprivileged_daemon_gets_exactly_what_its_rtprio_limit_grants(limit, granted):
    hard = resource.getrlimit(resource.RLIMIT_RTPRIO)[1]
    if limit and hard != resource.RLIM_INFINITY and hard < limit:
        pytest.skip(
            f"this machine's hard RLIMIT_RTPRIO is {hard}, and raising it needs CAP_SYS_RESOURCE"
        )
    done = subprocess.run(
        [sys.executable, "-c", ASK, str(limit)],
        capture_output=True, text=True, timeout=30, cwd="/",
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    got, left = json.loads(done.stdout)
    # Refused, nothing changed; or priority 1 kept when 2 is refused.
    assert got == granted
    assert left == (os.SCHED_FIFO if limit else os.SCHED_OTHER)


def test_where_the_policy_is_refused_nothing_changes(monkeypatch):
    def refused(*_a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refused)
    assert realtime.take() is None
    realtime.give_back(None)  # nothing to give back


@linux
@allowed
async def test_the_daemon_runs_its_loop_at_fifo_and_its_helpers_normal(start_daemon):
    before = policy()
    async with start_daemon() as d:
        assert d.daemon.realtime and policy() == os.SCHED_FIFO
        loop = asyncio.get_running_loop()
        assert await loop.run_in_executor(d.daemon._camera_thread, policy) == os.SCHED_OTHER
        assert await asyncio.to_thread(policy) == os.SCHED_OTHER
    assert policy() == before and not d.daemon.realtime


@linux
async def test_realtime_false_keeps_the_loop_at_normal_priority(start_daemon):
    before = policy()
    async with start_daemon(hw={"realtime": False}) as d:
        assert not d.daemon.realtime and policy() == before


def test_the_service_unit_grants_priority_1_and_no_more():
    from rolle import service

    unit = service.render_unit("/home/pi/rolle.toml", "pi", command=["rolle"], workdir="/home/pi")
    assert "\nLimitRTPRIO=1\n" in unit and "\nRestrictRealtime=no\n" in unit
    assert "CAP_SYS_NICE" not in unit and "\nCapabilityBoundingSet=\n" in unit
