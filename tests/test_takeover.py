"""Taking over from the model without leaving autonomous mode, counting it live, and recording it."""

from __future__ import annotations

import asyncio
import csv
import json
import math

import pytest
from conftest import next_json
from helpers import TICK, steer_us, throttle_us, wait_until

from rolle.car.autonomy import AutonomyCounter, LapTimer, autonomy_percent


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


# -- the formula, on a clock the test moves --


def test_autonomy_is_the_simulators_formula():
    assert autonomy_percent(0, 60.0) == 100.0
    assert autonomy_percent(2, 60.0) == pytest.approx(80.0)
    assert autonomy_percent(20, 60.0) == 0.0  # floored
    assert autonomy_percent(1, 0.0) == 0.0


def test_each_takeover_counts_once_and_sessions_are_summarised():
    clock = Clock()
    counter = AutonomyCounter(clock=clock, wall=clock)
    assert counter.fields()["autonomy"] is None
    counter.start()
    clock.t += 30
    assert counter.takeover(True) is True
    assert counter.takeover(True) is False  # still the same takeover
    clock.t += 2
    counter.takeover(False)
    clock.t += 28
    fields = counter.fields()
    assert fields["interventions"] == 1 and fields["autonomous_s"] == 60.0
    assert fields["autonomy"] == pytest.approx(90.0)
    summary = counter.end()
    assert summary["interventions"] == 1 and summary["autonomy"] == pytest.approx(90.0)
    after = counter.fields()
    assert after["autonomy"] is None and after["last_session"]["autonomy"] == pytest.approx(90.0)


def test_laps_marked_by_hand():
    clock = Clock()
    laps = LapTimer(clock=clock)
    assert laps.fields() is None
    assert laps.mark() is None
    clock.t += 12.5
    assert laps.mark() == pytest.approx(12.5)
    clock.t += 11.0
    laps.mark()
    clock.t += 3.0
    assert laps.fields() == {"count": 2, "current_s": 3.0, "last_s": 11.0, "best_s": 11.0}


# -- the running car, with the shipped model --


async def autonomous(d):
    ws = await d.ws()
    await ws.send_json({"type": "heartbeat"})
    await ws.send_json({"type": "mode", "mode": "autonomous"})
    assert (await next_json(ws, "mode"))["mode"] == "autonomous"
    return ws


async def beat(ws, seconds: float, **drive):
    """The page's 20 Hz tick: takeover drives while the keys are held, else heartbeats."""
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        if drive:
            await ws.send_json({"type": "drive", **drive})
        else:
            await ws.send_json({"type": "heartbeat"})
        await asyncio.sleep(0.05)


async def test_a_takeover_steers_within_one_message_and_the_model_resumes(daemon):
    ws = await autonomous(daemon)
    await beat(ws, 0.4)
    assert throttle_us(daemon) > 1550  # the model drives at the autopilot throttle
    await ws.send_json({"type": "drive", "steering": -1.0, "throttle": 0.2, "takeover": True})
    await wait_until(lambda: abs(steer_us(daemon) - 1200) < TICK, timeout=0.2)
    await beat(ws, 0.3, steering=-1.0, throttle=0.2, takeover=True)
    st = await daemon.status()
    assert st["mode"] == "autonomous" and st["takeover"] is True and st["interventions"] == 1
    assert st["steering"] == -1.0 and st["throttle"] == pytest.approx(0.2)
    telemetry = await next_json(ws, "telemetry")
    assert isinstance(telemetry["predicted"], float)  # the model keeps running, and is shown
    # Hands off: drives without takeover (or heartbeats) give the wheel back.
    await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
    await beat(ws, 0.3)
    st = await daemon.status()
    assert st["takeover"] is False and st["mode"] == "autonomous"
    assert st["throttle"] == pytest.approx(st["autopilot_throttle"])
    assert abs(steer_us(daemon) - 1200) > 20  # the model steers again
    # A second takeover is a second intervention.
    await beat(ws, 0.2, steering=1.0, throttle=0.1, takeover=True)
    await beat(ws, 0.2)
    st = await daemon.status()
    assert st["interventions"] == 2
    expected = max(0.0, 100 * (1 - 2 * 6 / st["autonomous_s"]))
    assert st["autonomy"] == pytest.approx(expected, abs=0.5)
    await ws.close()


async def test_leaving_autonomous_mode_keeps_a_session_summary(daemon):
    ws = await autonomous(daemon)
    await beat(ws, 0.2, steering=0.5, throttle=0.1, takeover=True)
    await beat(ws, 0.3)
    await ws.send_json({"type": "mode", "mode": "manual"})
    summary = await next_json(ws, "session")
    assert summary["interventions"] == 1 and summary["autonomous_s"] > 0.4
    assert summary["autonomy"] == pytest.approx(
        max(0.0, 100 * (1 - 6 / summary["autonomous_s"])), abs=0.1
    )
    st = await daemon.status()
    assert st["autonomy"] is None and st["last_session"]["interventions"] == 1
    await ws.close()


async def test_takeover_in_manual_mode_is_just_a_drive(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "drive", "steering": 0.5, "throttle": 0.3, "takeover": True})
    await wait_until(lambda: throttle_us(daemon) > 1550)
    st = await daemon.status()
    assert st["takeover"] is False and st["interventions"] == 0
    await ws.close()


async def test_a_silent_takeover_is_stopped_by_the_watchdog(daemon):
    ws = await autonomous(daemon)
    await beat(ws, 0.2, steering=0.5, throttle=0.3, takeover=True)
    notice = await next_json(ws, "failsafe", timeout=2)
    assert notice["code"] == "no_command"
    st = await daemon.status()
    assert st["mode"] == "manual" and st["throttle"] == 0.0 and st["takeover"] is False
    await ws.close()


async def test_recorded_rows_say_manual_autonomous_or_takeover_and_carry_the_prediction(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
    await ws.send_json({"type": "record", "on": True})
    run_id = (await next_json(ws, "recording"))["run"]
    await beat(ws, 0.4, steering=0.0, throttle=0.2)
    await ws.send_json({"type": "mode", "mode": "autonomous"})
    await beat(ws, 0.4)
    await beat(ws, 0.4, steering=-0.6, throttle=0.2, takeover=True)
    await beat(ws, 0.4)
    await ws.send_json({"type": "mode", "mode": "manual"})
    await beat(ws, 0.2, steering=0.0, throttle=0.0)
    await ws.send_json({"type": "record", "on": False})
    await next_json(ws, "recording")
    await wait_until(lambda: not daemon.daemon.recorder.busy(run_id), timeout=10)
    await ws.close()

    run = daemon.daemon.data_dir / "runs" / run_id
    with open(run / "driving_log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == [
        "frame", "timestamp", "image", "steering", "throttle", "mode", "predicted",
        "predicted_throttle",  # issue 21 appended it
    ]  # fmt: skip
    # The shipped model predicts throttle too: each row with a prediction has both.
    assert all((r["predicted_throttle"] == "") == (r["predicted"] == "") for r in rows)
    assert all(math.isfinite(float(r["predicted_throttle"])) for r in rows if r["predicted"])
    modes = [r["mode"] for r in rows]
    assert {"manual", "autonomous", "takeover"} <= set(modes)
    # Takeover rows hold what the pilot commanded; every row the model saw has its prediction.
    takeover = [r for r in rows if r["mode"] == "takeover"]
    assert all(float(r["steering"]) == pytest.approx(-0.6) for r in takeover[1:])
    predicted = [r["predicted"] for r in rows]
    assert sum(1 for p in predicted if p) >= 0.8 * len(rows)
    assert all(-1.0 <= float(p) <= 1.0 for p in predicted if p)
    meta = json.loads((run / "run.json").read_text())
    sessions = meta["autonomy_sessions"]
    assert len(sessions) == 1 and sessions[0]["interventions"] == 1
    assert sessions[0]["end"] is not None


async def test_marking_laps_by_hand_shows_in_telemetry_and_the_run(start_daemon):
    async with start_daemon() as d:
        ws = await d.ws()
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
        await ws.send_json({"type": "record", "on": True})
        run_id = (await next_json(ws, "recording"))["run"]
        await ws.send_json({"type": "lap"})
        assert (await next_json(ws, "lap"))["lap_s"] is None
        await asyncio.sleep(0.3)
        await ws.send_json({"type": "lap"})
        lap = await next_json(ws, "lap")
        assert lap["lap_s"] == pytest.approx(0.3, abs=0.15)
        await ws.send_json({"type": "record", "on": False})
        await next_json(ws, "recording")
        await wait_until(lambda: not d.daemon.recorder.busy(run_id), timeout=10)
        meta = json.loads((d.daemon.data_dir / "runs" / run_id / "run.json").read_text())
        assert [m["lap_s"] for m in meta["laps"]][0] is None and len(meta["laps"]) == 2
        await ws.close()


async def test_status_and_telemetry_come_from_one_snapshot(daemon):
    ws = await daemon.ws()
    telemetry = await next_json(ws, "telemetry")
    status = await daemon.status()
    frame_only = {"type", "t", "frame", "predicted", "latency_ms", "inference_ms", "control"}
    frame_only |= {"sent_age_ms", "sim"}
    assert set(status) - {"sim", "version"} == set(telemetry) - frame_only
    await ws.close()


async def test_a_run_that_ends_during_a_session_keeps_the_session_so_far(daemon):
    ws = await autonomous(daemon)
    await ws.send_json({"type": "record", "on": True})
    run_id = (await next_json(ws, "recording"))["run"]
    await beat(ws, 0.2, steering=0.4, throttle=0.1, takeover=True)
    await beat(ws, 0.2)
    await ws.send_json({"type": "record", "on": False})
    await next_json(ws, "recording")
    await wait_until(lambda: not daemon.daemon.recorder.busy(run_id), timeout=10)
    meta = json.loads((daemon.daemon.data_dir / "runs" / run_id / "run.json").read_text())
    (session,) = meta["autonomy_sessions"]
    assert session["open"] is True and session["end"] is None and session["interventions"] == 1
    assert (await daemon.status())["mode"] == "autonomous"  # the session itself goes on
    await ws.close()


async def test_heartbeats_alone_end_a_takeover(daemon):
    ws = await autonomous(daemon)
    await beat(ws, 0.2, steering=-1.0, throttle=0.3, takeover=True)
    assert (await daemon.status())["takeover"] is True
    await beat(ws, 0.3)  # the page lost the keys and only beats: the pilot's throttle must not stay
    st = await daemon.status()
    assert st["takeover"] is False and st["throttle"] == pytest.approx(st["autopilot_throttle"])
    await ws.close()
