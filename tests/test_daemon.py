"""The whole daemon in-process: websocket messages in, register values on the fake bus out."""

import asyncio
import json
import os
import signal

import aiohttp
import pytest
from conftest import TOKEN, next_json
from helpers import TICK, steer_us, throttle_us, wait_until

from rolle.car import BusFault
from rolle.daemon import Daemon, _install_signals
from rolle.hw.fakebus import FakeBus, channel_writes


async def test_startup_leaves_chip_awake_at_neutral(daemon):
    assert not daemon.bus.devices[0x40].sleeping
    assert steer_us(daemon) == pytest.approx(1500, abs=TICK)
    assert throttle_us(daemon) == pytest.approx(1500, abs=TICK)
    st = await daemon.status()
    assert st["mode"] == "manual" and st["pilot"] is False
    assert st["pwm"]["throttle_us"] == pytest.approx(1500, abs=TICK)


async def test_drive_message_shows_up_as_register_values(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "drive", "steering": -1.0, "throttle": 1.0})
    await wait_until(lambda: abs(steer_us(daemon) - 1200) < TICK)
    assert throttle_us(daemon) == pytest.approx(
        1750, abs=TICK
    )  # +1 limited to half the forward range
    st = await daemon.status()
    assert st["steering"] == -1.0 and st["throttle"] == 1.0 and st["pilot"] is True
    assert st["pwm"]["steering_us"] == pytest.approx(1200, abs=TICK)
    await ws.send_json({"type": "drive", "steering": 0.5, "throttle": -0.5})
    await wait_until(lambda: abs(steer_us(daemon) - 1650) < TICK)
    assert throttle_us(daemon) == pytest.approx(1375, abs=TICK)
    await ws.close()


async def test_values_are_clamped(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "drive", "steering": 5, "throttle": -9})
    await wait_until(lambda: abs(steer_us(daemon) - 1800) < TICK)
    assert throttle_us(daemon) == pytest.approx(1250, abs=TICK)
    await ws.close()


async def test_telemetry_and_frames_stream_to_viewers(daemon):
    ws = await daemon.ws()
    hello = await next_json(ws, "hello")
    assert hello["command_timeout_s"] == 0.5
    got_frame = False
    for _ in range(40):
        msg = await ws.receive(timeout=3)
        if msg.type == aiohttp.WSMsgType.BINARY:
            assert msg.data[:2] == b"\xff\xd8"  # a JPEG
            got_frame = True
        elif json.loads(msg.data)["type"] == "telemetry" and got_frame:
            t = json.loads(msg.data)
            assert {
                "t",
                "frame",
                "steering",
                "throttle",
                "predicted",
                "mode",
                "recording",
                "fps",
                "latency_ms",
            } <= set(t)
            # The shipped model runs on every frame, in manual mode too, and is shown.
            assert -1.0 <= t["predicted"] <= 1.0 and t["model"] == "pilotnet.onnx"
            assert t["control"] == "none"
            assert t["pwm"] == {"steering_us": 1500.0, "throttle_us": 1500.0}
            break
    assert got_frame
    await ws.close()


async def test_throttle_goes_neutral_when_pilot_goes_silent(start_daemon):
    async with start_daemon() as d:
        ws = await d.ws()
        loop = asyncio.get_running_loop()
        sent = loop.time()
        await ws.send_json({"type": "drive", "steering": 0.3, "throttle": 0.8})
        await wait_until(lambda: throttle_us(d) > 1600)
        await wait_until(lambda: abs(throttle_us(d) - 1500) < TICK, timeout=2.0, step=0.002)
        elapsed = loop.time() - sent
        # The watchdog is a timer from the last command: neutral at the timeout, not a
        # frame tick later (one 32 fps frame period, plus slack for a loaded machine).
        assert 0.5 <= elapsed <= 0.5 + 1 / 32 + 0.1
        notice = await next_json(ws, "failsafe")
        assert "no command" in notice["reason"]
        st = await d.status()
        assert st["throttle"] == 0.0 and st["pilot"] is False
        await ws.close()


async def test_steady_commands_keep_driving(daemon):
    ws = await daemon.ws()
    for _ in range(20):  # 1 s at 20 Hz: longer than the timeout, never silent
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.6})
        await asyncio.sleep(0.05)
        assert throttle_us(daemon) > 1600
    await ws.close()


async def test_throttle_goes_neutral_when_pilot_disconnects(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.8})
    await wait_until(lambda: throttle_us(daemon) > 1600)
    await ws.close()
    await wait_until(
        lambda: abs(throttle_us(daemon) - 1500) < TICK, timeout=0.45
    )  # before the 0.5 s watchdog could act
    assert (await daemon.status())["pilot"] is False


async def test_stop_brings_neutral_at_once(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "drive", "steering": 0.5, "throttle": 0.8})
    await wait_until(lambda: throttle_us(daemon) > 1600)
    await ws.send_json({"type": "stop"})
    await wait_until(
        lambda: abs(throttle_us(daemon) - 1500) < TICK, timeout=0.4
    )  # before the 0.5 s watchdog could act
    assert steer_us(daemon) == pytest.approx(1500, abs=TICK)
    st = await daemon.status()
    assert st["mode"] == "manual" and st["throttle"] == 0.0
    await ws.close()


async def test_any_viewer_may_stop_but_not_drive(daemon):
    pilot = await daemon.ws()
    viewer = await daemon.ws()
    await pilot.send_json({"type": "drive", "steering": 0.0, "throttle": 0.8})
    await wait_until(lambda: throttle_us(daemon) > 1600)
    writes_before = len(daemon.bus.log)
    await viewer.send_json({"type": "drive", "steering": 1.0, "throttle": 1.0})
    err = await next_json(viewer, "error")
    assert "another pilot holds control" in err["error"]
    assert len(daemon.bus.log) == writes_before
    assert steer_us(daemon) == pytest.approx(1500, abs=TICK)
    for msg in ({"type": "mode", "mode": "manual"}, {"type": "record", "on": True}):
        await viewer.send_json(msg)
        assert "another pilot" in (await next_json(viewer, "error"))["error"]
    assert not daemon.daemon.recorder.active
    await viewer.send_json({"type": "stop"})  # an emergency stop is never refused
    await wait_until(lambda: abs(throttle_us(daemon) - 1500) < TICK)
    await pilot.close()
    await viewer.close()


async def test_control_passes_on_after_the_pilot_leaves(daemon):
    first = await daemon.ws()
    await first.send_json({"type": "drive", "steering": 0.0, "throttle": 0.1})
    await wait_until(lambda: daemon.car.holder is not None)
    await first.close()
    await wait_until(lambda: daemon.car.holder is None)
    second = await daemon.ws()
    await second.send_json({"type": "drive", "steering": -1.0, "throttle": 0.0})
    await wait_until(lambda: abs(steer_us(daemon) - 1200) < TICK)
    await second.close()


MALFORMED = [
    ("not json", "not valid JSON"),
    ('{"type": "drive", "steering": NaN, "throttle": 0}', "not a finite number"),
    ('{"type": "drive", "steering": Infinity, "throttle": 0}', "not a finite number"),
    ('{"type": "drive", "steering": -Infinity, "throttle": 0}', "not a finite number"),
    ('{"type": "drive", "steering": 1e999, "throttle": 0}', "finite"),
    ('{"type": "drive", "steering": "left", "throttle": 0}', "'steering' must be a finite number"),
    ('{"type": "drive", "steering": true, "throttle": 0}', "'steering' must be a finite number"),
    ('{"type": "drive", "throttle": 0.5}', "'drive' needs 'steering'"),
    ('{"type": "drive", "steering": 0.5}', "'drive' needs 'throttle'"),
    ('{"type": "fly"}', "unknown message type 'fly'"),
    ('{"steering": 1}', "needs a string 'type'"),
    ("[1, 2]", "must be a JSON object"),
    ('{"type": "mode", "mode": "turbo"}', "mode must be"),
    ('{"type": "mode"}', "needs 'mode'"),
    ('{"type": "record", "on": "yes"}', "needs 'on'"),
    ('"drive"', "must be a JSON object"),
]


@pytest.mark.parametrize(("text", "reason"), MALFORMED)
async def test_malformed_message_gets_error_and_changes_nothing(daemon, text, reason):
    ws = await daemon.ws()
    await next_json(ws, "hello")
    writes = len(daemon.bus.log)
    await ws.send_str(text)
    err = await next_json(ws, "error")
    assert reason in err["error"]
    assert len(daemon.bus.log) == writes
    assert daemon.car.holder is None
    # the connection and the car carry on
    await ws.send_json({"type": "drive", "steering": 1.0, "throttle": 0.0})
    await wait_until(lambda: abs(steer_us(daemon) - 1800) < TICK)
    await ws.close()


async def test_oversized_frames_are_refused_and_the_server_lives(daemon):
    ws = await daemon.ws()
    await next_json(ws, "hello")
    writes = len(daemon.bus.log)
    pad = json.dumps({"type": "drive", "steering": 0, "throttle": 0, "pad": "x" * 8000})
    await ws.send_str(pad)  # over the 4 KiB control limit, under the transport's: a reply
    assert "too large" in (await next_json(ws, "error"))["error"]
    await ws.send_bytes(b"\x00" * 8000)
    assert "binary" in (await next_json(ws, "error"))["error"]
    await ws.send_bytes(b"\x00" * (1024 * 1024))  # beyond the transport's limit: closed, 1009
    msg = await ws.receive(timeout=5)
    assert msg.type == aiohttp.WSMsgType.CLOSE and msg.data == 1009
    assert len(daemon.bus.log) == writes
    pilot = await daemon.ws()
    await pilot.send_json({"type": "drive", "steering": -1.0, "throttle": 0.0})
    await wait_until(lambda: abs(steer_us(daemon) - 1200) < TICK)
    await pilot.close()


async def test_no_token_is_401_and_nothing_happens(daemon):
    s = daemon.session
    for path in ("/api/status", "/api/runs", "/api/models"):
        async with s.get(daemon.url + path) as r:
            assert r.status == 401
    async with s.get(
        daemon.url + "/api/status", headers={"Authorization": "Bearer wrong-token"}
    ) as r:
        assert r.status == 401
    with pytest.raises(aiohttp.WSServerHandshakeError) as info:
        await s.ws_connect(daemon.url + "/ws")
    assert info.value.status == 401
    async with s.get(daemon.url + "/api/status", params={"token": TOKEN}) as r:
        assert r.status == 200


async def test_foreign_origin_is_403(daemon):
    with pytest.raises(aiohttp.WSServerHandshakeError) as info:
        await daemon.ws(headers={**daemon.headers, "Origin": "http://evil.example"})
    assert info.value.status == 403
    ws = await daemon.ws(headers={**daemon.headers, "Origin": daemon.url})
    await ws.close()


async def test_page_token_moves_to_cookie(daemon):
    s = daemon.session
    async with s.get(daemon.url + "/", params={"token": TOKEN}, allow_redirects=False) as r:
        assert r.status == 303 and r.headers["Location"] == "/"
        assert "rolle_token" in r.cookies
    async with s.get(daemon.url + "/") as r:  # the session kept the cookie
        assert r.status == 200
        assert "<canvas" in await r.text()
    async with aiohttp.ClientSession() as fresh, fresh.get(daemon.url + "/") as r:
        assert r.status == 401
        assert "access token" in await r.text()


async def test_the_simulator_starts_with_the_shipped_model_active(daemon):
    assert (await daemon.status())["model"] == "pilotnet.onnx"
    ws = await daemon.ws()
    await ws.send_json({"type": "mode", "mode": "autonomous"})
    assert (await next_json(ws, "mode"))["mode"] == "autonomous"
    await ws.close()


async def test_autonomous_without_model_is_refused(start_daemon):
    async with start_daemon(autopilot={"shipped_model": False}) as d:
        assert (await d.status())["model"] is None
        ws = await d.ws()
        await ws.send_json({"type": "mode", "mode": "autonomous"})
        err = await next_json(ws, "error")
        assert err["code"] == "no_model" and err["about"] == "mode"
        assert "no model loaded" in err["error"]
        assert (await d.status())["mode"] == "manual"
        await ws.close()


async def test_i2c_error_mid_drive_stops_car_and_exits_nonzero(start_daemon):
    bus = FakeBus()
    async with start_daemon(bus=bus) as d:
        ws = await d.ws()
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.8})
        await wait_until(lambda: throttle_us(d) > 1600)
        bus.fail_next(2)  # the driver's retry fails too
        await ws.send_json({"type": "drive", "steering": 0.2, "throttle": 0.8})
        fault = await next_json(ws, "fault")
        assert "I2C error" in fault["error"]
        # the neutral that follows the failure reaches the chip
        assert throttle_us(d) == pytest.approx(1500, abs=TICK)
        with pytest.raises(BaseExceptionGroup) as info:
            await asyncio.wait_for(d.task, 5)
        assert info.group_contains(BusFault)
    assert channel_writes(bus, 8)[-1] == pytest.approx(1500, abs=TICK)


async def test_i2c_error_with_retry_keeps_daemon_and_recovers(start_daemon):
    bus = FakeBus()
    async with start_daemon(bus=bus, hw={"on_bus_error": "retry"}) as d:
        ws = await d.ws()
        bus.fail_always()
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.8})
        assert "I2C error" in (await next_json(ws, "fault"))["error"]
        assert (await d.status())["fault"]
        bus.heal()
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.8})
        latched = await next_json(ws, "error")  # after a failsafe: centre the throttle first
        assert latched["code"] == "stop_latched"
        assert throttle_us(d) == pytest.approx(1500, abs=TICK)
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.8})
        await wait_until(lambda: throttle_us(d) > 1600)
        assert (await d.status())["fault"] is None
        assert not d.task.done()
        await ws.close()


async def test_sigterm_leaves_neutral_as_last_writes(start_daemon):
    async with start_daemon() as d:
        _install_signals(d.daemon)
        try:
            ws = await d.ws()
            await ws.send_json({"type": "drive", "steering": 0.7, "throttle": 0.9})
            await wait_until(lambda: throttle_us(d) > 1600)
            os.kill(os.getpid(), signal.SIGTERM)
            assert await asyncio.wait_for(d.task, 5) == 0
        finally:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
    last = d.bus.log[-2:]
    regs = {w.register for w in last}
    assert regs == {0x06 + 4 * 0, 0x06 + 4 * 8}
    assert channel_writes(d.bus, 8)[-1] == pytest.approx(1500, abs=TICK)
    assert channel_writes(d.bus, 0)[-1] == pytest.approx(1500, abs=TICK)


async def test_crash_inside_loop_leaves_neutral_and_raises(start_daemon):
    async with start_daemon() as d:
        ws = await d.ws()
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.9})
        await wait_until(lambda: throttle_us(d) > 1600)

        async def boom(frame):
            raise RuntimeError("bug in the loop")

        d.car.on_frame = boom
        with pytest.raises(BaseExceptionGroup) as info:
            await asyncio.wait_for(d.task, 5)
        assert info.group_contains(RuntimeError)
    assert channel_writes(d.bus, 8)[-1] == pytest.approx(1500, abs=TICK)


def test_daemon_url_shows_token():
    from rolle.config import Config
    from rolle.hardware import build

    cfg = Config().replace(camera={"source": "pattern"}, server={"token": "abcdefgh12"})
    d = Daemon(cfg, build(cfg))
    d.port = 8080
    assert d.url == "http://localhost:8080/?token=abcdefgh12"


async def test_live_calibration_moves_wheels_and_saves(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "calibrate", "steering": {"center_us": 1540}})
    reply = await next_json(ws, "calibration")
    assert reply["steering"]["center_us"] == 1540 and reply["saved_to"] is None
    assert steer_us(daemon) == pytest.approx(1540, abs=TICK)  # straight now means 1540 us
    await ws.send_json({"type": "calibrate", "throttle": {"neutral_us": 1520}})
    assert "confirm" in (await next_json(ws, "error"))["error"]
    assert throttle_us(daemon) == pytest.approx(1500, abs=TICK)
    await ws.send_json({"type": "calibrate", "steering": {"left_us": 3000}})
    assert "outside the servo pulse range" in (await next_json(ws, "error"))["error"]
    await ws.send_json({"type": "calibrate", "steering": {"channel": 3}})
    assert "no key 'channel'" in (await next_json(ws, "error"))["error"]
    await ws.send_json(
        {
            "type": "calibrate",
            "throttle": {"neutral_us": 1520},
            "confirm_throttle": True,
            "save": True,
        }
    )
    reply = await next_json(ws, "calibration")
    assert throttle_us(daemon) == pytest.approx(1520, abs=TICK)
    from rolle import config

    saved = config.load(reply["saved_to"])
    assert saved.steering.center_us == 1540 and saved.throttle.neutral_us == 1520
    assert saved.server.token == ""  # the command line's token is not written into the file
    async with daemon.session.get(daemon.url + "/api/calibration", headers=daemon.headers) as r:
        assert (await r.json())["throttle"]["neutral_us"] == 1520
    await ws.close()


async def test_bus_lost_while_idle_is_noticed_and_reported(start_daemon):
    bus = FakeBus()
    async with start_daemon(bus=bus, hw={"bus_check_s": 0.1, "on_bus_error": "retry"}) as d:
        ws = await d.ws()
        await next_json(ws, "hello")
        bus.fail_always()  # nobody is driving: only the periodic MODE1 read can see it
        fault = await next_json(ws, "fault", timeout=2)
        assert "I2C error" in fault["error"]
        bus.heal()
        cleared = await next_json(ws, "fault", timeout=2)
        assert cleared["error"] is None
        assert throttle_us(d) == pytest.approx(1500, abs=TICK)
        await ws.close()


async def test_chip_reset_while_idle_is_woken_at_neutral(start_daemon):
    bus = FakeBus()
    async with start_daemon(bus=bus, hw={"bus_check_s": 0.1, "on_bus_error": "retry"}) as d:
        ws = await d.ws()
        await next_json(ws, "hello")
        bus.devices[0x40].power_on()  # a brown-out: asleep, outputs off
        assert "asleep" in (await next_json(ws, "fault", timeout=2))["error"]
        await wait_until(lambda: not bus.devices[0x40].sleeping, timeout=2)
        assert throttle_us(d) == pytest.approx(1500, abs=TICK)
        await ws.close()


async def test_camera_stall_in_autonomous_mode_stops_the_car(daemon, tmp_path):
    import threading

    from test_autopilot import driving_autonomously

    async with driving_autonomously(daemon, tmp_path, steering=0.2) as ws:
        release = threading.Event()
        camera = daemon.daemon.hw.camera
        real_read = camera.read

        def stalled():
            release.wait(10)  # no error, no frame: a camera that hangs
            return real_read()

        camera.read = stalled
        try:
            notice = await next_json(ws, "failsafe", timeout=3)
            assert "camera failed" in notice["reason"] and "no frame" in notice["reason"]
            assert throttle_us(daemon) == pytest.approx(1500, abs=TICK)
            assert (await daemon.status())["mode"] == "manual"
        finally:
            release.set()
            camera.read = real_read
