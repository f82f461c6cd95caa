"""`rolle doctor`: checks the car, line by line, and names the fix for each problem.

Every check prints one line: `ok`, `FAIL` (something that stops the car from
driving), `warn` (it drives, but something is off) or `skip` (could not be
checked because an earlier check failed). The exit code is 1 when any check
failed. The hardware is reached only through the injected openers, so tests run
the same checks against FakeBus, fake cameras and injected faults.

It reads the config `rolle serve` would read (rolle/configsearch.py). In the simulator
(hw.backend = "sim", the built-in config) a daemon already running is no problem: it
holds no hardware, so the doctor says so and checks on beside it; on the real car the
running service holds the camera and the PCA9685, and the doctor asks to stop it.
"""

from __future__ import annotations

import argparse
import errno
import glob
import json
import os
import queue
import shutil
import socket
import statistics
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from rolle import accesstoken, configsearch, hardware, ports
from rolle import config as config_mod
from rolle.config import Config
from rolle.errors import UserError
from rolle.hw import pca9685 as chip
from rolle.hw.bus import Bus
from rolle.hw.camera import CameraSource
from rolle.resources import default_model

# Recordings carry Unix timestamps; a Pi without network time starts at its last
# shutdown (fake-hwclock) or in 1970. Nothing RollE records predates this.
CLOCK_FLOOR = time.mktime((2024, 1, 1, 0, 0, 0, 0, 0, -1))
FIRST_FRAME_TIMEOUT_S = 5.0
FPS_TOLERANCE = 0.9  # the camera must reach 90% of camera.fps
MIN_FREE_BYTES = 1_000_000_000  # about 20 minutes of recording at 32 fps


@dataclass(frozen=True)
class Result:
    status: str  # "ok", "FAIL", "warn", "skip"
    name: str
    message: str


class Report:
    """Prints each result as soon as it is known, so a hang shows where it hangs."""

    def __init__(self, out: TextIO) -> None:
        self.out = out
        self.results: list[Result] = []

    def add(self, status: str, name: str, message: str) -> Result:
        r = Result(status, name, message)
        self.results.append(r)
        self.out.write(f"  {status:<4}  {name + ':':<9} {message}\n")
        self.out.flush()
        return r

    def ok(self, name, message):
        return self.add("ok", name, message)

    def fail(self, name, message):
        return self.add("FAIL", name, message)

    def warn(self, name, message):
        return self.add("warn", name, message)

    def skip(self, name, message):
        return self.add("skip", name, message)

    @property
    def failures(self) -> list[Result]:
        return [r for r in self.results if r.status == "FAIL"]


# -- the real openers, which tests replace --


def default_open_bus(cfg: Config) -> Bus:
    return hardware.open_bus(cfg)


def default_open_camera(cfg: Config, bus: Bus | None) -> CameraSource:
    camera, _sim = hardware.open_camera(cfg, bus, cfg.sim.track or None)
    return camera


def default_ntp_synced() -> bool | None:
    """True/False from systemd-timesyncd; None when it cannot be told."""
    if os.path.exists("/run/systemd/timesync/synchronized"):
        return True
    timedatectl = shutil.which("timedatectl")
    if not timedatectl:
        return None
    try:
        out = subprocess.run(
            [timedatectl, "show", "-p", "NTPSynchronized", "--value"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return {"yes": True, "no": False}.get(out)


def default_throttled() -> int | None:
    """The firmware's under-voltage and throttling flags (vcgencmd get_throttled), or None."""
    vcgencmd = shutil.which("vcgencmd")
    if not vcgencmd:
        return None
    try:
        out = subprocess.run(
            [vcgencmd, "get_throttled"], capture_output=True, text=True, timeout=5
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    try:
        return int(out.strip().split("=")[1], 16)
    except (IndexError, ValueError):
        return None


def default_port_in_use(host: str, port: int) -> bool:
    if port == 0:
        return False
    target = "127.0.0.1" if host in ("0.0.0.0", "", "::") else host
    try:
        with socket.create_connection((target, port), timeout=0.5):
            return True
    except OSError:
        return False


@dataclass(frozen=True)
class Listener:
    """What listens on the daemon's port."""

    rolle: bool  # a RollE daemon: it answered as one, or its process is `rolle`
    sim: bool | None  # it runs the simulator (None: it would not say)
    who: str | None  # the process, as rolle.ports.holder names it


def default_listener(cfg: Config) -> Listener:
    """Asks the daemon on the port for its status, with the token `rolle serve` would
    use (the fixed one, else the one kept in the data dir); a wrong token still tells a
    RollE daemon by its answer."""
    host, port = cfg.server.host, cfg.server.port
    target = "127.0.0.1" if host in ("0.0.0.0", "", "::") else host
    who = ports.holder(port)
    token = (
        cfg.server.token
        or os.environ.get("ROLLE_TOKEN")
        or accesstoken.peek(cfg.record.resolved_data_dir())
    )
    request = urllib.request.Request(f"http://{target}:{port}/api/status")
    if token:
        request.add_header("Authorization", f"Bearer {token}")
    rolle = who is not None and "rolle" in who
    try:
        with urllib.request.urlopen(request, timeout=2.0) as r:
            sim = json.loads(r.read(65536)).get("sim")
            return Listener(True, sim if isinstance(sim, bool) else None, who)
    except urllib.error.HTTPError as exc:
        try:
            rolle = rolle or json.loads(exc.read(4096)).get("code") == "unauthorized"
        except (ValueError, AttributeError):
            pass
    except (OSError, ValueError):
        pass
    return Listener(rolle, None, who)


# -- the checks --


def check_config(report: Report, found: configsearch.Found | None) -> Config | None:
    if found is None:
        return None
    try:
        cfg = config_mod.load(found.path)
    except UserError as exc:
        report.fail("config", str(exc))
        return None
    where = str(found.path) if found.path else "the built-in config"
    c = cfg.camera
    if cfg.hw.backend == "pi":
        report.ok(
            "config",
            f"{where} is valid: real car, camera {c.source} {c.width}x{c.height} at {c.fps:g} fps, "
            f"rotation {c.rotation}",
        )
    else:
        report.ok(
            "config",
            f'{where} is valid: hw.backend = "sim", so these checks run against the simulator\'s '
            'fake bus; set hw.backend = "pi" on the car',
        )
    return cfg


def check_bus(report: Report, cfg: Config, open_bus: Callable[[Config], Bus]) -> Bus | None:
    n = cfg.hw.i2c_bus
    try:
        bus = open_bus(cfg)
    except UserError as exc:
        message = str(exc)
        others = sorted(p for p in glob.glob("/dev/i2c-*") if p != f"/dev/i2c-{n}")
        if cfg.hw.backend == "pi" and others and "does not exist" in message:
            message += f" (found {', '.join(others)}: on a Pi the header's bus is 1)"
        report.fail("i2c", message)
        return None
    except OSError as exc:
        report.fail("i2c", f"cannot open I2C bus {n}: {exc.strerror or exc}")
        return None
    if cfg.hw.backend == "pi":
        report.ok("i2c", f"/dev/i2c-{n} is open")
    else:
        report.ok("i2c", "fake bus (simulator)")
    return bus


def _looks_like_pca9685(bus: Bus, address: int) -> str | None:
    """None when the device at `address` reads back like a PCA9685, else what is odd."""
    mode1 = bus.read_byte_data(address, chip.MODE1)
    prescale = bus.read_byte_data(address, chip.PRESCALE)
    if prescale < chip.PRESCALE_MIN:
        return f"MODE1 reads 0x{mode1:02x} but PRESCALE reads 0x{prescale:02x}, which a PCA9685 never holds"
    return None


def _scan(bus: Bus, skip: int) -> list[int]:
    """The addresses a PCA9685 could have (0x40..0x7f) where something answers."""
    found = []
    for address in range(0x40, 0x80):
        if address == skip:
            continue
        try:
            bus.read_byte_data(address, chip.MODE1)
        except OSError:
            continue
        found.append(address)
    return found


def check_pca9685(report: Report, cfg: Config, bus: Bus) -> bool:
    address, n = cfg.hw.pca9685_address, cfg.hw.i2c_bus
    try:
        mode1 = bus.read_byte_data(address, chip.MODE1)
        odd = _looks_like_pca9685(bus, address)
    except OSError as exc:
        if exc.errno == errno.EACCES:
            report.fail(
                "pca9685",
                f"permission denied talking to 0x{address:02x} on bus {n}: "
                "add the user to the i2c group (sudo adduser $USER i2c) and log in again",
            )
            return False
        others = _scan(bus, address)
        hint = ""
        if others:
            listed = ", ".join(f"0x{a:02x}" for a in others)
            hint = f"; something answers at {listed}: set hw.pca9685_address to it if that is the board"
            if others == [0x70]:
                hint = (
                    "; only the PCA9685 all-call address 0x70 answers: the board is there but its "
                    "address jumpers (A0..A5) differ, find it with i2cdetect -y 1"
                )
        report.fail(
            "pca9685",
            f"no PCA9685 answers at 0x{address:02x} on bus {n} ({exc.strerror or exc}): "
            f"check VCC to 3.3 V (pin 1), GND (pin 6), SDA (pin 3), SCL (pin 5) and the address "
            f"jumpers{hint}",
        )
        return False
    if odd:
        report.fail(
            "pca9685",
            f"the device at 0x{address:02x} is not a PCA9685: {odd}; check hw.pca9685_address",
        )
        return False
    asleep = "asleep, outputs off until the daemon starts" if mode1 & chip.SLEEP else "awake"
    report.ok("pca9685", f"answers at 0x{address:02x}: MODE1 reads back 0x{mode1:02x} ({asleep})")
    return True


def _reader(camera: CameraSource, frames: queue.Queue, stop: threading.Event) -> None:
    try:
        while not stop.is_set():
            image, t, _info = camera.read()
            frames.put((time.perf_counter(), time.time(), image, t))
    except BaseException as exc:  # handed to the checking thread, which reports it
        frames.put(exc)


def check_camera(
    report: Report,
    cfg: Config,
    bus: Bus | None,
    open_camera: Callable[[Config, Bus | None], CameraSource],
    seconds: float,
) -> bool:
    c = cfg.camera
    try:
        camera = open_camera(cfg, bus)
        camera.open()
    except UserError as exc:
        report.fail("camera", str(exc))
        return False
    except ImportError as exc:
        report.fail("camera", f"camera source {c.source!r} is not available: {exc}")
        return False
    except Exception as exc:  # a camera stack raises anything; the user needs the text
        report.fail("camera", f"{c.source} camera does not open: {exc}")
        return False
    # The reader runs in a daemon thread: a driver that never returns a frame cannot hang us.
    frames: queue.Queue = queue.Queue()
    stop = threading.Event()
    reader = threading.Thread(target=_reader, args=(camera, frames, stop), daemon=True)
    reader.start()
    got = []
    try:
        deadline = time.perf_counter() + FIRST_FRAME_TIMEOUT_S + seconds
        started = None
        while time.perf_counter() < deadline:
            try:
                item = frames.get(timeout=max(0.01, deadline - time.perf_counter()))
            except queue.Empty:
                break
            if isinstance(item, BaseException):
                report.fail("camera", f"{c.source} camera stopped delivering frames: {item}")
                return False
            got.append(item)
            if started is None:
                started = item[0]
                deadline = started + seconds
    finally:
        stop.set()
        reader.join(timeout=2.0)
        try:
            camera.close()
        except Exception:
            pass
    if not got:
        report.fail(
            "camera",
            f"{c.source} camera opened but delivered no frame in {FIRST_FRAME_TIMEOUT_S:g} s: "
            "check the ribbon cable (contacts facing the right way) and rpicam-hello --list-cameras",
        )
        return False
    image = got[-1][2]
    if image.ndim != 3 or image.shape[:2] != (c.height, c.width):
        h, w = image.shape[:2]
        report.fail("camera", f"frames are {w}x{h}, camera.width x height is {c.width}x{c.height}")
        return False
    # The median interval: one scheduling hiccup is not a slow camera, a steady lag is.
    intervals = [b[0] - a[0] for a, b in zip(got, got[1:], strict=False)]
    fps = 1.0 / statistics.median(intervals) if intervals else 0.0
    stamps = [g[3] for g in got]
    if any(b < a for a, b in zip(stamps, stamps[1:], strict=False)):
        report.fail("camera", "frame timestamps go backwards; recordings would be out of order")
        return False
    age = max(g[1] - g[3] for g in got)
    if not -0.05 <= age <= 1.0:
        report.fail(
            "camera",
            f"frame timestamps are {age:+.2f} s away from the clock: the capture time is wrong",
        )
        return False
    if fps < FPS_TOLERANCE * c.fps:
        report.fail(
            "camera",
            f"{len(got)} frames in {seconds:g} s: {fps:.1f} fps, camera.fps is {c.fps:g}: lower "
            "camera.fps or the resolution, or give it more light (a long exposure caps the rate; "
            "see camera.exposure_us)",
        )
        return False
    mean = float(image.mean())
    message = f"{c.source} delivers {c.width}x{c.height} at {fps:.1f} fps (camera.fps {c.fps:g}), timestamped at capture"
    if mean < 8:
        report.warn(
            "camera",
            message + f"; but the picture is almost black (mean {mean:.0f}): lens cap? light?",
        )
    else:
        report.ok("camera", message)
    return True


def check_model(
    report: Report,
    cfg: Config,
    load_model: Callable[[str, int], object],
    shipped: Callable[[], Path | None] = default_model,
) -> bool:
    path = cfg.autopilot.model
    real_car = cfg.hw.backend == "pi"
    if not path and real_car:
        report.ok(
            "model",
            "none configured (autopilot.model is empty): a real car starts with no model, so "
            "Autonomous waits until you activate one under Models on the page or name one in "
            "autopilot.model (the shipped pilotnet.onnx learned in the simulator only)",
        )
        return True
    note = ""
    if not path:
        found = shipped()
        if found is None:
            report.warn(
                "model",
                "none configured and no shipped model installed: Autonomous is refused until "
                "you upload one on the page (reinstall RollE to get pilotnet.onnx back)",
            )
            return True
        path = str(found)
        note = (
            " (shipped; active at start in the simulator, while a real car, "
            'hw.backend = "pi", gets none unless autopilot.model names one)'
        )
    try:
        model = load_model(path, cfg.autopilot.threads)
    except UserError as exc:
        report.fail("model", str(exc))
        return False
    except Exception as exc:
        report.fail("model", f"{path} does not load: {exc}")
        return False
    import numpy as np

    from rolle.pipeline.preprocess import INPUT_SHAPE

    x = np.zeros(INPUT_SHAPE, np.float32)
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        model.predict(x)
        times.append((time.perf_counter() - t0) * 1000.0)
    ms = statistics.median(times)
    budget = 1000.0 / cfg.camera.fps
    message = (
        f"{Path(path).name} loads and answers in {ms:.1f} ms ({cfg.autopilot.threads} thread(s))"
        + note
    )
    if ms > budget:
        report.warn(
            "model",
            f"{message}, more than a frame ({budget:.1f} ms): the autopilot will skip frames; "
            "try autopilot.threads = 2..4",
        )
    else:
        report.ok("model", message)
    return True


def check_clock(
    report: Report, clock: Callable[[], float], ntp_synced: Callable[[], bool | None]
) -> bool:
    now = clock()
    shown = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(now))
    if now < CLOCK_FLOOR:
        report.fail(
            "clock",
            f"the clock says {shown}: recordings would carry wrong timestamps; connect the Pi to a "
            "network with internet once, or set it: sudo date -s '2025-06-01 12:00'",
        )
        return False
    synced = ntp_synced()
    if synced is False:
        report.warn(
            "clock",
            f"{shown}, not synchronised with network time (the Pi has no battery clock): "
            "timestamps are right within a run, the date may not be",
        )
    else:
        report.ok("clock", f"{shown}" + (", synchronised" if synced else ""))
    return True


def check_data_dir(report: Report, cfg: Config) -> bool:
    d = cfg.record.resolved_data_dir()
    probe = d
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not os.access(probe, os.W_OK):
        report.fail("storage", f"{d} is not writable: recordings cannot be saved (record.data_dir)")
        return False
    free = shutil.disk_usage(probe).free
    message = f"{d}: {free / 1e9:.1f} GB free"
    if free < MIN_FREE_BYTES:
        report.warn("storage", message + ": less than 1 GB, recordings will soon fill the card")
    else:
        report.ok("storage", message)
    return True


def check_port(
    report: Report,
    cfg: Config,
    port_in_use: Callable[[str, int], bool],
    listener: Callable[[Config], Listener] = default_listener,
) -> bool:
    """The daemon's port; False when the daemon that holds it holds the car's camera too."""
    host, port = cfg.server.host, cfg.server.port
    if not port_in_use(host, port):
        report.ok("server", f"port {port} is free")
        return True
    held = listener(cfg)
    by = f" ({held.who})" if held.who else ""
    sim_here = cfg.hw.backend == "sim"
    if held.rolle and (held.sim or (held.sim is None and sim_here)):
        simulator = f"the RollE simulator runs on port {port}{by}"
        if sim_here:
            report.ok(
                "server",
                f"{simulator}: it holds no hardware, so the checks go on beside it "
                "(a second rolle serve needs --port 0)",
            )
        else:
            report.fail(
                "server",
                f"{simulator}, and this car's daemon needs the port: stop the simulator "
                "(Ctrl+C where it runs) or set another server.port",
            )
        return True
    if held.rolle and not sim_here:
        report.fail(
            "server",
            f"port {port} is in use: is the rolle service running{by}? It holds the camera "
            "and the PCA9685; stop it while checking: sudo systemctl stop rolle",
        )
        return False
    if held.rolle:  # a real car's daemon, while the simulator is being checked
        report.warn(
            "server",
            f"a RollE car daemon runs on port {port}{by}: this checks the simulator's config; "
            "to check the car, pass its config: rolle doctor --config ~/rolle.toml",
        )
        return False
    who = held.who or "another program"
    report.fail(
        "server",
        f"port {port} is in use by {who}, so rolle serve cannot listen there: stop it, or "
        "choose another port (rolle serve --port 0 picks a free one; server.port in the config)",
    )
    return True


THROTTLED_FLAGS = {
    0x1: "under-voltage now",
    0x4: "throttled now",
    0x10000: "under-voltage since boot",
    0x40000: "throttled since boot",
}


def check_power(report: Report, throttled: Callable[[], int | None]) -> bool:
    flags = throttled()
    if flags is None:
        report.skip("power", "vcgencmd not found, so under-voltage cannot be checked")
        return True
    seen = [text for bit, text in THROTTLED_FLAGS.items() if flags & bit]
    if seen:
        report.warn(
            "power",
            f"{', '.join(seen)} (get_throttled = 0x{flags:x}): power the Pi from its own 5 V 3 A "
            "supply or a good BEC, never from the ESC's servo line with the servo on it",
        )
    else:
        report.ok("power", "no under-voltage since boot")
    return True


def _load_model(path: str, threads: int):
    from rolle.pipeline.model import validate_model

    return validate_model(path, threads=threads)


def run_doctor(
    config_path: str | None,
    *,
    open_bus: Callable[[Config], Bus] = default_open_bus,
    open_camera: Callable[[Config, Bus | None], CameraSource] = default_open_camera,
    load_model: Callable[[str, int], object] = _load_model,
    shipped_model: Callable[[], Path | None] = default_model,
    clock: Callable[[], float] = time.time,
    ntp_synced: Callable[[], bool | None] = default_ntp_synced,
    port_in_use: Callable[[str, int], bool] = default_port_in_use,
    listener: Callable[[Config], Listener] = default_listener,
    throttled: Callable[[], int | None] = default_throttled,
    camera_seconds: float = 1.5,
    out: TextIO = sys.stdout,
    environ: dict | None = None,
) -> int:
    """Runs every check and prints one line each; returns 0 when nothing failed, else 1.
    `config_path` None: the config `rolle serve` would find (configsearch)."""
    report = Report(out)
    try:
        found = configsearch.find(config_path, os.environ if environ is None else environ)
    except UserError as exc:
        found = None
        out.write(f"rolle doctor: checking {config_path or 'the config'}\n")
        report.fail("config", str(exc))
    else:
        where = f"{found.path} ({found.origin})" if found.path else "the built-in config"
        out.write(f"rolle doctor: checking {where}\n")
    cfg = check_config(report, found)
    if cfg is None:
        for name in ("i2c", "pca9685", "camera", "model"):
            report.skip(name, "needs a valid config")
    else:
        port_free = check_port(report, cfg, port_in_use, listener)
        bus = check_bus(report, cfg, open_bus)
        try:
            if bus is None:
                report.skip("pca9685", "needs the I2C bus")
            else:
                check_pca9685(report, cfg, bus)
            if port_free:
                check_camera(report, cfg, bus, open_camera, camera_seconds)
            else:
                report.skip("camera", "the running service holds it")
        finally:
            if bus is not None:
                bus.close()
        check_model(report, cfg, load_model, shipped_model)
        check_data_dir(report, cfg)
        if cfg.hw.backend == "pi":
            check_power(report, throttled)
    check_clock(report, clock, ntp_synced)
    problems = len(report.failures)
    if problems:
        out.write(
            f"{problems} problem{'s' if problems > 1 else ''} found: fix the FAIL lines above.\n"
        )
        return 1
    out.write("all checks passed.\n")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        metavar="FILE",
        help="the config to check, e.g. ~/rolle.toml on the car (default: the one rolle "
        "serve reads: $ROLLE_CONFIG, else ~/.config/rolle/rolle.toml if it exists, else the "
        "built-in config, which checks the simulator)",
    )


def doctor_command(args) -> int:
    return run_doctor(args.config)
