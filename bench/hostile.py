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

`--only neutral`: `rolle neutral` alone, started on a chip left driving forward, with a
valid config and with one broken outside the keys neutral reads (a typo in [camera]):
the time from the process's start to the neutral throttle on the chip (the bench polls
the chip's register file) and to its exit, median over --neutrals.

The model attacks (issue 26), each against `rolle serve` in a subprocess with the
`pattern` camera: a model gated on that camera's frames (harmless on every validation
frame, see tests/hostile_models.py) is uploaded, then activated and driven
autonomously --rounds times. Measured: whether validation let it in, the failsafe codes,
the daemon's memory (VmRSS peak over its idle size, and VmHWM), the daemon's threads and
child processes that still spin 5 s after the last fault, whether a fresh model then
drives, and the exit status and time of a SIGTERM. Beside it, the issue's own version
of the model (gated on any input but the all-zero one) is offered to the validator.

- gated-memory: 3 x 512 MB once the gate opens;
- gated-loop: a Loop of 10^12 iterations once the gate opens.

The daemon gets systemd's default of 1024 open files unless --nofile says otherwise
(the unit sets LimitNOFILE=4096). Run it niced:

    nice -n 19 python bench/hostile.py [--messages 1000] [--stops 50] [--kills 5] [--neutrals 15] [--rounds 3] [--only NAME] [--nofile N]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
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

import hostile_pilots  # noqa: E402  (the MQTT and serial Pilot attacks)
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


def _driving_chip(path: Path) -> None:
    """A register file holding what a daemon that died left: awake, forward throttle."""
    import fakecar

    from rolle.hw.actuators import Steering, Throttle
    from rolle.hw.pca9685 import PCA9685

    cfg = Config()
    pwm = PCA9685(fakecar.shared_bus(path, cfg), frequency_hz=cfg.hw.pwm_frequency_hz)
    pwm.init()
    Throttle(pwm, cfg.throttle).set(0.8)
    Steering(pwm, cfg.steering).set(1.0)
    assert fakecar.chip_pulse_us(path, 8) > 1650


def neutral_start_to_write(runs: int) -> list[dict]:
    """`rolle neutral` (through tests/fakecar.py's file chip): start -> neutral on the chip."""
    import fakecar

    configs = {
        "valid": "[throttle]\nneutral_us = 1500.0\n",
        "broken_camera": "[camera]\nsorce = 1\n",
    }
    rows = []
    for name, text in configs.items():
        to_write, to_exit, codes = [], [], []
        for _ in range(runs):
            with tempfile.TemporaryDirectory() as tmp:
                chip, config = Path(tmp) / "chip", Path(tmp) / "rolle.toml"
                config.write_text(text)
                _driving_chip(chip)
                argv = fakecar.command("neutral", "--config", str(config), chip=chip)
                started = time.perf_counter()
                proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                wrote = None
                while wrote is None and proc.poll() is None:
                    if abs(fakecar.chip_pulse_us(chip, 8) - 1500) < 5:
                        wrote = time.perf_counter()
                    time.sleep(0.0005)  # polls at 2 kHz, leaving the CPU to the process timed
                code = proc.wait()
                ended = time.perf_counter()
                if wrote is None and abs(fakecar.chip_pulse_us(chip, 8) - 1500) < 5:
                    wrote = ended  # written in the last moment before the exit
                codes.append(code)
                to_exit.append((ended - started) * 1e3)
                if wrote is not None:
                    to_write.append((wrote - started) * 1e3)
        row = {"scenario": "neutral", "config": name, "runs": runs, "wrote": len(to_write),
               "exit_codes": sorted(set(codes)),
               "exit_median_ms": round(statistics.median(to_exit), 1)}  # fmt: skip
        if to_write:
            row["start_to_write_median_ms"] = round(statistics.median(to_write), 1)
            row["start_to_write_max_ms"] = round(max(to_write), 1)
        rows.append(row)
    return rows


# -- models gated on the camera's frames, against `rolle serve` (issue 26) --

MODEL_ATTACKS = {"gated-memory": "memory", "gated-loop": "loop"}


def _proc_status_mb(pid: int, field: str) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        pass
    return None


def _tasks(pid: int) -> dict[str, str]:
    """The stat paths of a process's threads and of its child processes."""
    paths, kids = {}, []
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        tids = []
    for tid in tids:
        paths[f"thread {tid}"] = f"/proc/{pid}/task/{tid}/stat"
        try:
            kids += Path(f"/proc/{pid}/task/{tid}/children").read_text().split()
        except OSError:
            pass
    paths.update({f"child {k}": f"/proc/{k}/stat" for k in kids})
    return paths


def _state_cpu(path: str) -> tuple[str, float] | None:
    try:
        fields = Path(path).read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return fields[0], (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _spinning(pid: int, window: float = 2.0, step: float = 0.01) -> list[str]:
    """Threads and children of `pid` runnable (state R) in 60% of the samples and using CPU:
    spinning, however little CPU a busy machine gives them."""
    first = {k: _state_cpu(p) for k, p in _tasks(pid).items()}
    running: dict[str, int] = {}
    samples = 0
    end = time.monotonic() + window
    while time.monotonic() < end:
        samples += 1
        for k, p in _tasks(pid).items():
            sc = _state_cpu(p)
            running[k] = running.get(k, 0) + bool(sc and sc[0] == "R")
        await asyncio.sleep(step)
    out = []
    for k, p in _tasks(pid).items():
        sc, sc0 = _state_cpu(p), first.get(k)
        used = sc[1] - (sc0[1] if sc0 else sc[1]) if sc else 0.0
        if running.get(k, 0) >= 0.6 * samples and used > 0.05 * window:
            out.append(k)
    return out


async def _notice(ws, type_: str, timeout: float, skip: tuple = ()) -> dict | None:
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        try:
            msg = await ws.receive(timeout=left)
        except TimeoutError:
            return None
        if msg.type == aiohttp.WSMsgType.TEXT:
            data = json.loads(msg.data)
            if data.get("type") == type_ and data.get("code") not in skip:
                return data
        elif msg.type != aiohttp.WSMsgType.BINARY:
            return None
    return None


async def _model_attack(url: str, pid: int, model: Path, fresh: Path, rounds: int) -> dict:
    out: dict = {"codes": []}
    peak = [0.0]

    async def sample() -> None:
        while True:
            peak[0] = max(peak[0], _proc_status_mb(pid, "VmRSS") or 0.0)
            await asyncio.sleep(0.01)

    async def upload(s, path: Path) -> tuple[int, dict]:
        form = aiohttp.FormData()
        form.add_field("file", path.read_bytes(), filename=path.name)
        async with s.post(f"{url}/api/models", data=form, headers=BEARER) as r:
            return r.status, await r.json()

    async def drive(ws, until) -> None:
        await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
        await ws.send_json({"type": "mode", "mode": "autonomous"})
        beat = asyncio.create_task(_beat(ws))
        try:
            return await until
        finally:
            beat.cancel()

    sampler = asyncio.create_task(sample())
    async with aiohttp.ClientSession() as s:
        status, body = await upload(s, model)
        out["validation"] = "passed" if status == 201 else body.get("error")
        if status != 201:
            sampler.cancel()
            return out
        ws = await s.ws_connect(f"{url}/ws", headers=BEARER)
        last_fault = time.monotonic()
        for _ in range(rounds):
            async with s.post(f"{url}/api/models/{model.name}/activate", headers=BEARER) as r:
                if r.status != 200:
                    out["codes"].append(f"activate {r.status}")
                    break
            fs = await drive(ws, _notice(ws, "failsafe", 30, skip=("no_command",)))
            out["codes"].append(fs["code"] if fs else "no failsafe in 30 s")
            last_fault = time.monotonic()
            gone = await _notice(ws, "model", 15)  # the model goes with its process
            out.setdefault("model_dropped", []).append(bool(gone) and gone.get("model") is None)
        await ws.close()
        await asyncio.sleep(max(0.0, last_fault + 5.0 - time.monotonic()))
        out["spinning_5s_after"] = await _spinning(pid)
        sampler.cancel()
        out["peak_rss_mb"] = round(peak[0], 1)
        status, _ = await upload(s, fresh)
        ws = await s.ws_connect(f"{url}/ws", headers=BEARER)
        async with s.post(f"{url}/api/models/{fresh.name}/activate", headers=BEARER) as r:
            activated = r.status == 200
        steering = None
        if activated:

            async def steered():
                while (t := await _notice(ws, "telemetry", 10)) is not None:
                    if t.get("mode") == "autonomous" and t.get("predicted") is not None:
                        return t["steering"]
                return None

            steering = await drive(ws, steered())
        out["fresh_model_drives"] = steering is not None and abs(steering - 0.5) < 1e-3
        await ws.close()
    return out


async def _beat(ws) -> None:
    while True:
        await ws.send_json({"type": "heartbeat"})
        await asyncio.sleep(0.05)


def model_attack(name: str, rounds: int) -> dict:
    from browser_helpers import tiny_model
    from hostile_models import gated_endless_model, gated_greedy_model
    from serve import start_serve

    from rolle.pipeline.model import ModelError, validate_isolated

    build = {"memory": gated_greedy_model, "loop": gated_endless_model}[MODEL_ATTACKS[name]]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        model = build(tmp / f"{name}.onnx")
        fresh = tiny_model(tmp / "fresh.onnx", steering=0.5)
        anything = build(tmp / f"{name}-on-anything.onnx", gate="nonzero")
        try:
            validate_isolated(anything, timeout_s=10.0)
            issue_model = "passed"
        except ModelError as exc:
            issue_model = f"refused: {exc}"
        proc, url = start_serve(tmp / "data", "pattern")
        try:
            time.sleep(2.0)
            idle = _proc_status_mb(proc.pid, "VmRSS")
            row = asyncio.run(_model_attack(url, proc.pid, model, fresh, rounds))
            hwm = _proc_status_mb(proc.pid, "VmHWM")
        finally:
            started = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            try:
                code = proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = f"killed after 30 s ({proc.wait()})"
            stopped_s = time.monotonic() - started
    peak = row.pop("peak_rss_mb", None)
    return {
        "attack": name,
        "issue_model_validation": issue_model,
        **row,
        "idle_rss_mb": idle,
        "peak_rss_growth_mb": None if peak is None or idle is None else round(peak - idle, 1),
        "hwm_mb": hwm,
        "sigterm_exit": code,
        "sigterm_s": round(stopped_s, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--messages", type=int, default=1000, help="drive messages (default 1000)")
    ap.add_argument("--stops", type=int, default=50, help="Stops per scenario (default 50)")
    ap.add_argument("--kills", type=int, default=5, help="SIGKILLs to time (default 5)")
    ap.add_argument(
        "--neutrals", type=int, default=15, help="`rolle neutral` runs to time (default 15)"
    )
    ap.add_argument(
        "--only",
        choices=[*SCENARIOS, "kill", "neutral", *MODEL_ATTACKS, *hostile_pilots.ATTACKS,
                 *HTTP_ATTACKS],
        help="one scenario (default: all)",
    )  # fmt: skip
    http_arguments(ap)
    ap.add_argument(
        "--nofile",
        type=int,
        default=1024,
        help="the daemon's open-file limit (default 1024, systemd's; the unit sets 4096)",
    )
    ap.add_argument("--load", nargs=3, metavar=("KIND", "URL", "N"), help=argparse.SUPPRESS)
    ap.add_argument("--probe", nargs=3, metavar=("URL", "M", "S"), help=argparse.SUPPRESS)
    hostile_pilots.add_arguments(ap)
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
    everything = [
        *SCENARIOS, "kill", "neutral", *MODEL_ATTACKS, *hostile_pilots.ATTACKS, *HTTP_ATTACKS
    ]  # fmt: skip
    names = [args.only] if args.only else everything
    for name in names:
        if name == "neutral":
            for row in neutral_start_to_write(args.neutrals):
                print(json.dumps(row), flush=True)
            continue
        if name in MODEL_ATTACKS:
            print(json.dumps(model_attack(name, args.rounds)), flush=True)
            continue
        if name in hostile_pilots.ATTACKS:
            print(json.dumps({"scenario": name, **hostile_pilots.ATTACKS[name](args)}), flush=True)
            continue
        if name in HTTP_ATTACKS:
            print(json.dumps(HTTP_ATTACKS[name](args)), flush=True)
            continue
        row = kill_to_neutral(args.kills) if name == "kill" else scenario(name, args)
        print(json.dumps({"scenario": name, **row} if name == "kill" else row), flush=True)


if __name__ == "__main__":
    main()
