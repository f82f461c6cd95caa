"""Control latency and daemon CPU: a script, not a test.

1. Latency: the time from sending a websocket `drive` message to the PCA9685
   register write on the fake bus, p50/p99 over N messages, while 4 viewers in
   another process receive frames at the camera's 32 fps. The daemon runs in a
   thread of this process so both ends share one clock; the viewers run in a
   subprocess so their decoding does not compete for this process's GIL.
2. CPU: `rolle serve` in a subprocess at 32 fps with one viewer; CPU time over a
   window divided by wall time, as a share of one core: the daemon's and its model
   process's (the model runs in a sandbox process of its own, on every frame).

    python bench/control_latency.py [--messages 2000] [--camera sim|pattern] [--cpu-seconds 10] [--takeover]
    python bench/control_latency.py --sender-process --rate 10 --messages 600

With `--sender-process`, the drives come from a client process of its own at `--rate`
Hz (the method the issue measured with: nothing of the sender shares the daemon's GIL
or its thread's turn on a core). Both processes read CLOCK_MONOTONIC (perf_counter),
so a send in one and a write in the other are on one clock.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import aiohttp

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from serve import TOKEN, start_serve  # noqa: E402

from rolle.config import Config  # noqa: E402
from rolle.daemon import Daemon  # noqa: E402
from rolle.hardware import build  # noqa: E402
from rolle.hw.pca9685 import channel_register  # noqa: E402


def percentile(values, q):
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]


def start_daemon_thread(cfg: Config):
    hw = build(cfg)
    daemon = Daemon(cfg, hw)
    ready = threading.Event()
    loop = asyncio.new_event_loop()

    def run():
        asyncio.set_event_loop(loop)
        started = loop.create_future()
        started.add_done_callback(lambda _f: ready.set())
        loop.run_until_complete(daemon.run(started))

    thread = threading.Thread(target=run, name="daemon", daemon=True)
    thread.start()
    if not ready.wait(30):
        raise SystemExit("daemon did not start")
    return daemon, loop, thread


def start_viewers(url: str, n: int, seconds: float) -> subprocess.Popen:
    """`n` viewers of the daemon at `url` for `seconds`, in a process of their own (their
    frame decoding does not compete for the measuring process's GIL); give them 2 s to
    connect. `communicate()` gives their JSON line of fps."""
    proc = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "--viewer-process", url,
         "--viewers", str(n), "--viewer-seconds", str(seconds)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    time.sleep(2.0)
    return proc


async def viewers(url: str, n: int, seconds: float) -> None:
    """Run n viewers that count frames; print one JSON line of fps per viewer."""
    async with aiohttp.ClientSession() as s:

        async def one():
            frames = 0
            ws = await s.ws_connect(f"{url}/ws", headers={"Authorization": f"Bearer {TOKEN}"})
            end = time.perf_counter() + seconds
            while time.perf_counter() < end:
                try:
                    msg = await ws.receive(timeout=max(0.01, end - time.perf_counter()))
                except TimeoutError:
                    break
                if msg.type == aiohttp.WSMsgType.BINARY:
                    frames += 1
                elif msg.type != aiohttp.WSMsgType.TEXT:
                    break
            await ws.close()
            return frames / seconds

        fps = await asyncio.gather(*(one() for _ in range(n)))
    print(json.dumps({"viewer_fps": fps}), flush=True)


def steering_ticks(daemon: Daemon, steering: float) -> int:
    """The PCA9685 OFF count a drive's steering gives."""
    return daemon.hw.pwm.ticks_for(daemon.hw.steering.pulse_for(steering))


def off_ticks(w) -> int:
    """The OFF count a write of a channel's four registers sets."""
    return w.data[2] | w.data[3] << 8


class SteeringWrites:
    """The steering write a drive asks for, as a future: `expect(steering)` before the
    drive is sent, then await what it gives. At the write, on the writer's thread, the
    future gets `(the write's perf_counter time, *snap())`; `snap` (default: nothing)
    takes whatever else must be read at that moment."""

    def __init__(self, daemon: Daemon, loop: asyncio.AbstractEventLoop, snap=tuple) -> None:
        self.daemon, self.loop, self.snap = daemon, loop, snap
        self.register = channel_register(daemon.cfg.steering.channel)
        self.waiter: dict = {}
        daemon.hw.bus.on_write(self._on_write)

    def _on_write(self, w) -> None:
        if w.register != self.register or "fut" not in self.waiter:
            return
        if off_ticks(w) == self.waiter["ticks"]:
            got, fut = (w.t, *self.snap()), self.waiter["fut"]
            self.loop.call_soon_threadsafe(lambda: fut.done() or fut.set_result(got))

    def expect(self, steering: float) -> asyncio.Future:
        fut = self.loop.create_future()
        self.waiter.update(fut=fut, ticks=steering_ticks(self.daemon, steering))
        return fut

    def clear(self) -> None:
        self.waiter.clear()


async def measure_latency(
    daemon: Daemon, messages: int, takeover: bool = False, inference: list | None = None
) -> list[float]:
    """Manual drives; or, with `takeover`, takeover drives in autonomous mode (the model
    running on every frame and its prediction recorded, the pilot's drive steering).
    `inference` gets the telemetry's `inference_ms` of every frame meanwhile."""
    writes = SteeringWrites(daemon, asyncio.get_running_loop())
    lat = []
    async with aiohttp.ClientSession() as s:
        ws = await s.ws_connect(
            f"http://127.0.0.1:{daemon.port}/ws", headers={"Authorization": f"Bearer {TOKEN}"}
        )

        async def drain():
            async for msg in ws:
                if inference is not None and msg.type == aiohttp.WSMsgType.TEXT:
                    t = json.loads(msg.data)
                    if t.get("type") == "telemetry" and t.get("inference_ms") is not None:
                        inference.append(t["inference_ms"])

        reader = asyncio.create_task(drain())
        if takeover:
            # A new pilot after the first phase's disconnect centres the throttle first.
            await ws.send_str(json.dumps({"type": "drive", "steering": 0.0, "throttle": 0.0}))
            await ws.send_str(json.dumps({"type": "mode", "mode": "autonomous"}))
            # Within the command timeout (0.5 s): a pilot silent for longer is stopped, and
            # a check at 0.5 s raced that failsafe.
            deadline = time.perf_counter() + 0.3
            while daemon.car.mode != "autonomous" and time.perf_counter() < deadline:
                await asyncio.sleep(0.005)
            assert daemon.car.mode == "autonomous", "the car did not enter autonomous mode"
        kind = {"type": "drive", "takeover": True} if takeover else {"type": "drive"}
        for i in range(messages):
            steering = -0.9 + (i % 10) * 0.2  # consecutive values differ by more than one PWM step
            fut = writes.expect(steering)
            sent = time.perf_counter()
            await ws.send_str(json.dumps({**kind, "steering": steering, "throttle": 0.0}))
            (written,) = await asyncio.wait_for(fut, 2.0)
            lat.append((written - sent) * 1000.0)
            writes.clear()
            await asyncio.sleep(0.004)
        reader.cancel()
        await ws.close()
    return lat


async def send_drives(url: str, messages: int, rate: float) -> None:
    """The sender process: `messages` manual drives at `rate` Hz; print one JSON line of
    [perf_counter at send, steering] pairs."""
    sent = []
    async with aiohttp.ClientSession() as s:
        ws = await s.ws_connect(f"{url}/ws", headers={"Authorization": f"Bearer {TOKEN}"})
        reader = asyncio.create_task(ws.receive())  # keep the socket read; nothing to check
        # Intervals drawn from 0.5 to 1.5 periods: at exactly 10 Hz against the camera's
        # 32 fps, the drives would fall on only 5 phases of the frame cycle, chosen by
        # the start, and one run would differ from the next by whichever they were.
        rng = random.Random(1)
        at = time.perf_counter() + 0.5
        for i in range(messages):
            steering = round(-0.9 + (i % 10) * 0.2, 3)
            at += rng.uniform(0.5, 1.5) / rate
            await asyncio.sleep(max(0.0, at - time.perf_counter()))
            sent.append((time.perf_counter(), steering))
            await ws.send_str(json.dumps({"type": "drive", "steering": steering, "throttle": 0.0}))
        await asyncio.sleep(0.2)
        reader.cancel()
        await ws.close()
    print(json.dumps(sent), flush=True)


def measure_latency_from_process(daemon: Daemon, messages: int, rate: float) -> list[float]:
    """Drives from a sender process (`send_drives`); each one's latency is its send to
    the first write of its steering pulse after it, before the next send."""
    register = channel_register(daemon.cfg.steering.channel)
    writes: list[tuple[float, int]] = []
    daemon.hw.bus.on_write(lambda w: w.register == register and writes.append((w.t, off_ticks(w))))
    url = f"http://127.0.0.1:{daemon.port}"
    out = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--sender-url", url,
         "--messages", str(messages), "--rate", str(rate)],
        stdout=subprocess.PIPE, text=True, check=True, timeout=messages / rate + 60,
    ).stdout  # fmt: skip
    sent = json.loads(out.strip().splitlines()[-1])
    lat = []
    for i, (t, steering) in enumerate(sent):
        ticks = steering_ticks(daemon, steering)
        until = sent[i + 1][0] if i + 1 < len(sent) else float("inf")
        hit = next((w for w, k in writes if t <= w < until and k == ticks), None)
        if hit is None:
            raise SystemExit(f"drive {i} (steering {steering}) was never written")
        lat.append((hit - t) * 1000.0)
    return lat


def proc_cpu_seconds(pid: int, children: bool = True) -> float:
    """The CPU time of a process and, with `children`, of its live child processes (the
    daemon's model runs in one: its inference is the daemon's work)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    total = (int(fields[11]) + int(fields[12])) / ticks
    if children:
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                kids = Path(f"/proc/{pid}/task/{tid}/children").read_text().split()
            except OSError:
                continue
            for kid in kids:
                try:
                    total += proc_cpu_seconds(int(kid), children=False)
                except OSError:
                    pass
    return total


async def measure_cpu(camera: str, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        proc, url = start_serve(Path(tmp), camera)
        try:
            async with aiohttp.ClientSession() as s:
                ws = await s.ws_connect(f"{url}/ws", headers={"Authorization": f"Bearer {TOKEN}"})
                frames = 0
                warm = time.perf_counter() + 2.0
                while time.perf_counter() < warm:  # warm up, reading as a viewer does
                    await ws.receive(timeout=2)
                c0, t0 = proc_cpu_seconds(proc.pid), time.perf_counter()
                end = t0 + seconds
                while time.perf_counter() < end:
                    msg = await ws.receive(timeout=2)
                    frames += msg.type == aiohttp.WSMsgType.BINARY
                c1, t1 = proc_cpu_seconds(proc.pid), time.perf_counter()
                await ws.close()
            return {
                "camera": camera,
                "cpu_percent_of_one_core": 100 * (c1 - c0) / (t1 - t0),
                "viewer_fps": frames / (t1 - t0),
            }
        finally:
            proc.terminate()
            proc.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--messages", type=int, default=2000)
    ap.add_argument("--viewers", type=int, default=4)
    ap.add_argument("--camera", default="sim", choices=("sim", "pattern"))
    ap.add_argument("--cpu-seconds", type=float, default=10.0)
    ap.add_argument(
        "--takeover",
        action="store_true",
        help="also measure takeover drives in autonomous mode (the model running), same daemon",
    )
    ap.add_argument(
        "--switch-interval",
        type=float,
        metavar="MS",
        help="the interpreter's GIL switch interval for this run (sys.setswitchinterval), in ms",
    )
    ap.add_argument(
        "--sender-process",
        action="store_true",
        help="send the drives from a client process of its own, at --rate Hz",
    )
    ap.add_argument(
        "--no-realtime",
        action="store_true",
        help="the daemon's loop thread at normal priority ([hw] realtime = false; A/B against rolle/realtime.py)",
    )
    ap.add_argument(
        "--rate", type=float, default=10.0, help="drives per second with --sender-process"
    )
    ap.add_argument("--sender-url", metavar="URL", help=argparse.SUPPRESS)
    ap.add_argument("--viewer-process", metavar="URL", help=argparse.SUPPRESS)
    ap.add_argument("--viewer-seconds", type=float, default=30.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.viewer_process:
        asyncio.run(viewers(args.viewer_process, args.viewers, args.viewer_seconds))
        return
    if args.sender_url:
        asyncio.run(send_drives(args.sender_url, args.messages, args.rate))
        return
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval / 1000.0)

    with tempfile.TemporaryDirectory() as tmp:
        cfg = Config().replace(
            server={"host": "127.0.0.1", "port": 0, "token": TOKEN},
            record={"data_dir": tmp},
            camera={"source": args.camera, "fps": 32.0},
            hw={"realtime": not args.no_realtime},
        )
        daemon, loop, thread = start_daemon_thread(cfg)
        loop_policy = "SCHED_FIFO" if daemon.realtime else "normal"
        url = f"http://127.0.0.1:{daemon.port}"
        per = 1.0 / args.rate + 0.01 if args.sender_process else 0.006
        est = args.messages * per * (2 if args.takeover else 1) + 8
        view = start_viewers(url, args.viewers, est)
        if args.sender_process:
            lat = measure_latency_from_process(daemon, args.messages, args.rate)
        else:
            lat = asyncio.run(measure_latency(daemon, args.messages))
        inference: list[float] = []
        lat_takeover = (
            asyncio.run(measure_latency(daemon, args.messages, takeover=True, inference=inference))
            if args.takeover
            else None
        )
        out, _ = view.communicate(timeout=est + 30)
        viewer_fps = json.loads(out.strip().splitlines()[-1])["viewer_fps"]
        loop.call_soon_threadsafe(daemon.request_stop)
        thread.join(15)

    print(
        f"control latency, websocket drive -> PCA9685 write, {len(lat)} messages"
        + (f" at {args.rate:g} Hz from a sender process" if args.sender_process else "")
        + f", {args.viewers} viewers ({args.camera} camera),"
        f" loop thread {loop_policy},"
        f" GIL switch interval {sys.getswitchinterval() * 1000:g} ms:"
    )
    print(
        f"  p50 {statistics.median(lat):.3f} ms   p99 {percentile(lat, 99):.3f} ms   max {max(lat):.3f} ms"
    )
    if lat_takeover:
        print(
            f"  takeover drives in autonomous mode: p50 {statistics.median(lat_takeover):.3f} ms"
            f"   p99 {percentile(lat_takeover, 99):.3f} ms   max {max(lat_takeover):.3f} ms"
        )
        if inference:
            print(
                f"  autonomous inference (telemetry inference_ms, {len(inference)} frames):"
                f" p50 {statistics.median(inference):.3f} ms   p99 {percentile(inference, 99):.3f} ms"
            )
    print(f"  viewers received {statistics.median(viewer_fps):.1f} fps each (median)")
    cpu = asyncio.run(measure_cpu(args.camera, args.cpu_seconds))
    print(
        f"daemon CPU at 32 fps, one viewer ({cpu['camera']} camera): {cpu['cpu_percent_of_one_core']:.1f}% of one core, "
        f"viewer got {cpu['viewer_fps']:.1f} fps"
    )


if __name__ == "__main__":
    main()
