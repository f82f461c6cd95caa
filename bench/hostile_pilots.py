"""bench/hostile.py's attacks on the pilots' front ends: MQTT and the serial Pilot.

Each attack runs the daemon in a thread of the bench process (the fake PCA9685 and the
bench share one clock); attackers and probes are small processes of their own
(bench/floods.py), which say when they are under way:

- mqtt_flood: a raw publisher floods `<prefix>throttle` at --mqtt-rate messages a second
  (10,000) through Mosquitto on loopback, while a websocket pilot drives the car. A
  bystander publishes `<prefix>stop` (QoS 1); measured: stop published -> the stop
  carried out (its neutral write and its `stop_pressed` notice, on the daemon's thread),
  median and max over --stops, the daemon's CPU and loop lag, and the bridge's drops.
- mqtt_flood_pilot: the same, but the flood is the MQTT pilot and drives the car itself
  (a 0 in each ten values lets the stop's latch go, so it drives again between stops).
- mqtt_oversize: one 200 MB publish on `<prefix>throttle`, to a bridge speaking MQTT 5
  (the broker is told the size cap and drops it) and to one speaking 3.1.1 (the guard
  skips it as it comes); measured: the bench process's VmRSS and VmHWM before and after
  (the daemon is most of it), and that the link lives.
- mqtt_open: a broker that listens on every address, with anonymous clients, and a
  daemon whose URL says 127.0.0.1 and that has no login. Measured: whether the daemon
  starts (and its one-line error), and whether a client from this machine's network
  address moves the throttle.
- serial_flood: a fake Pilot on a pty writes up to --serial-rate readings a second
  (28,000) into the daemon's serial Pilot, with a stop press halfway; a websocket
  viewer sends a message the daemon answers, 20 times a second. Measured: the viewer's
  round trip (p50 / p99 / max), quiet and under the flood, the rate the pty's writer
  achieved (it blocks while the daemon reads no more), the steering writes the flood
  caused, and that the stop press was acted on.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
for _p in (ROOT, ROOT / "bench", ROOT / "tests"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from control_latency import percentile, start_daemon_thread  # noqa: E402
from netclients import RawMqtt, mqtt_publish  # noqa: E402
from serve import TOKEN  # noqa: E402

from rolle.config import Config  # noqa: E402
from rolle.hw.pca9685 import channel_register  # noqa: E402

PREFIX = "RollE_MKII/"


def add_arguments(ap) -> None:
    ap.add_argument("--mqtt-rate", type=float, default=10000.0,
                    help="mqtt_flood: messages a second (default 10000)")  # fmt: skip
    ap.add_argument("--serial-rate", type=float, default=28000.0,
                    help="serial_flood: readings a second (default 28000)")  # fmt: skip
    ap.add_argument("--bus-write-us", type=float, default=250.0,
                    help="serial_flood: what a PCA9685 block write costs, as the Pi's I2C at "
                         "400 kHz does (default 250; the fake bus alone takes ~0)")  # fmt: skip


def _cpu_s() -> float:
    import resource

    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _memory() -> dict:
    text = Path("/proc/self/status").read_text()
    return {k: int(re.search(rf"{k}:\s+(\d+)", text).group(1)) // 1024 for k in ("VmRSS", "VmHWM")}


def _daemon(tmp: str, **sections):
    cfg = Config().replace(
        server={"host": "127.0.0.1", "port": 0, "token": TOKEN},
        record={"data_dir": tmp},
        camera={"source": "sim", "fps": 32.0},
        **sections,
    )
    return start_daemon_thread(cfg)


def _stop_daemon(daemon, loop, thread) -> None:
    loop.call_soon_threadsafe(daemon.request_stop)
    thread.join(15)


class _Child:
    """bench/floods.py KIND ARGS... as a process; made once it says it is under way."""

    def __init__(self, *argv: str, stdin: bool = False, pass_fds: tuple = ()) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(ROOT / "bench" / "floods.py"), *argv],
            stdin=subprocess.PIPE if stdin else None, stdout=subprocess.PIPE, text=True,
            pass_fds=pass_fds,
        )  # fmt: skip
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"bench/floods.py {argv[0]} ended (exit {self.proc.wait()})")
        self.ready = json.loads(line)

    def say(self, line: str) -> dict:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def end(self, timeout: float = 60) -> dict:
        """Closes its stdin (the sign to finish) and returns its last JSON line."""
        self.proc.stdin.close()
        out = self.proc.stdout.read()
        self.proc.wait(timeout)
        lines = [x for x in out.splitlines() if x.startswith("{")]
        return json.loads(lines[-1]) if lines else {}

    def result(self, timeout: float = 60) -> dict:
        out, _ = self.proc.communicate(timeout=timeout)
        lines = [x for x in out.splitlines() if x.startswith("{")]
        return json.loads(lines[-1]) if lines else {}

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


# -- MQTT --


async def _loop_lag(lags: list[float]) -> None:
    """How late the daemon's loop wakes a 2 ms sleep: its own stalls (as bench/hostile.py)."""
    while True:
        t = time.perf_counter()
        await asyncio.sleep(0.002)
        lags.append((time.perf_counter() - t - 0.002) * 1000.0)


class _Writes:
    """The fake bus's throttle writes as (time, ticks), from the daemon's thread."""

    def __init__(self, daemon) -> None:
        self.register = channel_register(daemon.cfg.throttle.channel)
        self.neutral = daemon.hw.pwm.ticks_for(daemon.cfg.throttle.neutral_us)
        self.log: list[tuple[float, int]] = []
        daemon.hw.bus.on_write(self._on)

    def _on(self, w) -> None:
        if w.register == self.register and len(w.data) == 4:
            self.log.append((w.t, w.data[2] | w.data[3] << 8))

    def wait(self, pred, since: float, timeout: float = 10.0) -> float | None:
        deadline = time.perf_counter() + timeout
        seen = 0
        while time.perf_counter() < deadline:
            log = self.log
            for t, ticks in log[seen:]:
                if t >= since and pred(ticks):
                    return t
            seen = len(log)
            time.sleep(0.0005)
        return None


def mqtt_flood(args) -> dict:
    """The page drives; the flood is refused (another pilot holds control)."""
    return _flood_and_stop(args, flood_drives=False)


def mqtt_flood_pilot(args) -> dict:
    """The flood is the MQTT pilot and drives the car (a 0 in each ten lets the latch go)."""
    return _flood_and_stop(args, flood_drives=True)


def _flood_and_stop(args, flood_drives: bool) -> dict:
    from mqtt import start_broker  # bench/mqtt.py

    with tempfile.TemporaryDirectory() as tmp:
        broker, port = start_broker(Path(tmp))
        daemon, loop, thread = _daemon(tmp, mqtt={"broker": f"mqtt://127.0.0.1:{port}"})
        writes = _Writes(daemon)
        stopped: list[float] = []  # when each stop was carried out, on the daemon's thread

        def on_notice(msg: dict) -> None:
            if msg.get("type") == "failsafe" and msg.get("code") == "stop_pressed":
                stopped.append(time.perf_counter())

        loop.call_soon_threadsafe(daemon.car.subscribe, on_notice)
        url = f"http://127.0.0.1:{daemon.port}"
        pilot = None if flood_drives else _Child("pilot", url, stdin=True)
        flood = None
        stopper = RawMqtt("127.0.0.1", port, "bystander")
        lat, missed, lags = [], 0, []
        monitor = None
        try:
            time.sleep(2.0)  # the bridge connects, the pilot takes the wheel
            seconds = 3.0 + args.stops * 0.6
            values = "unlatch" if flood_drives else "drive"
            flood = _Child(
                "mqtt", str(port), PREFIX + "throttle", str(args.mqtt_rate), str(seconds), values
            )
            time.sleep(1.0)  # the flood well under way
            monitor = asyncio.run_coroutine_threadsafe(_loop_lag(lags), loop)
            cpu0, wall0 = _cpu_s(), time.perf_counter()
            for i in range(args.stops):
                if pilot is not None:
                    pilot.say("drive")
                if writes.wait(lambda t: t > writes.neutral + 20, time.perf_counter() - 1) is None:
                    missed += 1
                    continue
                time.sleep(0.1 + (i % 5) * 0.02)
                seen = len(stopped)
                sent = time.perf_counter()
                stopper.send(mqtt_publish(PREFIX + "stop", b"1", qos=1, packet_id=i + 1))
                deadline = sent + 10.0
                while len(stopped) == seen and time.perf_counter() < deadline:
                    time.sleep(0.0005)
                if len(stopped) == seen:
                    missed += 1
                else:
                    lat.append((stopped[seen] - sent) * 1000.0)
                time.sleep(0.2)
            cpu = (_cpu_s() - cpu0) / (time.perf_counter() - wall0)
            flooded = flood.result(timeout=seconds + 30)
            link = dict(daemon.car.links.get("mqtt") or {})
        finally:
            if monitor is not None:
                monitor.cancel()
            stopper.close()
            if pilot is not None:
                pilot.kill()
            if flood:
                flood.kill()
            _stop_daemon(daemon, loop, thread)
            broker.kill()
            broker.wait()
    return {
        "flood": flooded,
        "stop_p50_ms": round(statistics.median(lat), 2) if lat else None,
        "stop_max_ms": round(max(lat), 2) if lat else None,
        "stops": len(lat),
        "missed": missed,
        "daemon_cpu": round(cpu, 2),  # CPU seconds a second, the bench process (daemon) alone
        "loop_lag_p99_ms": round(percentile(lags, 99), 2) if lags else None,
        "loop_lag_max_ms": round(max(lags), 2) if lags else None,
        "dropped": link.get("dropped"),
    }


def mqtt_oversize(args) -> dict:
    import aiomqtt
    from mqtt import start_broker  # bench/mqtt.py

    from rolle.config import MqttConfig
    from rolle.mqtt import Bridge

    megabytes = 200
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        broker, port = start_broker(Path(tmp))
        daemon, loop, thread = _daemon(tmp)
        try:
            for name, protocol in (("mqtt5", "V5"), ("mqtt3.1.1", "V311")):
                # The car's bridge, speaking one version: MQTT 5 tells the broker the size
                # cap (it drops the packet); with 3.1.1 the guard must skip it as it comes.
                bridge = Bridge(MqttConfig(broker=f"mqtt://127.0.0.1:{port}"), daemon.car)
                bridge.protocol = getattr(aiomqtt.ProtocolVersion, protocol)
                run = asyncio.run_coroutine_threadsafe(bridge.run(), loop)
                time.sleep(2.0)
                before = _memory()
                started = time.perf_counter()
                _Child("big", str(port), PREFIX + "throttle", str(megabytes)).result(600)
                deadline = time.perf_counter() + (60 if protocol == "V311" else 3)
                while time.perf_counter() < deadline and not bridge.dropped["oversize"]:
                    time.sleep(0.1)
                skipped_s = time.perf_counter() - started
                time.sleep(1.0)
                after = _memory()
                rows[name] = {
                    "publish_mb": megabytes,
                    "skipped_after_s": round(skipped_s, 1) if bridge.dropped["oversize"] else None,
                    "rss_mb": f"{before['VmRSS']} -> {after['VmRSS']}",
                    "hwm_growth_mb": after["VmHWM"] - before["VmHWM"],
                    "link": (daemon.car.links.get("mqtt") or {}).get("state"),
                    "dropped": dict(bridge.dropped),
                }
                run.cancel()
                time.sleep(0.5)
        finally:
            _stop_daemon(daemon, loop, thread)
            broker.kill()
            broker.wait()
    return rows


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mqtt_open(args) -> dict:
    import threading

    from rolle.daemon import _first
    from rolle.errors import UserError
    from rolle.hw.fakebus import pulse_us
    from rolle.mqttguard import local_addresses

    outside = next((a for a in local_addresses() if "%" not in a), None)
    if outside is None:
        return {"error": "this machine has no address beyond loopback to attack from"}
    errors: list[BaseException] = []
    hook = threading.excepthook
    threading.excepthook = lambda e: errors.append(e.exc_value)  # the daemon's exit, if any
    with tempfile.TemporaryDirectory() as tmp:
        port = _free_port()
        conf = Path(tmp) / "open.conf"
        conf.write_text(f"listener {port}\nallow_anonymous true\npersistence false\n")
        broker = subprocess.Popen(["mosquitto", "-c", str(conf)], stderr=subprocess.DEVNULL)
        time.sleep(0.5)
        daemon, loop, thread = _daemon(tmp, mqtt={"broker": f"mqtt://127.0.0.1:{port}"})
        try:
            time.sleep(3.0)
            exited = not thread.is_alive()
            outsider = RawMqtt(outside, port, "outsider", source=outside)
            for _ in range(10):
                outsider.send(mqtt_publish(PREFIX + "throttle", b"0.5"))
                time.sleep(0.05)
            outsider.close()
            throttle = round(pulse_us(daemon.hw.bus, daemon.cfg.throttle.channel), 1)
            link = dict(daemon.car.links.get("mqtt") or {})
        finally:
            _stop_daemon(daemon, loop, thread)
            threading.excepthook = hook
            broker.kill()
            broker.wait()
    why = next((_first(e, (UserError,)) for e in errors), None)
    return {
        "attacker": outside,
        "daemon_exited_at_start": exited,
        "error": str(why) if why else None,
        "link": link.get("state"),
        "throttle_us_after_attack": throttle,
        "neutral_us": daemon.cfg.throttle.neutral_us,
    }


# -- the serial Pilot --


def _rtt_summary(rtts: list, start: float, end: float) -> dict:
    """The round trips of the pings sent between `start` and `end` (perf_counter)."""
    ms = [r for sent, r in rtts if start <= sent < end] or [float("nan")]
    return {
        "p50_ms": round(statistics.median(ms), 2),
        "p99_ms": round(percentile(ms, 99), 2),
        "max_ms": round(max(ms), 2),
        "pings": len(ms),
    }


def _slow_bus(bus, seconds: float) -> None:
    """Each block write takes `seconds`, as on the Pi's I2C (the fake bus is instant)."""
    if seconds <= 0:
        return
    write = bus.write_i2c_block_data

    def slow(*a, **kw):
        write(*a, **kw)
        time.sleep(seconds)  # smbus2's ioctl blocks the caller, without the GIL

    bus.write_i2c_block_data = slow


def serial_flood(args) -> dict:
    import pty
    import tty

    master, slave = pty.openpty()
    tty.setraw(slave)  # no echo before the daemon opens it (pyserial sets it raw too)
    path = os.ttyname(slave)
    notices: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        daemon, loop, thread = _daemon(tmp, pilot={"serial": path})
        _slow_bus(daemon.hw.bus, args.bus_write_us / 1e6)
        steer = channel_register(daemon.cfg.steering.channel)
        drives = [0]
        daemon.hw.bus.on_write(
            lambda w: w.register == steer and drives.__setitem__(0, drives[0] + 1)
        )
        loop.call_soon_threadsafe(lambda: daemon.car.subscribe(notices.append))
        url = f"http://127.0.0.1:{daemon.port}"
        seconds = 8.0
        probe = None
        try:
            time.sleep(2.0)
            probe = _Child("rtt", url, "20", stdin=True)  # connected before the flood
            quiet_from = time.perf_counter()
            time.sleep(5.0)
            before = drives[0]
            flood_from = time.perf_counter()
            flood = _Child("pty", str(master), str(args.serial_rate), str(seconds),
                           pass_fds=(master,))  # fmt: skip
            sent = flood.result(timeout=seconds + 60)
            flood_to = time.perf_counter()
            reached = drives[0] - before
            time.sleep(2.0)
            rtts = probe.end(timeout=600)["rtt"]
        finally:
            if probe is not None:
                probe.kill()
            _stop_daemon(daemon, loop, thread)
            os.close(master)
            os.close(slave)
        quiet = _rtt_summary(rtts, quiet_from, flood_from)
        flooded_rtt = _rtt_summary(rtts, flood_from, flood_to)
    stops = [n for n in notices if n.get("type") == "failsafe" and n.get("code") == "stop_pressed"]
    return {
        "flood": sent,
        "rtt_quiet": quiet,
        "rtt_flood": flooded_rtt,
        "steering_writes_during_flood": reached,
        "stop_presses_acted_on": len(stops),
        "bus_write_us": args.bus_write_us,
    }


ATTACKS = {
    "mqtt_flood": mqtt_flood,
    "mqtt_flood_pilot": mqtt_flood_pilot,
    "mqtt_oversize": mqtt_oversize,
    "mqtt_open": mqtt_open,
    "serial_flood": serial_flood,
}
