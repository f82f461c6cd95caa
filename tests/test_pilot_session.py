"""PilotSession and the daemon-side serial Pilot, against pyserial's loop:// port.

A fake Pilot writes reading lines into a real pyserial loop:// port; the session
reads them in its thread. `FakeCar` records what the session asks of the car.
The daemon's own serial Pilot (local.py) is tested in test_daemon_serial_pilot.py.
"""

from __future__ import annotations

import asyncio
import contextlib

import pytest
import serial
from helpers import wait_until

from rolle.errors import UserError
from rolle.pilot.local import short_refusal
from rolle.pilot.protocol import (
    BUTTON_MODE,
    BUTTON_RECORD,
    BUTTON_STOP,
    FAULT_STEERING,
    LineReader,
    Reading,
    Status,
    crc16,
    format_info,
    format_reading,
)
from rolle.pilot.session import REFUSAL_TEXT, PilotSession, notice_text, open_serial, refusal_text

FAST = {"retry_s": 0.1, "silence_s": 0.25, "status_every_s": 0.05}


class TapPort:
    """A loop:// port whose writes (status lines) are kept for the test, not echoed."""

    def __init__(self) -> None:
        self.inner = open_serial("loop://", 115200)
        self.port = "loop://"
        self.written = bytearray()

    @property
    def in_waiting(self) -> int:
        return self.inner.in_waiting

    def read(self, n: int) -> bytes:
        return self.inner.read(n)

    def write(self, data: bytes) -> int:
        if not self.inner.is_open:
            raise serial.PortNotOpenError()
        self.written += data
        return len(data)

    def cancel_read(self) -> None:
        self.inner.cancel_read()

    def close(self) -> None:
        self.inner.close()

    # -- the Pilot's side --

    def pilot_writes(self, data: bytes) -> None:
        self.inner.write(data)

    def status_lines(self) -> list[Status]:
        reader = LineReader()
        return [m for m in reader.feed(bytes(self.written)) if isinstance(m, Status)]

    def status_versions(self) -> set[bytes]:
        return {line[:3] for line in bytes(self.written).splitlines() if line}


class Plug:
    """The opener: hands out a new TapPort while plugged in, else fails like a missing device."""

    def __init__(self) -> None:
        self.plugged = True
        self.ports: list[TapPort] = []

    def __call__(self, port: str, baud: int) -> TapPort:
        if not self.plugged:
            raise serial.SerialException(2, "could not open port: No such file or directory")
        self.ports.append(TapPort())
        return self.ports[-1]

    def unplug(self) -> None:
        self.plugged = False
        self.ports[-1].close()

    async def port(self, n: int = 1, timeout: float = 3.0) -> TapPort:
        await wait_until(lambda: len(self.ports) >= n, timeout)
        return self.ports[n - 1]


class FakeCar:
    """Behaves like a car: a drive with throttle 0 lets its stop latch go, and
    autonomous mode is refused while latched or without a model (the text the LCD shows)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.codes: list[str] = []  # the code of each release
        self.link_up = True
        self.mode = "manual"
        self.recording = False
        self.message = ""
        self.latched = False
        self.autonomy: float | None = None
        self.autopilot_throttle = 0.25
        self.model = True

    def status(self) -> Status:
        return Status(
            self.link_up,
            self.mode if self.link_up else None,
            self.recording,
            self.message,
            takeover=any(c[0] == "drive" and c[3] for c in self.calls[-1:]),
            latched=self.latched,
            autonomy=self.autonomy,
            autopilot_throttle=self.autopilot_throttle,
        )

    def drive(self, steering: float, throttle: float, takeover: bool = False) -> None:
        self.calls.append(("drive", steering, throttle, takeover))
        if throttle == 0.0:
            self.latched = False

    def toggle_record(self) -> None:
        self.recording = not self.recording
        self.calls.append(("record", self.recording))

    def mark_lap(self) -> None:
        self.calls.append(("lap",))

    def toggle_mode(self) -> None:
        mode = "manual" if self.mode == "autonomous" else "autonomous"
        self.calls.append(("mode", mode))
        if mode == "autonomous" and (self.latched or not self.model):
            self.message = refusal_text("stop_latched" if self.latched else "no_model")
            return
        self.mode = mode

    def stop(self) -> None:
        self.calls.append(("stop",))

    def release(self, code: str, reason: str) -> None:
        self.calls.append(("release", reason))
        self.codes.append(code)
        self.released_at = asyncio.get_running_loop().time()

    def drives(self) -> list[tuple[float, float]]:
        return [c[1:3] for c in self.calls if c[0] == "drive"]

    def takeovers(self) -> list[bool]:
        return [c[3] for c in self.calls if c[0] == "drive"]

    def named(self, name: str) -> list[tuple]:
        return [c for c in self.calls if c[0] == name]


class FakePilot:
    """Writes readings at 50 Hz, with a sequence number and press counts, like the firmware.

    version=1 plays firmware 1.x: no press counts, and it wants RS1 status lines;
    mode_switch=False plays firmware 2.0, which counts no presses of the steering stick.
    """

    def __init__(self, version: int = 2, mode_switch: bool = True) -> None:
        self.seq = 0
        self.version = version
        self.mode_switch = mode_switch and version >= 2
        self.taps = self.laps = self.modes = 0

    async def send(
        self, port: TapPort, n: int = 1, steering=0.0, throttle=0.0, buttons=0, faults=0
    ):
        for _ in range(n):
            counts = (self.taps % 256, self.laps % 256) if self.version >= 2 else (None, None)
            modes = self.modes % 256 if self.mode_switch else None
            reading = Reading(self.seq % 256, steering, throttle, buttons, faults, *counts, modes)
            port.pilot_writes(format_reading(reading))
            self.seq += 1
            await asyncio.sleep(0.02)

    async def tap(self, port: TapPort) -> None:
        """A short press of record, as firmware 2 reports it: held, then counted on release."""
        await self.send(port, 5, buttons=BUTTON_RECORD)
        self.taps += 1
        await self.send(port, 2)

    async def press_stick(self, port: TapPort, steering=0.0, throttle=0.0) -> None:
        """A press of the steering stick's switch: held, then counted when let go."""
        await self.send(port, 5, steering, throttle, buttons=BUTTON_MODE)
        self.modes += 1
        await self.send(port, 2, steering, throttle)

    async def long_press(self, port: TapPort) -> None:
        await self.send(port, 40, buttons=BUTTON_RECORD)
        self.laps += 1  # counted at 0.8 s, while still held
        await self.send(port, 10, buttons=BUTTON_RECORD)
        await self.send(port, 2)


@contextlib.asynccontextmanager
async def session_running(car, plug=None, **options):
    said: list[str] = []
    session = PilotSession(
        "loop://", 115200, car, say=said.append, opener=plug or Plug(), **{**FAST, **options}
    )
    task = asyncio.create_task(session.run())
    try:
        yield session, said
    finally:
        task.cancel()
        await asyncio.wait([task])


async def test_readings_drive_the_car_one_command_each():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug):
        port = await plug.port()
        await pilot.send(port, 3)
        await pilot.send(port, 5, steering=-0.5, throttle=0.25)
        await wait_until(lambda: len(car.drives()) == 8)
    assert car.drives() == [(0.0, 0.0)] * 3 + [(-0.5, 0.25)] * 5


async def test_throttle_held_when_the_pilot_connects_does_not_drive():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug) as (session, _):
        port = await plug.port()
        await pilot.send(port, 3, throttle=0.9)
        await wait_until(lambda: len(car.drives()) == 3)
        assert {t for _, t in car.drives()} == {0.0}
        await wait_until(lambda: any(s.message == "Centre throttle" for s in port.status_lines()))
        await pilot.send(port, 2, throttle=0.0)
        await pilot.send(port, 2, throttle=0.9)
        await wait_until(lambda: len(car.drives()) == 7)
    assert car.drives()[-1] == (0.0, 0.9)


async def test_a_short_press_of_record_toggles_recording_once_per_press():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug):
        port = await plug.port()
        await pilot.send(port, 2)
        await pilot.tap(port)
        await wait_until(lambda: len(car.drives()) == 9)
        assert car.named("record") == [("record", True)]
        await pilot.tap(port)
        await wait_until(lambda: len(car.named("record")) == 2)
    assert car.named("record")[-1] == ("record", False)
    assert car.named("lap") == []


async def test_a_long_press_of_record_marks_a_lap_and_leaves_recording_alone():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug) as (_, said):
        port = await plug.port()
        await pilot.send(port, 2)
        await pilot.long_press(port)
        await wait_until(lambda: len(car.drives()) == 54)
    assert car.named("lap") == [("lap",)]
    assert car.named("record") == []
    assert "Pilot: lap marked" in said


async def test_a_v1_pilot_still_drives_toggles_on_the_press_and_gets_v1_status_lines():
    car, plug, pilot = FakeCar(), Plug(), FakePilot(version=1)
    car.autonomy = 97.0
    async with session_running(car, plug):
        port = await plug.port()
        await pilot.send(port, 2)
        await pilot.send(port, 3, steering=0.5, throttle=0.25)
        await pilot.send(port, 30, buttons=BUTTON_RECORD)  # however long it is held
        await wait_until(lambda: len(car.drives()) == 35)
        await wait_until(lambda: Status(True, "manual", True, "") in port.status_lines())
        port.written.clear()
        await asyncio.sleep(0.15)
        assert port.status_versions() == {b"RS1"}
    assert car.drives()[2:5] == [(0.5, 0.25)] * 3
    assert car.named("record") == [("record", True)]
    assert car.named("lap") == []


async def test_status_lines_carry_autonomy_takeover_and_the_latch_to_a_v2_pilot():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    car.mode, car.autonomy, car.latched = "autonomous", 97.6, True
    async with session_running(car, plug):
        port = await plug.port()
        latched = Status(True, "autonomous", False, "", latched=True, autonomy=97)
        await wait_until(lambda: latched in port.status_lines())
        await pilot.send(port, 5, steering=-0.6)  # takes over; its throttle 0 lets go the latch
        taking_over = Status(True, "autonomous", False, "", takeover=True, autonomy=97)
        await wait_until(lambda: taking_over in port.status_lines())
        assert port.status_versions() == {b"RS2"}


async def test_an_announcing_pilot_has_restarted_and_its_counts_start_again():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug) as (_, said):
        port = await plug.port()
        pilot.taps, pilot.laps = 7, 3
        await pilot.send(port, 2)
        port.pilot_writes(format_info("RollE Pilot 2.0 centre 512/512 lcd 27"))
        pilot.taps, pilot.laps = 0, 0  # its counters begin again
        await pilot.send(port, 3)
        await wait_until(lambda: len(car.drives()) == 5)
    assert car.named("record") == car.named("lap") == []
    assert "Pilot says: RollE Pilot 2.0 centre 512/512 lcd 27" in said


# ---- autonomous mode: the sticks take over ----


async def test_sticks_in_autonomous_mode_take_over_and_centred_give_the_wheel_back():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    car.mode = "autonomous"
    async with session_running(car, plug):
        port = await plug.port()
        await pilot.send(port, 2)
        await pilot.send(port, 3, steering=-0.6)  # steering alone: at the autopilot's pace
        await pilot.send(port, 2, steering=0.2, throttle=0.5)
        await pilot.send(port, 2)
        await wait_until(lambda: len(car.drives()) == 9)
    assert car.takeovers() == [False] * 2 + [True] * 5 + [False] * 2
    assert car.drives()[2:7] == [(-0.6, 0.25)] * 3 + [(0.2, 0.5)] * 2


async def test_sticks_in_manual_mode_are_never_a_takeover():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug):
        port = await plug.port()
        await pilot.send(port, 2)
        await pilot.send(port, 3, steering=-0.6, throttle=0.4)
        await wait_until(lambda: len(car.drives()) == 5)
    assert not any(car.takeovers())


# ---- the steering stick's switch: manual <-> autonomous ----


async def test_a_press_of_the_steering_stick_switches_to_autonomous_and_the_next_back():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug) as (_, said):
        port = await plug.port()
        await pilot.send(port, 2)
        await pilot.press_stick(port)
        await wait_until(lambda: car.named("mode") == [("mode", "autonomous")])
        assert car.mode == "autonomous"
        await pilot.send(port, 3, steering=-0.6)  # the sticks take over, as ever
        await pilot.press_stick(port, steering=-0.6, throttle=0.5)  # taking over, throttle on
        await wait_until(lambda: len(car.named("mode")) == 2)
        await pilot.send(port, 2)
        await wait_until(lambda: len(car.drives()) == 21)
    assert car.named("mode")[-1] == ("mode", "manual")  # handing back is never refused
    assert car.mode == "manual"
    assert True in car.takeovers()
    assert "Pilot: steering stick pressed; asking for autonomous mode" in said
    assert "Pilot: steering stick pressed; asking for manual mode" in said


async def test_a_stick_press_while_driving_switches_nothing_and_says_centre_throttle():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug):
        port = await plug.port()
        await pilot.send(port, 2)
        await pilot.press_stick(port, throttle=0.5)
        await wait_until(lambda: any(s.message == "Centre throttle" for s in port.status_lines()))
        await pilot.send(port, 5, throttle=0.5)
        assert car.drives()[-1] == (0.0, 0.5)  # still driving, still manual
        await pilot.send(port, 2)  # centred: the refused press is not done now
        await wait_until(lambda: len(car.drives()) == 16)
    assert car.named("mode") == [] and car.mode == "manual"


async def test_a_refused_switch_shows_the_cars_reason_on_the_lcd():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    car.model = False
    async with session_running(car, plug):
        port = await plug.port()
        await pilot.send(port, 2)
        await pilot.press_stick(port)
        await wait_until(lambda: any(s.message == "No model loaded" for s in port.status_lines()))
    assert car.named("mode") == [("mode", "autonomous")] and car.mode == "manual"


async def test_a_pilot_with_firmware_2_0_drives_and_never_switches_the_mode():
    car, plug, pilot = FakeCar(), Plug(), FakePilot(mode_switch=False)
    async with session_running(car, plug):
        port = await plug.port()
        await pilot.send(port, 2)
        await pilot.send(port, 5, buttons=BUTTON_MODE)  # it sends no such bit; if it did
        await pilot.send(port, 3, steering=0.5)
        await wait_until(lambda: len(car.drives()) == 10)
    assert car.named("mode") == []
    assert car.drives()[-1] == (0.5, 0.0)


# ---- the stop latch ----


async def test_a_latched_car_disarms_the_pilot_until_the_throttle_is_centred():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug):
        port = await plug.port()
        await pilot.send(port, 2)
        await pilot.send(port, 3, throttle=0.6)
        await wait_until(lambda: car.drives()[-1:] == [(0.0, 0.6)])
        car.latched = True  # a failsafe, or Stop from the page
        await pilot.send(port, 4, throttle=0.6)
        await wait_until(lambda: len(car.drives()) == 9)
        assert car.drives()[5:] == [(0.0, 0.0)] * 4  # no throttle although the stick is pushed
        assert not car.latched  # the first throttle-0 drive let the car's latch go
        await wait_until(lambda: any(s.message == "Centre throttle" for s in port.status_lines()))
        await pilot.send(port, 2, throttle=0.0)
        await pilot.send(port, 2, throttle=0.6)
        await wait_until(lambda: len(car.drives()) == 13)
    assert car.drives()[-1] == (0.0, 0.6)


async def test_stop_button_sends_stop_once_and_holds_the_throttle():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug) as (_, said):
        port = await plug.port()
        await pilot.send(port, 2)
        await pilot.send(port, 2, throttle=0.6)
        await pilot.send(port, 4, throttle=0.6, buttons=BUTTON_STOP)
        await pilot.send(port, 2, throttle=0.6)
        await wait_until(lambda: len(car.drives()) == 10)
    assert car.named("stop") == [("stop",)]
    assert car.drives()[2:4] == [(0.0, 0.6)] * 2
    assert {t for _, t in car.drives()[4:]} == {0.0}
    assert "Pilot: stop pressed" in said


async def test_a_faulty_stick_reading_drives_nothing():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug):
        port = await plug.port()
        await pilot.send(port, 3, steering=0.0, faults=FAULT_STEERING)
        await wait_until(lambda: len(car.drives()) == 3)
    assert car.drives() == [(0.0, 0.0)] * 3


async def test_silent_pilot_releases_the_car_before_its_command_timeout():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug) as (session, said):
        port = await plug.port()
        await pilot.send(port, 5, throttle=0.0)
        await wait_until(lambda: car.named("release"))
        # Timed on the session's own clock, from the last reading it got to the release.
        waited = car.released_at - session._last_good
        assert car.named("release") == [("release", "pilot silent")]
        assert car.codes == ["pilot_silent"]
        assert 0.25 <= waited < 0.45  # the car's own failsafe is at 0.5 s
        assert not session.live
        assert any("no reading for 0.25 s" in s for s in said)
        # the Pilot comes back: throttle must be centred again before it drives
        await pilot.send(port, 3, throttle=0.5)
        await wait_until(lambda: len(car.drives()) == 8)
        assert car.drives()[-1] == (0.0, 0.0)


async def test_garbage_never_drives_and_is_reported():
    car, plug = FakeCar(), Plug()
    async with session_running(car, plug, no_lines_warn_s=0.3) as (session, said):
        port = await plug.port()
        for _ in range(20):
            port.pilot_writes(b"\x00\xfe garbage at the wrong baud rate \x81\n")
            port.pilot_writes(b"RP1,1,0,900,0,0*0000\n")  # a wrong checksum
            await asyncio.sleep(0.02)
        await wait_until(lambda: any("no valid line" in s for s in said))
    assert car.drives() == []
    assert session.lines.counts["garbled"] >= 19 and session.lines.counts["checksum"] >= 19
    assert any(s.startswith("Pilot: dropped") for s in said)


async def test_a_pilot_of_another_protocol_version_is_named():
    car, plug = FakeCar(), Plug()
    async with session_running(car, plug) as (_, said):
        port = await plug.port()
        body = b"RP3,0,0,0,0,0,0,0"
        for _ in range(5):
            port.pilot_writes(body + b"*%04X\n" % crc16(body))
        await wait_until(lambda: any("protocol v3, this rolle speaks v1 and v2" in s for s in said))
    assert car.drives() == []


async def test_unplug_releases_at_once_and_replug_drives_again():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    async with session_running(car, plug) as (_, said):
        port = await plug.port()
        await pilot.send(port, 3)
        await wait_until(lambda: len(car.drives()) == 3)
        plug.unplug()
        await wait_until(lambda: car.named("release"), timeout=1.0)
        assert car.named("release")[0] == ("release", "pilot unplugged")
        assert car.codes[0] == "pilot_disconnected"
        await wait_until(lambda: any("cannot open" in s for s in said))
        plug.plugged = True
        port = await plug.port(2)
        await pilot.send(port, 3, steering=0.4)
        await wait_until(lambda: car.drives()[-1:] == [(0.4, 0.0)])
    assert any(s.startswith("Pilot: lost loop://") for s in said)
    assert sum("cannot open" in s for s in said) == 1  # said once, not every retry


async def test_status_lines_tell_the_pilot_about_the_car():
    car, plug, pilot = FakeCar(), Plug(), FakePilot()
    car.recording = True
    async with session_running(car, plug):
        port = await plug.port()
        await pilot.send(port, 2)
        await wait_until(lambda: Status(True, "manual", True, "") in port.status_lines())
        car.link_up = False
        await wait_until(lambda: port.status_lines()[-1] == Status(False, None, True, ""))


async def test_a_port_name_pyserial_cannot_use_is_a_user_error():
    session = PilotSession("nosuch://x", 115200, FakeCar(), say=lambda s: None, **FAST)
    with pytest.raises(UserError, match="cannot use serial port"):
        await session.run()


@pytest.mark.parametrize("code", sorted(REFUSAL_TEXT))
def test_lcd_words_for_a_refusal_come_from_its_code(code):
    words = short_refusal(code, "whatever the text says")
    assert words == refusal_text(code) == REFUSAL_TEXT[code]
    assert 0 < len(words) <= 20


def test_lcd_words_never_come_from_matching_the_wording():
    # the English text of a refusal, without a code it knows, is shown as text, not recognised
    assert short_refusal("future_code", "another pilot holds control; this one can only watch") == (
        "another pilot holds"
    )
    assert short_refusal("future_code", "a new refusal, explained") == "a new refusal  expla"
    assert short_refusal("another_pilot", "") == "Another pilot drives"
    assert refusal_text(None, "") == "Car refused"
    assert notice_text("no_command", "Car failsafe") == "Failsafe: no command"
    assert notice_text("stop pressed", "Car failsafe") == "Car failsafe"
