"""Where the daemon's time goes per camera frame: a bench aid, not part of the daemon.

The daemon runs in a thread of this process, as in bench/control_latency.py, with
`--viewers` viewers in another process and, with `--drives`, a pilot sending `drive`
at 10 Hz from this process's main thread. Everything is counted in CPU time
(per-thread clocks), so a busy machine slows the run but barely changes the numbers:

- the CPU time of each thread of the daemon (event loop, camera, JPEG) and of the
  model's sandbox process, per camera frame;
- named parts, in CPU ms per frame and per call, on the thread that runs them;
- the event loop's callbacks by kind: CPU ms per frame, the longest, and how many took
  over 0.5 and 1 ms of CPU; the loop iterations over those marks;
- with `--drives`: per drive message, the event loop's CPU and its iterations between
  the send and the PCA9685 write (the work the drive queued behind, and its own), the
  CPU the other threads of this process used meanwhile (their GIL competition), the
  time the loop and the pilot's threads waited for a CPU (schedstat: the machine's
  load), and what is left of the wall time: the message on its way, a thread waiting
  for the GIL.

    python bench/loop_monitor.py [--camera sim|pattern] [--seconds 20] [--viewers 4] [--drives]
"""

from __future__ import annotations

import argparse
import asyncio
import asyncio.base_events
import asyncio.events
import collections
import cProfile
import functools
import gc
import json
import os
import pstats
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import aiohttp

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from control_latency import (  # noqa: E402
    SteeringWrites,
    proc_cpu_seconds,
    start_daemon_thread,
    start_viewers,
)
from serve import TOKEN  # noqa: E402

from rolle.config import Config  # noqa: E402

LONG_ITERATION_S = 0.0003  # iterations over this are broken down by what ran in them


class Stat:
    __slots__ = ("n", "cpu", "worst", "over_05", "over_1")

    def __init__(self) -> None:
        self.n, self.cpu, self.worst, self.over_05, self.over_1 = 0, 0.0, 0.0, 0, 0

    def add(self, cpu: float) -> None:
        self.n += 1
        self.cpu += cpu
        self.worst = max(self.worst, cpu)
        self.over_05 += cpu > 0.0005
        self.over_1 += cpu > 0.001


class Monitor:
    """Counts, off by default, switched on for the measuring window."""

    def __init__(self) -> None:
        self.on = False
        self.loop_thread: int | None = None
        self.callbacks: dict[str, Stat] = collections.defaultdict(Stat)
        self.parts: dict[tuple[str, str], Stat] = collections.defaultdict(Stat)
        self.iterations = Stat()
        self.iteration_cpu: list[float] = []
        self._ran: list[tuple[str, float]] = []  # this iteration's callbacks
        self.long_iterations: collections.Counter = collections.Counter()  # what ran in them
        self.iteration_count = 0  # read by the pilot thread: a plain int is safe to read

    def label(self, handle) -> str:
        cb = handle._callback
        owner = getattr(cb, "__self__", None)
        if isinstance(owner, asyncio.Task):
            coro = owner.get_coro()
            name = getattr(coro, "__qualname__", type(coro).__name__)
            kind = "step" if type(cb).__name__ == "TaskStepMethWrapper" else "wakeup"
            return f"task {name} ({kind})"
        if isinstance(cb, functools.partial):
            cb = cb.func
        return getattr(cb, "__qualname__", repr(cb))

    def install(self) -> None:
        handle_run = asyncio.events.Handle._run
        run_once = asyncio.base_events.BaseEventLoop._run_once
        mon = self

        def _run(handle):
            if not mon.on or threading.get_ident() != mon.loop_thread:
                return handle_run(handle)
            c0 = time.thread_time()
            try:
                return handle_run(handle)
            finally:
                label = mon.label(handle)
                cpu = time.thread_time() - c0
                mon.callbacks[label].add(cpu)
                mon._ran.append((label, cpu))

        def _run_once(loop):
            if threading.get_ident() != mon.loop_thread:
                return run_once(loop)
            mon.iteration_count += 1
            if not mon.on:
                return run_once(loop)
            c0 = time.thread_time()
            try:
                return run_once(loop)
            finally:
                cpu = time.thread_time() - c0
                mon.iterations.add(cpu)
                mon.iteration_cpu.append(cpu)
                if cpu > LONG_ITERATION_S:
                    heavy = sorted({label for label, c in mon._ran if c > 0.00002})
                    mon.long_iterations[" + ".join(heavy)] += 1
                mon._ran.clear()

        gc_start: dict[int, float] = {}

        def on_gc(phase, info):  # the collector runs in whichever thread allocated
            if not mon.on:
                return
            tid = threading.get_ident()
            if phase == "start":
                gc_start[tid] = time.thread_time()
            elif tid in gc_start:
                name = threading.current_thread().name
                mon.parts[(name, f"gc generation {info['generation']}")].add(
                    time.thread_time() - gc_start.pop(tid)
                )

        gc.callbacks.append(on_gc)
        asyncio.events.Handle._run = _run
        asyncio.base_events.BaseEventLoop._run_once = _run_once

    def part(self, owner, attr: str, label: str | None = None) -> None:
        """Time calls of owner.attr (a function or a coroutine function: its synchronous
        stretches only are not separable, so coroutines are timed by their steps above)."""
        fn = getattr(owner, attr)
        name = label or f"{getattr(owner, '__name__', owner)}.{attr}"
        mon = self

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            if not mon.on:
                return fn(*args, **kwargs)
            c0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                mon.parts[(threading.current_thread().name, name)].add(time.thread_time() - c0)

        setattr(owner, attr, timed)


def time_coroutine(mon: Monitor, owner, attr: str, label: str) -> None:
    """Time a coroutine method from its start to its end: only meaningful for one that
    seldom suspends, as a websocket send does (no compression, a transport not paused)."""
    fn = getattr(owner, attr)

    @functools.wraps(fn)
    async def timed(*args, **kwargs):
        if not mon.on:
            return await fn(*args, **kwargs)
        c0 = time.thread_time()
        try:
            return await fn(*args, **kwargs)
        finally:
            mon.parts[(threading.current_thread().name, label)].add(time.thread_time() - c0)

    setattr(owner, attr, timed)


def thread_clock(thread: threading.Thread) -> int:
    return time.pthread_getcpuclockid(thread.ident)


def instrument(mon: Monitor) -> None:
    import cv2
    from aiohttp import web

    from rolle import server
    from rolle.car.api import Car
    from rolle.hw import camera
    from rolle.recording import Recorder
    from rolle.sandbox import protocol
    from rolle.sim import camera as simcamera
    from rolle.sim import sensor, simulator

    mon.part(camera.Capture, "read", "Capture.read (all)")
    mon.part(camera.PatternCamera, "read")
    mon.part(camera, "rotate")
    mon.part(simulator.SimCamera, "read", "SimCamera.read (all)")
    mon.part(simulator.Simulator, "step", "Simulator.step (physics)")
    mon.part(simulator.Simulator, "expose")
    mon.part(simulator.Simulator, "state")
    mon.part(simcamera.Renderer, "render")
    mon.part(sensor.Sensor, "develop")
    mon.part(cv2, "imencode")
    mon.part(Car, "publish", "Car.publish (telemetry dict)")
    mon.part(Car, "snapshot")
    mon.part(Car, "recorded_values")
    mon.part(Car, "frame_captured")
    mon.part(Recorder, "offer")
    mon.part(Recorder, "predicted")
    mon.part(protocol.SharedBuffer, "put", "SharedBuffer.put (frame to the model)")
    mon.part(server.TelemetryText, "get", "TelemetryText.get (json)")
    mon.part(server, "_parse", "server._parse (a message's JSON)")
    mon.part(Car, "_drive", "Car._drive (to the PCA9685 write)")
    time_coroutine(mon, web.WebSocketResponse, "send_bytes", "ws.send_bytes (a JPEG)")
    time_coroutine(mon, web.WebSocketResponse, "send_str", "ws.send_str")


async def pilot(daemon, seconds: float, mon: Monitor, threads: dict, gap: float) -> list[dict]:
    """Drives `gap` seconds apart; per drive, what the daemon's threads did between send and write."""
    clocks = {name: thread_clock(t) for name, t in threads.items()}

    # Kept open and read with pread: this runs on the loop thread at every write.
    schedstat = {
        n: os.open(f"/proc/self/task/{threads[n].native_id}/schedstat", os.O_RDONLY)
        for n in ("daemon", "bench main")
    }

    def snap():
        times = {n: time.clock_gettime(c) for n, c in clocks.items()}
        for n, fd in schedstat.items():
            # schedstat's second field: ns the thread waited for a CPU (a busy machine)
            times[f"{n} queued"] = int(os.pread(fd, 100, 0).split()[1]) / 1e9
        return times, mon.iteration_count

    writes = SteeringWrites(daemon, asyncio.get_running_loop(), snap)  # snap at the write
    out = []
    async with aiohttp.ClientSession() as s:
        ws = await s.ws_connect(
            f"http://127.0.0.1:{daemon.port}/ws", headers={"Authorization": f"Bearer {TOKEN}"}
        )
        reader = asyncio.create_task(ws.receive())  # drain
        end = time.perf_counter() + seconds
        i = 0
        while time.perf_counter() < end:
            if reader.done():
                reader = asyncio.create_task(ws.receive())
            steering = -0.9 + (i % 10) * 0.2
            i += 1
            fut = writes.expect(steering)
            before, it0 = snap()
            sent = time.perf_counter()
            await ws.send_str(json.dumps({"type": "drive", "steering": steering, "throttle": 0.0}))
            written, after, it1 = await asyncio.wait_for(fut, 2.0)
            wall = written - sent
            writes.clear()
            used = {f"{n}_ms": (after[n] - before[n]) * 1000 for n in after}
            out.append(
                {
                    "wall_ms": wall * 1000,
                    "iterations": it1 - it0,
                    **used,
                    # Neither end running nor waiting for a CPU: the bytes on their way,
                    # and a thread waiting for the GIL.
                    "asleep_ms": wall * 1000
                    - sum(used[f"{n}{k}_ms"] for n in schedstat for k in ("", " queued")),
                }
            )
            await asyncio.sleep(gap)
        reader.cancel()
        await ws.close()
    for fd in schedstat.values():
        os.close(fd)
    return out


def report(mon: Monitor, frames: int, seconds: float, cpu: dict, drives: list[dict]) -> None:
    per = 1000.0 / max(1, frames)
    print(f"\n{frames} frames; CPU ms per frame by thread:")
    for name, used in cpu.items():
        print(f"  {name:<28} {used * per:7.3f}")
    print("\nparts (CPU ms): thread, part, per frame, per call, worst call, calls")
    for (thread, name), st in sorted(mon.parts.items(), key=lambda kv: -kv[1].cpu):
        print(
            f"  {thread:<8} {name:<40} {st.cpu * per:7.3f} {1000 * st.cpu / st.n:7.3f}"
            f" {1000 * st.worst:7.3f} {st.n:6d}"
        )
    print(
        "\nevent-loop callbacks (CPU ms): kind, per frame, per call, worst, calls, >0.5 ms, >1 ms"
    )
    for name, st in sorted(mon.callbacks.items(), key=lambda kv: -kv[1].cpu)[:25]:
        print(
            f"  {name[:60]:<60} {st.cpu * per:7.3f} {1000 * st.cpu / st.n:7.3f}"
            f" {1000 * st.worst:7.3f} {st.n:6d} {st.over_05:5d} {st.over_1:5d}"
        )
    it = mon.iterations
    print(
        f"\nloop iterations: {it.n} ({it.n / max(1, frames):.1f} per frame), CPU {it.cpu * per:.3f} ms"
        f" per frame, worst {1000 * it.worst:.3f} ms, >0.5 ms {it.over_05}, >1 ms {it.over_1}"
    )
    print(
        "  by their CPU: over, iterations, their CPU ms per second (on a quiet machine, the"
        " chance in 1000 that a message arrives during one):"
    )
    for ms in (0.1, 0.2, 0.3, 0.5, 1.0):
        long = [c for c in mon.iteration_cpu if c > ms / 1000]
        print(f"    > {ms:3.1f} ms {len(long):7d} {1000 * sum(long) / seconds:8.3f}")
    print(f"  over {LONG_ITERATION_S * 1000:g} ms, by the callbacks over 0.02 ms in them:")
    for what, n in mon.long_iterations.most_common(8):
        print(f"    {n:6d}  {what}")
    if drives:
        print(
            f"\n{len(drives)} drives: median / p90 / p99 / max of, between send and PCA9685 write"
            " (wall ms; iterations of the daemon's loop; each thread's CPU ms):"
        )
        for key in drives[0]:
            vals = sorted(d[key] for d in drives)
            p90, p99 = (vals[int(q * (len(vals) - 1))] for q in (0.9, 0.99))
            print(
                f"  {key:<20} {statistics.median(vals):8.3f} {p90:8.3f} {p99:8.3f} {vals[-1]:8.3f}"
            )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--camera", default="sim", choices=("sim", "pattern"))
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--viewers", type=int, default=4)
    ap.add_argument("--drives", action="store_true", help="a pilot from this process too")
    ap.add_argument(
        "--gap",
        type=float,
        default=0.004,
        help="seconds between a drive's write and the next drive (default: 0.004, as"
        " bench/control_latency.py; 0.1 is a 10 Hz pilot)",
    )
    ap.add_argument(
        "--profile", type=int, metavar="N", help="also print the loop thread's top N functions"
    )
    args = ap.parse_args()

    mon = Monitor()
    mon.install()
    instrument(mon)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Config().replace(
            server={"host": "127.0.0.1", "port": 0, "token": TOKEN},
            record={"data_dir": tmp},
            camera={"source": args.camera, "fps": 32.0},
        )
        daemon, loop, thread = start_daemon_thread(cfg)
        mon.loop_thread = thread.ident
        threads = {
            t.name: t for t in threading.enumerate() if t.name in ("daemon", "camera", "jpeg")
        }
        threads["bench main"] = threading.main_thread()
        view = start_viewers(f"http://127.0.0.1:{daemon.port}", args.viewers, args.seconds + 6)
        model = daemon.car.autopilot.model
        clocks = {n: thread_clock(t) for n, t in threads.items()}
        c0 = {n: time.clock_gettime(c) for n, c in clocks.items()}
        m0 = proc_cpu_seconds(model.pid, children=False) if model else 0.0
        f0 = daemon.car.telemetry.seq
        mon.on = True
        prof = cProfile.Profile() if args.profile else None
        if prof:  # cProfile counts the thread that enables it: the loop's
            loop.call_soon_threadsafe(prof.enable)
        drives = (
            asyncio.run(pilot(daemon, args.seconds, mon, threads, args.gap))
            if args.drives
            else time.sleep(args.seconds) or []
        )
        mon.on = False
        if prof:
            done = threading.Event()
            loop.call_soon_threadsafe(lambda: (prof.disable(), done.set()))
            done.wait(5)
        frames = daemon.car.telemetry.seq - f0
        cpu = {n: time.clock_gettime(c) - c0[n] for n, c in clocks.items()}
        if model:
            cpu["model process"] = proc_cpu_seconds(model.pid, children=False) - m0
        view.communicate(timeout=60)
        loop.call_soon_threadsafe(daemon.request_stop)
        thread.join(15)
    print(f"{args.camera} camera, {args.viewers} viewers, {args.seconds:g} s")
    report(mon, frames, args.seconds, cpu, drives)
    if prof:
        print("\nthe loop thread's functions (wall time, so a busy machine inflates it):")
        pstats.Stats(prof).sort_stats("tottime").print_stats(args.profile)


if __name__ == "__main__":
    main()
