"""A serial port that sends far more readings than a Pilot: the loop gets only what matters.

The session's reader thread parses the lines and keeps, for the loop, the newest of
the readings that change nothing but the sticks, and every reading that changes a
button, a fault, a press count, or the throttle's centre. The floods below are
written in one go while the test holds the loop until the thread has read them all,
so the loop takes none before: the outcome does not depend on timing.
"""

from __future__ import annotations

import threading
import time

import pytest
from helpers import wait_until
from test_pilot_session import FakeCar, FakePilot, Plug, TapPort, session_running

from rolle.pilot.protocol import BUTTON_STOP, Info, LineReader, Reading, format_reading
from rolle.pilot.session import INBOX_MAX, _Inbox, _key, _raw_key, _Skimmer


class FloodPort(TapPort):
    """A port whose Pilot side takes any amount at once (loop:// holds 4 KiB)."""

    def __init__(self) -> None:
        super().__init__()
        self.data = bytearray()
        self.cond = threading.Condition()

    @property
    def in_waiting(self) -> int:
        return len(self.data)

    def read(self, n: int) -> bytes:
        with self.cond:
            if not self.data:
                self.cond.wait(0.1)
            out = bytes(self.data[:n])
            del self.data[:n]
            return out

    def cancel_read(self) -> None:
        with self.cond:
            self.cond.notify_all()

    def pilot_writes(self, data: bytes) -> None:
        with self.cond:
            self.data += data
            self.cond.notify_all()


class FloodPlug(Plug):
    def __call__(self, port: str, baud: int) -> TapPort:
        self.ports.append(FloodPort())
        return self.ports[-1]


def flood(pilot: FakePilot, n: int, steering=None, throttle=0.3, buttons=0) -> bytes:
    out = []
    for i in range(n):
        s = (i % 100) / 100 if steering is None else steering
        out.append(format_reading(Reading(pilot.seq % 256, s, throttle, buttons, 0, 0, 0, 0)))
        pilot.seq += 1
    return b"".join(out)


def hold_until_read(session, start: int, n: int, timeout: float = 30.0) -> None:
    """Holds the loop (the test runs on it) until the reader thread has put `n` readings
    into the inbox since it had put `start` (see `put_so_far`)."""
    deadline = time.monotonic() + timeout
    while put_so_far(session) - start < n:
        assert time.monotonic() < deadline, "the reader thread did not read the flood"
        time.sleep(0.01)


def put_so_far(session) -> int:
    inbox = session._inbox
    return inbox.collapsed + len(inbox._items)  # the loop takes none while it is held


def r(steering=0.0, throttle=0.0, buttons=0, taps=0) -> Reading:
    return Reading(0, steering, throttle, buttons, 0, taps, 0, 0)


def test_the_inbox_keeps_the_newest_drive_and_every_reading_that_changes_something():
    woken = []
    inbox = _Inbox(lambda: woken.append(1))
    lines = LineReader()
    pushed = [r(0.1 * i, 0.5) for i in range(5)]
    inbox.put([r(), *pushed, r(0.2, 0.5, BUTTON_STOP), r(0.3, 0.5), r(0.4, 0.5)], lines)
    inbox.put([r(0.5, 0.5, taps=1), Info("hello"), r(0.6, 0.0), r(0.7, 0.0)], lines)
    assert woken == [1]  # once a batch
    assert inbox.take() == [
        r(),  # the first reading
        pushed[4],  # pushed off centre: the newest of that run
        r(0.2, 0.5, BUTTON_STOP),  # stop pressed
        r(0.4, 0.5),  # stop let go (the newest of that run: 0.3 went)
        r(0.5, 0.5, taps=1),  # a press counted
        Info("hello"),
        r(0.7, 0.0),  # centred again
    ]
    assert inbox.collapsed == 6
    inbox.put([r(0.8, 0.0)], lines)  # after a take the next reading is news again
    assert inbox.take() == [r(0.8, 0.0)] and woken == [1, 1]


@pytest.mark.parametrize("takeovers", [True, False])
def test_a_line_s_raw_key_tells_apart_what_its_parsed_key_tells_apart(takeovers):
    # The reader thread skips lines by their raw key: equal raw keys must mean equal keys.
    sticks = [0, 49, 50, 51, 99, 100, 101, 999, 1000]
    readings = [
        Reading(seq, s * sign / 1000, t * tsign / 1000, b, f, taps, 0, modes)
        for seq, (s, t) in enumerate((s, t) for s in sticks for t in sticks)
        for sign, tsign in ((1, 1), (-1, -1))
        for b, f, taps, modes in ((0, 0, 0, 0), (2, 0, 0, 0), (0, 1, 0, 0), (0, 0, 3, None))
    ]
    by_raw: dict = {}
    for reading in readings:
        line = format_reading(reading).rstrip(b"\n")
        by_raw.setdefault(_raw_key(line, takeovers), set()).add(_key(reading, takeovers))
    assert None not in by_raw
    assert all(len(keys) == 1 for keys in by_raw.values())
    assert len(by_raw) == len({_key(r, takeovers) for r in readings})  # and no coarser


def test_the_reader_parses_only_the_newest_line_of_a_run():
    lines = LineReader()
    skim = _Skimmer(lines)
    run = b"".join(format_reading(r(0.01 * i, 0.5)) for i in range(50))
    stop = format_reading(r(0.0, 0.5, BUTTON_STOP))
    got = skim.messages(run + stop + run)
    first, newest = r(0.0, 0.5), r(0.49, 0.5)  # of each run, the first (a change) and newest
    assert got == [first, newest, r(0.0, 0.5, BUTTON_STOP), first, newest]
    assert skim.skipped == 2 * 48  # 48 of each 50 went unparsed
    assert lines.counts["good"] == 5


def test_a_full_inbox_holds_the_reader_until_the_loop_takes():
    inbox = _Inbox(lambda: None)
    lines = LineReader()
    events = [r(buttons=i % 2) for i in range(INBOX_MAX + 3)]  # every one a change
    writer = threading.Thread(target=inbox.put, args=(events, lines))
    writer.start()
    time.sleep(0.2)
    assert writer.is_alive()  # waiting: nothing was dropped
    got = inbox.take()
    writer.join(2)
    assert not writer.is_alive()
    assert got + inbox.take() == events


async def test_a_flood_of_readings_reaches_the_car_as_its_newest_reading():
    car, plug, pilot = FakeCar(), FloodPlug(), FakePilot()
    async with session_running(car, plug, silence_s=30.0) as (session, _):
        port = await plug.port()
        await pilot.send(port, 3)  # centred: armed
        await pilot.send(port, 2, throttle=0.3)
        await wait_until(lambda: car.drives()[-1:] == [(0.0, 0.3)])
        before = len(car.drives())
        start = put_so_far(session)
        port.pilot_writes(flood(pilot, 5000, steering=None, throttle=0.3))
        hold_until_read(session, start, 5000)
        # The loop takes the flood before the next reading: sent at once, a reading the
        # reader thread puts in beside the flood's newest would rightly supersede it.
        await wait_until(lambda: len(car.drives()) > before)
        await pilot.send(port, 2, steering=0.5, throttle=0.3)
        await wait_until(lambda: car.drives()[-1:] == [(0.5, 0.3)])
    drives = car.drives()[before:]
    assert len(drives) <= 5, f"{len(drives)} drives for one flood"
    assert drives[0] == (0.99, 0.3)  # the flood's newest


async def test_a_stop_press_and_an_arming_centre_inside_a_flood_are_never_dropped():
    car, plug, pilot = FakeCar(), FloodPlug(), FakePilot()
    async with session_running(car, plug, silence_s=30.0) as (session, _):
        port = await plug.port()
        await pilot.send(port, 3, throttle=0.5)  # held at connect: not armed, throttle 0
        await wait_until(lambda: len(car.drives()) == 3)
        assert car.drives()[-1] == (0.0, 0.0)
        start = put_so_far(session)
        port.pilot_writes(
            flood(pilot, 2000, throttle=0.5)
            + flood(pilot, 1, steering=0.0, throttle=0.0)  # centred: the link arms
            + flood(pilot, 2000, throttle=0.5)  # ... so the throttle drives
            + flood(pilot, 3, steering=0.0, throttle=0.5, buttons=BUTTON_STOP)
            + flood(pilot, 2000, throttle=0.5)  # disarmed by the stop: throttle 0
        )
        hold_until_read(session, start, 6003)
        await wait_until(lambda: car.drives()[-1:] == [(0.99, 0.0)])
    assert len(car.named("stop")) == 1
    throttles = [t for _, t in car.drives()[3:]]
    assert 0.5 in throttles  # armed by the one centred reading among 6,003
    assert throttles[-1] == 0.0
    assert len(throttles) <= 12, f"{len(throttles)} drives for one flood"
