"""What many test modules share: the PCA9685's step, the pulses on the fake bus, and the
one way to wait for a condition. (Fixtures live in conftest.py.)"""

from __future__ import annotations

import asyncio
import inspect

from rolle.hw.fakebus import pulse_us

# One PCA9685 step at 60 Hz, in microseconds: prescale 101 gives 59.84 Hz, a period of
# 16,711.68 us in 4,096 steps (4.08 us); plus a little for the float arithmetic. A pulse
# read back from the registers is within one TICK of the one asked for.
TICK = 16_711.68 / 4096 + 0.01


def steer_us(d) -> float:
    """The steering pulse on the fake bus of `d` (anything with `.bus` and `.cfg`)."""
    return pulse_us(d.bus, d.cfg.steering.channel)


def throttle_us(d) -> float:
    """The throttle pulse on the fake bus of `d`."""
    return pulse_us(d.bus, d.cfg.throttle.channel)


async def wait_until(predicate, timeout: float = 3.0, step: float = 0.005, what: str = ""):
    """Until `predicate()` (a plain or an async function) answers something true, which it
    returns; AssertionError, naming `what` and the last answer, after `timeout` seconds of
    the running loop's clock. The one poll-until of the tests."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        last = predicate()
        if inspect.isawaitable(last):
            last = await last
        if last:
            return last
        if loop.time() > deadline:
            raise AssertionError(
                f"{what or 'condition'} not reached in {timeout:g} s (last: {last!r})"
            )
        await asyncio.sleep(step)
