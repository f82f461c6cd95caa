"""The daemon in autonomous mode: a model steers through the fake bus, and its failures stop the car."""

import asyncio
import contextlib

import aiohttp
import pytest
from browser_helpers import tiny_model
from conftest import next_json
from helpers import TICK, steer_us, throttle_us, wait_until


async def upload(d, path, name=None):
    form = aiohttp.FormData()
    form.add_field(
        "file",
        path.read_bytes(),
        filename=name or path.name,
        content_type="application/octet-stream",
    )
    async with d.session.post(f"{d.url}/api/models", data=form, headers=d.headers) as r:
        return r.status, await r.json()


async def activate(d, name):
    async with d.session.post(f"{d.url}/api/models/{name}/activate", headers=d.headers) as r:
        return r.status, await r.json()


async def keep_alive(ws, stop: asyncio.Event):
    while not stop.is_set():
        await ws.send_json({"type": "heartbeat"})
        await asyncio.sleep(0.05)


@contextlib.asynccontextmanager
async def driving_autonomously(d, tmp_path, steering: float):
    """A tiny model steering, the pilot's heartbeat keeping it alive; yields the pilot's websocket."""
    await upload(d, tiny_model(tmp_path / "m.onnx", steering=steering))
    await activate(d, "m.onnx")
    ws = await d.ws()
    await ws.send_json({"type": "mode", "mode": "autonomous"})
    stop = asyncio.Event()
    alive = asyncio.create_task(keep_alive(ws, stop))
    await wait_until(lambda: throttle_us(d) > 1550)
    try:
        yield ws
    finally:
        stop.set()
        await alive
        await ws.close()


async def test_model_steers_the_car_in_autonomous_mode(daemon, tmp_path):
    status, body = await upload(daemon, tiny_model(tmp_path / "right.onnx", steering=0.5))
    assert status == 201 and body["name"] == "right.onnx"
    assert (await activate(daemon, "right.onnx"))[0] == 200
    assert (await daemon.status())["model"] == "right.onnx"
    ws = await daemon.ws()
    await ws.send_json({"type": "mode", "mode": "autonomous"})
    assert (await next_json(ws, "mode"))["mode"] == "autonomous"
    stop = asyncio.Event()
    alive = asyncio.create_task(keep_alive(ws, stop))
    await wait_until(lambda: abs(steer_us(daemon) - 1650) < TICK)  # 0.5 -> 1500 + 0.5 * 300
    # the configured constant throttle, 0.3, within the 0.5 forward limit
    assert throttle_us(daemon) == pytest.approx(1500 + 0.3 * 0.5 * 500, abs=TICK)
    for _ in range(20):
        t = await next_json(ws, "telemetry")
        if t["predicted"] is not None:
            break
    assert t["predicted"] == pytest.approx(0.5, abs=1e-6) and t["mode"] == "autonomous"
    assert t["inference_ms"] is not None and t["latency_ms"] is not None
    await ws.send_json({"type": "autopilot", "throttle": 0.6})
    await wait_until(lambda: abs(throttle_us(daemon) - (1500 + 0.6 * 0.5 * 500)) < TICK)
    # the pilot goes silent: the dead-man watchdog stops the car even in autonomous mode
    stop.set()
    await alive
    notice = await next_json(ws, "failsafe")
    assert "no command" in notice["reason"]
    assert throttle_us(daemon) == pytest.approx(1500, abs=TICK)
    assert (await daemon.status())["mode"] == "manual"
    await ws.close()


@pytest.mark.parametrize("failure", ["raises", "nan"])
async def test_model_failure_triggers_failsafe(daemon, tmp_path, failure):
    async with driving_autonomously(daemon, tmp_path, steering=-0.5) as ws:
        model = daemon.car.autopilot.model  # the daemon's side of its sandbox process

        async def broken(image):
            if failure == "raises":
                raise RuntimeError("onnxruntime exploded")
            return float("nan"), None

        model.predict = broken
        notice = await next_json(ws, "failsafe", timeout=5)
        assert "model failed" in notice["reason"]
        assert throttle_us(daemon) == pytest.approx(1500, abs=TICK)
        assert (await daemon.status())["mode"] == "manual"


async def test_garbage_upload_is_refused_and_active_model_stays(daemon, tmp_path):
    await upload(daemon, tiny_model(tmp_path / "good.onnx"))
    await activate(daemon, "good.onnx")
    garbage = tmp_path / "bad.onnx"
    garbage.write_bytes(b"this is not a neural network")
    status, body = await upload(daemon, garbage)
    assert status == 400 and "onnx" in body["error"].lower()
    assert (await daemon.status())["model"] == "good.onnx"
    async with daemon.session.get(f"{daemon.url}/api/models", headers=daemon.headers) as r:
        names = {m["name"]: m for m in await r.json()}
    assert "bad.onnx" not in names and names["good.onnx"]["active"]
    status, body = await upload(daemon, tiny_model(tmp_path / "x.onnx"), name="notes.txt")
    assert status == 400 and ".onnx" in body["error"]
    assert (await activate(daemon, "missing.onnx"))[0] == 404
    assert (await activate(daemon, "..%2fevil.onnx"))[0] == 404


async def test_model_named_in_config_loads_at_start(start_daemon, tmp_path):
    path = tiny_model(tmp_path / "start.onnx", steering=0.1)
    async with start_daemon(autopilot={"model": str(path)}) as d:
        st = await d.status()
        assert st["model"] == "start.onnx"
        ws = await d.ws()
        for _ in range(20):
            t = await next_json(ws, "telemetry")
            if t["predicted"] is not None:
                break
        assert t["predicted"] == pytest.approx(0.1, abs=1e-6)
        assert t["mode"] == "manual"  # predictions are shown, but the pilot still drives
        await ws.close()
