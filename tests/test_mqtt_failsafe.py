"""The MQTT pilot's failsafe: silence, a broker that dies or never came, a daemon that dies."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TOKEN
from helpers import TICK, throttle_us, wait_until
from test_mqtt import (
    LIGHT,
    Mosquitto,
    bridge_up,
    broker_fixture,  # noqa: F401  (the `broker` fixture)
    listening,
    mqtt_section,
    needs_mosquitto,
)

from rolle.car import codes

pytestmark = needs_mosquitto

NEUTRAL = 1500


def link_state(d) -> str | None:
    return (d.car.links.get("mqtt") or {}).get("state")


def failsafes(d) -> list[dict]:
    """The failsafe notices the car sends from now on, as every front-end sees them."""
    seen: list[dict] = []
    d.car.subscribe(lambda msg: seen.append(msg) if msg.get("type") == "failsafe" else None)
    return seen


async def test_silence_on_the_drive_topics_is_neutral_after_the_command_timeout(
    start_daemon, broker
):
    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d:
        async with listening(broker, "RollE_MKII/notice") as me:
            await bridge_up(d)
            loop = asyncio.get_running_loop()
            await me.client.publish("RollE_MKII/throttle", "0.5")
            last = loop.time()  # nothing is published after this
            await wait_until(lambda: throttle_us(d) > NEUTRAL + 100)
            await wait_until(lambda: abs(throttle_us(d) - NEUTRAL) < TICK, timeout=3.0)
            elapsed = loop.time() - last
            timeout = d.cfg.failsafe.command_timeout_s
            assert timeout <= elapsed < timeout + 1.0  # the watchdog, with slack for a loaded CI
            notice = await me.wait("RollE_MKII/notice", lambda m: m.json()["type"] == "failsafe")
            assert notice.json()["code"] == codes.NO_COMMAND
            assert d.car.holder is None


async def test_a_dead_broker_is_neutral_at_once_and_the_bridge_comes_back(start_daemon, broker):
    # A long command timeout: only the dropped link can explain a prompt neutral.
    async with start_daemon(mqtt=mqtt_section(broker), failsafe={"command_timeout_s": 3.0}, **LIGHT) as d:  # fmt: skip
        seen = failsafes(d)
        async with listening(broker) as me:
            await bridge_up(d)
            await me.client.publish("RollE_MKII/throttle", "0.5")
            await wait_until(lambda: throttle_us(d) > NEUTRAL + 100)
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            broker.kill()
            await wait_until(lambda: abs(throttle_us(d) - NEUTRAL) < TICK, timeout=2.0)
            assert loop.time() - t0 < 1.5  # at once, well before the 3 s watchdog
        assert [m["code"] for m in seen] == [codes.BROKER_LOST]
        assert d.car.holder is None
        await wait_until(lambda: link_state(d) in ("down", "connecting"))
        # the daemon runs on: the page still drives, and telemetry shows the link down
        st = await d.status()
        assert st["mqtt"]["state"] in ("down", "connecting")
        assert st["mqtt"]["broker"] == broker.url
        assert not d.task.done()
        broker.start()  # the same port
        await bridge_up(d, timeout=15.0)  # backoff: 0.5 s, doubling
        async with listening(broker, "RollE_MKII/error") as me:
            # the stop latched the throttle: centre it, then drive again
            await me.client.publish("RollE_MKII/throttle", "0.5")
            err = await me.error("RollE_MKII/throttle")
            assert err["code"] == codes.STOP_LATCHED
            await me.client.publish("RollE_MKII/throttle", "0")
            await me.client.publish("RollE_MKII/throttle", "0.5")
            await wait_until(lambda: throttle_us(d) > NEUTRAL + 100)


async def test_a_dead_broker_leaves_a_websocket_pilot_driving(start_daemon, broker):
    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d:
        await bridge_up(d)
        ws = await d.ws()

        async def page():
            while True:  # the page's steady 10 Hz
                await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.5})
                await asyncio.sleep(0.1)

        driving = asyncio.create_task(page())
        try:
            await wait_until(lambda: throttle_us(d) > NEUTRAL + 100)
            holder = d.car.holder
            broker.kill()
            await wait_until(lambda: link_state(d) != "connected")
            await asyncio.sleep(0.3)
            assert d.car.holder == holder and throttle_us(d) > NEUTRAL + 100
        finally:
            driving.cancel()
            await ws.close()


async def test_the_daemon_starts_without_its_broker_and_connects_when_it_comes(
    start_daemon, tmp_path
):
    folder = tmp_path / "late"
    folder.mkdir()
    late = Mosquitto(folder)  # a port, but nothing listens yet
    async with start_daemon(mqtt=mqtt_section(late), **LIGHT) as d:
        await wait_until(lambda: link_state(d) == "down", timeout=5.0)
        assert (await d.status())["mode"] == "manual"  # the daemon serves regardless
        late.start()
        try:
            await bridge_up(d, timeout=15.0)
            async with listening(late) as me:
                await me.client.publish("RollE_MKII/throttle", "0.3")
                await wait_until(lambda: throttle_us(d) > NEUTRAL + 50)
        finally:
            late.kill()


# ---- the last will: the daemon dies without a goodbye ----


@pytest.mark.skipif(sys.platform != "linux", reason="SIGKILL of a child process")
async def test_a_killed_daemon_is_marked_offline_by_its_last_will(broker, tmp_path):
    cfg = tmp_path / "rolle.toml"
    cfg.write_text(
        '[hw]\nbackend = "sim"\nbus_check_s = 0.0\n'
        "[camera]\nfps = 10.0\n"
        "[autopilot]\nshipped_model = false\n"
        f'[mqtt]\nbroker = "{broker.url}"\nprefix = "RollE/will/"\n'
    )
    env = {**os.environ, "ROLLE_TOKEN": TOKEN}
    proc = subprocess.Popen(
        [sys.executable, "-m", "rolle", "serve", "--config", str(cfg), "--host", "127.0.0.1",
         "--port", "0", "--data-dir", str(tmp_path / "data")],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        cwd=Path(__file__).resolve().parent.parent,
    )  # fmt: skip
    try:
        async with listening(broker, "RollE/will/status") as me:
            online = await me.wait("RollE/will/status", lambda m: m.json()["online"], timeout=60)
            assert online.json()["mqtt"]["state"] == "connected"
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            offline = await me.wait("RollE/will/status", lambda m: not m.json()["online"])
            assert offline.json() == {"online": False, "reason": "connection lost"}
        async with listening(broker, "RollE/will/status") as later:  # and it stays retained
            kept = await later.wait("RollE/will/status", lambda m: m.retain)
            assert kept.json()["online"] is False
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        proc.wait(10)


async def test_a_hung_broker_cannot_hold_the_daemon_s_shutdown(start_daemon, broker):
    loop = asyncio.get_running_loop()
    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d:
        await bridge_up(d)
        async with broker.client() as me:
            await me.publish("RollE_MKII/throttle", "0.5")
        await wait_until(lambda: throttle_us(d) > NEUTRAL + 100)
        broker.proc.send_signal(signal.SIGSTOP)  # the link stays open; nothing answers
        try:
            t0 = loop.time()
            d.daemon.request_stop()
            await asyncio.wait_for(asyncio.shield(d.task), 10.0)
            assert loop.time() - t0 < 5.0  # the offline status and the goodbye are bounded
            assert abs(throttle_us(d) - NEUTRAL) < TICK
        finally:
            broker.proc.send_signal(signal.SIGCONT)
