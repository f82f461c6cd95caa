"""One Pilot on one serial port driving one car: the loop both ends share.

`PilotSession.run()` opens the port (and keeps trying every second while it is
absent), reads it in a thread, turns readings into commands for a `Car` through
`PilotLink`, and writes status lines back for the LCD, in the protocol version
the Pilot speaks. When the readings stop (unplugged cable, reset board, noise
instead of lines) it tells the car to release at once, well before the car's
own command timeout would. When the car latches its throttle (a stop or a
failsafe), the link disarms: the Pilot's throttle stays 0 until centred.
A press of the steering stick asks the car for the other mode (`toggle_mode`).

The reader thread reads the lines itself and hands the loop only readings that
matter (`_Inbox`): a port that sends far more than the Pilot's 50 a second (a broken
board, a hostile device) cannot flood the loop. Of each run of readings that change
nothing but the sticks, only the newest is parsed (`_Skimmer`) and kept; one that
changes a button, a fault, a press count, whether the throttle is centred or (in
autonomous mode) the sticks' takeover threshold, is always kept, in order. The loop
takes them at most every 10 ms; when 16 wait, the thread stops reading the port until
the loop has taken them.

`rolle pilot` gives it a car behind a websocket (transmitter.py); the daemon
gives it a car API session (local.py). Same code, same failsafe.
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
import threading
from collections.abc import Callable
from typing import Protocol

import serial

from rolle.car import codes
from rolle.errors import UserError
from rolle.pilot.link import (
    CENTRED,
    TAKEOVER_END,
    TAKEOVER_START,
    Drive,
    MarkLap,
    PilotLink,
    Stop,
    ToggleMode,
    ToggleRecord,
)
from rolle.pilot.protocol import (
    AXIS_FULL,
    VERSION,
    VERSIONS,
    Info,
    LineError,
    LineReader,
    Reading,
    Status,
    clean_message,
    format_status,
)

READ_TIMEOUT_S = 0.1  # how long a blocked read may delay closing the port
WRITE_TIMEOUT_S = 0.5
INBOX_MAX = 16  # kept readings waiting for the loop; beyond, the reader thread waits
FULL_PAUSE_S = 0.02  # after a full batch the loop takes the next one this much later
# The loop takes readings at most this often (a Pilot sends one every 20 ms): under a
# flood the car gets the newest drive 100 times a second, not once per read of the port.
TAKE_EVERY_S = 0.01
# A read this big is a flood (a Pilot sends one 40-byte line every 20 ms): the reader then
# pauses a little before the next, so its parsing does not hold the GIL the loop needs.
FLOOD_BYTES = 1024
FLOOD_PAUSE_S = 0.002


class Car(Protocol):
    """The car as a Pilot session sees it. Every method returns at once, on the loop.

    `status()` is read before every reading is acted on: `mode` decides whether
    the sticks may take over, `autopilot_throttle` is the pace a steering-only
    takeover keeps, and `latched` going true disarms the Pilot's throttle.
    `toggle_mode()` asks for the opposite of the mode `status()` gives; a refusal
    (`no_model`, `stop_latched`, `another_pilot`) shows in `status().message`.
    """

    @property
    def link_up(self) -> bool: ...

    def status(self) -> Status: ...

    def drive(self, steering: float, throttle: float, takeover: bool = False) -> None: ...

    def toggle_record(self) -> None: ...

    def mark_lap(self) -> None: ...

    def toggle_mode(self) -> None: ...

    def stop(self) -> None: ...

    def release(self, code: str, reason: str) -> None: ...


# What the LCD's bottom row says for each refusal and notice code of the car API
# (docs/interfaces.md). Text comes from the code only; an unknown code shows the
# car's own text, cut to the row.
REFUSAL_TEXT = {
    codes.BAD_MESSAGE: "Car: bad message",
    codes.UNKNOWN_TYPE: "Car cannot do that",
    codes.ANOTHER_PILOT: "Another pilot drives",
    codes.NO_MODEL: "No model loaded",
    codes.MODEL_NOT_FOUND: "Model not found",
    codes.BAD_MODEL: "Bad model",
    codes.CALIBRATING: "Calibrating",
    codes.STOP_LATCHED: "Centre throttle",
    codes.NOT_SIM: "Simulator only",
    codes.RECORDING_FAILED: "Recording failed",
    codes.STORAGE: "Car storage full",
    codes.BUSY: "Car busy",
}
NOTICE_TEXT = {
    codes.STOP_PRESSED: "Stop pressed",
    codes.NO_COMMAND: "Failsafe: no command",
    codes.PILOT_DISCONNECTED: "Failsafe: link lost",
    codes.PILOT_SILENT: "Pilot went silent",
    codes.MODEL_FAILED: "Model failed",
    codes.MODEL_STALLED: "Model too slow",
    codes.CAMERA_FAILED: "Camera failed",
    codes.BUS_FAULT: "Bus fault",
    codes.BROKER_LOST: "MQTT broker lost",
    codes.SHUTDOWN: "Car shutting down",
    codes.RECORDING_FAILED: "Recording failed",
    codes.STORAGE: "Car storage full",
}


def refusal_text(code: object, text: str = "") -> str:
    """The LCD's words for a refusal: from its code; else its own text cut to one row."""
    if isinstance(code, str) and code in REFUSAL_TEXT:
        return REFUSAL_TEXT[code]
    return clean_message(text) or "Car refused"


def notice_text(code: object, fallback: str) -> str:
    """The LCD's words for a failsafe or fault notice, from its code."""
    if isinstance(code, str) and code in NOTICE_TEXT:
        return NOTICE_TEXT[code]
    return fallback


def open_serial(port: str, baud: int) -> serial.SerialBase:
    """A device path or any pyserial URL (loop://, rfc2217://...)."""
    return serial.serial_for_url(
        port,
        baudrate=baud,
        timeout=READ_TIMEOUT_S,
        write_timeout=WRITE_TIMEOUT_S,
        exclusive=True,  # two readers on one Pilot would each see half the lines
    )


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _why(exc: BaseException) -> str:
    text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return text.splitlines()[0]


def _key(r: Reading, takeovers: bool = True) -> tuple:
    """What a reading means to the link, beyond the sticks' exact values: readings with
    equal keys one after another differ only in where the sticks are. With `takeovers`
    (autonomous mode) the sticks crossing the takeover thresholds counts too."""
    tier = 0
    if takeovers:
        pushed = max(abs(r.steering), abs(r.throttle))
        tier = 2 if pushed >= TAKEOVER_START else 1 if pushed >= TAKEOVER_END else 0
    return (r.buttons, r.faults, r.taps, r.laps, r.modes, abs(r.throttle) < CENTRED, tier)


# The same thresholds in the wire's thousandths, for lines not yet parsed.
_CENTRED = round(CENTRED * AXIS_FULL)
_START, _END = round(TAKEOVER_START * AXIS_FULL), round(TAKEOVER_END * AXIS_FULL)


def _raw_key(line: bytes, takeovers: bool = True) -> tuple | None:
    """A reading line's `_key`, read cheaply from its text without checking it: two lines
    with equal raw keys would parse to readings with equal keys. None: not such a line."""
    star = line.rfind(b"*")
    parts = line[:star].split(b",")
    if star < 0 or not line.startswith(b"RP") or len(parts) < 6:
        return None
    try:
        steering, throttle = int(parts[2]), int(parts[3])
    except ValueError:
        return None
    tier = 0
    if takeovers:
        pushed = max(abs(steering), abs(throttle))
        tier = 2 if pushed >= _START else 1 if pushed >= _END else 0
    return (parts[0], tuple(parts[4:]), abs(throttle) < _CENTRED, tier)


class _Skimmer:
    """In the reader thread: which lines are worth parsing. Of a run of reading lines with
    equal raw keys only the newest is parsed (and checked): the inbox would keep only it.
    A flood then costs a split and two int() a line, not a full parse."""

    def __init__(self, lines: LineReader) -> None:
        self.lines = lines
        self._last: tuple | None = None  # the raw key of the last good reading
        self.skipped = 0

    def messages(self, data: bytes, takeovers: bool = True) -> list:
        out: list = []
        held = None  # the newest line of the current run, not parsed yet
        for line in self.lines.lines(data):
            key = _raw_key(line, takeovers)
            if key is not None and key == self._last:
                if held is not None:
                    self.skipped += 1
                held = line
                continue
            if held is not None:
                self._parse(held, out)
                held = None
            if self._parse(line, out):
                self._last = key
        if held is not None:
            self._parse(held, out)
        return out

    def _parse(self, line: bytes, out: list) -> bool:
        msg = self.lines.parse(line)
        if msg is not None:
            out.append(msg)
        return isinstance(msg, Reading)


class _Inbox:
    """What the reader thread has for the loop, in order: the readings that matter.

    A reading with the same `_key` as the one before it replaces that one if it is
    still waiting: of each run of readings that differ only in the sticks, the loop
    sees the newest (the link sees every change of key, with the newest sticks). Info
    lines are kept. `wake()` asks the loop, from the thread, to call `take()`; it is
    called once per batch."""

    def __init__(self, wake: Callable[[], None]) -> None:
        self._cond = threading.Condition()
        self._items: list[Reading | Info] = []
        self._wake = wake
        self._asked = False
        self._last_key: tuple | None = None
        self.closed = False
        self.takeovers = True  # set by the loop: autonomous, so the takeover thresholds count
        self.collapsed = 0  # readings replaced by a newer one before the loop saw them
        self.counts: dict[str, int] = {}  # the line counts as the thread last left them
        self.last_error: LineError | None = None

    def put(self, messages: list, lines: LineReader, skipped: int = 0) -> None:
        """From the thread: one chunk's messages (Status lines are echoes: not ours), and
        how many readings were skipped unparsed before them (they count as collapsed)."""
        wake = False
        with self._cond:
            self.counts = dict(lines.counts)
            self.last_error = lines.last_error
            self.collapsed += skipped
            for msg in messages:
                if isinstance(msg, Reading):
                    key = _key(msg, self.takeovers)
                    same, self._last_key = key == self._last_key, key
                    if same and self._items and isinstance(self._items[-1], Reading):
                        self._items[-1] = msg
                        self.collapsed += 1
                        continue
                elif not isinstance(msg, Info):
                    continue
                while len(self._items) >= INBOX_MAX and not self.closed:
                    self._cond.wait(0.1)
                if self.closed:
                    return
                self._items.append(msg)
                if not self._asked:
                    self._asked = wake = True
        if wake:
            self._wake()

    def take(self) -> list[Reading | Info]:
        """From the loop: everything waiting. After a full batch `wake` stays quiet: the
        loop takes the next one itself, a little later."""
        with self._cond:
            items, self._items = self._items, []
            self._asked = len(items) >= INBOX_MAX
            self._cond.notify_all()
        return items

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


class _Reader(threading.Thread):
    """Blocking reads and the line parsing in a thread; the loop gets what `_Inbox` keeps,
    and the final error."""

    def __init__(
        self,
        ser: serial.SerialBase,
        lines: LineReader,
        inbox: _Inbox,
        on_error: Callable[[BaseException], None],
    ) -> None:
        super().__init__(name=f"pilot-reader {ser.port}", daemon=True)
        self.ser = ser
        self.lines = lines
        self.skim = _Skimmer(lines)
        self.inbox = inbox
        self.on_error = on_error
        self._stopping = threading.Event()

    def run(self) -> None:
        try:
            while not self._stopping.is_set():
                data = self.ser.read(self.ser.in_waiting or 1)
                if data:
                    skipped = self.skim.skipped
                    messages = self.skim.messages(data, self.inbox.takeovers)
                    self.inbox.put(messages, self.lines, self.skim.skipped - skipped)
                if len(data) >= FLOOD_BYTES:
                    self._stopping.wait(FLOOD_PAUSE_S)
        except Exception as exc:
            if self._stopping.is_set():
                return
            if not isinstance(exc, OSError):  # pyserial raises odd types on a vanished port
                exc = serial.SerialException(f"read failed: {exc!r}")
            with contextlib.suppress(RuntimeError):  # the loop may be gone already
                self.on_error(exc)

    def stop(self) -> None:
        self._stopping.set()
        self.inbox.close()
        with contextlib.suppress(Exception):
            self.ser.cancel_read()
        self.join(timeout=1.0)


class PilotSession:
    TICK_S = 0.05

    def __init__(
        self,
        port: str,
        baud: int,
        car: Car,
        *,
        say: Callable[[str], None] = _stderr,
        opener: Callable[[str, int], serial.SerialBase] = open_serial,
        retry_s: float = 1.0,
        silence_s: float = 0.25,
        status_every_s: float = 0.2,
        no_lines_warn_s: float = 3.0,
    ) -> None:
        self.port, self.baud, self.car = port, baud, car
        self.say, self.opener = say, opener
        self.retry_s = retry_s
        self.silence_s = silence_s  # 12 missed readings at 50 Hz
        self.status_every_s = status_every_s
        self.no_lines_warn_s = no_lines_warn_s  # the Uno reboots when the port opens
        self.link = PilotLink()
        self.lines = LineReader()  # counts over the whole session, across reconnects
        self.open = False  # the port is open
        self.live = False  # good readings are arriving
        self.readings = 0
        self._last_good = 0.0
        self._car_was_up = False
        self._reported_bad = 0
        self._next_bad_report = 0.0
        self._told_version = False
        self._car_was_latched = False
        self.pilot_version = VERSION  # the protocol the Pilot last spoke; status lines use it
        self._inbox: _Inbox | None = None  # the open port's, from its reader thread
        self._took_at = -TAKE_EVERY_S  # when the loop last took readings from it

    # -- the outer loop: open, pump, and reopen --

    async def run(self) -> None:
        """Runs until cancelled; the car is released on every way out."""
        told = None
        try:
            while True:
                try:
                    ser = await asyncio.to_thread(self.opener, self.port, self.baud)
                except ValueError as exc:  # not a port name pyserial can use
                    raise UserError(f"cannot use serial port {self.port!r}: {exc}") from None
                except OSError as exc:  # serial.SerialException is an OSError
                    if _why(exc) != told:
                        told = _why(exc)
                        self.say(
                            f"Pilot: cannot open {self.port} ({told}); "
                            f"retrying every {self.retry_s:g} s"
                        )
                    await asyncio.sleep(self.retry_s)
                    continue
                told = None
                self.say(f"Pilot: {self.port} open, waiting for readings")
                try:
                    await self._pump(ser)
                except OSError as exc:
                    self.say(
                        f"Pilot: lost {self.port} ({_why(exc)}); the car is neutral; "
                        f"retrying every {self.retry_s:g} s"
                    )
                finally:
                    self._gone("pilot unplugged")
                    with contextlib.suppress(Exception):
                        ser.close()
                await asyncio.sleep(self.retry_s)
        finally:
            self._gone("pilot stopped")

    def _gone(self, reason: str) -> None:
        self.open = False
        if self.live:
            self.live = False
        self.link.reset()
        self.car.release(codes.PILOT_DISCONNECTED, reason)

    # -- one open port --

    async def _pump(self, ser: serial.SerialBase) -> None:
        loop = asyncio.get_running_loop()
        failed: asyncio.Future[None] = loop.create_future()

        def fail(exc: BaseException) -> None:
            if not failed.done():
                failed.set_exception(exc)

        def wake() -> None:
            with contextlib.suppress(RuntimeError):  # the loop may be gone already
                loop.call_soon_threadsafe(self._on_wake)

        self._inbox = _Inbox(wake)
        reader = _Reader(
            ser, self.lines, self._inbox, lambda exc: loop.call_soon_threadsafe(fail, exc)
        )
        self.open, self.live = True, False
        self.link.reset()
        opened = loop.time()
        warned_no_lines = False
        next_status = opened
        reader.start()
        try:
            while True:
                await asyncio.wait([failed], timeout=self.TICK_S)
                if failed.done():
                    failed.result()
                now = loop.time()
                if self.live and now - self._last_good > self.silence_s:
                    self.live = False
                    self.link.reset()
                    self.car.release(codes.PILOT_SILENT, "pilot silent")
                    self.say(f"Pilot: no reading for {self.silence_s:g} s; the car is neutral")
                if (
                    not self.readings
                    and not warned_no_lines
                    and now - opened > self.no_lines_warn_s
                ):
                    warned_no_lines = True
                    bad = sum(n for k, n in self._inbox.counts.items() if k != "good")
                    self.say(
                        f"Pilot: no valid line from {self.port} in {self.no_lines_warn_s:g} s "
                        f"({bad} bad): is it a RollE Pilot, at {self.baud} baud?"
                    )
                self._report_bad_lines(now)
                if now >= next_status:
                    next_status = now + self.status_every_s
                    line = format_status(self.pilot_status(), self.pilot_version)
                    await asyncio.to_thread(ser.write, line)
        finally:
            reader.stop()

    def pilot_status(self) -> Status:
        """What the Pilot's LCD should show now."""
        car = self.car.status()
        return Status(
            car.link,
            car.mode,
            car.recording,
            car.message or self.link.message,
            takeover=car.takeover,
            latched=car.latched,
            autonomy=car.autonomy,
        )

    # -- on the loop, as bytes arrive --

    def _on_wake(self) -> None:
        loop = asyncio.get_running_loop()
        wait = self._took_at + TAKE_EVERY_S - loop.time()
        if wait > 0:
            loop.call_later(wait, self._on_batch)
        else:
            self._on_batch()

    def _on_batch(self) -> None:
        inbox = self._inbox
        if inbox is None:
            return
        loop = asyncio.get_running_loop()
        self._took_at = loop.time()
        inbox.takeovers = self.car.status().mode == "autonomous"
        items = inbox.take()
        if len(items) >= INBOX_MAX:  # a flood of readings that matter: pace the loop
            loop.call_later(FULL_PAUSE_S, self._on_batch)
        for msg in items:
            if not self.open or inbox is not self._inbox:
                return  # in flight when the port closed
            if isinstance(msg, Reading):
                self._on_reading(msg)
            else:
                self.say(f"Pilot says: {msg.text}")
                self.link.reset()  # it announces itself when it starts: its counts begin at 0

    def _on_reading(self, reading: Reading) -> None:
        loop = asyncio.get_running_loop()
        self._last_good = loop.time()
        self.readings += 1
        if not self.live:
            self.live = True
            self.say("Pilot: readings arriving; centre the throttle to drive")
        self.pilot_version = reading.version
        up = self.car.link_up
        if up and not self._car_was_up:
            self.link.disarm()  # the car came back: do not resume at the stick's throttle
        self._car_was_up = up
        car = self.car.status()
        if car.latched and not self._car_was_latched:
            self.link.disarm()  # a stop or a failsafe: the throttle waits for the centre
        self._car_was_latched = car.latched
        commands = self.link.on_reading(
            reading,
            autonomous=car.mode == "autonomous",
            autopilot_throttle=car.autopilot_throttle,
        )
        for command in commands:
            if isinstance(command, Drive):
                if command.takeover:
                    self.car.drive(command.steering, command.throttle, takeover=True)
                else:  # two arguments: a car that predates takeover still drives
                    self.car.drive(command.steering, command.throttle)
            elif isinstance(command, Stop):
                self.say("Pilot: stop pressed")
                self.car.stop()
            elif isinstance(command, ToggleRecord):
                self.car.toggle_record()
            elif isinstance(command, MarkLap):
                self.say("Pilot: lap marked")
                self.car.mark_lap()
            elif isinstance(command, ToggleMode):
                other = "manual" if car.mode == "autonomous" else "autonomous"
                self.say(f"Pilot: steering stick pressed; asking for {other} mode")
                self.car.toggle_mode()

    def _report_bad_lines(self, now: float) -> None:
        # The reader thread counts; its last snapshot is read here, not the live counter.
        counts = self._inbox.counts if self._inbox is not None else {}
        err = self._inbox.last_error if self._inbox is not None else None
        if err is not None and err.reason == "version" and not self._told_version:
            self._told_version = True
            spoken = " and ".join(f"v{v}" for v in VERSIONS)
            self.say(
                f"Pilot: it speaks protocol v{err.version}, this rolle speaks {spoken}: "
                "flash firmware/ from this rolle, or update rolle"
            )
        bad = sum(n for k, n in counts.items() if k != "good")
        if bad > self._reported_bad and now >= self._next_bad_report:
            said = ", ".join(f"{k} {n}" for k, n in sorted(counts.items()) if k != "good")
            self.say(f"Pilot: dropped {bad - self._reported_bad} bad lines ({said} in all)")
            self._reported_bad = bad
            self._next_bad_report = now + 5.0
