"""Issue 26, finding 1: a model runs in a sandbox process, never in the daemon.

A model that is harmless on every validation frame and hostile on the car's camera
frames (a memory bomb, an endless loop, gated on the `pattern` camera's test pattern,
see tests/hostile_models.py) is uploaded, passes validation, is activated and driven:

- the daemon's own memory grows by at most 100 MB;
- the car ends neutral, with the code on the websocket, in manual mode;
- 5 s after the fault no thread or process of the daemon spins;
- the daemon keeps serving, and a fresh model can be activated and drives;
- `rolle serve` still exits 0 on SIGTERM afterwards;
- scoring such a model ends its job in an error, and the next score works.

And the sandbox on its own: the frame that crosses into the process gives the answer the
model gives in process, the CPU limit per frame ends a loop the clock has not caught
yet, a process that is killed is a failure of its own kind, and the process dies with
the daemon. The validator now also shows a model camera-like frames, so the issue's own
models (gated on "any input but zero") are refused at upload.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import aiohttp
import numpy as np
import pytest
from browser_helpers import tiny_model
from conftest import TOKEN, next_json
from helpers import TICK, steer_us, wait_until
from hostile_models import gated_endless_model, gated_greedy_model, gated_nan_model
from test_autopilot import activate, upload
from test_car_safety import gone, neutral
from test_runs_review_api import finished_job, post_score

from rolle import realtime
from rolle.config import Config, PreprocessConfig
from rolle.hw.camera import PatternCamera
from rolle.modelstore import BUILTIN_DIR
from rolle.pipeline.model import ModelError, SteeringModel, autopilot_steering, validate_isolated
from rolle.pipeline.runwriter import RunWriter, run_meta
from rolle.sandbox.client import Limits, ModelCrashed, ModelStalled, SandboxedModel
from rolle.sandbox.scoring import ScoringModel

SHIPPED = BUILTIN_DIR / "pilotnet.onnx"
RSS_BUDGET_MB = 100
SPINNING = 0.6  # runnable in this share of the samples


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    """Built once, before any daemon starts (importing onnx holds the GIL)."""
    d = tmp_path_factory.mktemp("gated")
    return {
        "memory": gated_greedy_model(d / "memory.onnx"),
        "loop": gated_endless_model(d / "loop.onnx"),
        "nan": gated_nan_model(d / "nan.onnx"),
        "memory_on_anything": gated_greedy_model(d / "any_memory.onnx", gate="nonzero"),
        "loop_on_anything": gated_endless_model(d / "any_loop.onnx", gate="nonzero"),
        "fresh": tiny_model(d / "fresh.onnx", steering=0.5),
    }


def pattern_frame() -> np.ndarray:
    image, _t, _info = PatternCamera(paced=False).read()
    return image


# -- what the daemon process holds and does --


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def _stat(path: str) -> tuple[str, float]:
    """(state, CPU seconds) of a thread or process, from its /proc stat."""
    fields = Path(path).read_text().rsplit(")", 1)[1].split()
    return fields[0], (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def children() -> list[int]:
    pids = []
    for tid in os.listdir("/proc/self/task"):
        with contextlib.suppress(OSError):
            pids += [int(p) for p in Path(f"/proc/self/task/{tid}/children").read_text().split()]
    return pids


def _stats() -> dict[str, tuple[str, float]]:
    """Every thread of this process but the calling one, and every child process."""
    me = threading.get_native_id()
    paths = {f"thread {t}": f"/proc/self/task/{t}/stat" for t in os.listdir("/proc/self/task")}
    paths.pop(f"thread {me}", None)
    paths.update({f"process {pid}": f"/proc/{pid}/stat" for pid in children()})
    now = {}
    for name, path in paths.items():
        with contextlib.suppress(OSError):
            now[name] = _stat(path)
    return now


def existing() -> set[str]:
    """The threads and child processes there are now (the test session's, before a daemon)."""
    return set(_stats())


async def spinning(before: set[str], window: float = 1.0, step: float = 0.01) -> list[str]:
    """The threads and child processes, new since `before` (the daemon's), that spin:
    running or waiting for a core (state R) in most samples over `window`, and using
    CPU. Load-independent, unlike a share of a core: on a busy machine a spinning thread
    gets little CPU, but it is always runnable, where an idle one sleeps."""
    first = _stats()
    running: dict[str, int] = {}
    samples = 0
    loop = asyncio.get_running_loop()
    end = loop.time() + window
    while loop.time() < end:
        samples += 1
        for name, (state, _cpu) in _stats().items():
            running[name] = running.get(name, 0) + (state == "R")
        await asyncio.sleep(step)
    last = _stats()
    return [
        name
        for name, (_state, cpu) in last.items()
        if name not in before
        and running.get(name, 0) >= SPINNING * samples
        and cpu - first.get(name, ("", cpu))[1] > 0.05 * window
    ]


class PeakRss:
    """The highest VmRSS of this process (the daemon's, in process) while it runs."""

    def __init__(self) -> None:
        self.baseline = rss_mb()
        self.peak = self.baseline
        self._task = asyncio.create_task(self._sample())

    async def _sample(self) -> None:
        while True:
            self.peak = max(self.peak, rss_mb())
            await asyncio.sleep(0.01)

    def stop(self) -> float:
        self._task.cancel()
        self.peak = max(self.peak, rss_mb())
        return self.peak - self.baseline


@contextlib.asynccontextmanager
async def autonomous(d, ws):
    """The pilot on `ws` puts the car in autonomous mode and keeps it alive with heartbeats."""
    await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})  # centred: no latch
    await ws.send_json({"type": "mode", "mode": "autonomous"})
    stop = asyncio.Event()

    async def beat():
        while not stop.is_set():
            await ws.send_json({"type": "heartbeat"})
            await asyncio.sleep(0.05)

    task = asyncio.create_task(beat())
    try:
        yield
    finally:
        stop.set()
        await task


async def notice(ws, type_: str, timeout: float) -> dict:
    return await next_json(ws, type_, timeout=timeout)


async def model_failsafe(ws, timeout: float) -> dict:
    """The next failsafe but the pilot's own: a pilot that stops driving a manual car
    (the model's fault ended autonomous mode) loses it to `no_command`."""
    while (msg := await notice(ws, "failsafe", timeout))["code"] == "no_command":
        pass
    return msg


# -- in the daemon --


@pytest.mark.parametrize(
    ("attack", "code"), [("memory", "model_failed"), ("loop", "model_stalled")]
)
async def test_a_model_gated_on_camera_frames_cannot_grow_the_daemon_or_leave_it_spinning(
    start_daemon, hostile, attack, code
):
    before = existing()
    async with start_daemon(camera={"source": "pattern"}) as d:
        status, body = await upload(d, hostile[attack])
        assert status == 201, body  # shut on every validation frame: it passes
        ws = await d.ws()
        await next_json(ws, "hello")
        watch = PeakRss()
        try:
            assert (await activate(d, hostile[attack].name))[0] == 200
            pid = d.car.autopilot.model.pid
            async with autonomous(d, ws):
                failsafe = await notice(ws, "failsafe", timeout=10)
                assert failsafe["code"] == code, failsafe
                assert neutral(d) and d.car.mode == "manual"
                await wait_until(lambda: d.car.autopilot.model is None, timeout=10)
                fault = asyncio.get_running_loop().time()
            assert (await d.status())["model"] is None
            await wait_until(lambda: gone(pid), timeout=5)  # killed or ended, and reaped
            await asyncio.sleep(max(0.0, fault + 5.0 - asyncio.get_running_loop().time()))
            assert await spinning(before) == []
            assert set(children()) <= {int(k.split()[1]) for k in before if "process" in k}
        finally:
            grew = watch.stop()
        assert grew <= RSS_BUDGET_MB, f"the daemon grew by {grew:.0f} MB"
        await ws.close()  # unread for seconds: the car has let it go as a slow viewer
        # It keeps serving, and a fresh model gets a fresh process and drives.
        ws = await d.ws()
        status, body = await upload(d, hostile["fresh"])
        assert status == 201, body
        assert (await activate(d, "fresh.onnx"))[0] == 200
        assert d.car.autopilot.model.pid != pid
        async with autonomous(d, ws):
            await wait_until(lambda: abs(steer_us(d) - 1650) < TICK, timeout=5)
            assert d.car.mode == "autonomous"
        await ws.close()


async def test_a_model_that_answers_nan_on_camera_frames_stops_the_car_and_keeps_its_process(
    start_daemon, hostile
):
    async with start_daemon(camera={"source": "pattern"}) as d:
        assert (await upload(d, hostile["nan"]))[0] == 201
        assert (await activate(d, "nan.onnx"))[0] == 200
        model = d.car.autopilot.model
        ws = await d.ws()
        await next_json(ws, "hello")
        async with autonomous(d, ws):
            failsafe = await notice(ws, "failsafe", timeout=5)
        assert failsafe["code"] == "model_failed" and "nan" in failsafe["reason"]
        assert neutral(d)
        # An answer it could not give is the model's failure, not its process's: it stays.
        assert d.car.autopilot.model is model and model.alive
        await ws.close()


async def test_a_killed_model_process_stops_the_car_and_drops_the_model(start_daemon):
    async with start_daemon(camera={"source": "pattern"}) as d:
        car = d.car
        model = car.autopilot.model  # the shipped model, in its process
        ws = await d.ws()
        await next_json(ws, "hello")
        async with autonomous(d, ws):
            await wait_until(lambda: car.mode == "autonomous" and not neutral(d), timeout=5)
            os.kill(model.pid, signal.SIGKILL)  # as the kernel's OOM killer would
            failsafe = await notice(ws, "failsafe", timeout=5)
        assert failsafe["code"] == "model_failed" and "killed" in failsafe["reason"]
        assert neutral(d) and car.mode == "manual"
        await wait_until(lambda: car.autopilot.model is None)
        assert (await activate(d, "pilotnet.onnx"))[0] == 200  # a fresh process
        assert car.autopilot.model.pid != model.pid and car.autopilot.model.alive
        await ws.close()


async def test_activating_another_model_ends_the_old_ones_process(daemon, hostile):
    old = daemon.car.autopilot.model
    others = set(children()) - {old.pid}
    assert (await upload(daemon, hostile["fresh"]))[0] == 201
    assert (await activate(daemon, "fresh.onnx"))[0] == 200
    await wait_until(lambda: gone(old.pid), timeout=5)
    assert set(children()) - others == {daemon.car.autopilot.model.pid}


def _serve_config(tmp_path: Path) -> Path:
    config = tmp_path / "rolle.toml"
    config.write_text(
        f'[server]\nhost = "127.0.0.1"\nport = 0\ntoken = "{TOKEN}"\n'
        f'[record]\ndata_dir = "{tmp_path / "data"}"\n'
        '[camera]\nsource = "pattern"\n'
    )
    return config


async def test_rolle_serve_exits_0_on_sigterm_after_hostile_models_ran_away(tmp_path, hostile):
    import fakecar

    chip = tmp_path / "chip"
    proc = fakecar.start("serve", "--config", str(_serve_config(tmp_path)), chip=chip)
    try:
        url = fakecar.ready_url(proc)
        headers = {"Authorization": f"Bearer {TOKEN}"}
        async with aiohttp.ClientSession() as s:
            form = aiohttp.FormData()
            form.add_field("file", hostile["loop"].read_bytes(), filename="loop.onnx")
            async with s.post(f"{url}/api/models", data=form, headers=headers) as r:
                assert r.status == 201, await r.text()
            ws = await s.ws_connect(f"{url}/ws", headers=headers)
            await next_json(ws, "hello")
            for _ in range(3):  # the three activations
                async with s.post(f"{url}/api/models/loop.onnx/activate", headers=headers) as r:
                    assert r.status == 200, await r.text()
                async with autonomous(None, ws):
                    assert (await model_failsafe(ws, timeout=10))["code"] == "model_stalled"
                    while (await notice(ws, "model", timeout=10))["model"] is not None:
                        pass  # the model goes once its process is killed
            await ws.close()
        assert abs(fakecar.chip_pulse_us(chip, 8) - 1500) < TICK
    finally:
        code = fakecar.stop(proc, timeout=15)
    assert code == 0


async def test_scoring_a_hostile_model_ends_the_job_in_an_error_and_the_next_score_works(
    start_daemon, hostile
):
    async with start_daemon(camera={"source": "pattern"}, autopilot={"inference_cpu_s": 0.05}) as d:
        w = RunWriter.create(
            d.daemon.data_dir, run_meta(Config(), "test"), fsync=False, run_id="pattern"
        )
        camera = PatternCamera(paced=False)
        for i in range(40):
            w.write(1000.0 + i / 32, camera.read()[0], 0.0, 0.3, "manual")
        w.close()
        others = set(children())
        for attack, says in (("loop", "s of CPU for one frame"), ("memory", "MB its process")):
            assert (await upload(d, hostile[attack]))[0] == 201
            status, body = await post_score(d, "pattern", {"model": hostile[attack].name})
            assert status == 202, body
            job = await finished_job(d, body["job"], timeout=60)
            assert job["state"] == "error", job
            assert says in job["error"] and "\n" not in job["error"], job
        assert set(children()) <= others  # no scoring process left
        assert (await upload(d, hostile["fresh"]))[0] == 201
        status, body = await post_score(d, "pattern", {"model": "fresh.onnx"})
        assert status == 202, body
        job = await finished_job(d, body["job"], timeout=60)
        assert job["state"] == "done", job
        assert job["result"]["predicted"] == [pytest.approx(0.5, abs=1e-6)] * 40


# -- the validator's camera-like frames --


@pytest.mark.parametrize(
    ("model", "message"),
    [
        ("memory_on_anything", r"^model used more than 64 MB while validating"),
        ("loop_on_anything", r"^model did not finish one inference within 2 s"),
    ],
)
def test_a_model_hostile_on_anything_but_a_blank_frame_is_refused_by_the_validator(
    hostile, model, message
):
    with pytest.raises(ModelError, match=message):
        validate_isolated(hostile[model], memory_mb=64, timeout_s=2.0)


def test_a_model_gated_on_a_sight_no_validator_shows_passes_it(hostile):
    assert validate_isolated(hostile["loop"], memory_mb=64, timeout_s=5.0)["ok"]


# -- the sandbox on its own --


async def test_a_frame_through_the_sandbox_gets_the_answer_the_model_gives_in_process():
    crop = PreprocessConfig(crop_top=0.35)  # the shipped model's own crop wins, in both
    model = await SandboxedModel.start(SHIPPED, Limits(), crop)
    local = SteeringModel(SHIPPED)
    try:
        for image in (pattern_frame(), np.ascontiguousarray(pattern_frame()[::-1, ::-1])):
            assert await model.steer(image) == pytest.approx(
                autopilot_steering(local, image, crop), abs=1e-6
            )
        big = np.zeros((480, 640, 3), np.uint8)  # the buffer grows for a larger frame
        assert await model.steer(big) == pytest.approx(
            autopilot_steering(local, big, crop), abs=1e-6
        )
        assert model.alive
    finally:
        model.close(wait=True)
    assert not model.alive and gone(model.pid)


def test_a_scoring_process_answers_batches_like_the_model_in_process():
    local = SteeringModel(SHIPPED)
    x = np.random.default_rng(0).uniform(0, 255, (40, 3, 66, 200)).astype(np.float32)
    with ScoringModel(SHIPPED, Limits(), batch=16) as model:
        assert model.name == "pilotnet.onnx" and model.trained_preprocess is not None
        np.testing.assert_allclose(model.predict_batch(x), local.predict_batch(x), atol=1e-6)
        pid = model.process.pid
    assert gone(pid)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
@pytest.mark.parametrize(("loop_realtime", "nice"), [(True, 10), (False, 19)])
def test_a_scoring_process_runs_at_the_background_niceness_not_that_added_to_its_thread(
    tmp_path, monkeypatch, loop_realtime, nice
):
    # A job's thread is niced already; the model's process is at the background priority
    # (10 beside a real-time loop, else 19), not at the thread's niceness plus that.
    from rolle.modelstore import ModelStore

    monkeypatch.setattr(realtime, "held", lambda: loop_realtime)
    store = ModelStore(tmp_path)

    def start_at_nice_5():
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 5)
        with store.scorer(SHIPPED) as model:
            return os.getpriority(os.PRIO_PROCESS, model.process.pid)

    out: list[int] = []
    worker = threading.Thread(target=lambda: out.append(start_at_nice_5()))
    worker.start()
    worker.join(60)
    assert out == [nice]


async def test_the_cpu_limit_per_frame_ends_a_loop_before_the_clock_does(hostile):
    limits = Limits(cpu_s=0.2, timeout_s=30.0)
    model = await SandboxedModel.start(hostile["loop"], limits)
    started = time.monotonic()
    with pytest.raises(ModelStalled, match=r"used more than 0.2 s of CPU for one frame"):
        await model.steer(pattern_frame())
    assert time.monotonic() - started < 20.0
    assert not model.alive and gone(model.pid)


async def test_the_clock_ends_a_frame_that_never_answers(hostile):
    model = await SandboxedModel.start(hostile["fresh"], Limits(timeout_s=0.3))
    os.kill(model.pid, signal.SIGSTOP)
    with pytest.raises(ModelStalled, match=r"did not answer one frame within 0.3 s"):
        await model.steer(pattern_frame())
    assert not model.alive
    await wait_until(lambda: gone(model.pid))


async def test_the_memory_limit_is_the_processes_own_and_ends_it(hostile):
    model = await SandboxedModel.start(hostile["memory"], Limits(memory_mb=128))
    before = rss_mb()
    with pytest.raises(ModelError, match="asked for more than the 128 MB its process may use"):
        await model.steer(pattern_frame())
    assert rss_mb() - before < RSS_BUDGET_MB
    assert not model.alive  # after memory ran out it is not trusted again
    await wait_until(lambda: gone(model.pid))


async def test_a_process_killed_from_outside_is_a_crash():
    model = await SandboxedModel.start(SHIPPED, Limits())
    os.kill(model.pid, signal.SIGKILL)
    await wait_until(lambda: not model.alive)
    with pytest.raises(ModelCrashed, match="killed"):
        await model.steer(pattern_frame())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_the_model_process_dies_with_the_daemon(tmp_path):
    script = (
        "import asyncio, sys\n"
        "from rolle.sandbox.client import Limits, SandboxedModel\n"
        "async def main():\n"
        f"    m = await SandboxedModel.start({str(SHIPPED)!r}, Limits())\n"
        "    print(m.pid, flush=True)\n"
        "    await asyncio.sleep(60)\n"
        "asyncio.run(main())\n"
    )
    daemon = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        pid = int(daemon.stdout.readline())
        assert not gone(pid)
        daemon.kill()  # SIGKILL: the daemon gets no chance to clean up
        daemon.wait()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and Path(f"/proc/{pid}").exists():
            time.sleep(0.02)
        assert not Path(f"/proc/{pid}").exists()  # reaped by init, as it died too
    finally:
        daemon.kill()
        daemon.wait()


def test_a_report_over_the_pipe_is_the_validators_own(hostile):
    with ScoringModel(hostile["fresh"], Limits()) as model:
        report = model.report
    assert report["ok"] and report["name"] == "fresh.onnx"
    assert json.loads(json.dumps(report)) == report
