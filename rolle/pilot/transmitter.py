"""`rolle pilot`: a RollE Pilot on this computer's serial port drives a car over its websocket.

Two links, each reconnecting on its own: the Pilot's serial port
(`PilotSession`) and the car's `/ws` (`WebsocketCar`). Every reading becomes a
`drive` message at the Pilot's rate (with `"takeover": true` while the sticks
take the wheel in autonomous mode); the buttons become `record`, `lap` and
`stop`, and a press of the steering stick a `mode` message asking for the mode
the car is not in. The car's telemetry (mode, recording, takeover, latch,
autonomy) comes back to the Pilot's LCD as status lines; its errors and notices
show there by their code. While either link is down this says so, and the car
is neutral: a silent Pilot is released at once, and a lost websocket trips the
car's own failsafe.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import signal
import sys
import urllib.parse
from collections import deque
from collections.abc import Callable

import aiohttp

from rolle.car import codes
from rolle.errors import UserError
from rolle.pilot.protocol import Status
from rolle.pilot.session import PilotSession, notice_text, open_serial, refusal_text

BAUDS = (9600, 19200, 38400, 57600, 115200, 230400)
MESSAGE_SHOW_S = 3.0  # how long a car error stays on the LCD


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def websocket_url(url: str) -> str:
    """The car's page URL (http://car.local:8080) to its websocket (ws://car.local:8080/ws)."""
    if "://" not in url:
        url = "http://" + url
    parts = urllib.parse.urlsplit(url)
    schemes = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}
    if parts.scheme not in schemes:
        raise UserError(f"--url {url!r}: use http://HOST:PORT (or https, ws, wss)")
    try:
        parts.port  # noqa: B018 - parsing the port is the check
    except ValueError:
        raise UserError(f"--url {url!r} has a bad port") from None
    if not parts.hostname:
        raise UserError(f"--url {url!r} names no host")
    path = parts.path.rstrip("/")
    if not path.endswith("/ws"):
        path += "/ws"
    return urllib.parse.urlunsplit((schemes[parts.scheme], parts.netloc, path, "", ""))


def short_error(code: object, text: str = "") -> str:
    """A car error for one LCD row: words chosen by its code, else its own text cut."""
    return refusal_text(code, text)


def _number(value: object) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _drive_message(steering: float, throttle: float, takeover: bool) -> dict:
    msg = {"type": "drive", "steering": steering, "throttle": throttle}
    if takeover:  # without it, the model has the wheel
        msg["takeover"] = True
    return msg


class WebsocketCar:
    """The car behind its websocket, as a `Car` for a `PilotSession`.

    Commands never wait for the network: drives go through a one-slot mailbox
    (a slow link sends the newest, never a backlog), record, lap and stop
    through a queue where each one counts. One sender task per connection
    sends them. Its state is only what the car last said (telemetry, notices),
    kept to answer `status()`; a failsafe notice counts as a latch until a
    drive with throttle 0 goes out, as it does on the car.
    """

    def __init__(
        self,
        url: str,
        token: str,
        *,
        say: Callable[[str], None] = _stderr,
        retry_s: float = 1.0,
        heartbeat_s: float = 1.0,
        connect_timeout_s: float = 3.0,
    ) -> None:
        self.url, self.token, self.say = url, token, say
        self.retry_s = retry_s
        self.heartbeat_s = heartbeat_s  # a car that stops answering pings is down
        self.connect_timeout_s = connect_timeout_s
        self.connects = 0
        self._forget_car()
        self._ws: aiohttp.ClientWebSocketResponse | None = None
        self._drive: tuple[float, float, bool] | None = None
        self._events: deque[dict] = deque()
        self._wake = asyncio.Event()
        self._holding = False  # drives sent since the last release
        self._message = ""
        self._message_until = 0.0

    # -- the Car protocol --

    @property
    def link_up(self) -> bool:
        return self._ws is not None and not self._ws.closed

    def status(self) -> Status:
        now = asyncio.get_running_loop().time()
        message = self._message if now < self._message_until else ""
        if not self.link_up:
            return Status(False, None, False, message)
        return Status(
            True,
            self.mode,
            self.recording,
            message,
            takeover=self.takeover,
            latched=self.latched or self._latch_notice,
            autonomy=self.autonomy if self.autonomy is not None else self.last_autonomy,
            autopilot_throttle=self.autopilot_throttle,
        )

    def drive(self, steering: float, throttle: float, takeover: bool = False) -> None:
        if self.link_up:
            self._drive = (steering, throttle, takeover)
            self._holding = True
            if throttle == 0.0:
                self._latch_notice = False  # the car lets its latch go on this drive
            self._wake.set()

    def toggle_record(self) -> None:
        if not self.link_up:
            self._show("No car link")
            return
        self.recording = not self.recording  # until telemetry says otherwise
        self._events.append({"type": "record", "on": self.recording})
        self._wake.set()

    def mark_lap(self) -> None:
        if not self.link_up:
            self._show("No car link")
            return
        self._events.append({"type": "lap"})
        self._wake.set()

    def toggle_mode(self) -> None:
        """The other mode than telemetry's; the car's mode notice or telemetry says if it did."""
        if not self.link_up:
            self._show("No car link")
            return
        if self.mode is None:  # nothing heard from the car yet: no opposite to ask for
            return
        if self._drive is not None:
            # the drive the same reading asked for goes first: its throttle 0 is what lets
            # a latched car go before it is asked for autonomous mode
            self._events.append(_drive_message(*self._drive))
            self._drive = None
        other = "manual" if self.mode == "autonomous" else "autonomous"
        self._events.append({"type": "mode", "mode": other})
        self._wake.set()

    def stop(self) -> None:
        if self.link_up:
            self._drive = None  # nothing queued before the stop may overtake it
            self._events.append({"type": "stop"})
            self._wake.set()

    def release(self, code: str, reason: str) -> None:
        """The Pilot is gone: neutral now, rather than after the car's timeout."""
        if self.link_up and self._holding:
            self._holding = False
            self._drive = (0.0, 0.0, False)
            self._wake.set()

    # -- what the car said --

    def _forget_car(self) -> None:
        self.mode: str | None = None
        self.recording = False
        self.takeover = False
        self.latched = False
        self._latch_notice = False
        self.autonomy: float | None = None  # this autonomous session's
        self.last_autonomy: float | None = None  # the last finished session's
        self.autopilot_throttle = 0.0

    def _on_state(self, st: dict) -> None:
        """Telemetry, or the status in `hello`: keys an older car lacks keep their defaults."""
        if st.get("mode") in ("manual", "autonomous"):
            self.mode = st["mode"]
        for key in ("recording", "takeover", "latched"):
            if isinstance(st.get(key), bool):
                setattr(self, key, st[key])
        if "autonomy" in st:
            self.autonomy = _number(st["autonomy"])
        if "last_session" in st:
            last = st["last_session"]
            self.last_autonomy = _number(last.get("autonomy")) if isinstance(last, dict) else None
        pace = _number(st.get("autopilot_throttle"))
        if pace is not None:
            self.autopilot_throttle = max(-1.0, min(1.0, pace))

    # -- the connection --

    def _show(self, message: str) -> None:
        self._message = message
        self._message_until = asyncio.get_running_loop().time() + MESSAGE_SHOW_S

    async def run(self) -> None:
        """Connects, and reconnects every retry_s, until cancelled."""
        timeout = aiohttp.ClientTimeout(
            total=None, connect=self.connect_timeout_s, sock_connect=self.connect_timeout_s
        )
        headers = {"Authorization": f"Bearer {self.token}"}
        told = None
        async with aiohttp.ClientSession(timeout=timeout) as http:
            while True:
                try:
                    async with http.ws_connect(
                        self.url, headers=headers, heartbeat=self.heartbeat_s
                    ) as ws:
                        told = None
                        reason = await self._connected(ws)
                    self.say(
                        f"Car: link down ({reason}); the car's failsafe has stopped it; "
                        f"retrying every {self.retry_s:g} s"
                    )
                    told = reason
                except aiohttp.WSServerHandshakeError as exc:
                    if exc.status == 401:
                        raise UserError(
                            f"the car at {self.url} refused the token (HTTP 401)"
                        ) from None
                    if exc.status in (403, 404):
                        raise UserError(
                            f"no RollE websocket at {self.url} (HTTP {exc.status}): check --url"
                        ) from None
                    reason = f"HTTP {exc.status}"
                    if reason != told:
                        told = reason
                        self.say(f"Car: cannot connect to {self.url} ({reason}); retrying")
                except (aiohttp.ClientError, OSError, TimeoutError) as exc:
                    reason = str(exc) or type(exc).__name__
                    if reason != told:
                        told = reason
                        self.say(
                            f"Car: cannot connect to {self.url} ({reason}); "
                            f"retrying every {self.retry_s:g} s"
                        )
                finally:
                    self._ws = None
                await asyncio.sleep(self.retry_s)

    async def _connected(self, ws: aiohttp.ClientWebSocketResponse) -> str:
        """Serves one connection; returns why it ended."""
        self._ws = ws
        self.connects += 1
        self._forget_car()
        self._drive, self._holding = None, False
        self._events.clear()
        self.say(f"Car: connected to {self.url}")
        sender = asyncio.create_task(self._send(ws), name="car sender")
        try:
            async for msg in ws:
                if msg.type == aiohttp.WSMsgType.TEXT:
                    self._on_text(msg.data)
                elif msg.type == aiohttp.WSMsgType.ERROR:
                    return f"error: {ws.exception()}"
            return f"closed by the car, code {ws.close_code}" if ws.close_code else "closed"
        finally:
            self._ws = None
            sender.cancel()
            await asyncio.wait([sender])

    async def _send(self, ws: aiohttp.ClientWebSocketResponse) -> None:
        try:
            while True:
                await self._wake.wait()
                self._wake.clear()
                while self._events:
                    await ws.send_str(json.dumps(self._events.popleft()))
                if self._drive is not None:
                    msg = _drive_message(*self._drive)
                    self._drive = None
                    await ws.send_str(json.dumps(msg))
        except (aiohttp.ClientError, ConnectionError, RuntimeError):
            # the socket broke under us; closing it ends the receive loop, which reconnects
            with contextlib.suppress(Exception):
                await ws.close()

    def _on_text(self, data: str) -> None:
        try:
            msg = json.loads(data)
        except ValueError:
            return
        if not isinstance(msg, dict):
            return
        kind, code = msg.get("type"), msg.get("code")
        if kind == "telemetry":
            self._on_state(msg)
        elif kind == "hello" and isinstance(msg.get("status"), dict):
            self._on_state(msg["status"])
        elif kind == "mode" and msg.get("mode") in ("manual", "autonomous"):
            self.mode = msg["mode"]
        elif kind == "recording":
            if isinstance(msg.get("on"), bool):
                self.recording = msg["on"]
            if code:  # stopped by an error, not by a pilot
                self._show(notice_text(code, "Recording stopped"))
        elif kind == "error":
            self._show(short_error(code, str(msg.get("error", ""))))
            if code == codes.STOP_LATCHED:
                self._latch_notice = True
        elif kind == "failsafe":
            self._show(notice_text(code, "Car failsafe"))
            self._latch_notice = True  # the car holds neutral until a drive with throttle 0
        elif kind == "fault" and msg.get("error") is not None:
            self._show(notice_text(code, "Car fault"))


async def transmit(
    port: str,
    baud: int,
    url: str,
    token: str,
    *,
    say: Callable[[str], None] = _stderr,
    opener=open_serial,
    stop: asyncio.Event | None = None,
    **session_options,
) -> None:
    """Runs both links until `stop` is set (or forever); a UserError ends it."""
    car = WebsocketCar(url, token, say=say)
    session = PilotSession(port, baud, car, say=say, opener=opener, **session_options)
    tasks = [
        asyncio.create_task(session.run(), name="pilot serial"),
        asyncio.create_task(car.run(), name="car link"),
    ]
    if stop is not None:
        tasks.append(asyncio.create_task(stop.wait(), name="stop"))
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:  # the session first: it releases the car before the link closes
            task.cancel()
            await asyncio.wait([task])
    for task in done:
        if not task.cancelled() and task.exception() is not None:
            raise task.exception()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--serial",
        required=True,
        metavar="PORT",
        help="the Pilot's serial port, e.g. /dev/ttyUSB0 or /dev/ttyACM0 (Windows: COM3)",
    )
    p.add_argument(
        "--url", required=True, help="the car's page address, e.g. http://rolle.local:8080"
    )
    p.add_argument("--token", required=True, help="the access token `rolle serve` printed")
    p.add_argument(
        "--baud",
        type=int,
        default=115200,
        help=f"the Pilot's serial speed, as its firmware sets it; one of "
        f"{', '.join(map(str, BAUDS))}",
    )


def pilot_command(args) -> int:
    url = websocket_url(args.url)
    if not args.token.strip():
        raise UserError("--token is empty: give the token `rolle serve` printed")
    if args.baud not in BAUDS:
        raise UserError(f"--baud {args.baud} is not one of {', '.join(map(str, BAUDS))}")

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            # Windows has no loop signal handlers; Ctrl-C then arrives as KeyboardInterrupt
            with contextlib.suppress(NotImplementedError):
                loop.add_signal_handler(sig, stop.set)
        _stderr(f"rolle pilot: Pilot on {args.serial}, car at {url}; Ctrl-C stops")
        await transmit(args.serial, args.baud, url, args.token, stop=stop)

    asyncio.run(main())
    _stderr("rolle pilot: stopped; the car is neutral")
    return 0
