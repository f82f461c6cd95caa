"""`rolle pilot` end to end: a fake Pilot on a pty drives the in-process daemon.

The fake Pilot writes reading lines into the master side of a pty at 50 Hz and
reads the status lines the transmitter sends back. The transmitter opens the
slave through a symlink, so an unplug is "close the pty, remove the link" and a
replug is a new pty behind the same name, as a USB device behaves.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import select
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import aiohttp
import pytest
from aiohttp import web
from helpers import TICK, wait_until

from rolle import cli
from rolle.errors import UserError
from rolle.hw.fakebus import pulse_us
from rolle.pilot.protocol import (
    BUTTON_MODE,
    BUTTON_RECORD,
    BUTTON_STOP,
    LineReader,
    Reading,
    Status,
    format_reading,
)
from rolle.pilot.transmitter import WebsocketCar, short_error, transmit, websocket_url

FAST = {"retry_s": 0.2}


class PtyPilot:
    """A RollE Pilot (firmware 2.1) on a pty: sticks and buttons set by the test, 50 Hz.

    Like the firmware it counts a release of record within 0.8 s as a tap and a
    hold of 0.8 s as a lap, and a release of the steering stick's switch
    (BUTTON_MODE) as a mode press; version=1 plays firmware 1.x, which counts nothing.
    """

    def __init__(self, path: Path, version: int = 2) -> None:
        self.path = path
        self.version = version
        self.steering = self.throttle = 0.0
        self.buttons = 0
        self.sending = True  # False: the stream stops while the port stays open
        self.statuses: list[Status] = []
        self.taps = self.laps = self.modes = 0
        self._held_since: float | None = None
        self._mode_held = False
        self._seq = 0
        self._threads: list[threading.Thread] = []
        self._running = False

    def plug(self) -> None:
        self.master, self.slave = os.openpty()
        os.symlink(os.ttyname(self.slave), self.path)
        self._running = True
        self._threads = [
            threading.Thread(target=self._write_loop, daemon=True),
            threading.Thread(target=self._read_loop, daemon=True),
        ]
        for t in self._threads:
            t.start()

    def unplug(self) -> None:
        self._running = False
        for t in self._threads:
            t.join()
        self.path.unlink()
        os.close(self.master)
        os.close(self.slave)

    def _count_presses(self) -> None:
        now = time.monotonic()
        held = bool(self.buttons & BUTTON_RECORD)
        if held and self._held_since is None:
            self._held_since = now
        elif held and self._held_since is not None and now - self._held_since >= 0.8:
            self.laps += 1
            self._held_since = float("inf")  # counted: the release counts for nothing
        elif not held and self._held_since is not None:
            if self._held_since <= now:
                self.taps += 1
            self._held_since = None
        mode_held = bool(self.buttons & BUTTON_MODE)
        if self._mode_held and not mode_held:
            self.modes += 1
        self._mode_held = mode_held

    def _write_loop(self) -> None:
        while self._running:
            self._count_presses()
            if self.sending:
                counts = (
                    (self.taps % 256, self.laps % 256, self.modes % 256)
                    if self.version >= 2
                    else (None, None, None)
                )
                r = Reading(self._seq % 256, self.steering, self.throttle, self.buttons, 0, *counts)
                with contextlib.suppress(OSError):
                    os.write(self.master, format_reading(r))
                self._seq += 1
            threading.Event().wait(0.02)

    def _read_loop(self) -> None:
        reader = LineReader()
        while self._running:
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if ready:
                try:
                    data = os.read(self.master, 1024)
                except OSError:  # nobody has the slave open yet
                    threading.Event().wait(0.05)
                    continue
                self.statuses += [m for m in reader.feed(data) if isinstance(m, Status)]


@pytest.fixture
def pilot(tmp_path):
    p = PtyPilot(tmp_path / "ttyPilot")
    p.plug()
    yield p
    if p.path.is_symlink():
        p.unplug()


def until(cond, timeout: float = 5.0, what: str = "condition"):
    """helpers.wait_until at this module's pace (each poll asks the daemon over HTTP)."""
    return wait_until(cond, timeout, 0.02, what)


@contextlib.asynccontextmanager
async def transmitter(pilot: PtyPilot, url: str, token: str):
    said: list[str] = []
    stop = asyncio.Event()
    task = asyncio.create_task(
        transmit(
            str(pilot.path), 115200, websocket_url(url), token, say=said.append, stop=stop, **FAST
        )
    )
    try:
        yield said
    finally:
        stop.set()
        await asyncio.wait_for(task, 5)


def status_is(d, **want):
    async def check() -> bool:
        st = await d.status()
        return all(
            abs(st[k] - v) < 1e-6 if isinstance(v, float) else st[k] == v for k, v in want.items()
        )

    return check


async def test_the_stick_moves_steering_and_throttle_follow(start_daemon, pilot):
    async with (
        start_daemon(camera={"source": "sim"}) as daemon,
        transmitter(pilot, daemon.url, daemon.token),
    ):
        await until(status_is(daemon, pilot=True), what="pilot takes control")
        pilot.steering, pilot.throttle = -0.5, 0.4
        await until(status_is(daemon, steering=-0.5, throttle=0.4), what="car follows the sticks")
        neutral = daemon.cfg.throttle.neutral_us
        assert pulse_us(daemon.bus, daemon.cfg.throttle.channel) > neutral + 50
        # status lines tell the Pilot the car link is up
        await until(
            lambda: _true(any(s.link and s.mode == "manual" for s in pilot.statuses)),
            what="status lines: car link up, manual",
        )


async def test_the_stream_stops_and_the_car_goes_neutral_within_the_timeout(daemon, pilot):
    async with transmitter(pilot, daemon.url, daemon.token):
        pilot.throttle = 0.0
        await until(status_is(daemon, pilot=True))
        pilot.throttle = 0.6
        await until(status_is(daemon, throttle=0.6))
        pilot.sending = False
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await until(status_is(daemon, throttle=0.0), timeout=1.0)
        assert loop.time() - t0 < 0.5 + 0.1  # no later than the car's command timeout
        neutral = daemon.cfg.throttle.neutral_us
        assert pulse_us(daemon.bus, daemon.cfg.throttle.channel) == pytest.approx(neutral, abs=TICK)


async def test_record_button_toggles_recording_and_stop_stops(daemon, pilot):
    async with transmitter(pilot, daemon.url, daemon.token):
        await until(status_is(daemon, pilot=True))
        pilot.buttons = BUTTON_RECORD
        await asyncio.sleep(0.1)
        pilot.buttons = 0  # a short press counts when it is let go
        await until(status_is(daemon, recording=True), what="recording starts")
        pilot.buttons = BUTTON_RECORD
        await asyncio.sleep(0.1)
        pilot.buttons = 0
        await until(status_is(daemon, recording=False), what="recording stops")
        pilot.throttle = 0.5
        await until(status_is(daemon, throttle=0.5))
        pilot.buttons = BUTTON_STOP
        await until(status_is(daemon, throttle=0.0), timeout=0.3, what="stop is immediate")


async def test_a_stick_press_switches_the_car_to_autonomous_and_back(daemon, pilot):
    # the simulator starts with the shipped model active
    async with transmitter(pilot, daemon.url, daemon.token):
        await until(status_is(daemon, pilot=True))
        await press_stick(pilot)
        await until(status_is(daemon, mode="autonomous"), what="autonomous after a press")
        await until(
            lambda: _true(pilot.statuses and pilot.statuses[-1].mode == "autonomous"),
            what="the LCD told",
        )
        pilot.steering = 0.7
        await until(status_is(daemon, takeover=True, interventions=1), what="a takeover")
        pilot.steering = 0.0
        await until(status_is(daemon, takeover=False), what="the wheel back to the model")
        await press_stick(pilot)
        await until(status_is(daemon, mode="manual"), what="manual after a second press")
    st = await daemon.status()
    assert st["last_session"]["interventions"] == 1


async def test_unplug_and_replug_of_the_pilot_reconnects(daemon, pilot):
    async with transmitter(pilot, daemon.url, daemon.token) as said:
        await until(status_is(daemon, pilot=True))
        pilot.throttle = 0.0
        await asyncio.sleep(0.1)
        pilot.throttle = 0.3
        await until(status_is(daemon, throttle=0.3))
        pilot.unplug()
        await until(status_is(daemon, throttle=0.0), timeout=0.5, what="neutral on unplug")
        await asyncio.sleep(0.5)
        assert any("Pilot: lost" in s for s in said)
        pilot.throttle = 0.0
        pilot.plug()
        await asyncio.sleep(0.3)
        pilot.steering, pilot.throttle = 0.25, 0.2
        await until(
            status_is(daemon, steering=0.25, throttle=0.2), what="driving again after replug"
        )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def test_car_going_away_and_coming_back_reconnects(start_daemon, pilot):
    port = free_port()
    async with start_daemon(server={"port": port}) as d:
        url, token = d.url, d.token
        async with transmitter(pilot, url, token) as said:
            await until(status_is(d, pilot=True))
            await until(lambda: _true(pilot.statuses and pilot.statuses[-1].link))
            # the daemon stops: the transmitter and the Pilot's LCD say so
            d.daemon.request_stop()
            await asyncio.wait_for(asyncio.shield(d.task), 10)
            await until(lambda: _true(not pilot.statuses[-1].link), what="LCD told: no car link")
            assert any("Car: link down" in s for s in said)
            async with start_daemon(server={"port": port}) as d2:
                pilot.steering = 0.75
                await until(status_is(d2, steering=0.75), what="driving the restarted car")
                await until(lambda: _true(pilot.statuses[-1].link), what="LCD told: car link")


async def _true(value) -> bool:
    return bool(value)


async def test_a_wrong_token_ends_rolle_pilot_with_a_clear_error(daemon, pilot):
    with pytest.raises(UserError, match="refused the token"):
        await asyncio.wait_for(
            transmit(
                str(pilot.path),
                115200,
                websocket_url(daemon.url),
                "wrong-token-123",
                say=lambda s: None,
            ),
            5,
        )
    st = await daemon.status()
    assert st["pilot"] is False


# ---- arguments ----


@pytest.mark.parametrize(
    "url, ws",
    [
        ("http://car.local:8080", "ws://car.local:8080/ws"),
        ("http://car.local:8080/", "ws://car.local:8080/ws"),
        ("https://car.example/?token=abc", "wss://car.example/ws"),
        ("car.local:8080", "ws://car.local:8080/ws"),
        ("ws://10.0.0.2:8080/ws", "ws://10.0.0.2:8080/ws"),
    ],
)
def test_the_page_url_becomes_the_websocket_url(url, ws):
    assert websocket_url(url) == ws


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--url", "ftp://car"], "use http://HOST:PORT"),
        (["--url", "http://car:99999"], "bad port"),
        (["--url", "http://car:8080", "--baud", "1234"], "--baud 1234"),
        (["--url", "http://car:8080", "--token", " "], "--token is empty"),
    ],
)
def test_bad_arguments_are_one_line_errors(capsys, argv, message):
    base = {"--serial": "/dev/null", "--token": "t0ken-t0ken"}
    args = ["pilot"]
    for flag, value in base.items():
        if flag not in argv:
            args += [flag, value]
    assert cli.main(args + argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_car_errors_show_by_code_and_unknown_ones_cut_to_one_lcd_row():
    assert short_error("another_pilot", "whatever it says") == "Another pilot drives"
    assert short_error("stop_latched", "") == "Centre throttle"
    # the wording alone is never recognised
    assert short_error(None, "another pilot holds control") == "another pilot holds"
    assert len(short_error(None, "x" * 80)) == 20


async def test_rolle_pilot_drives_the_car_and_stops_cleanly_on_ctrl_c(daemon, pilot):
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "rolle",
        "pilot",
        "--serial",
        str(pilot.path),
        "--url",
        daemon.url,
        "--token",
        daemon.token,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        await until(status_is(daemon, pilot=True), timeout=15, what="rolle pilot takes control")
        pilot.throttle = 0.3
        await until(status_is(daemon, throttle=0.3))
        proc.send_signal(signal.SIGINT)
        _, err = await asyncio.wait_for(proc.communicate(), 10)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert proc.returncode == 0, err.decode()
    assert "Traceback" not in err.decode()
    await until(
        status_is(daemon, throttle=0.0, pilot=False), timeout=1.0, what="neutral after exit"
    )


# ---- the wire, against a fake car whose every message the test controls ----
#
# The daemon on main does not know takeover, lap, codes or the latch yet; these
# tests pin down what `rolle pilot` sends and how it reads what it is sent.


class FakeCarServer:
    """A websocket at /ws that keeps what it receives and sends what the test says."""

    def __init__(self) -> None:
        self.received: list[dict] = []
        self.clients: list[web.WebSocketResponse] = []
        self.hello_status = {"mode": "manual", "recording": False}
        self.url = ""

    async def handler(self, request: web.Request) -> web.WebSocketResponse:
        if request.headers.get("Authorization") != f"Bearer {TOKEN}":
            return web.json_response({"error": "missing or wrong token"}, status=401)
        ws = web.WebSocketResponse()
        await ws.prepare(request)
        self.clients.append(ws)
        await ws.send_json({"type": "hello", "status": self.hello_status})
        async for msg in ws:
            if msg.type == aiohttp.WSMsgType.TEXT:
                self.received.append(json.loads(msg.data))
        self.clients.remove(ws)
        return ws

    async def send(self, msg: dict) -> None:
        for ws in list(self.clients):
            await ws.send_json(msg)

    async def telemetry(self, **fields) -> None:
        await self.send({"type": "telemetry", "mode": "manual", "recording": False, **fields})

    def of_type(self, kind: str) -> list[dict]:
        return [m for m in self.received if m["type"] == kind]

    def drives(self) -> list[dict]:
        return self.of_type("drive")


TOKEN = "fake-car-token-0123"


@pytest.fixture
async def fake_car():
    car = FakeCarServer()
    app = web.Application()
    app.router.add_get("/ws", car.handler)
    runner = web.AppRunner(app)
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", 0)
    await site.start()
    port = site._server.sockets[0].getsockname()[1]
    car.url = f"http://127.0.0.1:{port}"
    yield car
    await runner.cleanup()


@contextlib.asynccontextmanager
async def piloting(pilot: PtyPilot, car: FakeCarServer):
    async with transmitter(pilot, car.url, TOKEN) as said:
        await until(lambda: _true(car.clients and car.drives()), what="drives arriving")
        yield said


async def drive_becomes(car: FakeCarServer, what: str, **want) -> dict:
    async def check() -> bool:
        d = car.drives()[-1]
        return all(d.get(k) == v for k, v in want.items()) and (
            "takeover" in want or "takeover" not in d
        )

    await until(check, what=what)
    return car.drives()[-1]


async def test_sticks_in_autonomous_mode_send_takeover_drives_and_centred_ones_without(
    fake_car, pilot
):
    fake_car.hello_status = {"mode": "autonomous", "recording": False}
    async with piloting(pilot, fake_car):
        await fake_car.telemetry(mode="autonomous", autopilot_throttle=0.3)
        await drive_becomes(fake_car, "centred: the model drives", steering=0.0, throttle=0.0)
        pilot.steering = -0.5
        await drive_becomes(
            fake_car, "steering takes over at the autopilot's pace",
            steering=-0.5, throttle=0.3, takeover=True,
        )  # fmt: skip
        pilot.throttle = 0.6
        await drive_becomes(fake_car, "the throttle stick sets it", throttle=0.6, takeover=True)
        pilot.steering = pilot.throttle = 0.0
        await drive_becomes(fake_car, "centred again: back to the model", steering=0.0)
    assert all(d["takeover"] is True for d in fake_car.drives() if "takeover" in d)


async def test_sticks_in_manual_mode_never_send_takeover(fake_car, pilot):
    async with piloting(pilot, fake_car):
        await fake_car.telemetry(mode="manual", autopilot_throttle=0.3)
        pilot.steering, pilot.throttle = 0.7, 0.4
        await drive_becomes(fake_car, "manual driving", steering=0.7, throttle=0.4)
    assert not any("takeover" in d for d in fake_car.drives())


async def test_a_long_press_of_record_sends_one_lap_and_a_short_one_record(fake_car, pilot):
    async with piloting(pilot, fake_car):
        pilot.buttons = BUTTON_RECORD
        await until(lambda: _true(fake_car.of_type("lap")), what="a lap after 0.8 s")
        await asyncio.sleep(0.3)  # still held: no second lap
        pilot.buttons = 0
        await asyncio.sleep(0.2)  # let go: nothing more
        assert fake_car.of_type("lap") == [{"type": "lap"}]
        assert fake_car.of_type("record") == []
        pilot.buttons = BUTTON_RECORD
        await asyncio.sleep(0.1)
        pilot.buttons = 0
        await until(lambda: _true(fake_car.of_type("record")), what="a tap toggles recording")
    assert fake_car.of_type("record") == [{"type": "record", "on": True}]
    assert len(fake_car.of_type("lap")) == 1


async def test_the_lcd_shows_the_cars_autonomy_takeover_and_latch(fake_car, pilot):
    async with piloting(pilot, fake_car):

        def shown(**want):
            async def check() -> bool:
                s = pilot.statuses[-1] if pilot.statuses else None
                return s is not None and all(getattr(s, k) == v for k, v in want.items())

            return check

        await fake_car.telemetry(mode="autonomous", autonomy=97.4, takeover=False)
        await until(shown(mode="autonomous", autonomy=97, takeover=False), what="AUTO 97%")
        await fake_car.telemetry(mode="autonomous", autonomy=91.0, takeover=True)
        await until(shown(autonomy=91, takeover=True), what="TAKE 91%")
        last = {"start": 1.0, "end": 60.0, "interventions": 1, "autonomous_s": 59, "autonomy": 89.8}
        await fake_car.telemetry(mode="manual", autonomy=None, last_session=last, latched=True)
        await until(shown(mode="manual", autonomy=89, latched=True), what="the session's figure")
        await fake_car.telemetry(mode="manual", autonomy=None, last_session=None)
        await until(shown(autonomy=None), what="no figure")


async def test_a_failsafe_notice_disarms_the_pilot_until_the_stick_is_centred(fake_car, pilot):
    async with piloting(pilot, fake_car):
        pilot.throttle = 0.5
        await drive_becomes(fake_car, "driving", throttle=0.5)
        await fake_car.send({"type": "failsafe", "code": "no_command", "reason": "words"})
        await drive_becomes(fake_car, "throttle 0 while the stick is pushed", throttle=0.0)
        await until(
            lambda: _true(any(s.message == "Failsafe: no command" for s in pilot.statuses)),
            what="the LCD names the failsafe by its code",
        )
        await asyncio.sleep(0.2)
        assert fake_car.drives()[-1]["throttle"] == 0.0  # still held at 0
        pilot.throttle = 0.0
        await asyncio.sleep(0.1)
        pilot.throttle = 0.5
        await drive_becomes(fake_car, "driving again after centring", throttle=0.5)


async def test_telemetry_saying_latched_disarms_the_pilot(fake_car, pilot):
    async with piloting(pilot, fake_car):
        pilot.throttle = 0.4
        await drive_becomes(fake_car, "driving", throttle=0.4)
        await fake_car.telemetry(latched=True)  # e.g. Stop pressed on the page
        await drive_becomes(fake_car, "held at 0", throttle=0.0)
        await fake_car.telemetry(latched=False)  # our throttle-0 drive let it go
        await until(
            lambda: _true(any(s.message == "Centre throttle" for s in pilot.statuses)),
            what="LCD: Centre throttle",
        )
        assert fake_car.drives()[-1]["throttle"] == 0.0


async def test_car_errors_reach_the_lcd_by_code_not_by_wording(fake_car, pilot):
    async with piloting(pilot, fake_car):

        async def lcd_says(text: str) -> None:
            await until(
                lambda: _true(pilot.statuses and pilot.statuses[-1].message == text),
                what=f"LCD: {text}",
            )

        await fake_car.send({"type": "error", "code": "another_pilot", "error": "nope"})
        await lcd_says("Another pilot drives")
        await fake_car.send(
            {"type": "error", "code": "mystery", "error": "another pilot holds control"}
        )
        await lcd_says("another pilot holds")
        await fake_car.send({"type": "fault", "code": "bus_fault", "error": "I2C error 121"})
        await lcd_says("Bus fault")
        await fake_car.send(
            {"type": "recording", "on": False, "run": "r1", "code": "storage", "reason": "x"}
        )
        await lcd_says("Car storage full")


async def press_stick(pilot: PtyPilot) -> None:
    pilot.buttons |= BUTTON_MODE
    await asyncio.sleep(0.1)
    pilot.buttons &= ~BUTTON_MODE  # counted when let go


async def test_a_press_of_the_steering_stick_asks_for_the_other_mode_than_telemetrys(
    fake_car, pilot
):
    async with piloting(pilot, fake_car) as said:
        await fake_car.telemetry(mode="manual")
        await press_stick(pilot)
        await until(lambda: _true(fake_car.of_type("mode")), what="a mode message")
        assert fake_car.of_type("mode") == [{"type": "mode", "mode": "autonomous"}]
        await fake_car.send({"type": "mode", "mode": "autonomous"})  # the car switched
        await until(
            lambda: _true(pilot.statuses and pilot.statuses[-1].mode == "autonomous"),
            what="the LCD shows autonomous",
        )
        pilot.steering = 0.6  # taking over: the press still hands the car back
        await press_stick(pilot)
        await until(lambda: _true(len(fake_car.of_type("mode")) == 2), what="a second one")
    assert fake_car.of_type("mode")[1] == {"type": "mode", "mode": "manual"}
    assert "Pilot: steering stick pressed; asking for manual mode" in said


async def test_a_stick_press_with_the_throttle_pushed_sends_no_mode(fake_car, pilot):
    async with piloting(pilot, fake_car):
        await fake_car.telemetry(mode="manual")
        pilot.throttle = 0.5
        await drive_becomes(fake_car, "driving", throttle=0.5)
        await press_stick(pilot)
        await until(
            lambda: _true(any(s.message == "Centre throttle" for s in pilot.statuses)),
            what="LCD: Centre throttle",
        )
        pilot.throttle = 0.0
        await drive_becomes(fake_car, "centred", throttle=0.0)
        await asyncio.sleep(0.1)
    assert fake_car.of_type("mode") == []


async def test_a_refused_switch_shows_the_cars_reason_by_code(fake_car, pilot):
    async with piloting(pilot, fake_car):
        await press_stick(pilot)
        await until(lambda: _true(fake_car.of_type("mode")), what="a mode message")
        await fake_car.send({"type": "error", "code": "no_model", "error": "whatever"})
        await until(
            lambda: _true(pilot.statuses and pilot.statuses[-1].message == "No model loaded"),
            what="LCD: No model loaded",
        )


async def test_the_drive_of_the_same_reading_goes_out_before_the_mode(fake_car):
    # its throttle 0 is what lets a latched car go; a mode first would be refused
    car = WebsocketCar(websocket_url(fake_car.url), TOKEN, say=lambda s: None)
    task = asyncio.create_task(car.run())
    try:
        await until(lambda: _true(car.link_up and car.mode == "manual"), what="connected")
        car.drive(0.1, 0.0)
        car.toggle_mode()
        await until(lambda: _true(fake_car.of_type("mode")), what="a mode message")
    finally:
        task.cancel()
        await asyncio.wait([task])
    assert fake_car.received[-2:] == [
        {"type": "drive", "steering": 0.1, "throttle": 0.0},
        {"type": "mode", "mode": "autonomous"},
    ]


async def test_a_stick_press_without_a_car_link_says_so_and_queues_nothing():
    car = WebsocketCar("ws://127.0.0.1:9/ws", TOKEN, say=lambda s: None)
    car.toggle_mode()
    assert car.status() == Status(False, None, False, "No car link")
    assert not car._events


async def test_a_lap_without_a_car_link_says_so_and_queues_nothing():
    car = WebsocketCar("ws://127.0.0.1:9/ws", TOKEN, say=lambda s: None)
    car.mark_lap()
    car.drive(0.1, 0.2, takeover=True)
    assert car.status() == Status(False, None, False, "No car link")
    assert car._drive is None and not car._events  # nothing waits to surprise a later link
