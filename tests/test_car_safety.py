"""The car's safety rules, whatever the front-end: a stop that latches, no stale commands,
only `drive` keeps a manual throttle alive, a watchdog that fires while an inference
hangs, and a drive loop that ends on the first cancel (Python 3.11's `wait_for`)."""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import signal

import pytest
from browser_helpers import tiny_model
from conftest import next_json
from helpers import TICK, steer_us, throttle_us, wait_until
from test_autopilot import activate, upload

from rolle.drive import drive_loop
from rolle.hw.camera import Frame
from rolle.hw.fakebus import channel_writes
from rolle.mailbox import Latest

NEUTRAL = 1500.0


def neutral(d) -> bool:
    return abs(throttle_us(d) - NEUTRAL) < TICK


async def drive_for(ws, seconds: float, steering: float, throttle: float, hz: float = 20.0):
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        await ws.send_json({"type": "drive", "steering": steering, "throttle": throttle})
        await asyncio.sleep(1 / hz)


# -- finding 7: a stop that latches --


async def test_a_bystanders_stop_is_not_undone_by_the_pilots_next_drive(daemon):
    pilot, bystander = await daemon.ws(), await daemon.ws()
    await pilot.send_json({"type": "drive", "steering": 0.0, "throttle": 0.5})
    await wait_until(lambda: throttle_us(daemon) > 1600)
    await bystander.send_json({"type": "stop"})
    notice = await next_json(pilot, "failsafe")
    assert notice["code"] == "stop_pressed"
    # The pilot's key is still down: its drives keep coming and must not resume driving.
    await drive_for(pilot, 0.4, 0.3, 0.5)
    assert neutral(daemon)
    latched = await next_json(pilot, "error")
    assert latched["code"] == "stop_latched" and latched["about"] == "drive"
    status = await daemon.status()
    assert status["latched"] is True and status["mode"] == "manual"
    assert status["steering"] == pytest.approx(0.3)  # the wheels still steer
    # Letting go (throttle 0), then pushing again, drives.
    await pilot.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
    await drive_for(pilot, 0.2, 0.0, 0.5)
    assert throttle_us(daemon) > 1600
    assert (await daemon.status())["latched"] is False
    await pilot.close()
    await bystander.close()


async def test_the_latch_refusal_is_sent_once_per_latch(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.5})
    await wait_until(lambda: throttle_us(daemon) > 1600)
    await ws.send_json({"type": "stop"})
    await next_json(ws, "failsafe")
    await drive_for(ws, 0.5, 0.0, 0.5)
    errors = []
    with pytest.raises(TimeoutError):
        while True:
            errors.append(await next_json(ws, "error", timeout=0.3))
    assert [e["code"] for e in errors] == ["stop_latched"]
    await ws.close()


async def test_commands_queued_during_a_blackout_do_not_resume_driving(daemon):
    ws = await daemon.ws()
    await drive_for(ws, 0.3, 0.0, 0.5)
    assert throttle_us(daemon) > 1600
    # The link goes quiet (Wi-Fi blackout): the watchdog stops the car...
    await asyncio.sleep(1.0)
    assert neutral(daemon)
    before = len(channel_writes(daemon.bus, daemon.cfg.throttle.channel))
    # ...then the link returns and delivers everything the page queued, in one burst.
    for _ in range(20):
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.5})
    await asyncio.sleep(0.3)
    assert neutral(daemon), "a stale burst took control again"
    writes = channel_writes(daemon.bus, daemon.cfg.throttle.channel)[before:]
    assert all(abs(us - NEUTRAL) < TICK for us in writes)
    await ws.close()


@pytest.mark.parametrize(
    "message",
    [
        {"type": "heartbeat"},
        {"type": "record", "on": False},
        {"type": "autopilot", "throttle": 0.3},
        {"type": "mode", "mode": "manual"},
    ],
)
async def test_only_drive_keeps_a_manual_throttle_alive(daemon, message):
    ws = await daemon.ws()
    await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.5})
    await wait_until(lambda: throttle_us(daemon) > 1600)
    loop = asyncio.get_running_loop()
    sent = loop.time()
    while loop.time() - sent < 1.0:
        await ws.send_json(message)
        await asyncio.sleep(0.05)
        if neutral(daemon):
            break
    assert neutral(daemon), f"{message['type']} alone kept the throttle for 1 s"
    assert loop.time() - sent < 0.5 + 0.25  # the command timeout, with room for a loaded machine
    notice = await next_json(ws, "failsafe")
    assert notice["code"] == "no_command"
    await ws.close()


async def test_every_failsafe_latches_the_throttle(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.5})
    await wait_until(lambda: throttle_us(daemon) > 1600)
    await ws.close()  # pilot_disconnected
    await wait_until(lambda: neutral(daemon))
    assert (await daemon.status())["latched"] is True
    ws = await daemon.ws()
    await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.5})
    assert (await next_json(ws, "error"))["code"] == "stop_latched"
    assert neutral(daemon)
    await ws.close()


async def test_a_viewer_closing_its_tab_logs_no_failsafe(daemon, caplog):
    pilot = await daemon.ws()
    await pilot.send_json({"type": "drive", "steering": 0.0, "throttle": 0.3})
    await wait_until(lambda: throttle_us(daemon) > 1550)
    viewer = await daemon.ws()
    await next_json(viewer, "hello")
    with caplog.at_level(logging.INFO, logger="rolle"):
        await viewer.close()
        await asyncio.sleep(0.1)
    assert not [r for r in caplog.records if "failsafe" in r.getMessage()]
    assert throttle_us(daemon) > 1550  # the pilot still drives
    await pilot.close()


# -- finding 2: an inference that hangs --


def hang(model) -> None:
    """The model's sandbox process stops answering mid-inference, as a model that hangs
    inside onnxruntime would (SIGSTOP: it neither answers nor dies)."""
    os.kill(model.pid, signal.SIGSTOP)


def gone(pid: int) -> bool:
    """The process has ended and been reaped (no zombie left)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


async def test_a_hanging_inference_stops_an_autonomous_car_and_the_camera_keeps_running(daemon):
    car = daemon.car
    model = car.autopilot.model  # the shipped model, in its sandbox process
    ws = await daemon.ws()
    await ws.send_json({"type": "mode", "mode": "autonomous"})
    assert (await next_json(ws, "mode"))["mode"] == "autonomous"

    async def heartbeats():
        while True:
            await ws.send_json({"type": "heartbeat"})
            await asyncio.sleep(0.05)

    beat = asyncio.create_task(heartbeats())
    try:
        await wait_until(lambda: throttle_us(daemon) > 1550)
        hang(model)
        loop = asyncio.get_running_loop()
        hung = loop.time()
        notice = await next_json(ws, "failsafe", timeout=3)
        assert notice["code"] == "model_stalled"
        assert loop.time() - hung < 0.5 + 0.3  # the command timeout, with room
        assert neutral(daemon) and (await daemon.status())["mode"] == "manual"
        frames = daemon.daemon.frames.seq
        await asyncio.sleep(0.5)
        assert daemon.daemon.frames.seq - frames >= 8  # the camera never waited for the model
    finally:
        beat.cancel()
    await ws.close()


async def test_a_hung_inference_has_its_process_killed_and_drops_the_model(start_daemon):
    async with start_daemon(autopilot={"inference_timeout_s": 0.3}) as d:
        car = d.car
        model = car.autopilot.model
        hang(model)
        await wait_until(lambda: car.autopilot.model is None, timeout=3)
        assert (await d.status())["model"] is None
        await wait_until(lambda: gone(model.pid), timeout=3)


# -- finding 6: SIGTERM on Python 3.11 --


async def test_the_drive_loop_ends_when_cancelled_in_the_same_iteration_as_a_frame():
    class Car:
        seen = 0

        async def on_frame(self, frame):
            self.seen += 1

    frames: Latest[Frame] = Latest()
    task = asyncio.create_task(drive_loop(Car(), frames))
    await asyncio.sleep(0)  # the loop now waits for a frame
    for _ in range(50):
        frames.put(Frame(0, 0.0, None))
        task.cancel()  # the frame and the cancel land in the same loop iteration
        done, _ = await asyncio.wait({task}, timeout=1.0)
        assert task in done and task.cancelled(), "the cancellation was swallowed"
        task = asyncio.create_task(drive_loop(Car(), frames))
        await asyncio.sleep(0)
    task.cancel()


async def test_sigterm_ends_the_daemon_while_frames_keep_coming(start_daemon):
    for _ in range(5):
        async with start_daemon() as d:
            await asyncio.sleep(0.1)
            d.daemon.request_stop()
            assert await asyncio.wait_for(asyncio.shield(d.task), 5) == 0
            assert steer_us(d) == pytest.approx(NEUTRAL, abs=TICK) and neutral(d)


# -- codes on every refusal --


@pytest.mark.parametrize(
    ("text", "code"),
    [
        ("not json", "bad_message"),
        ("[1, 2]", "bad_message"),
        ('{"type": "drive", "steering": NaN, "throttle": 0}', "bad_message"),
        ('{"type": "drive", "steering": "left", "throttle": 0}', "bad_message"),
        ('{"type": "drive", "steering": 0, "throttle": 0, "takeover": "yes"}', "bad_message"),
        ('{"type": "fly"}', "unknown_type"),
        ('{"type": "reset"}', None),  # the simulator: allowed
        ('{"type": "calibrate", "steering": {"centre_us": 1500}}', "calibrating"),
        ('{"type": "calibrate", "throttle": {"neutral_us": 1510}}', "calibrating"),
    ],
)
async def test_every_refusal_carries_a_code(daemon, text, code):
    ws = await daemon.ws()
    await next_json(ws, "hello")
    await ws.send_str(text)
    if code is None:
        with pytest.raises(TimeoutError):
            await next_json(ws, "error", timeout=0.5)
    else:
        err = await next_json(ws, "error")
        assert err["code"] == code and err["error"]
    assert not ws.closed
    await ws.close()


async def test_another_pilots_drive_is_refused_with_a_code(daemon):
    a, b = await daemon.ws(), await daemon.ws()
    await a.send_json({"type": "drive", "steering": 0.5, "throttle": 0.0})
    await wait_until(lambda: daemon.car.holder is not None)
    await b.send_json({"type": "drive", "steering": -0.5, "throttle": 0.0})
    err = await next_json(b, "error")
    assert err["code"] == "another_pilot" and err["about"] == "drive"
    assert steer_us(daemon) == pytest.approx(1650, abs=TICK)
    await a.close()
    await b.close()


async def test_a_model_upload_refusal_carries_a_code(daemon, tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    status, body = await upload(daemon, bad)
    assert status == 400 and body["code"] == "bad_model"
    status, body = await activate(daemon, "nosuch.onnx")
    assert status == 404 and body["code"] == "model_not_found"
    good = tiny_model(tmp_path / "fine.onnx", 0.1)
    assert (await upload(daemon, good))[0] == 201


# -- finding 8: full disks and missing file handles get replies --


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


async def test_record_on_a_full_disk_is_refused_with_a_reply(daemon):
    daemon.daemon.recorder.writer_factory = _no_space
    ws = await daemon.ws()
    await ws.send_json({"type": "record", "on": True})
    err = await next_json(ws, "error")
    assert err["code"] == "storage" and "No space left" in err["error"]
    assert (await daemon.status())["recording"] is False
    await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})  # still connected
    assert not ws.closed
    await ws.close()


async def test_saving_a_calibration_on_a_full_disk_is_refused_and_changes_no_file(
    daemon, tmp_path, monkeypatch
):
    path = tmp_path / "rolle.toml"
    path.write_text("# my car\n[steering]\nleft_us = 1200.0  # measured\n")
    daemon.car.config_file = path
    monkeypatch.setattr("rolle.configfile.os.replace", _no_space)
    ws = await daemon.ws()
    await ws.send_json({"type": "calibrate", "steering": {"left_us": 1250.0}, "save": True})
    err = await next_json(ws, "error")
    assert err["code"] == "storage" and err["about"] == "calibrate"
    assert path.read_text() == "# my car\n[steering]\nleft_us = 1200.0  # measured\n"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    assert not ws.closed
    await ws.close()


async def test_the_pages_save_keeps_the_users_comments(daemon, tmp_path):
    path = tmp_path / "rolle.toml"
    path.write_text(
        "# my car, tuned on the lino floor\n[steering]\nleft_us = 1200.0  # measured\n"
        "\n[camera]\nrotation = 180  # upside down, as the paper's\n"
    )
    daemon.car.config_file = path
    ws = await daemon.ws()
    await ws.send_json({"type": "calibrate", "steering": {"left_us": 1250.0}, "save": True})
    answer = await next_json(ws, "calibration")
    assert answer["saved_to"] == str(path)
    text = path.read_text()
    assert text.startswith(
        "# my car, tuned on the lino floor\n[steering]\nleft_us = 1250.0  # measured\n"
    )
    assert "rotation = 180  # upside down, as the paper's" in text
    assert (tmp_path / "rolle.toml.bak").read_text().count("left_us = 1200.0") == 1
    await ws.close()


async def test_a_stopping_daemon_tells_its_pilot_before_it_goes(start_daemon):
    async with start_daemon() as d:
        ws = await d.ws()
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.5})
        await wait_until(lambda: throttle_us(d) > 1600)
        d.daemon.request_stop()
        notice = await next_json(ws, "failsafe")
        assert notice["code"] == "shutdown"
        assert neutral(d)
