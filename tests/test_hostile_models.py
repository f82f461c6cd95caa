"""Findings 1 and 2 (validation side), and the upload's own failures.

A model is validated in a separate, killable process with a memory and a time limit,
never in the daemon's address space or its default executor:

- finding 1: an 800-byte model that allocates 8 x 512 MB is refused, and the daemon's
  own memory never grows by that allocation;
- finding 2: a Loop of 10^12 iterations is refused within its timeout, and no thread of
  the daemon's default executor waits for it, during or after;
- an upload never shadows a shipped model; an upload on a full disk is a `storage`
  error and leaves no partial file.
"""

from __future__ import annotations

import asyncio
import errno
import os
import resource
import threading
import time
from pathlib import Path

import aiohttp
import numpy as np
import pytest
from browser_helpers import tiny_model
from conftest import next_json
from helpers import TICK, steer_us, wait_until
from hostile_models import endless_model, greedy_model
from test_autopilot import activate, upload

from rolle import server
from rolle.config import AutopilotConfig, PreprocessConfig
from rolle.errors import UserError
from rolle.modelstore import BUILTIN_DIR, ModelStore
from rolle.pipeline.model import STARTUP_S, ModelError, validate_isolated

LOW_MEMORY_MB = 64
TIMEOUT_S = 2.0
SHIPPED = BUILTIN_DIR / "pilotnet.onnx"


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Built once, before any daemon starts (importing onnx holds the GIL)."""
    d = tmp_path_factory.mktemp("hostile")
    return {
        "greedy": greedy_model(d / "greedy.onnx"),
        "endless": endless_model(d / "endless.onnx"),
        "good": tiny_model(d / "good.onnx", 0.25),
    }


@pytest.fixture
async def guarded(start_daemon):
    """A daemon whose model store has low validation limits (from [autopilot])."""
    async with start_daemon(
        autopilot={"validate_memory_mb": LOW_MEMORY_MB, "validate_timeout_s": TIMEOUT_S}
    ) as d:
        assert d.daemon.models.memory_mb == LOW_MEMORY_MB  # the daemon's store has them
        yield d


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


async def all_default_workers_free(timeout: float = 10.0) -> bool:
    """True when every thread of the loop's default executor can be had at once."""
    n = min(32, (os.cpu_count() or 1) + 4)  # ThreadPoolExecutor's default size
    barrier = threading.Barrier(n)

    def meet() -> bool:
        try:
            barrier.wait(timeout)
            return True
        except threading.BrokenBarrierError:
            return False

    loop = asyncio.get_running_loop()
    return all(await asyncio.gather(*(loop.run_in_executor(None, meet) for _ in range(n))))


def leftovers(d) -> list[str]:
    models_dir = d.daemon.data_dir / "models"
    return sorted(os.listdir(models_dir)) if models_dir.is_dir() else []


# -- the validator on its own --


def test_a_greedy_model_is_refused_by_the_validator_in_one_line(models):
    with pytest.raises(ModelError) as info:
        validate_isolated(models["greedy"], memory_mb=LOW_MEMORY_MB, timeout_s=TIMEOUT_S)
    assert str(info.value).startswith(f"model used more than {LOW_MEMORY_MB} MB while validating")
    assert "\n" not in str(info.value)


def test_an_endless_model_is_refused_by_the_validator_within_its_timeout(models):
    started = time.monotonic()
    with pytest.raises(ModelError, match=r"^model did not finish one inference within 1 s"):
        validate_isolated(models["endless"], memory_mb=LOW_MEMORY_MB, timeout_s=1.0)
    assert time.monotonic() - started < 1.0 + STARTUP_S


def test_the_shipped_model_fits_the_default_limits_with_room():
    a = AutopilotConfig()
    report = validate_isolated(
        SHIPPED, memory_mb=a.validate_memory_mb, timeout_s=a.validate_timeout_s
    )
    assert report["ok"] and report["name"] == "pilotnet.onnx"
    assert report["model_mb"] * 4 <= a.validate_memory_mb
    assert report["seconds"] * 4 <= a.validate_timeout_s


# -- through the daemon --


async def test_a_greedy_upload_is_refused_and_the_daemon_never_holds_its_memory(guarded, models):
    d = guarded
    ws = await d.ws()
    await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
    before = peak_rss_mb()
    status, body = await upload(d, models["greedy"])
    assert status == 400, body
    assert body["code"] == "bad_model"
    assert body["error"].startswith(f"model used more than {LOW_MEMORY_MB} MB")
    # 8 x 512 MB were asked for; the daemon's peak grew by none of it.
    assert peak_rss_mb() - before < 256
    assert leftovers(d) == []
    assert [m["name"] for m in d.daemon.models.list()] == ["pilotnet.onnx"]
    # The daemon is alive and the pilot still drives.
    await ws.send_json({"type": "drive", "steering": 0.5, "throttle": 0.0})
    await wait_until(lambda: abs(steer_us(d) - 1650) < TICK)
    await ws.close()


async def test_endless_uploads_are_refused_in_time_and_no_worker_thread_waits(guarded, models):
    d = guarded
    ws = await d.ws()
    await next_json(ws, "hello")
    timeout = aiohttp.ClientTimeout(total=TIMEOUT_S + STARTUP_S + 30)

    async def one():
        form = aiohttp.FormData()
        form.add_field("file", models["endless"].read_bytes(), filename="endless.onnx")
        async with d.session.post(
            f"{d.url}/api/models", data=form, headers=d.headers, timeout=timeout
        ) as r:
            return r.status, await r.json()

    uploads = [asyncio.create_task(one()) for _ in range(6)]
    deadline = time.monotonic() + 20
    while not d.daemon.models.validating and time.monotonic() < deadline:
        await asyncio.sleep(0.01)
    assert d.daemon.models.validating, "the validator never started"
    # While the model loops in its own process, every worker thread is free ...
    assert await all_default_workers_free()
    # ... and the camera keeps delivering frames to the viewer.
    frames = 0
    while frames < 3:
        msg = await ws.receive(timeout=5)
        frames += msg.type == aiohttp.WSMsgType.BINARY
    results = await asyncio.gather(*uploads)
    codes = sorted(body["code"] for _, body in results)
    assert "bad_model" in codes and set(codes) <= {"bad_model", "busy"}, results
    for status, body in results:
        if body["code"] == "bad_model":
            assert status == 400
            assert body["error"].startswith(
                f"model did not finish one inference within {TIMEOUT_S:g} s"
            )
        else:
            assert status == 409
    assert await all_default_workers_free()
    assert leftovers(d) == []
    await ws.close()


async def test_activating_an_endless_model_is_refused_in_time_and_frees_its_thread(guarded, models):
    d = guarded
    models_dir = d.daemon.data_dir / "models"
    models_dir.mkdir(parents=True, exist_ok=True)
    (models_dir / "copied.onnx").write_bytes(models["endless"].read_bytes())
    before = (await d.status())["model"]
    status, body = await asyncio.wait_for(activate(d, "copied.onnx"), TIMEOUT_S + STARTUP_S + 30)
    assert status == 400 and "did not finish one inference" in body["error"]
    assert (await d.status())["model"] == before
    assert await all_default_workers_free()


async def test_a_hostile_model_named_at_start_stops_the_start(tmp_path, models):
    from conftest import daemon_config, running

    cfg = daemon_config(tmp_path, autopilot={"model": str(models["greedy"])})
    with pytest.raises(UserError, match=r"^model used more than \d+ MB while validating"):
        async with running(cfg):
            pass


async def test_an_upload_never_shadows_a_shipped_model(guarded, models):
    d = guarded
    status, body = await upload(d, models["good"], name="pilotnet.onnx")
    assert status == 400 and body["code"] == "bad_model"
    assert "pilotnet.onnx is the name of a model shipped with RollE" in body["error"]
    assert leftovers(d) == []
    listed = {m["name"]: m for m in d.daemon.models.list()}
    assert listed["pilotnet.onnx"]["builtin"]
    assert d.daemon.models.path("pilotnet.onnx") == SHIPPED


async def test_a_shipped_model_wins_over_an_old_upload_of_its_name(guarded, models):
    d = guarded
    models_dir = d.daemon.data_dir / "models"
    models_dir.mkdir(parents=True, exist_ok=True)
    (models_dir / "pilotnet.onnx").write_bytes(models["good"].read_bytes())
    assert d.daemon.models.path("pilotnet.onnx") == SHIPPED
    assert [m["name"] for m in d.daemon.models.list()] == ["pilotnet.onnx"]


async def test_an_upload_on_a_full_disk_is_a_storage_error_and_leaves_no_part_file(
    guarded, models, monkeypatch
):
    d = guarded
    real_open = open

    class FillsUp:
        """A file on a disk with 100 bytes free: the first write past them fails with ENOSPC."""

        def __init__(self, f):
            self.f, self.room = f, 100

        def write(self, data):
            if len(data) > self.room:
                self.f.write(data[: self.room])
                self.f.flush()
                raise OSError(errno.ENOSPC, "No space left on device")
            self.room -= len(data)
            return self.f.write(data)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    def full_disk_open(path, mode="r", *args, **kwargs):
        f = real_open(path, mode, *args, **kwargs)
        return FillsUp(f) if "w" in mode and str(path).endswith(".onnx") else f

    monkeypatch.setattr(server, "open", full_disk_open, raising=False)
    status, body = await upload(d, models["good"], name="big.onnx")
    assert status == 507, body
    assert body["code"] == "storage" and "No space left on device" in body["error"]
    assert leftovers(d) == []
    assert "big.onnx" not in [m["name"] for m in d.daemon.models.list()]


async def test_a_good_upload_is_kept_under_its_name_and_validated_once(guarded, models):
    d = guarded
    status, body = await upload(d, models["good"], name="mine.onnx")
    assert status == 201, body
    assert leftovers(d) == ["mine.onnx"]
    assert (await activate(d, "mine.onnx"))[0] == 200
    assert (await d.status())["model"] == "mine.onnx"
    assert Path(d.daemon.models.path("mine.onnx")).read_bytes() == models["good"].read_bytes()


# -- the store's asynchronous API (what the car API calls) --


async def test_add_async_keeps_a_good_upload_and_leaves_nothing_of_a_bad_one(
    tmp_path, models, monkeypatch
):
    store = ModelStore(tmp_path, memory_mb=LOW_MEMORY_MB, timeout_s=TIMEOUT_S)
    assert await store.add_async("mine.onnx", models["good"]) == "mine.onnx"
    with pytest.raises(ModelError, match=f"used more than {LOW_MEMORY_MB} MB"):
        await store.add_async("greedy.onnx", models["greedy"])

    def full(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("rolle.modelstore.shutil.copyfile", full)
    with pytest.raises(OSError, match="No space left"):
        await store.add_async("other.onnx", models["good"])
    assert sorted(os.listdir(tmp_path / "models")) == ["mine.onnx"]


async def test_starting_a_model_validates_it_in_its_process_and_leaves_the_default_workers_alone(
    tmp_path, models
):
    store = ModelStore(tmp_path, memory_mb=LOW_MEMORY_MB, timeout_s=TIMEOUT_S)
    loading = asyncio.create_task(store.start(models["endless"], PreprocessConfig()))
    while not store.validating and not loading.done():
        await asyncio.sleep(0.01)
    assert await all_default_workers_free()
    with pytest.raises(ModelError, match="did not finish one inference"):
        await loading
    model = await store.start(models["good"], PreprocessConfig())
    try:
        assert await model.steer(np.zeros((240, 320, 3), np.uint8)) == pytest.approx(0.25, abs=1e-6)
    finally:
        model.close(wait=True)
