"""Live-view benchmark: a script, not a test.

Runs the daemon (simulator, FakeBus) in a child process on loopback, with one pilot
driving at 20 Hz, and measures for 1, 5 and 20 viewers:

- frames per second each viewer receives (min and median over the viewers);
- frame age: capture to send (the car's `sent_age_ms`) and capture to arrival at the
  viewer (same clock on loopback), p50 and p99;
- the car's side: camera fps, and pilot-to-wheels latency (drive message sent to the
  PCA9685 write done, measured inside the daemon), p50 and p99.

Two scenarios add a bad viewer to five good ones: one that reads only 2 messages a
second, and one that never reads at all (tiny socket buffers, a frozen phone). The
others and the car must not notice. With --browser, the real page in headless Chromium
is one more scenario: frames drawn per second on its canvas.

    python bench/web.py [--seconds 5] [--viewers 1,5,20] [--camera sim|pattern] [--browser] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import math
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import aiohttp

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TOKEN = "bench-token-0123456789"
WARMUP_S = 1.0


# -- the daemon, in its own process --


def child(camera: str) -> None:
    """The daemon with a probe on the drive path; reports latencies when stdin closes."""
    from rolle import server
    from rolle.config import Config
    from rolle.daemon import Daemon
    from rolle.hardware import build

    latencies: dict[str, list[float]] = {}
    handle = server._handle

    async def timed(car, client, msg):
        await handle(car, client, msg)  # drive() writes the PCA9685 before it returns
        if msg.get("type") == "drive" and "bench_t" in msg:
            latencies.setdefault(msg.get("bench_scenario", "?"), []).append(
                (time.time() - msg["bench_t"]) * 1000.0
            )

    server._handle = timed
    data = tempfile.mkdtemp(prefix="rolle-bench-web-")
    cfg = Config().replace(
        server={"host": "127.0.0.1", "port": 0, "token": TOKEN},
        record={"data_dir": data},
        camera={"source": camera},
    )
    hw = build(cfg)
    daemon = Daemon(cfg, hw)

    async def main():
        loop = asyncio.get_running_loop()
        started = loop.create_future()
        task = asyncio.create_task(daemon.run(started))
        await started
        print(f"PORT {daemon.port}", flush=True)
        await loop.run_in_executor(None, sys.stdin.read)  # until the parent closes stdin
        daemon.request_stop()
        await task

    try:
        asyncio.run(main())
    finally:
        hw.close()
    print("LATENCIES " + json.dumps(latencies), flush=True)


@contextlib.contextmanager
def daemon_process(camera: str):
    proc = subprocess.Popen(
        [sys.executable, __file__, "--child", "--camera", camera],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
    )
    result: dict = {}
    try:
        line = proc.stdout.readline()
        if not line.startswith("PORT "):
            raise SystemExit(f"bench/web.py: the daemon did not start: {line!r}")
        result["url"] = f"http://127.0.0.1:{int(line.split()[1])}"
        yield result
    finally:
        proc.stdin.close()
        for line in proc.stdout:
            if line.startswith("LATENCIES "):
                result["latencies"] = json.loads(line[len("LATENCIES ") :])
        proc.wait(timeout=30)


# -- the clients --


@dataclass
class Viewer:
    frames: int = 0
    sent_age: list[float] = field(default_factory=list)
    arrival_age: list[float] = field(default_factory=list)
    fps: list[float] = field(default_factory=list)  # the camera fps the car reported


async def watch(session, url: str, v: Viewer, start: float, end: float, slow_s: float = 0.0):
    async with session.ws_connect(f"{url}/ws", headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
        arrived = None
        while time.time() < end:
            try:
                msg = await ws.receive(timeout=max(0.05, end - time.time()))
            except TimeoutError:
                break
            now = time.time()
            if msg.type == aiohttp.WSMsgType.BINARY:
                arrived = now
            elif msg.type == aiohttp.WSMsgType.TEXT:
                data = json.loads(msg.data)
                if data.get("type") == "telemetry" and arrived is not None and now >= start:
                    v.frames += 1
                    v.sent_age.append(data["sent_age_ms"])
                    v.arrival_age.append((arrived - data["t"]) * 1000.0)
                    v.fps.append(data["fps"])
                arrived = None
            else:
                break
            if slow_s:
                await asyncio.sleep(slow_s)


async def stalled(url: str, end: float) -> None:
    """A viewer that upgrades to a websocket and then never reads, with tiny buffers: a
    phone whose browser froze. Its sender on the car blocks; nobody else's may."""
    host, port = url.removeprefix("http://").split(":")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.setblocking(False)
    await asyncio.get_running_loop().sock_connect(sock, (host, int(port)))
    reader, writer = await asyncio.open_connection(sock=sock, limit=1024)
    key = base64.b64encode(os.urandom(16)).decode()
    writer.write(
        (
            f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Authorization: Bearer {TOKEN}\r\n\r\n"
        ).encode()
    )
    await writer.drain()
    status = await reader.readline()
    if b" 101 " not in status:
        raise SystemExit(f"bench/web.py: the stalled viewer was refused: {status!r}")
    await asyncio.sleep(max(0.0, end - time.time()))
    writer.close()


async def pilot(session, url: str, scenario: str, end: float) -> int:
    """Drives a slow weave at a steady 20 Hz, stamping each command for the daemon's probe."""
    sent = 0
    async with session.ws_connect(f"{url}/ws", headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
        reader = asyncio.create_task(_drain(ws))
        next_t = time.perf_counter()
        while time.time() < end:
            steering = round(0.5 * math.sin(sent / 20.0), 4)
            await ws.send_json(
                {
                    "type": "drive",
                    "steering": steering,
                    "throttle": 0.3,
                    "bench_t": time.time(),
                    "bench_scenario": scenario,
                }
            )
            sent += 1
            next_t += 0.05
            await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
        await ws.send_json({"type": "stop"})
        reader.cancel()
    return sent


async def _drain(ws):
    with contextlib.suppress(Exception):
        async for _ in ws:
            pass


@contextlib.asynccontextmanager
async def browser_page(url: str):
    """The real page, opened and drawing before the measured window starts."""
    sys.path.insert(0, str(ROOT / "tests"))
    from browser_helpers import chromium

    async with chromium(viewport={"width": 1280, "height": 800}) as (_ctx, page):
        await page.goto(f"{url}/?token={TOKEN}")
        await page.wait_for_function(
            "Number(document.getElementById('view').dataset.drawn || 0) > 10"
        )
        yield page


async def page_fps(page, start: float, end: float) -> dict:
    js = "[Number(document.getElementById('view').dataset.drawn || 0), performance.now()]"
    await asyncio.sleep(max(0.0, start - time.time()))
    d0, t0 = await page.evaluate(js)
    await asyncio.sleep(max(0.1, end - time.time()))
    d1, t1 = await page.evaluate(js)
    return {"drawn_fps": (d1 - d0) / ((t1 - t0) / 1000.0)}


# -- scenarios --


def pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]


async def scenario(
    url: str, name: str, viewers: int, seconds: float, slow: int = 0, browser=False, stuck=0
):
    async with contextlib.AsyncExitStack() as stack:
        session = await stack.enter_async_context(aiohttp.ClientSession())
        page = await stack.enter_async_context(browser_page(url)) if browser else None
        start = time.time() + WARMUP_S
        end = start + seconds
        vs = [Viewer() for _ in range(viewers)]
        tasks = [watch(session, url, v, start, end) for v in vs]
        slow_vs = [Viewer() for _ in range(slow)]
        tasks += [watch(session, url, v, start, end, slow_s=0.5) for v in slow_vs]
        tasks += [stalled(url, end) for _ in range(stuck)]
        tasks.append(pilot(session, url, name, end))
        if page is not None:
            tasks.append(page_fps(page, start, end))
        results = await asyncio.gather(*tasks)
    row = {"scenario": name, "viewers": viewers, "slow_viewers": slow, "stalled_viewers": stuck}
    if slow_vs:
        row["slow_fps"] = round(min(v.frames for v in slow_vs) / seconds, 1)
    fps = [v.frames / seconds for v in vs]
    if fps:
        row["fps_min"] = round(min(fps), 1)
        row["fps_median"] = round(statistics.median(fps), 1)
    sent = [a for v in vs for a in v.sent_age]
    arrival = [a for v in vs for a in v.arrival_age]
    row["sent_age_p50_ms"] = _r(pct(sent, 50))
    row["sent_age_p99_ms"] = _r(pct(sent, 99))
    row["arrival_age_p50_ms"] = _r(pct(arrival, 50))
    row["arrival_age_p99_ms"] = _r(pct(arrival, 99))
    camera = [f for v in vs for f in v.fps]
    row["camera_fps"] = _r(statistics.median(camera)) if camera else None
    if browser:
        row["browser_drawn_fps"] = round(results[-1]["drawn_fps"], 1)
    return row


def _r(v):
    return None if v is None else round(v, 1)


def table(rows: list[dict]) -> str:
    cols = [
        ("scenario", "scenario"),
        ("fps_min", "fps min"),
        ("fps_median", "fps med"),
        ("sent_age_p50_ms", "sent p50"),
        ("sent_age_p99_ms", "sent p99"),
        ("arrival_age_p50_ms", "arrive p50"),
        ("arrival_age_p99_ms", "arrive p99"),
        ("camera_fps", "camera fps"),
        ("pilot_p50_ms", "pilot p50"),
        ("pilot_p99_ms", "pilot p99"),
        ("slow_fps", "slow fps"),
        ("browser_drawn_fps", "page fps"),
    ]
    widths = [max(len(h), *(len(str(r.get(k, "") or "")) for r in rows)) for k, h in cols]
    lines = ["  ".join(h.rjust(w) for (_, h), w in zip(cols, widths, strict=True))]
    for r in rows:
        cells = []
        for (k, _), w in zip(cols, widths, strict=True):
            v = r.get(k)
            cells.append(("" if v is None else str(v)).rjust(w))
        lines.append("  ".join(cells))
    return "\n".join(lines)


async def run(args) -> list[dict]:
    plan = [(f"{n} viewer{'s' if n > 1 else ''}", n, 0, 0, False) for n in args.viewers]
    plan.append(("5 + 1 slow", 5, 1, 0, False))
    plan.append(("5 + 1 stalled", 5, 0, 1, False))
    if args.browser:
        plan.append(("page + 1 viewer", 1, 0, 0, True))
    rows = []
    with daemon_process(args.camera) as d:
        for name, n, slow, stuck, browser in plan:
            rows.append(await scenario(d["url"], name, n, args.seconds, slow, browser, stuck))
            await asyncio.sleep(0.5)
    for r in rows:
        lat = d.get("latencies", {}).get(r["scenario"], [])
        r["pilot_p50_ms"] = _r(pct(lat, 50))
        r["pilot_p99_ms"] = _r(pct(lat, 99))
        r["pilot_commands"] = len(lat)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0, help="measurement time per scenario")
    p.add_argument("--viewers", default="1,5,20", help="viewer counts, comma-separated")
    p.add_argument("--camera", default="sim", choices=("sim", "pattern"))
    p.add_argument("--browser", action="store_true", help="also measure the real page in Chromium")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args.camera)
        return 0
    args.viewers = [int(n) for n in args.viewers.split(",") if n.strip()]
    rows = asyncio.run(run(args))
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(
            f"RollE live view on loopback: {args.camera} camera, {args.seconds:g} s per scenario, "
            f"one pilot at 20 Hz; ages in ms (sent: capture to send; arrive: capture to arrival)"
        )
        print(f"host: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
        print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
