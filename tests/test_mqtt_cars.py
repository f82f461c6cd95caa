"""Several cars on one broker, and an autopilot in another process that drives over MQTT."""

from __future__ import annotations

import asyncio
import contextlib
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import TICK, steer_us, throttle_us, wait_until
from test_mqtt import (
    LIGHT,
    bridge_up,
    broker_fixture,  # noqa: F401  (the `broker` fixture)
    listening,
    mqtt_section,
    needs_mosquitto,
)

from rolle.hw.fakebus import channel_writes

pytestmark = needs_mosquitto

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "mqtt_autopilot.py"


async def test_two_cars_on_one_broker_each_drive_on_their_own_prefix(start_daemon, broker):
    car1 = mqtt_section(broker, prefix="RollE/car1/")
    car2 = mqtt_section(broker, prefix="RollE/car2/", conventions="paper")
    async with start_daemon(mqtt=car1, **LIGHT) as d1, start_daemon(mqtt=car2, **LIGHT) as d2:
        async with listening(broker, "RollE/+/status") as me:
            await bridge_up(d1)
            await bridge_up(d2)
            pub = me.client.publish
            car1_stops: list = []
            d1.car.subscribe(
                lambda m: car1_stops.append(m) if m.get("code") == "stop_pressed" else None
            )
            await pub("RollE/car1/steering", "-1")  # car 1: full left, RollE's signs
            await pub("RollE/car2/steering", "-1")  # car 2: full right, the paper's signs
            await wait_until(lambda: abs(steer_us(d1) - 1200) < TICK)
            await wait_until(lambda: abs(steer_us(d2) - 1800) < TICK)
            await pub("RollE/car2/throttle", "-0.5")  # car 2 forward; car 1 stays put
            await wait_until(lambda: throttle_us(d2) > 1600)
            assert throttle_us(d1) == pytest.approx(1500, abs=TICK)
            # a stop on one car's prefix stops that car only
            await pub("RollE/car2/stop", "")
            await wait_until(lambda: abs(throttle_us(d2) - 1500) < TICK)
            assert d2.car.latched and car1_stops == []
            # each car's retained status lives under its own prefix
            for name in ("car1", "car2"):
                status = await me.wait(f"RollE/{name}/status", lambda m: m.json()["online"])
                assert status.json()["mqtt"]["state"] == "connected"


async def test_the_example_autopilot_steers_the_simulated_car_from_camera_frames(
    start_daemon, broker
):
    mqtt = mqtt_section(broker, camera_hz=10)
    async with start_daemon(mqtt=mqtt, sim={"track": "oval"}, **LIGHT) as d:
        await bridge_up(d)
        sim = d.daemon.sim
        sim.start_index = 100  # 1 m into the oval's first bend: the autopilot has to turn
        sim.reset()
        holders: list = []
        d.car.subscribe(lambda m: holders.append(m["pilot"]) if m["type"] == "control" else None)
        writes_before = len(channel_writes(d.bus, d.cfg.steering.channel))
        proc = subprocess.Popen(
            [sys.executable, str(EXAMPLE), "--broker", f"127.0.0.1:{broker.port}",
             "--prefix", "RollE_MKII/", "--seconds", "4", "--throttle", "0.3"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            await wait_until(lambda: throttle_us(d) > 1550, timeout=20.0)  # frames in, drives out
            start = d.car.telemetry.peek()["sim"]
            out, _ = await asyncio.to_thread(proc.communicate, timeout=30)
            assert proc.returncode == 0, out
        finally:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
        end = d.car.telemetry.peek()["sim"]
        steering = channel_writes(d.bus, d.cfg.steering.channel)[writes_before:]
        assert holders and holders[0] == f"mqtt:127.0.0.1:{broker.port}"
        assert len({round(us) for us in steering}) >= 3  # it steers, frame by frame
        assert min(steering) < 1500 - 60  # into the left-hand bend, not just wobbles
        assert end["distance_m"] - start["distance_m"] > 0.3
        assert abs(end["yaw"] - start["yaw"]) > 0.2  # the car turned with the track
        # on its way out it centred the throttle
        await wait_until(lambda: abs(throttle_us(d) - 1500) < TICK, timeout=3.0)
