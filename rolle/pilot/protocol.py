"""The RollE Pilot serial line protocol, version 2, and version 1 (docs/pilot.md).

One ASCII line per message, `R<kind><version>,<fields>*<CRC>\\n`, where CRC is
four hex digits of CRC-16/CCITT-FALSE over everything before the `*`:

    RP2,<seq>,<steering>,<throttle>,<buttons>,<faults>,<taps>,<laps>[,<modes>]*CRC
                                                                  Pilot -> host, 50 Hz
    RS2,<link>,<mode>,<recording>,<takeover>,<latched>,<autonomy>,<message>*CRC
                                                                  host -> Pilot, 5 Hz
    RI2,<text>*CRC                                                either way, for people

Version 1 (firmware 1.x) has no taps/laps in its readings and only
link,mode,recording,message in its status lines. In v2, firmware 2.0 sends
eight fields; 2.1 appends `modes` (presses of the steering stick's switch) as a
ninth. This end reads all of them and writes either version (`version=`); a
host answers a Pilot in the version it speaks.

This module mirrors firmware/RollE_Pilot/pilot_core.c; the tests check the two
against each other. Bad lines raise `LineError`; `LineReader` counts and drops them.
"""

from __future__ import annotations

import binascii
import math
import re
from collections import Counter
from dataclasses import dataclass

VERSION = 2  # what this end writes unless told otherwise
VERSIONS = (1, 2)  # what it reads
LINE_MAX = 64  # longest line accepted, without its newline
MESSAGE_MAX = 20  # a status message fills one LCD row
AXIS_FULL = 1000  # the wire carries thousandths of full deflection

BUTTON_RECORD = 0x01
BUTTON_STOP = 0x02
BUTTON_MODE = 0x04  # the steering stick's push switch
FAULT_STEERING = 0x01  # the steering centre was implausible at power-up
FAULT_THROTTLE = 0x02

_MODES = {"M": "manual", "A": "autonomous", "-": None}
_MODE_CODES = {v: k for k, v in _MODES.items()}

_INT = r"(-?\d{1,4})"
_READING_V1 = re.compile(rf"{_INT},{_INT},{_INT},{_INT},{_INT}(?:,.*)?")
# v2: seq..laps, then modes (firmware 2.1) if present; fields after it are ignored
_READING_V2 = re.compile(rf"{_INT},{_INT},{_INT},{_INT},{_INT},{_INT},{_INT}(?:,{_INT}(?:,.*)?)?")
_MESSAGE = rf"([^,]{{0,{MESSAGE_MAX}}})(?:,.*)?"
_STATUS_V1 = re.compile(rf"([01]),([MA-]),([01]),{_MESSAGE}")
_STATUS_V2 = re.compile(rf"([01]),([MA-]),([01]),([01]),([01]),(-|\d{{1,3}}),{_MESSAGE}")
_HEADER = re.compile(r"R([A-Z])(\d{1,3}),")


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: b"123456789" gives 0x29B1."""
    return binascii.crc_hqx(data, 0xFFFF)


@dataclass(frozen=True)
class Reading:
    """One sample of the sticks and buttons, as the Pilot sends it."""

    seq: int
    steering: float  # -1 full left .. +1 full right
    throttle: float  # -1 full reverse .. +1 full forward
    buttons: int = 0
    faults: int = 0
    # v2: short and long presses of record so far, each wrapping at 256; None from a v1 Pilot
    taps: int | None = 0
    laps: int | None = 0
    # v2 from firmware 2.1: presses of the steering stick's switch so far, wrapping at 256;
    # None from a Pilot that does not send it (firmware 2.0, or v1)
    modes: int | None = None

    @property
    def version(self) -> int:
        return 1 if self.taps is None or self.laps is None else 2

    @property
    def record(self) -> bool:
        return bool(self.buttons & BUTTON_RECORD)

    @property
    def stop(self) -> bool:
        return bool(self.buttons & BUTTON_STOP)

    @property
    def mode_switch(self) -> bool:
        return bool(self.buttons & BUTTON_MODE)


@dataclass(frozen=True)
class Status:
    """What the host tells the Pilot to show (v1 carries only the first four fields)."""

    link: bool  # the host has a live link to the car
    mode: str | None  # "manual", "autonomous", or None when unknown
    recording: bool
    message: str = ""
    takeover: bool = False  # autonomous, and a pilot holds the wheel
    latched: bool = False  # the car holds neutral after a stop or failsafe until centred
    # this autonomous session's figure (0..100), or the last session's after it; None: none
    # yet. The wire carries whole percent, rounded down.
    autonomy: float | None = None
    # The car's throttle in autonomous mode. Not sent to the Pilot: the link drives
    # at it while a takeover leaves the throttle stick centred.
    autopilot_throttle: float = 0.0


@dataclass(frozen=True)
class Info:
    text: str


Message = Reading | Status | Info


class LineError(ValueError):
    """A line that must be dropped. `reason` names the counter it goes to."""

    REASONS = ("garbled", "checksum", "version", "overlong")

    def __init__(self, reason: str, detail: str, version: int | None = None) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.version = version


def _frame(body: str) -> bytes:
    raw = body.encode("ascii")
    return raw + b"*%04X\n" % crc16(raw)


def format_reading(reading: Reading) -> bytes:
    """In the reading's own version: v1 when it has no press counts (as old firmware);
    v2 with eight fields when it has no `modes` (as firmware 2.0), else nine."""
    steering = round(max(-1.0, min(1.0, reading.steering)) * AXIS_FULL)
    throttle = round(max(-1.0, min(1.0, reading.throttle)) * AXIS_FULL)
    body = (
        f"RP{reading.version},{reading.seq & 0xFF},{steering},{throttle},"
        f"{reading.buttons & 0xFF},{reading.faults & 0xFF}"
    )
    if reading.version >= 2:
        body += f",{reading.taps & 0xFF},{reading.laps & 0xFF}"
        if reading.modes is not None:
            body += f",{reading.modes & 0xFF}"
    return _frame(body)


def clean_message(text: str) -> str:
    """Fit a message to the LCD: printable ASCII, no separators, one row."""
    out = "".join(c if " " <= c <= "~" and c not in ",*" else " " for c in text)
    return out[:MESSAGE_MAX].rstrip()


def autonomy_percent(value: float | None) -> int | None:
    """The whole percent the LCD shows: rounded down (100 only with no intervention)."""
    if value is None or not math.isfinite(value):
        return None
    return max(0, min(100, math.floor(value + 1e-6)))  # 1e-6: 97.0 computed as 96.99999...


def format_status(status: Status, version: int = VERSION) -> bytes:
    head = (
        f"RS{version},{int(status.link)},{_MODE_CODES.get(status.mode, '-')},"
        f"{int(status.recording)},"
    )
    if version >= 2:
        percent = autonomy_percent(status.autonomy)
        head += (
            f"{int(status.takeover)},{int(status.latched)},{'-' if percent is None else percent},"
        )
    return _frame(head + clean_message(status.message))


def format_info(text: str, version: int = VERSION) -> bytes:
    safe = "".join(c if " " <= c <= "~" and c != "*" else "?" for c in text)
    return _frame(f"RI{version},{safe[: LINE_MAX - 10]}")


def parse_line(line: bytes) -> Message:
    """One line, with or without its newline, to a message; LineError if it is bad."""
    line = line.rstrip(b"\n")
    if line.endswith(b"\r"):
        line = line[:-1]
    if len(line) > LINE_MAX:
        raise LineError("overlong", f"{len(line)} bytes, at most {LINE_MAX}")
    if len(line) < 6 or any(b < 0x20 or b > 0x7E for b in line):
        raise LineError("garbled", "not a line of printable ASCII")
    body, star, sent = line[:-5], line[-5:-4], line[-4:]
    if star != b"*" or not re.fullmatch(rb"[0-9A-Fa-f]{4}", sent):
        raise LineError("garbled", "no *CRC at the end")
    if not body.startswith(b"R"):
        raise LineError("garbled", "does not start with R")
    if crc16(body) != int(sent, 16):
        raise LineError("checksum", f"CRC {sent.decode()} does not match {crc16(body):04X}")
    text = body.decode("ascii")
    header = _HEADER.match(text)
    if not header:
        raise LineError("garbled", "no R<kind><version>, header")
    kind, version = header.group(1), int(header.group(2))
    if version not in VERSIONS:
        spoken = " and ".join(f"v{v}" for v in VERSIONS)
        raise LineError("version", f"protocol v{version}, this end speaks {spoken}", version)
    fields = text[header.end() :]
    if kind == "P":
        return _reading(fields, version)
    if kind == "S":
        return _status(fields, version)
    if kind == "I":
        return Info(fields)
    raise LineError("garbled", f"unknown line kind {kind!r}")


def _reading(fields: str, version: int) -> Reading:
    m = (_READING_V1 if version == 1 else _READING_V2).fullmatch(fields)
    if not m:
        counts = "" if version == 1 else ",taps,laps[,modes]"
        raise LineError(
            "garbled", f"a v{version} reading needs seq,steering,throttle,buttons,faults{counts}"
        )
    numbers = [None if g is None else int(g) for g in m.groups()]
    seq, steering, throttle, buttons, faults, *presses = numbers
    if not all(0 <= n <= 255 for n in (seq, buttons, faults, *presses) if n is not None):
        raise LineError("garbled", "seq, buttons, faults, taps, laps and modes must be 0..255")
    if not (-AXIS_FULL <= steering <= AXIS_FULL and -AXIS_FULL <= throttle <= AXIS_FULL):
        raise LineError("garbled", "steering and throttle must be -1000..1000")
    taps, laps, modes = presses if presses else (None, None, None)
    return Reading(
        seq, steering / AXIS_FULL, throttle / AXIS_FULL, buttons, faults, taps, laps, modes
    )


def _status(fields: str, version: int) -> Status:
    if version == 1:
        m = _STATUS_V1.fullmatch(fields)
        if not m:
            raise LineError("garbled", "a v1 status needs link,mode,recording,message")
        link, mode, recording, message = m.groups()
        return Status(link == "1", _MODES[mode], recording == "1", message)
    m = _STATUS_V2.fullmatch(fields)
    if not m:
        raise LineError(
            "garbled", "a v2 status needs link,mode,recording,takeover,latched,autonomy,message"
        )
    link, mode, recording, takeover, latched, autonomy, message = m.groups()
    percent = None if autonomy == "-" else int(autonomy)
    if percent is not None and percent > 100:
        raise LineError("garbled", "autonomy must be 0..100 or -")
    return Status(
        link == "1",
        _MODES[mode],
        recording == "1",
        message,
        takeover=takeover == "1",
        latched=latched == "1",
        autonomy=percent,
    )


class LineReader:
    """Bytes in, messages out. Bad lines are dropped and counted in `counts`."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()  # "good" and each LineError reason
        self.last_error: LineError | None = None
        self._buf = bytearray()
        self._dropping = False  # inside a too-long line, waiting for its newline

    @property
    def bad(self) -> int:
        return sum(n for k, n in self.counts.items() if k != "good")

    def feed(self, data: bytes) -> list[Message]:
        return [m for m in map(self.parse, self.lines(data)) if m is not None]

    def lines(self, data: bytes) -> list[bytes]:
        """The whole lines `data` completes, without their newlines; the rest is kept for
        the next call. An overlong line is dropped (and counted) as it goes."""
        out: list[bytes] = []
        start = 0
        while True:
            nl = data.find(b"\n", start)
            chunk = data[start:] if nl < 0 else data[start:nl]
            if not self._dropping:
                self._buf += chunk
                if len(self._buf) > LINE_MAX + 1:  # +1: a trailing \r
                    self._dropping = True
                    self._buf.clear()
            if nl < 0:
                return out
            start = nl + 1
            if self._dropping:
                self._dropping = False
                self._count(LineError("overlong", f"longer than {LINE_MAX} bytes"))
                continue
            line = bytes(self._buf)
            self._buf.clear()
            if line.strip(b"\r"):
                out.append(line)  # blank lines are not noise worth counting

    def parse(self, line: bytes) -> Message | None:
        """One whole line to a message, counted as good; None (counted by reason) if bad."""
        try:
            msg = parse_line(line)
        except LineError as exc:
            self._count(exc)
            return None
        self.counts["good"] += 1
        return msg

    def _count(self, exc: LineError) -> None:
        self.counts[exc.reason] += 1
        self.last_error = exc
