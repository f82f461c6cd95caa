"""The car under hostile load: a script, not a test (issue 12's measurements).

For each scenario, the daemon runs in a thread of this process (so the bench and the
fake PCA9685 share one clock) and the load runs in a separate process:

- quiet: nothing else;
- viewers: 200 websocket viewers receiving frames;
- slowloris: 1,000 slow half-open connections (from 127.0.0.2), each reconnecting half a
  second after the server closes it (harsher than slowloris.py, which waits 15 s);
- compressed: 50 connections (with the token) each sending 5 permessage-deflate frames
  that would expand to 4 MB, and again a second after the server closes them.

Measured in each:

1. the pilot's control latency: websocket `drive` sent -> the steering register write
   on the fake bus, p50 / p99 over --messages;
2. the Stop's effect time: `stop` sent by a bystander (a second connection that never
   drives) -> the neutral throttle write on the fake bus, p50 / max over --stops.

The pilot and the bystander run in a process of their own, as the load does; their
times include that process's own scheduling. The daemon's event-loop lag (how late a
2 ms sleep on its loop wakes) is reported beside them: the daemon's stalls alone.

Then the time from a SIGKILL of the daemon (what the OOM killer sends) to neutral on
the chip via the unit's ExecStopPost (`rolle neutral`), against a fake chip that
outlives the daemon (tests/fakecar.py), median over --kills.

The daemon gets systemd's default of 1024 open files unless --nofile says otherwise
(the unit sets LimitNOFILE=4096). Run it niced:

    nice -n 19 python bench/hostile.py [--messages 1000] [--stops 50] [--kills 5] [--only NAME] [--nofile N]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import resource
import shlex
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
from hostile_http import ATTACKS as HTTP_ATTACKS  # noqa: E402  (logreaders, chunked, deepjson)
from hostile_http import add_arguments as http_arguments  # noqa: E402
from serve import TOKEN  # noqa: E402

from rolle.config import Config  # noqa: E402
from rolle.hw.pca9685 import channel_register  # noqa: E402

BEARER = {"Authorization": f"Bearer {TOKEN}"}
SCENARIOS = {
    "quiet": None,
    "viewers": ("viewers", 200),
    "slowloris": ("slowloris", 1000),
    "compressed": ("compressed", 50),
}


# -- the load, in its own process --


async def _viewers(url: str, n: int, stop: asyncio.Event) -> dict:
    frames = [0] * n

    async def one(i: int, s: aiohttp.ClientSession) -> None:
        ws = await s.ws_connect(f"{url}/ws", headers=BEARER)
        while not stop.is_set():
            try:
                async with asyncio.timeout(1):
                    msg = await ws.receive()
            except TimeoutError:
                continue
            if msg.type == aiohttp.WSMsgType.BINARY:
                frames[i] += 1
            elif msg.type != aiohttp.WSMsgType.TEXT:
                break
        await ws.close()

    started = time.monotonic()
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(limit=0)) as s:
        tasks = [asyncio.create_task(one(i, s)) for i in range(n)]
        await asyncio.sleep(2)  # all connected
        print(json.dumps({"ready": True}), flush=True)
        await stop.wait()
        await asyncio.gather(*tasks, return_exceptions=True)
    seconds = time.monotonic() - started
    return {"viewers": n, "median_fps": round(statistics.median(frames) / seconds, 1)}


async def _slowloris(url: str, n: int, stop: asyncio.Event) -> dict:
    from netclients import Slowloris

    host, port = url.removeprefix("http://").rsplit(":", 1)
    attack = Slowloris(host, int(port), n, source="127.0.0.2")
    attack.start()
    while attack.connects < n:
        await asyncio.sleep(0.05)
    print(json.dumps({"ready": True}), flush=True)
    await stop.wait()
    await attack.stop()
    return {"connects": attack.connects, "closed_by_server": attack.closed_by_server}


async def _compressed(url: str, n: int, stop: asyncio.Event) -> dict:
    from netclients import RawWebSocket, bomb

    host, port = url.removeprefix("http://").rsplit(":", 1)
    payload = bomb(4 * 1024 * 1024)
    sent, closes = [0], {}

    async def one() -> None:
        while not stop.is_set():
            try:
                ws = await RawWebSocket.connect(
                    host, int(port), TOKEN, extensions="permessage-deflate"
                )
            except (OSError, ConnectionError):
                await asyncio.sleep(0.1)
                continue
            for _ in range(5):
                ws.send(payload, rsv1=True)
                sent[0] += 1
            code = await ws.close_code(timeout=5)
            closes[code] = closes.get(code, 0) + 1
            ws.abort()
            await asyncio.sleep(1.0)  # and again, once a second

    tasks = [asyncio.create_task(one()) for _ in range(n)]
    await asyncio.sleep(1)
    print(json.dumps({"ready": True, "compressed_bytes": len(payload)}), flush=True)
    await stop.wait()
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    return {"frames_sent": sent[0], "close_codes": closes}


async def _load_main(kind: str, url: str, n: int) -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, min(hard, 8192)), hard))
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    run = {"viewers": _viewers, "slowloris": _slowloris, "compressed": _compressed}[kind]
    print(json.dumps(await run(url, n, stop)), flush=True)


class Load:
    """This script with --load KIND URL N, in a subprocess; entered once it is under way."""

    def __init__(self, kind: str, url: str, n: int) -> None:
        self.argv = [sys.executable, __file__, "--load", kind, url, str(n)]
        self.result: dict = {}

    def __enter__(self) -> Load:
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"the load process ended (exit {self.proc.wait()})")
        self.ready = json.loads(line)
        return self

    def __exit__(self, *exc) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            out, _ = self.proc.communicate(timeout=60)
            lines = [x for x in out.splitlines() if x.startswith("{")]
            self.result = json.loads(lines[-1]) if lines else {}
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


# -- what is measured --
#
# The pilot and the bystander run in a process of their own too (--probe), so that
# nothing in the daemon's process but the daemon wants the GIL. They note when each
# message left (time.perf_counter: CLOCK_MONOTONIC, the same clock in every process);
# the fake bus notes when each register write happened; each message is matched to the
# first write of the pulse it asks for.


async def _probe_main(url: str, messages: int, stops: int) -> None:
    async with aiohttp.ClientSession() as s:
        pilot = await s.ws_connect(f"{url}/ws", headers=BEARER)
        bystander = await s.ws_connect(f"{url}/ws", headers=BEARER)
        drains = [asyncio.create_task(_drain(ws)) for ws in (pilot, bystander)]
        drives = []
        for i in range(messages):
            steering = -0.9 + (i % 10) * 0.2  # each differs from the last by many PWM steps
            sent = time.perf_counter()
            await pilot.send_json({"type": "drive", "steering": steering, "throttle": 0.0})
            drives.append((sent, steering))
            await asyncio.sleep(0.01)
        stopped = []
        for _ in range(stops):
            # throttle 0 first: after a Stop the pilot must centre it before driving again
            await pilot.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
            await pilot.send_json({"type": "drive", "steering": 0.0, "throttle": 0.5})
            await asyncio.sleep(0.05)
            sent = time.perf_counter()
            await bystander.send_json({"type": "stop"})
            stopped.append(sent)
            await asyncio.sleep(0.05)
        for t in drains:
            t.cancel()
        await pilot.close()
        await bystander.close()
    print(json.dumps({"drives": drives, "stops": stopped}), flush=True)


async def _drain(ws) -> None:
    async for _ in ws:
        pass


async def _loop_lag(lags: list[float]) -> None:
    """How late the daemon's event loop wakes a 2 ms sleep: its own stalls, without the
    clients' scheduling (which the pilot's and the Stop's times include)."""
    while True:
        t = time.perf_counter()
        await asyncio.sleep(0.002)
        lags.append((time.perf_counter() - t - 0.002) * 1000.0)


def _effect_ms(writes: list, sent: float, register: int, ticks: int) -> float | None:
    for t, reg, value in writes:
        if t >= sent and reg == register and value == ticks:
            return (t - sent) * 1000.0
    return None


def measure(daemon, messages: int, stops: int) -> tuple[list[float], list[float]]:
    """The pilot's drive -> steering write, and the bystander's Stop -> neutral throttle write."""
    hw = daemon.hw
    steer_reg = channel_register(daemon.cfg.steering.channel)
    throttle_reg = channel_register(daemon.cfg.throttle.channel)
    writes: list[tuple[float, int, int]] = []
    hw.bus.on_write(
        lambda w: (
            writes.append((w.t, w.register, w.data[2] | w.data[3] << 8))
            if len(w.data) == 4
            else None
        )
    )
    url = f"http://127.0.0.1:{daemon.port}"
    done = subprocess.run(
        [sys.executable, __file__, "--probe", url, str(messages), str(stops)],
        capture_output=True, text=True, check=True, timeout=120 + messages * 0.05 + stops,
    )  # fmt: skip
    report = json.loads(done.stdout.strip().splitlines()[-1])
    lat = [
        _effect_ms(writes, sent, steer_reg, hw.pwm.ticks_for(hw.steering.pulse_for(steering)))
        for sent, steering in report["drives"]
    ]
    neutral_us = getattr(hw.throttle, "neutral_pulse_us", lambda: daemon.cfg.throttle.neutral_us)()
    neutral = hw.pwm.ticks_for(neutral_us)
    stop = [_effect_ms(writes, sent, throttle_reg, neutral) for sent in report["stops"]]
    missing = lat.count(None) + stop.count(None)
    if missing:
        print(f"warning: {missing} messages had no effect on the bus", file=sys.stderr)
    return [x for x in lat if x is not None], [x for x in stop if x is not None]


def scenario(name: str, args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Config().replace(
            server={"host": "127.0.0.1", "port": 0, "token": TOKEN},
            record={"data_dir": tmp},
            camera={"source": "sim", "fps": 32.0},
        )
        daemon, loop, thread = start_daemon_thread(cfg)
        url = f"http://127.0.0.1:{daemon.port}"
        load = SCENARIOS[name]
        ctx = Load(load[0], url, load[1]) if load else None
        try:
            if ctx:
                ctx.__enter__()
            time.sleep(1.0)
            lags: list[float] = []
            monitor = asyncio.run_coroutine_threadsafe(_loop_lag(lags), loop)
            try:
                lat, stop = measure(daemon, args.messages, args.stops)
            except (subprocess.TimeoutExpired, subprocess.CalledProcessError) as exc:
                # The pilot could not connect or was cut off: that is the result.
                return {"scenario": name, "error": f"the pilot's probe failed: {exc}"}
            finally:
                monitor.cancel()
        finally:
            if ctx:
                ctx.__exit__(None, None, None)
            loop.call_soon_threadsafe(daemon.request_stop)
            thread.join(15)
    return {
        "scenario": name,
        "pilot_p50_ms": round(statistics.median(lat), 3),
        "pilot_p99_ms": round(percentile(lat, 99), 3),
        "pilot_max_ms": round(max(lat), 3),
        "stop_p50_ms": round(statistics.median(stop), 3),
        "stop_max_ms": round(max(stop), 3),
        "loop_lag_p99_ms": round(percentile(lags, 99), 3),
        "loop_lag_max_ms": round(max(lags), 3),
        "load": ctx.result if ctx else {},
    }


async def _drive_then_kill(proc: subprocess.Popen, url: str, chip: Path) -> None:
    import fakecar

    async with aiohttp.ClientSession() as s:
        ws = await s.ws_connect(f"{url}/ws", headers=BEARER)
        while fakecar.chip_pulse_us(chip, 8) < 1650:
            await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.8})
            await asyncio.sleep(0.05)
        proc.send_signal(signal.SIGKILL)  # mid-drive, as the OOM killer would
        proc.wait()
        await ws.close()


def kill_to_neutral(kills: int) -> dict:
    """SIGKILL a driving daemon; time the unit's ExecStopPost until the chip is neutral."""
    import fakecar

    from rolle import service

    durations, cpu = [], []
    for _ in range(kills):
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            chip = tmp / "chip"
            config = tmp / "rolle.toml"
            config.write_text(
                f'[server]\nhost = "127.0.0.1"\nport = 0\ntoken = "{TOKEN}"\n'
                f'[record]\ndata_dir = "{tmp / "data"}"\n'
            )
            proc = fakecar.start("serve", "--config", str(config), chip=chip)
            url = fakecar.ready_url(proc)

            asyncio.run(_drive_then_kill(proc, url, chip))
            assert fakecar.chip_pulse_us(chip, 8) > 1650  # the chip drives on without it
            unit = service.render_unit(
                config,
                "root",
                command=[sys.executable, str(fakecar.HERE), "--chip", str(chip), "--"],
            )
            (line,) = [x for x in unit.splitlines() if x.startswith("ExecStopPost=")]
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            started = time.perf_counter()
            subprocess.run(shlex.split(line.removeprefix("ExecStopPost=")), check=True,
                           capture_output=True)  # fmt: skip
            done = time.perf_counter()
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            assert abs(fakecar.chip_pulse_us(chip, 8) - 1500) < 5
            durations.append((done - started) * 1000.0)
            cpu.append((after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime) * 1e3)
    return {
        "stop_command_median_ms": round(statistics.median(durations), 1),
        "stop_command_max_ms": round(max(durations), 1),
        "stop_command_cpu_median_ms": round(statistics.median(cpu), 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--messages", type=int, default=1000, help="drive messages (default 1000)")
    ap.add_argument("--stops", type=int, default=50, help="Stops per scenario (default 50)")
    ap.add_argument("--kills", type=int, default=5, help="SIGKILLs to time (default 5)")
    ap.add_argument(
        "--only", choices=[*SCENARIOS, "kill", *HTTP_ATTACKS], help="one scenario (default: all)"
    )
    http_arguments(ap)
    ap.add_argument(
        "--nofile",
        type=int,
        default=1024,
        help="the daemon's open-file limit (default 1024, systemd's; the unit sets 4096)",
    )
    ap.add_argument("--load", nargs=3, metavar=("KIND", "URL", "N"), help=argparse.SUPPRESS)
    ap.add_argument("--probe", nargs=3, metavar=("URL", "M", "S"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.probe:
        url, m, n = args.probe
        asyncio.run(_probe_main(url, int(m), int(n)))
        return
    if args.load:
        kind, url, n = args.load
        asyncio.run(_load_main(kind, url, int(n)))
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(args.nofile, hard), hard))
    names = [args.only] if args.only else [*SCENARIOS, "kill", *HTTP_ATTACKS]
    for name in names:
        if name in HTTP_ATTACKS:
            print(json.dumps(HTTP_ATTACKS[name](args)), flush=True)
            continue
        row = kill_to_neutral(args.kills) if name == "kill" else scenario(name, args)
        print(json.dumps({"scenario": name, **row} if name == "kill" else row), flush=True)


if __name__ == "__main__":
    main()
