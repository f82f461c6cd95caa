"""The MQTT bridge against a real Mosquitto and the in-process simulator daemon.

Each test starts its own broker on a free loopback port (so no retained message
leaks from one test to the next) and stops it. The other test_mqtt_* modules use
the `Mosquitto` and `Inbox` helpers and the `broker` fixture defined here.
"""

from __future__ import annotations

import asyncio
import contextlib
import getpass
import json
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import aiomqtt
import pytest
from helpers import TICK, steer_us, throttle_us, wait_until

from rolle import config
from rolle.car import Refused, codes
from rolle.config import ConfigError, MqttConfig
from rolle.mqtt import number, switch

MOSQUITTO = shutil.which("mosquitto") or (
    "/usr/sbin/mosquitto" if Path("/usr/sbin/mosquitto").exists() else None
)
needs_mosquitto = pytest.mark.skipif(
    MOSQUITTO is None, reason="needs the mosquitto broker (apt-get install mosquitto)"
)
# The daemon under test: a lighter camera and no model, so the broker has the CPU it needs.
LIGHT = {"camera": {"fps": 15.0}, "autopilot": {"shipped_model": False}}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Mosquitto:
    """A broker of our own on loopback: started, killed (no goodbye) and restarted on one port."""

    def __init__(self, folder: Path, extra: str = "", bind: str = "127.0.0.1") -> None:
        self.folder = folder
        self.port = free_port()
        self.extra = extra
        self.bind = bind  # "": every address of this machine, as a broker on a network listens
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"

    def start(self, timeout: float = 10.0) -> None:
        conf = self.folder / "mosquitto.conf"
        listener = f"listener {self.port} {self.bind}".rstrip()
        conf.write_text(
            f"{listener}\n"
            # Started as root, mosquitto would drop to its own user and lose our files.
            f"user {getpass.getuser()}\n"
            "persistence false\n"
            "set_tcp_nodelay true\n"  # as docs/mqtt.md advises for the car's broker
            "log_dest stderr\nlog_type error\nlog_type warning\n"
            f"{self.extra or 'allow_anonymous true'}\n"
        )
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(conf)], stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.port), 0.2).close()
                return
            except OSError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("mosquitto did not start") from None
                time.sleep(0.02)

    def kill(self) -> None:
        """The broker dies: every client's connection drops without a DISCONNECT."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def client(self, **kwargs) -> aiomqtt.Client:
        return aiomqtt.Client("127.0.0.1", self.port, timeout=5.0, **kwargs)


@pytest.fixture(name="broker")
def broker_fixture(tmp_path):
    folder = tmp_path / "broker"
    folder.mkdir()
    b = Mosquitto(folder)
    b.start()
    yield b
    b.kill()


@dataclass
class Msg:
    topic: str
    payload: bytes
    retain: bool

    def json(self) -> dict:
        return json.loads(self.payload)


class Inbox:
    """Everything a test client received, in order, with waits that have room to spare."""

    def __init__(self, client: aiomqtt.Client) -> None:
        self.client = client
        self.messages: list[Msg] = []
        self._new = asyncio.Event()

    async def pump(self) -> None:
        async for m in self.client.messages:
            self.messages.append(Msg(str(m.topic), bytes(m.payload), bool(m.retain)))
            self._new.set()

    def mark(self) -> int:
        return len(self.messages)

    def on(self, topic: str, since: int = 0) -> list[Msg]:
        return [m for m in self.messages[since:] if m.topic == topic]

    async def wait(self, topic: str, pred=lambda m: True, timeout: float = 5.0, since: int = 0):
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        i = since
        while True:
            while i < len(self.messages):
                m = self.messages[i]
                i += 1
                if m.topic == topic and pred(m):
                    return m
            self._new.clear()
            left = deadline - loop.time()
            if left <= 0:
                seen = [(m.topic, m.payload[:80]) for m in self.messages[since:]][-5:]
                raise AssertionError(f"nothing on {topic} in time; last seen {seen}")
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(left):
                    await self._new.wait()

    async def error(self, topic: str, since: int = 0, **kwargs) -> dict:
        """The next <prefix>error answer about `topic`."""
        prefix = topic.rpartition("/")[0] + "/"
        m = await self.wait(prefix + "error", lambda m: m.json()["topic"] == topic, since=since)
        return m.json()


@contextlib.asynccontextmanager
async def listening(broker: Mosquitto, *topics: str):
    """A test's own MQTT client: publishes with `.client`, and collects what it hears."""
    async with broker.client() as client:
        inbox = Inbox(client)
        for topic in topics:
            await client.subscribe(topic)
        task = asyncio.create_task(inbox.pump())
        try:
            yield inbox
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)


async def bridge_up(d, timeout: float = 10.0) -> None:
    await wait_until(lambda: (d.car.links.get("mqtt") or {}).get("state") == "connected", timeout)


def mqtt_section(broker: Mosquitto, **values) -> dict:
    return {"broker": broker.url, **values}


# ---- config and payloads, no broker needed ----


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"broker": "http://car.local"}, "must look like mqtt://host:port or mqtts://host:port"),
        ({"broker": "mqtt://me:secret@car.local"}, "must not hold credentials"),
        ({"broker": "mqtt://car.local:99999"}, "port '99999' is not a port"),
        ({"broker": "mqtt://:1883"}, "names no host"),
        ({"broker": "mqtt://car.local/x"}, "must be only a host and a port"),
        ({"broker": "mqtt://::1:1883"}, "in [brackets]"),
        ({"prefix": "RollE/car1"}, "must end with '/'"),
        ({"prefix": "RollE/+/"}, "hold no '+'"),
        ({"prefix": "$SYS/"}, "not start with '$'"),
        ({"conventions": "donkey"}, "mqtt.conventions = 'donkey' is not one of 'rolle', 'paper'"),
        ({"telemetry_hz": 100}, "mqtt.telemetry_hz = 100 is outside 0..50"),
        ({"camera_hz": -1}, "mqtt.camera_hz = -1 is outside 0..60"),
        ({"password": "secret"}, "mqtt.password is set without mqtt.username"),
        ({"broker": "mqtt://h", "ca_file": "ca.pem"}, "mqtt.ca_file needs a TLS broker"),
    ],
)
def test_bad_mqtt_config_is_a_one_line_error(values, message):
    with pytest.raises(ConfigError) as err:
        config.Config().replace(mqtt=values)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_broker_addresses_take_the_default_ports():
    assert MqttConfig(broker="mqtt://car.local").address() == ("mqtt", "car.local", 1883)
    assert MqttConfig(broker="mqtts://car.local").address() == ("mqtts", "car.local", 8883)
    assert MqttConfig(broker="mqtt://[::1]:1884").address() == ("mqtt", "::1", 1884)


def test_mqtt_is_off_by_default_and_the_example_documents_every_key():
    assert config.Config().mqtt.broker == ""
    example = Path(__file__).resolve().parent.parent / "rolle.example.toml"
    text = example.read_text()
    section = text.split("[mqtt]", 1)[1].split("\n[", 1)[0]
    for name in MqttConfig.__dataclass_fields__:
        assert f"\n{name} = " in section, name
    assert config.load(example).mqtt == MqttConfig()


def test_credentials_from_the_environment_win_over_the_file():
    cfg = MqttConfig(broker="mqtt://h", username="file", password="filepw")
    assert cfg.credentials({}) == ("file", "filepw")
    env = {"ROLLE_MQTT_USERNAME": "env", "ROLLE_MQTT_PASSWORD": "envpw"}
    assert cfg.credentials(env) == ("env", "envpw")
    assert MqttConfig(broker="mqtt://h").credentials({}) == (None, None)
    with pytest.raises(ConfigError, match="without a username"):
        MqttConfig(broker="mqtt://h").credentials({"ROLLE_MQTT_PASSWORD": "pw"})


@pytest.mark.parametrize(
    ("payload", "value"),
    [(b"0.4", 0.4), (b"-1", -1.0), (b" .5\n", 0.5), (b"1e-1", 0.1), (b"3", 1.0), (b"-7.5", -1.0)],
)
def test_a_number_payload_is_text_clamped_to_the_unit_range(payload, value):
    assert number("steering", payload) == pytest.approx(value)


@pytest.mark.parametrize(
    "payload",
    [b"abc", b"nan", b"NaN", b"inf", b"-Infinity", b"1e999", b"", b"0x1", b"1_0", b"1,5",
     b"\xff\xfe", b"0" * 65, b"[0.4]", b"true"],
)  # fmt: skip
def test_a_bad_number_payload_is_refused_as_bad_message(payload):
    with pytest.raises(Refused) as err:
        number("throttle", payload)
    assert err.value.code == codes.BAD_MESSAGE


def test_switch_payloads():
    assert switch("record", b"on") and switch("record", b"TRUE") and switch("record", b"1")
    assert not switch("record", b"off") and not switch("record", b" false ")
    with pytest.raises(Refused):
        switch("record", b"maybe")


# ---- the paper's topics drive the simulated car ----


@pytest.mark.parametrize(
    ("conventions", "steering", "throttle"),
    [("rolle", "-1", "1"), ("paper", "1", "-1")],  # full left and full forward, either way
)
@needs_mosquitto
async def test_paper_topics_drive_the_car_in_either_convention(
    start_daemon, broker, conventions, steering, throttle
):
    mqtt = mqtt_section(broker, conventions=conventions)
    async with start_daemon(mqtt=mqtt, **LIGHT) as d, listening(broker) as me:
        await bridge_up(d)
        await me.client.publish("RollE_MKII/steering", steering)
        await wait_until(lambda: abs(steer_us(d) - 1200) < TICK)
        assert throttle_us(d) == pytest.approx(1500, abs=TICK)  # throttle still its first 0
        await me.client.publish("RollE_MKII/throttle", throttle)
        await wait_until(lambda: abs(throttle_us(d) - 1750) < TICK)  # +1 is half the range
        assert steer_us(d) == pytest.approx(1200, abs=TICK)  # a lone throttle keeps the steering
        assert d.car.holder == f"mqtt:127.0.0.1:{broker.port}"  # the bridge's own session
        # halfway right, in the convention's own sign
        half_right = "0.5" if conventions == "rolle" else "-0.5"
        await me.client.publish("RollE_MKII/steering", half_right)
        await wait_until(lambda: abs(steer_us(d) - 1650) < TICK)
        assert throttle_us(d) == pytest.approx(1750, abs=TICK)
        st = await d.status()
        assert st["steering"] == 0.5 and st["throttle"] == 1.0  # RollE's signs inside the car


@needs_mosquitto
async def test_mqtt_drives_are_refused_while_a_websocket_pilot_holds_control(start_daemon, broker):
    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d:
        async with listening(broker, "RollE_MKII/error") as me:
            await bridge_up(d)
            ws = await d.ws()
            await ws.send_json({"type": "drive", "steering": 0.5, "throttle": 0.0})
            await wait_until(lambda: abs(steer_us(d) - 1650) < TICK)
            await me.client.publish("RollE_MKII/steering", "-1")
            err = await me.error("RollE_MKII/steering")
            assert err["code"] == codes.ANOTHER_PILOT and err["error"]
            await me.client.publish("RollE_MKII/throttle", "1")
            assert (await me.error("RollE_MKII/throttle"))["code"] == codes.ANOTHER_PILOT
            assert steer_us(d) == pytest.approx(1650, abs=TICK)
            assert throttle_us(d) == pytest.approx(1500, abs=TICK)
            await ws.close()


@needs_mosquitto
async def test_stop_from_mqtt_stops_a_car_a_websocket_pilot_drives(start_daemon, broker):
    from conftest import next_json

    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d, listening(broker) as me:
        await bridge_up(d)
        ws = await d.ws()
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.6})
        await wait_until(lambda: throttle_us(d) > 1600)
        await me.client.publish("RollE_MKII/stop", "", qos=1)  # any payload
        await wait_until(lambda: abs(throttle_us(d) - 1500) < TICK)
        failsafe = await next_json(ws, "failsafe")
        assert failsafe["code"] == codes.STOP_PRESSED
        # the page's pilot keeps the lease, and its throttle stays latched until it centres
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.6})
        assert (await next_json(ws, "error"))["code"] == codes.STOP_LATCHED
        assert throttle_us(d) == pytest.approx(1500, abs=TICK)
        await ws.close()


@needs_mosquitto
async def test_malformed_payloads_are_answered_on_the_error_topic_and_nothing_moves(
    start_daemon, broker
):
    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d:
        async with listening(broker, "RollE_MKII/error") as me:
            await bridge_up(d)
            before = (steer_us(d), throttle_us(d))
            for topic, payload in [
                ("steering", "abc"),
                ("throttle", "nan"),
                ("throttle", "1e999"),
                ("steering", ""),
                ("mode", "fly"),
                ("record", "maybe"),
                ("takeover", "2"),
            ]:
                since = me.mark()
                await me.client.publish(f"RollE_MKII/{topic}", payload)
                err = await me.error(f"RollE_MKII/{topic}", since=since)
                assert err["code"] == codes.BAD_MESSAGE, (topic, payload, err)
            assert (steer_us(d), throttle_us(d)) == before
            assert d.car.holder is None  # a malformed message takes no control
            # the paper's training topics are ignored, without an error
            since = me.mark()
            await me.client.publish("RollE_MKII/steering_train", "0.9")
            await me.client.publish("RollE_MKII/throttle_train", "-0.9")
            await me.client.publish("RollE_MKII/steering", "x")  # a marker behind them
            await me.error("RollE_MKII/steering", since=since)
            assert [m.json()["topic"] for m in me.on("RollE_MKII/error", since)] == [
                "RollE_MKII/steering"
            ]
            assert (steer_us(d), throttle_us(d)) == before


@needs_mosquitto
async def test_a_retained_command_never_drives_when_the_bridge_connects(start_daemon, broker):
    async with broker.client() as someone:  # a careless client leaves a retained throttle
        await someone.publish("RollE_MKII/throttle", "0.8", qos=1, retain=True)
    async with listening(broker, "RollE_MKII/error") as me:
        async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d:
            err = await me.error("RollE_MKII/throttle", timeout=10)
            assert err["code"] == codes.BAD_MESSAGE and "retain" in err["error"]
            assert throttle_us(d) == pytest.approx(1500, abs=TICK)
            assert d.car.holder is None


@needs_mosquitto
async def test_telemetry_at_its_rate_and_a_retained_status(start_daemon, broker):
    mqtt = mqtt_section(broker, telemetry_hz=5)
    async with start_daemon(mqtt=mqtt, **LIGHT) as d:
        async with listening(broker, "RollE_MKII/telemetry") as me:
            await bridge_up(d)
            await me.client.publish("RollE_MKII/steering", "0.25")
            driving = await me.wait("RollE_MKII/telemetry", lambda m: m.json()["steering"] == 0.25)
            msg = driving.json()
            assert msg["type"] == "telemetry" and msg["frame"] is not None
            assert msg["control"] == "you"  # the MQTT session holds control
            assert msg["mqtt"] == {
                "state": "connected",
                "broker": broker.url,
                "dropped": {"rate": 0, "full": 0, "stopped": 0, "oversize": 0, "unanswered": 0},
            }
            t0 = me.mark()
            await asyncio.sleep(2.0)
            got = me.on("RollE_MKII/telemetry", since=t0)
            assert 4 <= len(got) <= 12  # 5 Hz for 2 s, with room for a loaded machine
            assert got[-1].json()["control"] == "none"  # silent for 0.5 s: released
        # a client that arrives later gets the retained status at once
        async with listening(broker, "RollE_MKII/status") as late:
            status = (await late.wait("RollE_MKII/status", lambda m: m.retain)).json()
            assert status["online"] is True and status["mode"] == "manual"
            assert status["mqtt"]["state"] == "connected"
            # it changes when the car does: a stop latches the throttle
            await late.client.publish("RollE_MKII/stop", "1")
            changed = await late.wait("RollE_MKII/status", lambda m: m.json()["latched"])
            assert changed.json()["online"] is True
    # the daemon stopped cleanly: the retained status says offline, and why
    async with listening(broker, "RollE_MKII/status") as after:
        final = (await after.wait("RollE_MKII/status", lambda m: m.retain)).json()
        assert final == {"online": False, "reason": "shutdown"}


@needs_mosquitto
async def test_camera_frames_at_camera_hz_only_while_asked(start_daemon, broker):
    mqtt = mqtt_section(broker, camera_hz=4, telemetry_hz=0)
    async with start_daemon(mqtt=mqtt, **LIGHT) as d:
        async with listening(broker, "RollE_MKII/camera", "RollE_MKII/telemetry") as me:
            await bridge_up(d)
            # the bridge asks the daemon for JPEGs (its camera task starts once connected)
            await wait_until(lambda: d.car.viewers == 1, 5)
            await me.wait("RollE_MKII/camera", timeout=5)
            t0 = me.mark()
            await asyncio.sleep(2.0)
            frames = me.on("RollE_MKII/camera", since=t0)
            assert 3 <= len(frames) <= 10  # 4 Hz for 2 s (the camera runs at 15)
            assert all(
                f.payload[:2] == b"\xff\xd8" and f.payload[-2:] == b"\xff\xd9" for f in frames
            )
            assert me.on("RollE_MKII/telemetry") == []  # telemetry_hz = 0: off


@needs_mosquitto
async def test_no_camera_topic_and_no_jpeg_work_by_default(start_daemon, broker):
    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d:
        async with listening(broker, "RollE_MKII/camera", "RollE_MKII/telemetry") as me:
            await bridge_up(d)
            assert d.car.viewers == 0
            await me.wait("RollE_MKII/telemetry")
            assert me.on("RollE_MKII/camera") == []


@needs_mosquitto
async def test_mode_record_and_lap_over_mqtt(start_daemon, broker):
    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d:
        async with listening(broker, "RollE_MKII/error", "RollE_MKII/notice") as me:
            await bridge_up(d)
            await me.client.publish("RollE_MKII/mode", "autonomous")
            assert (await me.error("RollE_MKII/mode"))["code"] == codes.NO_MODEL
            await me.client.publish("RollE_MKII/record", "on")
            await wait_until(lambda: d.car.snapshot()["recording"], timeout=5)
            await me.wait("RollE_MKII/notice", lambda m: m.json()["type"] == "recording")
            await me.client.publish("RollE_MKII/lap", "")
            lap = await me.wait("RollE_MKII/notice", lambda m: m.json()["type"] == "lap")
            assert lap.json()["lap_s"] is None  # the first mark starts the clock
            await me.client.publish("RollE_MKII/record", "off")
            await wait_until(lambda: not d.car.snapshot()["recording"], timeout=5)


@needs_mosquitto
async def test_takeover_held_with_the_drive_stream_steers_an_autonomous_car(start_daemon, broker):
    # The shipped model drives; a slow camera gives a loaded machine room before the car's
    # "the model has not steered" failsafe (4 frames).
    async with start_daemon(mqtt=mqtt_section(broker), camera={"fps": 5.0}) as d:
        async with listening(broker, "RollE_MKII/error") as me:
            await bridge_up(d)
            pub = me.client.publish
            await pub("RollE_MKII/mode", "autonomous")
            await wait_until(lambda: d.car.mode == "autonomous", timeout=5)

            async def hold(seconds, steering="-1", throttle="0.2"):
                end = asyncio.get_running_loop().time() + seconds
                while asyncio.get_running_loop().time() < end:  # the dead-man stream, 10 Hz
                    await pub("RollE_MKII/steering", steering)
                    await pub("RollE_MKII/throttle", throttle)
                    await asyncio.sleep(0.1)

            await hold(0.5)  # without takeover the model steers; the stream keeps the lease
            assert d.car.snapshot()["takeover"] is False
            await pub("RollE_MKII/takeover", "on")
            await hold(0.5)
            assert steer_us(d) == pytest.approx(1200, abs=TICK)  # our full left, not the model's
            snap = d.car.snapshot()
            assert snap["takeover"] is True and snap["interventions"] == 1
            await pub("RollE_MKII/takeover", "off")
            await hold(0.5)
            snap = d.car.snapshot()
            assert snap["takeover"] is False and snap["mode"] == "autonomous"
            assert snap["interventions"] == 1
            for _ in range(8):  # 0.8 s of heartbeats alone keep the autonomous lease
                await pub("RollE_MKII/heartbeat", "")
                await asyncio.sleep(0.1)
            assert d.car.mode == "autonomous" and d.car.holder.startswith("mqtt:")
            assert me.on("RollE_MKII/error") == []
