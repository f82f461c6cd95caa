"""The attackers and probes of bench/hostile_pilots.py, each a small process of its own.

They import almost nothing (no numpy, no OpenCV, no daemon), so they start at once even
on a loaded machine. Each prints one JSON line when it is under way ({"ready": ...}),
then one with its counts when it ends (or when told to stop with SIGTERM):

    python bench/floods.py mqtt PORT TOPIC RATE SECONDS [drive|unlatch]  # raw, paced
    python bench/floods.py big PORT TOPIC MEGABYTES       # one PUBLISH, streamed
    python bench/floods.py pty FD RATE SECONDS            # Pilot readings into a pty
    python bench/floods.py pilot URL                      # a websocket pilot that holds control
    python bench/floods.py rtt URL HZ                     # a viewer's round trips, until EOF
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

sys.path.insert(0, str(ROOT / "bench"))

from netclients import RawMqtt, mqtt_publish  # noqa: E402
from serve import TOKEN  # noqa: E402  (bench/serve.py: light, stdlib only)

BEARER = {"Authorization": f"Bearer {TOKEN}"}


def _say(**fields) -> None:
    print(json.dumps(fields), flush=True)


def _until_term() -> None:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))


def mqtt(port: int, topic: str, rate: float, seconds: float, values: str = "drive") -> None:
    """Publishes on `topic` at `rate` a second for `seconds`, as one raw client: 0.5 and 0.6
    in turn ("drive"), or with a 0 first in each ten ("unlatch": a stop's latch lets go)."""
    pub = RawMqtt("127.0.0.1", port, f"flood-{os.getpid()}")
    cycle = [mqtt_publish(topic, b"0.%d" % (5 + i % 2)) for i in range(10)]
    if values == "unlatch":
        cycle[0] = mqtt_publish(topic, b"0")
    block = b"".join(cycle)
    sent, started = 0, time.perf_counter()
    _until_term()
    _say(ready=True)
    try:
        while (now := time.perf_counter()) - started < seconds:
            due = int((now - started) * rate) - sent
            if due > 0:
                pub.send(block * (due // 10) + b"".join(cycle[: due % 10]))
                sent += due
            time.sleep(0.001)
    finally:
        _say(sent=sent, rate=round(sent / (time.perf_counter() - started)))


def big(port: int, topic: str, megabytes: int) -> None:
    """One PUBLISH of `megabytes` MiB, streamed: this process never holds it whole."""
    pub = RawMqtt("127.0.0.1", port, "big")
    _say(ready=True)
    head = mqtt_publish(topic, b"")
    body = len(head) - 2 + (megabytes << 20)  # the topic's bytes, then the payload
    length = bytearray()
    while True:
        body, byte = divmod(body, 128)
        length.append(byte | (0x80 if body else 0))
        if not body:
            break
    started = time.perf_counter()
    pub.send(b"\x30" + bytes(length) + head[2:])
    chunk = b"9" * (1 << 20)
    for _ in range(megabytes):
        pub.send(chunk)
    time.sleep(1.0)
    pub.close()
    _say(sent_mb=megabytes, seconds=round(time.perf_counter() - started, 2))


def pty(fd: int, rate: float, seconds: float) -> None:
    """Writes Pilot readings into the pty's master at `rate` a second, a stop press halfway."""
    from rolle.pilot.protocol import BUTTON_STOP, Reading, format_reading

    def reading(i: int, buttons: int = 0) -> bytes:
        return format_reading(Reading(i % 256, (i % 200 - 100) / 100, 0.0, buttons, 0, 0, 0, 0))

    block = b"".join(reading(i) for i in range(200))
    press = b"".join(reading(i, BUTTON_STOP) for i in range(3))
    sent, pressed, started = 0, False, time.perf_counter()
    _until_term()
    _say(ready=True)
    try:
        while (now := time.perf_counter()) - started < seconds:
            if not pressed and now - started >= seconds / 2:
                os.write(fd, press)
                pressed = True
            if int((now - started) * rate) - sent >= 200:
                os.write(fd, block)  # blocks while the daemon reads no more
                sent += 200
            else:
                time.sleep(0.001)
    finally:
        _say(sent=sent, rate=round(sent / (time.perf_counter() - started)), stop_pressed=pressed)


async def _drain(ws) -> None:
    async for _ in ws:
        pass


async def pilot(url: str) -> None:
    """A websocket pilot that holds control: it repeats its drive at 20 Hz, as the page does;
    on each line from stdin it sends throttle 0 (the stop's latch lets go), then 0.5."""
    import aiohttp

    loop = asyncio.get_running_loop()
    drive = {"type": "drive", "steering": 0.0, "throttle": 0.0}
    async with aiohttp.ClientSession() as s:
        ws = await s.ws_connect(f"{url}/ws", headers=BEARER)
        drain = asyncio.create_task(_drain(ws))

        async def repeat() -> None:
            while True:
                await ws.send_json(drive)
                await asyncio.sleep(0.05)

        repeating = asyncio.create_task(repeat())
        _say(ready=True)
        while await loop.run_in_executor(None, sys.stdin.readline):
            await ws.send_json({**drive, "throttle": 0.0})
            drive["throttle"] = 0.5
            await ws.send_json(drive)
            _say(sent=True)
        repeating.cancel()
        drain.cancel()
        await ws.close()


async def rtt(url: str, hz: float) -> None:
    """A viewer's round trips, `hz` a second until stdin closes: a message the daemon
    answers (an unknown type: an error). Each as [sent (perf_counter), ms]; a ping still
    unanswered at the end counts with the time it has waited so far."""
    import aiohttp

    loop = asyncio.get_running_loop()
    rtts: list[list[float]] = []
    async with aiohttp.ClientSession() as s:
        ws = await s.ws_connect(f"{url}/ws", headers=BEARER)
        answered = asyncio.Event()

        async def answers() -> None:
            async for msg in ws:
                if (
                    msg.type == aiohttp.WSMsgType.TEXT
                    and json.loads(msg.data).get("about") == "rtt"
                ):
                    answered.set()

        reading = asyncio.create_task(answers())
        closed = loop.run_in_executor(None, sys.stdin.read)
        _say(ready=True)
        while not closed.done():
            answered.clear()
            sent = time.perf_counter()
            await ws.send_json({"type": "rtt"})
            await asyncio.wait([asyncio.ensure_future(answered.wait()), closed],
                               return_when=asyncio.FIRST_COMPLETED)  # fmt: skip
            rtts.append([sent, (time.perf_counter() - sent) * 1000.0])
            await asyncio.sleep(1.0 / hz)
        reading.cancel()
        await ws.close()
    _say(rtt=rtts)


def main(argv: list[str]) -> None:
    kind, *rest = argv
    if kind == "mqtt":
        mqtt(int(rest[0]), rest[1], float(rest[2]), float(rest[3]), *rest[4:5])
    elif kind == "big":
        big(int(rest[0]), rest[1], int(rest[2]))
    elif kind == "pty":
        pty(int(rest[0]), float(rest[1]), float(rest[2]))
    elif kind == "pilot":
        asyncio.run(pilot(rest[0]))
    elif kind == "rtt":
        asyncio.run(rtt(rest[0], float(rest[1])))
    else:
        raise SystemExit(f"unknown kind {kind!r}")


if __name__ == "__main__":
    main(sys.argv[1:])
