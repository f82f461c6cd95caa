"""Issue 26, finding 3: reading long run logs cannot starve the car.

Before: logs were parsed in the daemon's own threads (holding the interpreter's lock
against the drive loop), any number at once, even while the car drove autonomously,
into a cache that counted runs, not bytes; six clients reading long logs took inference
from 3 to 441 ms and stopped an autonomous car (`camera_failed`). Now the parsing (and
a run's details) runs in one child process at the lowest CPU priority within a CPU
share, stopped while the car drives autonomously, and the results are kept within a
budget of bytes.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import signal
from pathlib import Path

import aiohttp
import pytest
from helpers import wait_until
from test_autopilot import keep_alive

from rolle import server
from rolle.train.synthetic import write_road_run

HEADER = "frame,timestamp,image,steering,throttle,mode,predicted\n"


def long_log(data_dir: Path, run_id: str, frames: int) -> Path:
    """A run folder whose log has `frames` rows (its images are not needed to read it)."""
    run_dir = data_dir / "runs" / run_id
    (run_dir / "images").mkdir(parents=True)
    rows = (
        f"{i},{1.7e9 + i / 32:.6f},images/{i:06d}.jpg,{(i % 200) / 100 - 1:.6f},0.300000,manual,"
        for i in range(frames)
    )
    (run_dir / "driving_log.csv").write_text(HEADER + "\n".join(rows) + "\n")
    (run_dir / "run.json").write_text(json.dumps({"id": run_id, "ended": "x", "frames": frames}))
    return run_dir


@contextlib.asynccontextmanager
async def autonomous(d):
    """The simulator's shipped model drives; the pilot's heartbeat keeps it going.

    Not before the camera's first frame: a daemon just started may still be building its
    world (seconds on a busy machine), and the failsafe rightly ends autonomous mode at once."""
    ws = await d.ws()
    async with asyncio.timeout(60):
        while (await ws.receive()).type != aiohttp.WSMsgType.BINARY:
            pass
    await ws.send_json({"type": "mode", "mode": "autonomous"})
    stop = asyncio.Event()
    alive = asyncio.create_task(keep_alive(ws, stop))
    await wait_until(lambda: d.car.mode == "autonomous")
    try:
        yield ws
    finally:
        stop.set()
        await alive
        await ws.close()
    await wait_until(lambda: d.car.mode == "manual")


def reader(d):
    return d.daemon.web_app[server.READER]


async def get(d, path, **headers):
    async with d.session.get(d.url + path, headers={**d.headers, **headers}) as r:
        return r.status, r.headers, await r.read()


def stopped(pid: int) -> bool:
    """Stopped, or about to be: a SIGSTOP waits until the kernel next runs the process,
    and one at the lowest priority on a busy machine may wait a while."""
    with open(f"/proc/{pid}/status") as f:
        status = dict(line.split(":", 1) for line in f)
    pending = int(status["ShdPnd"], 16) | int(status["SigPnd"], 16)
    return status["State"].split()[0] == "T" or bool(pending & 1 << (signal.SIGSTOP - 1))


@pytest.mark.parametrize("realtime", [True, False])
async def test_logs_are_parsed_in_a_child_process_at_the_background_priority(
    start_daemon, realtime
):
    # Below the car's threads either way: nice 10 beside a real-time control loop, where a
    # busy machine must not starve the run view; SCHED_IDLE beside a normal one.
    async with start_daemon(hw={"realtime": realtime}) as daemon:
        long_log(daemon.daemon.data_dir, "long", 2000)
        status, headers, body = await get(daemon, "/api/runs/long/log")
        assert status == 200
        assert json.loads(body)["frame"] == list(range(2000))
        pid = reader(daemon).pid
        assert pid is not None and pid != os.getpid()
        if daemon.daemon.realtime:
            assert (os.sched_getscheduler(pid), os.getpriority(os.PRIO_PROCESS, pid)) == (
                os.SCHED_OTHER,
                10,
            )
        else:
            assert os.sched_getscheduler(pid) == os.SCHED_IDLE


async def test_the_log_answer_keeps_its_format_gzip_or_not(daemon):
    run_dir = write_road_run(daemon.daemon.data_dir, 30, seed=2, run_id="road").path
    _s, zh, zipped = await get(daemon, "/api/runs/road/log", **{"Accept-Encoding": "gzip"})
    _s, ph, plain = await get(daemon, "/api/runs/road/log", **{"Accept-Encoding": "identity"})
    assert zh["Content-Encoding"] == "gzip" and "Content-Encoding" not in ph
    assert int(ph["Content-Length"]) == len(plain)
    cols = json.loads(plain)
    assert json.loads(zipped) == cols  # the client took the gzip off
    assert set(cols) == {"frame", "timestamp", "steering", "throttle", "mode"}
    rows = (run_dir / "driving_log.csv").read_text().splitlines()[1:]
    assert cols["steering"] == [float(r.split(",")[3]) for r in rows]
    async with daemon.session.head(daemon.url + "/api/runs/road/log", headers=daemon.headers) as r:
        assert r.status == 200 and int(r.headers["Content-Length"]) == int(zh["Content-Length"])
    assert (await get(daemon, "/api/runs/road/log"))[0] == 200  # the connection still works


async def test_a_log_is_not_parsed_while_the_car_drives_autonomously(daemon):
    long_log(daemon.daemon.data_dir, "long", 2000)
    async with autonomous(daemon):
        status, headers, body = await get(daemon, "/api/runs/long/log")
        assert status == 503 and json.loads(body)["code"] == "busy"
        assert "autonomous" in json.loads(body)["error"]
        assert int(headers["Retry-After"]) > 0
        status, _h, body = await get(daemon, "/api/runs/long")  # its details: the same
        assert status == 503 and json.loads(body)["code"] == "busy"
    status, _h, body = await get(daemon, "/api/runs/long/log")
    assert status == 200 and len(json.loads(body)["frame"]) == 2000


async def test_a_log_read_before_autonomous_mode_is_still_served_from_the_cache(daemon):
    long_log(daemon.daemon.data_dir, "long", 500)
    assert (await get(daemon, "/api/runs/long/log"))[0] == 200
    assert (await get(daemon, "/api/runs/long"))[0] == 200
    async with autonomous(daemon):
        assert (await get(daemon, "/api/runs/long/log"))[0] == 200
        assert (await get(daemon, "/api/runs/long/frames/0"))[0] == 404  # no image: not a 503
        assert (await get(daemon, "/api/runs/long"))[0] == 200


@contextlib.asynccontextmanager
async def reading_slowly(start_daemon):
    """A daemon whose reader has 5% of a core and no burst, and a long log's read under
    way (a few seconds of it): yields the daemon and the pending answer."""
    async with start_daemon(server={"log_reader_cpu_share": 0.05}) as d:
        r = reader(d)
        r.limits = dataclasses.replace(r.limits, burst_s=0.0)  # before its child starts
        long_log(d.daemon.data_dir, "long", 20_000)
        asking = asyncio.ensure_future(get(d, "/api/runs/long/log"))
        await wait_until(lambda: r.pid is not None, timeout=10)
        yield d, asking


async def test_the_reader_stops_while_the_car_drives_autonomously_and_finishes_after(
    start_daemon,
):
    async with reading_slowly(start_daemon) as (d, first):
        async with autonomous(d):
            status, _h, _b = await first  # the asker is told at once, the work is kept
            assert status == 503
            await wait_until(lambda: reader(d).paused, timeout=3)
            assert stopped(reader(d).pid)  # it takes no CPU at all
        await wait_until(lambda: not reader(d).paused, timeout=3)
        assert not stopped(reader(d).pid)
        await wait_until(lambda: len(reader(d).cache) == 1, timeout=60)  # parsed, kept
        status, _h, body = await get(d, "/api/runs/long/log")
        assert status == 200 and len(json.loads(body)["frame"]) == 20_000


async def test_the_cache_holds_a_budget_of_bytes_not_of_runs(start_daemon):
    async with start_daemon(server={"log_cache_mb": 0.5}) as d:
        for k in range(6):
            long_log(d.daemon.data_dir, f"run{k}", 8000)
            assert (await get(d, f"/api/runs/run{k}/log"))[0] == 200
        cache = reader(d).cache
        assert 0 < cache.nbytes <= 0.5 * 1024 * 1024
        assert len(cache) < 6


async def test_a_reader_that_dies_fails_its_request_and_the_next_one_starts_afresh(
    start_daemon,
):
    async with reading_slowly(start_daemon) as (d, asking):
        first = reader(d).pid
        os.kill(first, signal.SIGKILL)  # what the OOM killer would do
        status, _h, body = await asking
        assert status == 503 and json.loads(body)["code"] == "busy"
        long_log(d.daemon.data_dir, "short", 50)
        status, _h, body = await get(d, "/api/runs/short/log")
        assert status == 200 and len(json.loads(body)["frame"]) == 50
        assert reader(d).pid not in (None, first)


async def test_a_log_too_large_for_the_readers_memory_gives_empty_columns_and_why(
    start_daemon,
):
    async with start_daemon(server={"log_reader_memory_mb": 32, "log_reader_cpu_share": 1.0}) as d:
        long_log(d.daemon.data_dir, "huge", 400_000)
        status, _h, body = await get(d, "/api/runs/huge/log")
        answer = json.loads(body)
        assert status == 200 and answer["frame"] == []
        assert "log_reader_memory_mb" in answer["error"]
        assert d.car.mode == "manual"  # the daemon never noticed
        assert (await d.status())["fault"] is None


async def test_frames_and_exclusions_use_the_readers_index(daemon):
    write_road_run(daemon.daemon.data_dir, 12, seed=1, run_id="road")
    status, headers, jpeg = await get(daemon, "/api/runs/road/frames/3")
    assert status == 200 and jpeg[:2] == b"\xff\xd8"
    assert (await get(daemon, "/api/runs/road/frames/12"))[0] == 404
    async with daemon.session.put(
        daemon.url + "/api/runs/road/excluded", json={"ranges": [[0, 3]]}, headers=daemon.headers
    ) as r:
        assert r.status == 200 and (await r.json())["kept_frames"] == 8


def test_the_byte_cache_drops_the_least_recently_used_first():
    from rolle.readers import ByteCache

    cache = ByteCache(100)
    cache.put("a", 1, "A", 40)
    cache.put("b", 1, "B", 40)
    assert cache.get("a", 1) == "A"  # now b is the oldest
    cache.put("c", 1, "C", 40)
    assert cache.get("b", 1) is None and cache.get("a", 1) == "A" and cache.get("c", 1) == "C"
    assert cache.nbytes == 80
    assert cache.get("a", 2) is None  # another key: the file changed
    cache.put("big", 1, "X", 101)  # bigger than the whole budget: not kept
    assert cache.get("big", 1) is None and cache.nbytes <= 100


def test_the_cpu_budget_allows_a_burst_then_holds_the_process_to_its_share():
    from rolle.readers import CpuShare

    t = {"cpu": 0.0, "wall": 0.0}
    sleeps = []

    def sleep(s):
        sleeps.append(s)
        t["wall"] += s

    gate = CpuShare(0.5, burst_s=1.0, clock=lambda: t["cpu"], wall=lambda: t["wall"], sleep=sleep)

    def work(seconds):  # a slice of work at full speed, then the gate
        t["cpu"] += seconds
        t["wall"] += seconds
        gate()

    work(0.8)  # within the burst: no pause
    assert sleeps == []
    work(1.0)  # 0.2 left + 0.5 refilled - 1.0: 0.3 s over, made good at half a core
    assert sleeps == [pytest.approx(0.6)]
    cpu, wall = t["cpu"], t["wall"]
    for _ in range(20):  # a stream of work, the bucket empty: half a core
        work(0.1)
    assert (t["cpu"] - cpu) / (t["wall"] - wall) == pytest.approx(0.5)
    t["wall"] += 60  # a rest fills the bucket, no more than the burst
    sleeps.clear()
    work(1.0)
    assert sleeps == []


def test_a_full_share_never_sleeps():
    from rolle.readers import CpuShare

    t = [0.0]
    sleeps = []
    gate = CpuShare(1.0, burst_s=0.0, clock=lambda: t[0], wall=lambda: 0.0, sleep=sleeps.append)
    t[0] = 5.0
    gate()
    assert sleeps == []


def test_one_request_may_not_use_more_than_its_cpu_limit():
    from rolle import readers
    from rolle.readers import CpuShare

    times = iter([0.0, 0.0, readers.MAX_TASK_CPU_S + 1]).__next__
    gate = CpuShare(1.0, clock=times, wall=lambda: 0.0, sleep=lambda s: None)
    gate.start()
    with pytest.raises(TimeoutError):
        gate()


async def test_log_bodies_go_out_at_the_send_rate_in_all_after_a_burst():
    from rolle.readers import SendRate

    t = [0.0]

    async def sleep(s):
        t[0] += s

    rate = SendRate(1000.0, burst=500.0, clock=lambda: t[0], sleep=sleep)
    await rate.take(400)  # within the burst: at once
    assert t[0] == 0.0
    for _ in range(10):  # then 1,000 bytes a second, whoever takes them
        await rate.take(100)
    assert t[0] == pytest.approx(0.9)
    await rate.take(5000)  # a piece larger than the burst goes once the bucket is full
    assert t[0] == pytest.approx(0.9 + 0.5)


async def test_a_slow_log_body_arrives_whole(daemon):
    """Sent at the shared rate, in pieces: the answer is the same bytes."""
    long_log(daemon.daemon.data_dir, "long", 30_000)
    status, headers, body = await get(
        daemon, "/api/runs/long/log", **{"Accept-Encoding": "identity"}
    )
    assert status == 200 and int(headers["Content-Length"]) == len(body)
    assert json.loads(body)["frame"] == list(range(30_000))
