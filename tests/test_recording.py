"""Recording: crash-safe runs at camera rate, the runs API, zip download, replay."""

import asyncio
import csv
import errno
import io
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import aiohttp
import numpy as np
import pytest
from conftest import TOKEN, daemon_config, next_json, running
from helpers import wait_until

from rolle.config import Config
from rolle.pipeline import runstore
from rolle.pipeline.replay import ReplayCamera
from rolle.pipeline.runreader import CSV_HEADER, RunError, open_run
from rolle.pipeline.runwriter import RunWriter, run_meta
from rolle.recording import Recorder

HEADER = "frame,timestamp,image,steering,throttle,mode,predicted,predicted_throttle"
HEADER_V2 = "frame,timestamp,image,steering,throttle,mode,predicted"  # before predicted_throttle
HEADER_V1 = "frame,timestamp,image,steering,throttle,mode"  # runs recorded before `predicted`


def read_rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "driving_log.csv", newline="") as f:
        return list(csv.DictReader(f))


async def record_while_driving(d, commands, per_command_s=0.4):
    ws = await d.ws()
    # A new pilot after a failsafe starts from a centred throttle, as the page does.
    await ws.send_json({"type": "drive", "steering": commands[0][0], "throttle": 0.0})
    await ws.send_json({"type": "drive", "steering": commands[0][0], "throttle": commands[0][1]})
    await wait_until(lambda: d.car.wheels.steering.value == commands[0][0])
    await ws.send_json({"type": "record", "on": True})
    on = await next_json(ws, "recording")
    assert on["on"] is True
    run_id = on["run"]
    for steering, throttle in commands:
        end = asyncio.get_running_loop().time() + per_command_s
        while asyncio.get_running_loop().time() < end:
            await ws.send_json({"type": "drive", "steering": steering, "throttle": throttle})
            await asyncio.sleep(0.05)
    await ws.send_json({"type": "record", "on": False})
    off = await next_json(ws, "recording")
    assert off["on"] is False
    await wait_until(lambda: not d.daemon.recorder.busy(run_id), timeout=10)
    await ws.close()
    return run_id


async def test_recorded_rows_match_images_and_commands(daemon):
    commands = [(0.5, 0.2), (-0.5, 0.4), (0.0, 0.0)]
    run_id = await record_while_driving(daemon, commands)
    run_dir = daemon.daemon.data_dir / "runs" / run_id
    assert (run_dir / "driving_log.csv").read_text().splitlines()[0] == HEADER
    rows = read_rows(run_dir)
    assert len(rows) >= 20  # ~1.2 s at the camera's rate
    images = sorted(p.name for p in (run_dir / "images").iterdir())
    assert images == [Path(r["image"]).name for r in rows]
    assert [int(r["frame"]) for r in rows] == list(range(len(rows)))
    assert all(r["image"] == f"images/{int(r['frame']):06d}.jpg" for r in rows)
    ts = [float(r["timestamp"]) for r in rows]
    assert all(b > a for a, b in zip(ts, ts[1:], strict=False))
    assert abs(ts[0] - time.time()) < 30
    seen = {(float(r["steering"]), float(r["throttle"])) for r in rows}
    assert {(0.5, 0.2), (-0.5, 0.4)} <= seen  # the commands in force at capture
    assert {r["mode"] for r in rows} == {"manual"}
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["frames"] == len(rows) and meta["interrupted"] is False
    assert meta["camera"]["rotation_applied_deg"] == 0
    assert meta["calibration"]["steering"]["center_us"] == 1500
    assert meta["software"]["name"] == "rolle"


async def test_status_and_telemetry_say_recording(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "record", "on": True})
    run_id = (await next_json(ws, "recording"))["run"]
    st = await daemon.status()
    assert st["recording"] is True and st["run"] == run_id
    for _ in range(10):
        t = await next_json(ws, "telemetry")
        if t["recording"]:
            break
    assert t["run"] == run_id
    await ws.send_json({"type": "record", "on": False})
    await next_json(ws, "recording")
    st = await daemon.status()
    assert st["recording"] is False and st["run"] is None
    await ws.close()


async def test_runs_api_lists_details_zips_and_deletes(daemon):
    first = await record_while_driving(daemon, [(-0.8, 0.1)], 0.3)
    await asyncio.sleep(1.1)  # run ids have one-second resolution
    second = await record_while_driving(daemon, [(0.3, 0.1)], 0.3)
    s, h, url = daemon.session, daemon.headers, daemon.url
    async with s.get(f"{url}/api/runs", headers=h) as r:
        runs = await r.json()
    assert [run["id"] for run in runs] == [second, first]  # newest first
    assert {"id", "frames", "started", "duration_s", "bytes"} <= set(runs[0])
    assert runs[0]["frames"] > 0 and runs[0]["bytes"] > 0
    async with s.get(f"{url}/api/runs/{first}", headers=h) as r:
        info = await r.json()
    hist = info["histogram"]
    assert len(hist["counts"]) == 21 and sum(hist["counts"]) == info["frames"]
    assert hist["counts"][2] == info["frames"]  # all at -0.8: the bin [-0.81, -0.71)
    async with s.get(f"{url}/api/runs/{first}/zip", headers=h) as r:
        assert r.status == 200
        assert r.headers["Content-Disposition"] == f'attachment; filename="{first}.zip"'
        body = await r.read()
    run_dir = daemon.daemon.data_dir / "runs" / first
    with zipfile.ZipFile(io.BytesIO(body)) as zf:
        assert zf.testzip() is None
        names = set(zf.namelist())
        on_disk = {
            f"{first}/{p.relative_to(run_dir).as_posix()}"
            for p in run_dir.rglob("*")
            if p.is_file()
        }
        assert names == on_disk
        for name in names:
            assert zf.read(name) == (run_dir / name.split("/", 1)[1]).read_bytes()
    async with s.delete(f"{url}/api/runs/{first}", headers=h) as r:
        assert r.status == 200
    assert not run_dir.exists()
    async with s.get(f"{url}/api/runs/{first}", headers=h) as r:
        assert r.status == 404


async def test_downloaded_zip_reads_back_through_the_run_reader(daemon, tmp_path):
    run_id = await record_while_driving(daemon, [(0.25, 0.1)], 0.3)
    async with daemon.session.get(
        f"{daemon.url}/api/runs/{run_id}/zip", headers=daemon.headers
    ) as r:
        (tmp_path / "run.zip").write_bytes(await r.read())
    with (
        open_run(tmp_path / "run.zip") as run,
        open_run(daemon.daemon.data_dir / "runs" / run_id) as folder,
    ):
        assert run.id == run_id
        assert run.samples == folder.samples
        assert np.array_equal(run.load_image(run.samples[0]), folder.load_image(folder.samples[0]))


async def test_delete_while_recording_is_409(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "record", "on": True})
    run_id = (await next_json(ws, "recording"))["run"]
    async with daemon.session.delete(
        f"{daemon.url}/api/runs/{run_id}", headers=daemon.headers
    ) as r:
        assert r.status == 409
    assert (daemon.daemon.data_dir / "runs" / run_id).is_dir()
    await ws.send_json({"type": "record", "on": False})
    await ws.close()


@pytest.mark.parametrize(
    "path",
    [
        "..",
        "%2e%2e",
        "..%2f..%2fetc",
        "%2e%2e%2f%2e%2e%2fetc%2fpasswd",
        ".hidden",
        "a.b",
        "x%00y",
        "nope",
    ],
)
async def test_run_ids_are_names_not_paths(daemon, path):
    (daemon.daemon.data_dir / "secret").mkdir(parents=True, exist_ok=True)
    (daemon.daemon.data_dir / "secret" / "driving_log.csv").write_text(HEADER + "\n")
    for suffix, method in (("", "GET"), ("/zip", "GET"), ("", "DELETE")):
        async with daemon.session.request(
            method, f"{daemon.url}/api/runs/{path}{suffix}", headers=daemon.headers
        ) as r:
            assert r.status == 404, (path, suffix, method)
    assert (daemon.daemon.data_dir / "secret").is_dir()


async def test_runs_api_needs_token(daemon):
    for path in ("/api/runs", "/api/runs/x", "/api/runs/x/zip"):
        async with daemon.session.get(daemon.url + path) as r:
            assert r.status == 401


class FailingWriter(RunWriter):
    """A disk that fills up after a few frames."""

    fail_after = 5

    def write(self, *args):
        if self.frames >= self.fail_after:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(*args)


async def test_disk_full_stops_recording_cleanly_and_car_stays_controllable(tmp_path):
    cfg = daemon_config(tmp_path)
    async with running(cfg) as d:
        d.daemon.recorder.writer_factory = FailingWriter.create
        ws = await d.ws()
        await ws.send_json({"type": "record", "on": True})
        run_id = (await next_json(ws, "recording"))["run"]
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.3})
        off = await next_json(ws, "recording", timeout=5)
        assert off["on"] is False and "No space left" in off["reason"]
        st = await d.status()
        assert st["recording"] is False
        await ws.send_json({"type": "drive", "steering": 1.0, "throttle": 0.3})
        await wait_until(lambda: d.car.wheels.steering.value == 1.0)
        await ws.close()
    run_dir = cfg.record.resolved_data_dir() / "runs" / run_id
    rows = read_rows(run_dir)
    assert len(rows) == FailingWriter.fail_after
    assert all((run_dir / r["image"]).is_file() for r in rows)
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["interrupted"] is True and "No space" in meta["error"]


def test_full_queue_drops_and_counts_without_blocking(tmp_path):

    gate = threading.Event()

    class SlowWriter(RunWriter):
        def write(self, *args):
            gate.wait(5)
            return super().write(*args)

    loop = asyncio.new_event_loop()
    cfg = Config().replace(record={"queue_frames": 4})
    rec = Recorder(cfg, tmp_path, loop, writer_factory=SlowWriter.create)
    rec.start()
    from rolle.hw.camera import Frame

    img = np.zeros((48, 64, 3), np.uint8)
    t0 = time.perf_counter()
    for i in range(50):
        rec.offer(Frame(i, time.time() + i * 0.03, img), 0.0, 0.0, "manual")
    assert time.perf_counter() - t0 < 2.0  # never waits for the disk (the writer is held for 5 s)
    assert rec.dropped >= 40
    gate.set()
    run_id = rec.run_id
    rec.close_sync()
    meta = json.loads((tmp_path / "runs" / run_id / "run.json").read_text())
    assert meta["dropped"] == rec.dropped
    assert meta["frames"] + meta["dropped"] == 50
    loop.close()


def test_starting_a_run_never_waits_for_the_disk_on_the_callers_thread(tmp_path, monkeypatch):
    """The daemon starts runs on its event loop: an fsync there, on a busy SD card, can
    stall the loop past the failsafe. The new run reaches the disk from the writer's thread."""
    synced: list[tuple[str, str]] = []
    for name in ("fsync", "fdatasync"):
        real = getattr(os, name)

        def spy(fd, real=real, name=name):
            synced.append((threading.current_thread().name, os.readlink(f"/proc/self/fd/{fd}")))
            return real(fd)

        monkeypatch.setattr(os, name, spy)
    loop = asyncio.new_event_loop()
    rec = Recorder(Config(), tmp_path, loop)
    run_id = rec.start()
    caller = threading.current_thread().name
    assert [path for thread, path in synced if thread == caller] == []
    wait_for = time.monotonic() + 5
    while not any(p.endswith("run.json") for _, p in synced) and time.monotonic() < wait_for:
        time.sleep(0.01)
    by_writer = {Path(p).name for t, p in synced if t == f"recorder-{run_id}"}
    assert {"run.json", "driving_log.csv"} <= by_writer
    rec.close_sync()
    loop.close()


def test_run_writer_rows_only_after_images(tmp_path, monkeypatch):
    w = RunWriter.create(tmp_path, run_meta(Config(), "test"), flush_interval_s=0.05)
    img = np.zeros((48, 64, 3), np.uint8)
    for i in range(30):
        w.write(1000.0 + i / 32, img, 0.1, 0.2, "manual")
        time.sleep(0.003)
        text = (w.path / "driving_log.csv").read_text()
        for line in text.splitlines()[1:]:
            assert (w.path / line.split(",")[2]).is_file()
    w.close()
    assert len(read_rows(w.path)) == 30


def test_interrupted_run_is_recovered_and_readable(tmp_path):
    w = RunWriter.create(tmp_path, run_meta(Config(), "test"))
    img = np.zeros((48, 64, 3), np.uint8)
    for i in range(10):
        w.write(1000.0 + i / 32, img, -0.2, 0.3, "manual")
    w.flush()
    with open(w.path / "driving_log.csv", "a") as f:
        f.write("10,1000.3125,images/000010.jpg,0.1")  # a row cut off mid-write
    assert runstore.recover_interrupted(tmp_path) == [w.id]
    info = runstore.list_runs(tmp_path)[0]
    assert info["interrupted"] is True and info["frames"] == 10
    with open_run(w.path) as run:
        assert len(run.samples) == 10 and run.interrupted


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("", "driving_log.csv is empty"),
        ("a,b,c\n", "header is"),
        (HEADER_V2 + "\n", "the run has no frames"),
        (HEADER_V1 + "\n0,1.0,images/000000.jpg,nan,0,manual\n", "steering is nan"),
        (HEADER_V2 + "\n0,1.0,images/000000.jpg,0.1,0,manual,nan\n", "predicted is nan"),
        (HEADER_V2 + "\n0,1.0,images/000000.jpg,0.1,0,manual\n", "has 6 fields, expected 7"),
        (
            HEADER_V1 + "\n0,1.0,images/000000.jpg,0.1,0,manual\n",
            "image images/000000.jpg is missing",
        ),
        (HEADER_V2 + "\n0,1.0,../../etc/passwd,0.1,0,manual,\n", "leaves the run folder"),
    ],
)
def test_bad_runs_get_clear_errors(tmp_path, content, message):
    (tmp_path / "driving_log.csv").write_text(content)
    with pytest.raises(RunError, match=re.escape(message)):
        open_run(tmp_path)


def test_corrupt_zip_is_a_clear_error(tmp_path):
    (tmp_path / "run.zip").write_bytes(b"PK\x03\x04 this is not really a zip")
    with pytest.raises(RunError, match="not a readable zip"):
        open_run(tmp_path / "run.zip")


def test_replay_gives_the_recorded_frames(tmp_path):
    w = RunWriter.create(tmp_path, run_meta(Config(), "test"), jpeg_quality=95)
    rng = np.random.default_rng(1)
    for i in range(8):
        w.write(
            1000.0 + i * 0.02,
            rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
            i / 10,
            0.0,
            "manual",
        )
    w.close()
    cam = ReplayCamera(str(w.path), loop=False)
    cam.open()
    t0 = time.perf_counter()
    with open_run(w.path) as run:
        for s in run.samples:
            img, _t, info = cam.read()
            assert np.array_equal(img, run.load_image(s))
            assert info["replay"]["steering"] == s.steering
    assert time.perf_counter() - t0 >= 0.13  # 7 gaps of 20 ms: recorded timing
    cam.close()
    assert HEADER.split(",") == CSV_HEADER


def _start_subprocess(data_dir: Path, cfg_path: Path):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "rolle", "serve", "--config", str(cfg_path), "--host", "127.0.0.1", "--port", "0",
         "--token", TOKEN, "--data-dir", str(data_dir)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip


def _wait_url(proc) -> str:
    deadline = time.time() + 30
    while time.time() < deadline:
        line = proc.stdout.readline()
        m = re.search(r"ready: (http://\S+)/\?token=", line)
        if m:
            return m.group(1).replace("localhost", "127.0.0.1")
    raise AssertionError("daemon did not print its URL")


async def test_sigkill_mid_run_loses_at_most_a_second(tmp_path):
    data = tmp_path / "data"
    cfg_path = tmp_path / "rolle.toml"
    cfg_path.write_text('[camera]\nsource = "pattern"\n')
    proc = _start_subprocess(data, cfg_path)
    try:
        url = _wait_url(proc)
        async with aiohttp.ClientSession() as s:
            ws = await s.ws_connect(f"{url}/ws", headers={"Authorization": f"Bearer {TOKEN}"})
            await ws.send_json({"type": "record", "on": True})
            run_id = (await next_json(ws, "recording"))["run"]
            for _ in range(50):  # 2.5 s of driving
                await ws.send_json({"type": "drive", "steering": 0.1, "throttle": 0.2})
                await asyncio.sleep(0.05)
            killed_at = time.time()
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    run_dir = data / "runs" / run_id
    rows = read_rows(run_dir)
    assert rows, "nothing survived the kill"
    assert all((run_dir / r["image"]).is_file() for r in rows)
    assert killed_at - float(rows[-1]["timestamp"]) <= 1.0 + 0.2
    # the next start lists it, marked interrupted, and it reads back
    async with running(daemon_config(tmp_path, record={"data_dir": str(data)})) as d:
        async with d.session.get(f"{d.url}/api/runs", headers=d.headers) as r:
            runs = await r.json()
        assert runs[0]["id"] == run_id and runs[0]["interrupted"] is True
        assert runs[0]["frames"] == len(rows)
    with open_run(run_dir) as run:
        assert len(run.samples) == len(rows) and run.interrupted
