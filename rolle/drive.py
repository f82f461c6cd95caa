"""The drive loop and its watchdog: frames to the autopilot, and a car that never drives blind.

The drive loop takes the newest frame each time, so a slow model skips frames instead
of lagging. The watchdog is a separate task on its own timer: a camera that stalls or
an inference that hangs (no exception, just no answer) stops an autonomous car within a
few frame periods, whatever the drive loop is waiting for.
"""

from __future__ import annotations

import asyncio

from rolle.car.api import Car
from rolle.car.control import frame_timeout_s
from rolle.hw.camera import Frame
from rolle.mailbox import Latest


async def drive_loop(car: Car, frames: Latest[Frame]) -> None:
    seq = 0
    while True:
        # No timeout here: on Python 3.11 `wait_for` can swallow a cancellation that
        # arrives with a frame; the watchdog below covers a camera that stops.
        frame, seq = await frames.next(seq)
        await car.on_frame(frame)


async def watchdog_loop(car: Car) -> None:
    period = frame_timeout_s(car.cfg.camera.fps) / 4
    while True:
        await asyncio.sleep(period)
        car.check_alive()
