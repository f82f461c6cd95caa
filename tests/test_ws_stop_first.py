"""The websocket's receive path: when messages wait together, a stop goes first.

`stop_first` is tested alone; then the daemon, fed a burst of frames in one write
while its loop is held (this test runs on it), so they all wait together.
"""

from __future__ import annotations

import asyncio
import json
import time

import pytest
from conftest import TOKEN
from helpers import TICK, throttle_us, wait_until
from netclients import RawWebSocket, frame

from rolle.car import Refused
from rolle.hw.fakebus import channel_writes
from rolle.server import stop_first


def _drive(throttle: float) -> dict:
    return {"type": "drive", "steering": 0.0, "throttle": throttle}


STOP = {"type": "stop"}
BAD = Refused("bad_message", "not valid JSON")


@pytest.mark.parametrize(
    ("waiting", "order"),
    [
        ([_drive(0.1), _drive(0.2)], [_drive(0.1), _drive(0.2)]),  # no stop: as they came
        ([_drive(0.1), STOP, _drive(0.0)], [STOP, _drive(0.0)]),
        (  # a record and a bad message keep their answers; the mode change is void
            [{"type": "record", "on": True}, BAD, {"type": "mode", "mode": "autonomous"}, STOP],
            [STOP, {"type": "record", "on": True}, BAD],
        ),
        (  # two stops: the last one voids everything before it that moves the car
            [_drive(0.5), STOP, _drive(0.0), _drive(0.5), STOP, {"type": "lap"}],
            [STOP, {"type": "lap"}],
        ),
        ([{"type": "heartbeat"}, {"type": "autopilot", "throttle": 0.4}, STOP], [STOP]),
    ],
)
def test_a_stop_waiting_with_other_messages_goes_first(waiting, order):
    assert stop_first(waiting) == order


async def test_a_stop_overtakes_the_drives_waiting_before_it(start_daemon):
    async with start_daemon(failsafe={"command_timeout_s": 5.0}) as d:
        ws = await RawWebSocket.connect("127.0.0.1", d.daemon.port, TOKEN)
        try:
            neutral = d.cfg.throttle.neutral_us
            ws.send(json.dumps(_drive(0.3)).encode())
            await wait_until(lambda: throttle_us(d) > neutral + 50)
            channel = d.cfg.throttle.channel
            before = len(channel_writes(d.bus, channel))
            # 300 drives (among them the 0 that would release the stop's latch) and a
            # stop, in one write, while the daemon's loop is held: they wait together.
            drives = [0.5, 0.7] * 100 + [0.0] + [0.5, 0.7] * 50
            burst = [json.dumps(_drive(v)).encode() for v in drives] + [b'{"type": "stop"}']
            ws.writer.write(b"".join(frame(m) for m in burst))
            time.sleep(0.3)
            await asyncio.sleep(0.5)
            writes = channel_writes(d.bus, channel)[before:]
            first = next(i for i, us in enumerate(writes) if abs(us - neutral) < TICK)
            assert first <= 1, f"{first} drives went before the stop"  # the first, at once
            assert all(abs(us - neutral) < TICK for us in writes[first:])
            assert d.car.snapshot()["latched"]
        finally:
            ws.abort()
