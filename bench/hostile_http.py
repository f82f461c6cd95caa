"""HTTP attacks for bench/hostile.py (issue 26, findings 3, 5 and 6): run with
`python bench/hostile.py --only NAME`, or this file alone with the same `--only`.

- logreaders: five 60,000-frame runs on disk; six clients (another process) each read
  `GET /api/runs/{id}/log` of one run after another, as fast as the answers come, never
  waiting when told to (`Retry-After`). Compared with nobody reading, interleaved A/B
  rounds: the pilot's control latency in manual mode (drive -> steering write, as
  hostile.py measures it), then the car in autonomous mode for --auto-seconds (the
  model's `inference_ms` from telemetry, p50, and every failsafe notice by code).
  With --log-cache-mb small the logs never stay cached: every request parses.
- chunked: 8 connections each PUT a 60 MiB chunked body to `/api/runs/{id}/excluded`,
  again as soon as they are answered; what they got back, and how much each sent first.
- deepjson: 8 clients PUT `excluded` and POST `score` bodies nested 1,500 levels deep,
  back to back; their statuses and codes.

For chunked and deepjson the pilot's control latency is measured while the attack runs,
and beside it with nobody attacking (A/B). Memory: the daemon's VmHWM over its VmRSS
before each phase (the daemon runs in a thread of this process; the peak is reset before
each phase), and the run-log reader's child process's VmHWM when it has one.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import aiohttp

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "tests"))

from control_latency import percentile, start_daemon_thread  # noqa: E402
from serve import TOKEN  # noqa: E402

from rolle.config import Config  # noqa: E402

BEARER = {"Authorization": f"Bearer {TOKEN}"}
RUNS = 5
RUN_FRAMES = 60_000
READERS = 6
BODY_MIB = 60
BODIES = 8
DEEP = 1500


# -- memory, from /proc --


def _status_kb(pid: int | str, field: str) -> int | None:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def _reset_peak() -> None:
    """VmHWM starts again from VmRSS (Linux 4.0 and later)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def _reader(daemon):
    """The daemon's run reader (rolle.readers.RunReader), where it has one."""
    app = getattr(daemon, "web_app", None)
    from rolle import server

    key = getattr(server, "READER", None)
    return app.get(key) if app is not None and key is not None else None


class Memory:
    """The daemon's growth and CPU over a phase, and its reader child's peak."""

    def __enter__(self) -> Memory:
        _reset_peak()
        self.rss_kb = _status_kb("self", "VmRSS") or 0
        self.cpu, self.wall = time.process_time(), time.monotonic()
        return self

    def report(self, daemon) -> dict:
        hwm = _status_kb("self", "VmHWM") or 0
        # This process is the daemon (and the bench's own waiting): its CPU, in cores.
        cpu = (time.process_time() - self.cpu) / (time.monotonic() - self.wall)
        out = {
            "daemon_growth_mb": round(max(0, hwm - self.rss_kb) / 1024, 1),
            "daemon_cpu_cores": round(cpu, 3),
        }
        reader = _reader(daemon)
        if reader is not None and reader.pid is not None:
            out["reader_child_hwm_mb"] = round((_status_kb(reader.pid, "VmHWM") or 0) / 1024, 1)
        if reader is not None:
            out["reader_cache_mb"] = round(reader.cache.nbytes / 2**20, 1)
        return out

    def __exit__(self, *exc) -> None:
        pass


# -- the loads, in their own process --


async def _readers(url: str, n: int, stop: asyncio.Event) -> dict:
    statuses: dict[str, int] = {}
    wire = [0]
    started = time.monotonic()
    # The bytes as they come (gzip): a client elsewhere would unzip them on its own CPU.
    connector = aiohttp.TCPConnector(limit=0)
    async with aiohttp.ClientSession(connector=connector, auto_decompress=False) as s:
        async with s.get(f"{url}/api/runs", headers=BEARER) as r:
            ids = [run["id"] for run in await r.json()]

        async def one(i: int) -> None:
            k = i
            while not stop.is_set():
                run_id = ids[k % len(ids)]
                k += 1
                try:
                    async with s.get(f"{url}/api/runs/{run_id}/log", headers=BEARER) as r:
                        body = await r.read()
                except aiohttp.ClientError:
                    statuses["error"] = statuses.get("error", 0) + 1
                    await asyncio.sleep(0.1)
                    continue
                statuses[str(r.status)] = statuses.get(str(r.status), 0) + 1
                wire[0] += len(body)

        tasks = [asyncio.create_task(one(i)) for i in range(n)]
        print(json.dumps({"ready": True, "runs": len(ids)}), flush=True)
        await stop.wait()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    seconds = time.monotonic() - started
    return {
        "readers": n,
        "statuses": statuses,
        "answers_per_s": round(sum(statuses.values()) / seconds, 1),
        "mb_read": round(wire[0] / 2**20, 1),
    }


async def _chunked(url: str, n: int, stop: asyncio.Event) -> dict:
    from rawhttp import send_body

    host, port = url.removeprefix("http://").rsplit(":", 1)
    answers: dict[str, int] = {}
    sent: list[int] = []

    async def one() -> None:
        while not stop.is_set():
            try:
                a = await send_body(
                    host, int(port), "PUT", "/api/runs/target/excluded", BODY_MIB << 20,
                    headers=BEARER,
                )  # fmt: skip
            except (OSError, ConnectionError):
                await asyncio.sleep(0.1)
                continue
            code = _code(a.body)
            key = f"{a.status} {code}" if code else str(a.status)
            answers[key] = answers.get(key, 0) + 1
            sent.append(a.sent_before)

    tasks = [asyncio.create_task(one()) for _ in range(n)]
    await asyncio.sleep(0.5)
    print(json.dumps({"ready": True}), flush=True)
    await stop.wait()
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    return {
        "bodies": n,
        "answers": answers,
        "sent_before_answer_mib_median": round(statistics.median(sent) / 2**20, 2)
        if sent
        else None,
        "sent_before_answer_mib_max": round(max(sent, default=0) / 2**20, 2),
    }


def _code(body: bytes) -> str | None:
    try:
        return json.loads(body).get("code")
    except (ValueError, AttributeError):
        return None


async def _deepjson(url: str, n: int, stop: asyncio.Event) -> dict:
    answers: dict[str, int] = {}
    deep = "[" * DEEP + "]" * DEEP
    bodies = [
        ("PUT", "/api/runs/target/excluded", '{"ranges": ' + deep + "}"),
        ("POST", "/api/runs/target/score", '{"model": ' + deep + "}"),
        ("PUT", "/api/runs/target/excluded", deep),
    ]

    async with aiohttp.ClientSession() as s:

        async def one(i: int) -> None:
            k = i
            while not stop.is_set():
                method, path, body = bodies[k % len(bodies)]
                k += 1
                headers = {**BEARER, "Content-Type": "application/json"}
                try:
                    async with s.request(method, f"{url}{path}", data=body, headers=headers) as r:
                        text = await r.read()
                except aiohttp.ClientError:
                    await asyncio.sleep(0.1)
                    continue
                key = f"{r.status} {_code(text)}"
                answers[key] = answers.get(key, 0) + 1

        tasks = [asyncio.create_task(one(i)) for i in range(n)]
        print(json.dumps({"ready": True}), flush=True)
        await stop.wait()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    return {"clients": n, "answers": answers}


LOADS = {"readers": _readers, "chunked": _chunked, "deepjson": _deepjson}


async def _load_main(kind: str, url: str, n: int) -> None:
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    print(json.dumps(await LOADS[kind](url, n, stop)), flush=True)


def Load(kind: str, url: str, n: int):
    """hostile.py's Load (a context: the load in a subprocess, entered once it is under
    way), running this file's loads."""
    import hostile

    load = hostile.Load(kind, url, n)
    load.argv[1] = __file__
    return load


# -- the car in autonomous mode, from its own process --


async def _auto_main(url: str, seconds: float) -> None:
    """Autonomous mode with a heartbeat; every frame's inference_ms and every failsafe."""
    inference, failsafes, restarts = [], {}, 0
    async with aiohttp.ClientSession() as s:
        ws = await s.ws_connect(f"{url}/ws", headers=BEARER)
        # The last pilot's leaving latched the throttle: centre it, then hand over.
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
        await ws.send_json({"type": "mode", "mode": "autonomous"})
        loop = asyncio.get_running_loop()
        end = loop.time() + seconds
        next_beat = 0.0
        while loop.time() < end:
            now = loop.time()
            if now >= next_beat:
                await ws.send_json({"type": "heartbeat"})
                next_beat = now + 0.1
            try:
                msg = await ws.receive(timeout=max(0.01, min(next_beat, end) - loop.time()))
            except TimeoutError:
                continue
            if msg.type == aiohttp.WSMsgType.BINARY:
                continue
            if msg.type != aiohttp.WSMsgType.TEXT:
                break
            data = json.loads(msg.data)
            kind = data.get("type")
            if kind == "telemetry" and data.get("mode") == "autonomous":
                if data.get("inference_ms") is not None:
                    inference.append(data["inference_ms"])
            elif kind == "failsafe":
                failsafes[data["code"]] = failsafes.get(data["code"], 0) + 1
                restarts += 1
                # the throttle is latched after a stop: centre it, then drive on
                await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
                await ws.send_json({"type": "mode", "mode": "autonomous"})
        await ws.send_json({"type": "mode", "mode": "manual"})
        await ws.close()
    print(json.dumps({"inference_ms": inference, "failsafes": failsafes}), flush=True)


def autonomous(url: str, seconds: float) -> dict:
    done = subprocess.run(
        [sys.executable, __file__, "--auto", url, str(seconds)],
        capture_output=True, text=True, check=True, timeout=seconds + 60,
    )  # fmt: skip
    report = json.loads(done.stdout.strip().splitlines()[-1])
    inf = report["inference_ms"]
    return {
        "inference_p50_ms": round(statistics.median(inf), 2) if inf else None,
        "inference_p99_ms": round(percentile(inf, 99), 2) if inf else None,
        "inferences": len(inf),
        "failsafes": report["failsafes"],
    }


# -- the attacks --


def _config(data_dir: Path, **sections) -> Config:
    base = {
        "server": {"host": "127.0.0.1", "port": 0, "token": TOKEN},
        "record": {"data_dir": str(data_dir)},
        "camera": {"source": "sim", "fps": 32.0},
    }
    for name, values in sections.items():
        base[name] = {**base.get(name, {}), **values}
    return Config().replace(**base)


def _latency(daemon, loop, args) -> dict:
    import hostile

    lags: list[float] = []
    monitor = asyncio.run_coroutine_threadsafe(hostile._loop_lag(lags), loop)
    try:
        lat, _stop = hostile.measure(daemon, args.messages, 0)
    finally:
        monitor.cancel()
    return {
        "pilot_p50_ms": round(statistics.median(lat), 3),
        "pilot_p99_ms": round(percentile(lat, 99), 3),
        "loop_lag_p99_ms": round(percentile(lags, 99), 3),
    }


def _make_runs(data_dir: Path, runs: int, frames: int) -> None:
    """`runs` runs of `frames` frames: one written frame by frame, the others its copies
    (each its own log; the images hard links)."""
    import review

    first = review.make_run(data_dir, frames)
    for k in range(1, runs):
        dst = first.parent / f"long{k}"
        shutil.copytree(first, dst, copy_function=os.link)
        for name in ("driving_log.csv", "run.json"):
            (dst / name).unlink()
            shutil.copy(first / name, dst / name)


def _medians(rows: list[dict]) -> dict:
    out: dict = {}
    for key in rows[0]:
        values = [r[key] for r in rows if isinstance(r.get(key), int | float)]
        if values and len(values) == len(rows):
            out[key] = round(statistics.median(values), 3)
    return out


def _ab(name: str, args, daemon, loop, load: tuple, auto: bool) -> dict:
    """Interleaved rounds of nobody attacking (A) and the load (B); medians of each."""
    url = f"http://127.0.0.1:{daemon.port}"
    rows: dict[str, list[dict]] = {"none": [], name: []}
    loads = []
    for _ in range(args.rounds):
        for case in ("none", name):
            with Memory() as mem:
                ctx = Load(load[0], url, load[1]) if case != "none" else None
                try:
                    if ctx:
                        ctx.__enter__()
                        time.sleep(args.warmup)
                    row = _latency(daemon, loop, args)
                    if auto:
                        row |= autonomous(url, args.auto_seconds)
                finally:
                    if ctx:
                        ctx.__exit__(None, None, None)
                        loads.append(ctx.result)
                row |= mem.report(daemon)
            rows[case].append(row)
            print(json.dumps({"case": case, **row}), file=sys.stderr, flush=True)
    failsafes: dict[str, dict] = {}
    for case, case_rows in rows.items():
        for r in case_rows:
            for code, k in (r.get("failsafes") or {}).items():
                failsafes.setdefault(case, {})[code] = failsafes.get(case, {}).get(code, 0) + k
    return {
        "scenario": name,
        "rounds": args.rounds,
        "none": _medians(rows["none"]),
        name: _medians(rows[name]),
        "failsafes": failsafes,
        "load": loads[-1] if loads else {},
    }


def logreaders(args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp)
        started = time.perf_counter()
        _make_runs(data, RUNS, args.run_frames)
        print(f"made {RUNS} runs in {time.perf_counter() - started:.0f} s", file=sys.stderr)
        sections = {}
        if args.log_cache_mb is not None:
            sections["server"] = {"log_cache_mb": args.log_cache_mb}
        daemon, loop, thread = start_daemon_thread(_config(data, **sections))
        try:
            return _ab("logreaders", args, daemon, loop, ("readers", READERS), auto=True)
        finally:
            loop.call_soon_threadsafe(daemon.request_stop)
            thread.join(15)


def _target_run(data: Path) -> None:
    import review

    review.make_run(data, 64)
    (data / "runs" / review.RUN_ID).rename(data / "runs" / "target")


def _attack(name: str, load: tuple):
    def run(args) -> dict:
        with tempfile.TemporaryDirectory() as tmp:
            data = Path(tmp)
            _target_run(data)
            daemon, loop, thread = start_daemon_thread(_config(data))
            try:
                return _ab(name, args, daemon, loop, load, auto=False)
            finally:
                loop.call_soon_threadsafe(daemon.request_stop)
                thread.join(15)

    return run


ATTACKS = {
    "logreaders": logreaders,
    "chunked": _attack("chunked", ("chunked", BODIES)),
    "deepjson": _attack("deepjson", ("deepjson", BODIES)),
}


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """This file's options, also on hostile.py's command line."""
    ap.add_argument(
        "--rounds", type=int, default=3,
        help="A/B rounds; for bench/hostile.py's model attacks, activations (default 3)",
    )  # fmt: skip
    ap.add_argument("--warmup", type=float, default=3.0, help="s of load before measuring")
    ap.add_argument("--auto-seconds", type=float, default=15.0, help="s in autonomous mode")
    ap.add_argument("--run-frames", type=int, default=RUN_FRAMES, help="frames in each run")
    ap.add_argument(
        "--log-cache-mb", type=float, default=None, help="the daemon's server.log_cache_mb"
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--only", choices=list(ATTACKS), help="one attack (default: all)")
    ap.add_argument("--messages", type=int, default=1000, help="drive messages (default 1000)")
    add_arguments(ap)
    ap.add_argument("--load", nargs=3, metavar=("KIND", "URL", "N"), help=argparse.SUPPRESS)
    ap.add_argument("--auto", nargs=2, metavar=("URL", "S"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.load:
        kind, url, n = args.load
        asyncio.run(_load_main(kind, url, int(n)))
        return
    if args.auto:
        asyncio.run(_auto_main(args.auto[0], float(args.auto[1])))
        return
    for name in [args.only] if args.only else list(ATTACKS):
        print(json.dumps(ATTACKS[name](args)), flush=True)


if __name__ == "__main__":
    main()
