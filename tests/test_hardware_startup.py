"""The startup contract on the real car, without a Pi: a config naming real hardware
never falls back to the simulator, a missing bus or camera is a clear error that
names the fix, the ESC sees neutral before anything else, and every exit leaves
the PCA9685 at neutral. The Pi camera is a fake picamera2 module that paces and
timestamps frames as the real one does.
"""

from __future__ import annotations

import asyncio
import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import types
from pathlib import Path

import aiohttp
import numpy as np
import pytest
import smbus2
from conftest import running
from helpers import TICK

from rolle import cli, config, configfile
from rolle.hw import pca9685 as chip
from rolle.hw.camera import CameraError, PiCamera
from rolle.hw.fakebus import FakeBus, channel_writes

ROOT = Path(__file__).resolve().parents[1]

# IMX219 (camera v2) modes as picamera2 lists them: the small ones are centre crops.
IMX219_MODES = [
    {"size": (640, 480), "fps": 103.3, "bit_depth": 10, "crop_limits": (1000, 752, 1280, 960)},
    {"size": (1640, 1232), "fps": 41.85, "bit_depth": 10, "crop_limits": (0, 0, 3280, 2464)},
    {"size": (1920, 1080), "fps": 47.57, "bit_depth": 10, "crop_limits": (680, 692, 1920, 1080)},
    {"size": (3280, 2464), "fps": 21.19, "bit_depth": 10, "crop_limits": (0, 0, 3280, 2464)},
]


class FakeRequest:
    def __init__(self, image: np.ndarray, sensor_ns: int) -> None:
        self.image, self.sensor_ns = image, sensor_ns
        self.released = False

    def make_array(self, name: str) -> np.ndarray:
        assert name == "main"
        return self.image

    def get_metadata(self) -> dict:
        return {"SensorTimestamp": self.sensor_ns, "ExposureTime": 10_000}

    def release(self) -> None:
        self.released = True


class FakeJob:
    def __init__(self, camera: FakePicamera2) -> None:
        self.camera = camera

    def get_result(self, timeout=None):
        cam = self.camera
        if cam.stalled:
            time.sleep(timeout or 0)
            raise TimeoutError
        now = time.monotonic()
        cam.next_frame = max(cam.next_frame or now, now - cam.period)
        due = cam.next_frame
        time.sleep(max(0.0, due - now))
        cam.next_frame += cam.period
        # The sensor keeps its own time (a busy host does not move it) and read the frame
        # out a little before we get it, as on the Pi.
        sensor_ns = int((due - cam.readout_lag_s) * 1e9)
        w, h = cam.config["main"]["size"]
        image = np.full((h, w, 3), 90, np.uint8)
        request = FakeRequest(image, sensor_ns)
        cam.requests.append(request)
        return request


class FakePicamera2:
    """Enough of picamera2.Picamera2 for rolle.hw.camera.PiCamera, with injectable faults."""

    instances: list[FakePicamera2] = []
    open_error: Exception | None = None  # what Picamera2() raises: no camera, camera busy
    sensor_modes = IMX219_MODES

    def __init__(self) -> None:
        if FakePicamera2.open_error is not None:
            raise FakePicamera2.open_error
        self.opened_at = time.perf_counter()
        self.config: dict = {}
        self.started = self.closed = self.stalled = False
        self.requests: list[FakeRequest] = []
        self.next_frame = None
        self.readout_lag_s = 0.02
        FakePicamera2.instances.append(self)

    def create_video_configuration(self, main, controls, buffer_count=4, sensor=None):
        return {"main": dict(main), "controls": dict(controls), "sensor": sensor}

    def configure(self, config: dict) -> None:
        self.config = config
        frame_us = config["controls"]["FrameDurationLimits"][0]
        self.period = frame_us / 1e6

    def start(self) -> None:
        self.started = True

    def capture_request(self, wait=None):
        assert wait is False, "PiCamera waits with a timeout, never blocking forever"
        return FakeJob(self)

    def cancel_all_and_flush(self) -> None:
        pass

    def stop(self) -> None:
        self.started = False

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def picamera2(monkeypatch):
    """Installs the fake picamera2 module; yields the class so tests can inject faults."""
    FakePicamera2.instances = []
    FakePicamera2.open_error = None
    module = types.SimpleNamespace(Picamera2=FakePicamera2)
    monkeypatch.setitem(sys.modules, "picamera2", module)
    yield FakePicamera2
    FakePicamera2.open_error = None


def pi_config(tmp_path: Path, **sections) -> Path:
    """A real-car config file for a test: loopback, free port, a private data dir."""
    base = {
        "hw": {"backend": "pi"},
        "camera": {"source": "picamera2", "rotation": 180},
        "throttle": {"arm_seconds": 0.2},
        "server": {"host": "127.0.0.1", "port": 0, "token": "test-token-0123456789"},
        "record": {"data_dir": str(tmp_path / "data")},
    }
    for name, values in sections.items():
        base[name] = {**base.get(name, {}), **values}
    cfg = config.Config().replace(**base)
    path = tmp_path / "rolle.toml"
    path.write_text(configfile.dumps(cfg), encoding="utf-8")
    return path


@pytest.fixture
def no_simulator(monkeypatch):
    """Any attempt to build the simulator fails the test."""
    module = types.ModuleType("rolle.sim.simulator")

    class Simulator:
        def __init__(self, *args, **kwargs):
            raise AssertionError("a real-hardware config started the simulator")

    module.Simulator = Simulator
    monkeypatch.setitem(sys.modules, "rolle.sim.simulator", module)


def raising(exc: OSError):
    def open_bus(number):
        raise exc

    return open_bus


# -- the example config --


def test_example_pi_config_is_the_papers_car():
    cfg = config.load(ROOT / "deploy" / "rolle-pi.toml")
    assert cfg.hw.backend == "pi"
    assert cfg.camera.source == "picamera2"
    assert cfg.camera.rotation == 180
    assert (cfg.steering.channel, cfg.throttle.channel) == (0, 8)
    assert cfg.hw.pwm_frequency_hz == 60.0
    assert cfg.camera.fps == 32.0


# -- no silent fallback --


@pytest.mark.parametrize(
    "exc, fix",
    [
        (FileNotFoundError(errno.ENOENT, "No such file"), "sudo raspi-config nonint do_i2c 0"),
        (PermissionError(errno.EACCES, "Permission denied"), "sudo adduser $USER i2c"),
    ],
)
def test_hardware_config_without_bus_exits_naming_the_fix_and_starts_no_simulator(
    tmp_path, monkeypatch, capsys, no_simulator, exc, fix
):
    monkeypatch.setattr(smbus2, "SMBus", raising(exc))
    code = cli.main(["serve", "--config", str(pi_config(tmp_path))])
    err = capsys.readouterr()
    assert code == 2
    assert "/dev/i2c-1" in err.err and fix in err.err
    assert "Traceback" not in err.err
    assert "ready" not in err.out


@pytest.mark.skipif(os.path.exists("/dev/i2c-1"), reason="this machine has an I2C bus")
def test_serve_on_a_machine_without_i2c_fails_loudly(tmp_path):
    """The real path, no fakes at all: this machine is a Pi with I2C disabled."""
    proc = subprocess.run(
        [sys.executable, "-m", "rolle", "serve", "--config", str(pi_config(tmp_path))],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "rolle serve: error: /dev/i2c-1 does not exist: enable I2C "
        "(sudo raspi-config nonint do_i2c 0, then reboot)"
    ]
    assert "simulator" not in proc.stdout


def test_missing_camera_is_a_startup_error_that_leaves_neutral(
    tmp_path, monkeypatch, capsys, picamera2, no_simulator
):
    bus = FakeBus()
    monkeypatch.setattr("rolle.hardware.open_smbus", lambda n: bus)
    picamera2.open_error = IndexError("list index out of range")  # what picamera2 raises
    code = cli.main(["serve", "--config", str(pi_config(tmp_path))])
    err = capsys.readouterr().err
    assert code == 2
    assert "no Pi camera found" in err and "ribbon cable" in err
    assert channel_writes(bus, 8)[-1] == pytest.approx(1500, abs=TICK)
    assert channel_writes(bus, 0)[-1] == pytest.approx(1500, abs=TICK)


def test_camera_held_by_another_program_names_the_service(picamera2):
    picamera2.open_error = RuntimeError("Failed to acquire camera: Device or resource busy")
    with pytest.raises(CameraError, match="sudo systemctl stop rolle"):
        PiCamera().open()


def test_picamera2_missing_names_the_package_and_the_venv_flag(monkeypatch):
    monkeypatch.setitem(sys.modules, "picamera2", None)
    with pytest.raises(CameraError) as info:
        PiCamera().open()
    assert "python3-picamera2" in str(info.value) and "--system-site-packages" in str(info.value)


# -- arming and stopping on a real-hardware config --


async def test_esc_sees_neutral_first_and_is_armed_before_the_camera_starts(tmp_path, picamera2):
    cfg = config.load(pi_config(tmp_path, throttle={"arm_seconds": 0.3}))
    bus = FakeBus()
    neutral_at = []

    def first_throttle_write(w):
        if w.register == chip.channel_register(8) and not neutral_at:
            neutral_at.append(w.t)

    bus.on_write(first_throttle_write)
    async with running(cfg, bus=bus) as d:
        ws = await d.ws()
        await ws.send_json({"type": "drive", "steering": 0.5, "throttle": 0.6})
        await ws.receive(timeout=3)
        await ws.close()
    blocks = [w for w in bus.log if len(w.data) == 4]
    # The first pulse the chip ever outputs is neutral throttle, then straight wheels.
    assert blocks[0].register == chip.channel_register(8)
    assert channel_writes(bus, 8)[0] == pytest.approx(1500, abs=TICK)
    assert channel_writes(bus, 0)[0] == pytest.approx(1500, abs=TICK)
    # Before that, the chip was woken: MODE1 written, PRESCALE for 60 Hz.
    assert bus.log.index(blocks[0]) > 0
    assert any(w.register == chip.PRESCALE and w.data == (101,) for w in bus.log)
    # Neutral was held for arm_seconds before the camera was even opened.
    (camera,) = picamera2.instances
    assert camera.opened_at - neutral_at[0] >= 0.3
    # And the last writes, after driving, are neutral again.
    assert channel_writes(bus, 8)[-1] == pytest.approx(1500, abs=TICK)
    assert channel_writes(bus, 0)[-1] == pytest.approx(1500, abs=TICK)
    assert camera.closed


async def test_real_camera_frames_are_upright_timestamped_at_capture(tmp_path, picamera2):
    cfg = config.load(pi_config(tmp_path, throttle={"arm_seconds": 0.0}))
    async with running(cfg, bus=FakeBus()) as d:
        frame = None
        for _ in range(200):
            frame = d.daemon.frames.peek()
            if frame is not None and frame.index >= 3:
                break
            await asyncio.sleep(0.02)
        assert frame is not None and frame.index >= 3
        (camera,) = picamera2.instances
        sensor_s = [r.sensor_ns / 1e9 for r in camera.requests]
    # The capture time is the sensor's, moved onto the wall clock: 20 ms before delivery.
    assert 0.0 < time.time() - frame.t < 2.0
    deltas = np.diff(sensor_s)
    assert np.median(deltas) == pytest.approx(1 / 32, rel=0.2)
    assert frame.image.shape == (240, 320, 3)


# -- the Pi camera itself --


def test_picamera_picks_the_full_field_of_view_mode_that_reaches_the_frame_rate(picamera2):
    cam = PiCamera(320, 240, 32.0, exposure_us=8000, awb_mode="daylight")
    cam.open()
    try:
        (fake,) = picamera2.instances
        assert fake.config["sensor"] == {"output_size": (1640, 1232), "bit_depth": 10}
        assert fake.config["main"] == {"size": (320, 240), "format": "RGB888"}
        controls = fake.config["controls"]
        assert controls["FrameDurationLimits"] == (31250, 31250)
        assert controls["AeEnable"] is False and controls["ExposureTime"] == 8000
        assert controls["AwbMode"] == 5
    finally:
        cam.close()
    assert fake.closed


def test_picamera_stamps_each_frame_with_the_sensor_time(picamera2):
    cam = PiCamera(320, 240, 32.0)
    cam.open()
    try:
        image, t, _ = cam.read()
        received = time.time()
        fake = picamera2.instances[0]
        assert fake.requests[-1].released
    finally:
        cam.close()
    assert image.shape == (240, 320, 3)
    # The fake's sensor read the frame 20 ms before it was handed over.
    assert received - t == pytest.approx(0.02, abs=0.01)


def test_a_stalled_pi_camera_is_an_error_not_a_hang(picamera2, monkeypatch):
    monkeypatch.setattr(PiCamera, "CAPTURE_TIMEOUT_S", 0.2)
    cam = PiCamera()
    cam.open()
    picamera2.instances[0].stalled = True
    started = time.perf_counter()
    with pytest.raises(CameraError, match="no frame"):
        cam.read()
    assert time.perf_counter() - started < 1.0
    cam.close()


# -- losing the bus mid-drive: the exit code systemd sees --

BOOTSTRAP = textwrap.dedent(
    """
    import atexit, sys
    import rolle.hardware
    import rolle.hw.camera
    from rolle.hw.fakebus import FakeBus, pulse_us
    from rolle.hw.camera import PatternCamera

    bus = FakeBus()
    rolle.hardware.open_smbus = lambda n: bus
    rolle.hw.camera.PiCamera = lambda *a, **k: PatternCamera(320, 240, 32.0)
    atexit.register(lambda: print("AT EXIT neutral", abs(pulse_us(bus, 8) - 1500) < 5, flush=True))
    import rolle.car.api
    drive = rolle.car.api.Car._drive

    def failing_drive(self, pilot, steering, throttle, takeover):
        if throttle < 0:  # the test's signal: pull the cable now
            bus.fail_next(2)
            throttle = 0.5
        return drive(self, pilot, steering, throttle, takeover)

    rolle.car.api.Car._drive = failing_drive
    from rolle.cli import main
    sys.exit(main(["serve", "--config", sys.argv[1]]))
    """
)


def _start(tmp_path: Path, on_bus_error: str) -> tuple[subprocess.Popen, str]:
    path = pi_config(tmp_path, hw={"on_bus_error": on_bus_error}, camera={"source": "picamera2"})
    proc = subprocess.Popen(
        [sys.executable, "-c", BOOTSTRAP, str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    watchdog = threading.Timer(30, proc.kill)  # a daemon that never starts fails, not hangs
    watchdog.start()
    try:
        line = proc.stdout.readline()
    finally:
        watchdog.cancel()
    assert "ready:" in line, line + proc.stderr.read()
    return proc, line.split("ready: ")[1].strip()


async def _drive(url: str, *throttles: float) -> tuple[list[dict], dict | None]:
    """Sends each command, collects what the car says for a moment; then /api/status."""
    base, token = url.split("/?token=")
    headers = {"Authorization": f"Bearer {token}"}
    seen: list[dict] = []
    async with aiohttp.ClientSession() as s:
        ws = await s.ws_connect(f"{base}/ws", headers=headers)
        for thr in throttles:
            if thr > 0:  # after a failsafe the throttle is latched until centred: centre it
                await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
            await ws.send_json({"type": "drive", "steering": 0.0, "throttle": thr})
            deadline = time.monotonic() + 0.3
            while (left := deadline - time.monotonic()) > 0:
                try:
                    msg = await ws.receive(timeout=left)
                except TimeoutError:
                    break
                if msg.type == aiohttp.WSMsgType.TEXT:
                    seen.append(json.loads(msg.data))
                elif msg.type != aiohttp.WSMsgType.BINARY:
                    return seen, None  # the daemon went away
        async with s.get(f"{base}/api/status", headers=headers) as r:
            status = await r.json()
        await ws.close()
    return seen, status


async def test_lost_bus_with_exit_stops_the_car_and_exits_nonzero_for_systemd(tmp_path):
    proc, url = _start(tmp_path, "exit")
    try:
        seen, _ = await _drive(url, 0.5, -1.0)
        out, err = proc.communicate(timeout=15)
    finally:
        proc.kill()
    assert any(m["type"] == "fault" and "I2C error" in m["error"] for m in seen)
    assert proc.returncode == 3  # non-zero: Restart=on-failure brings the daemon back
    assert "stopped the car: I2C error" in err
    assert "AT EXIT neutral True" in out


async def test_lost_bus_with_retry_stops_the_car_and_keeps_serving(tmp_path):
    proc, url = _start(tmp_path, "retry")
    try:
        seen, status = await _drive(url, 0.5, -1.0, 0.4)
        assert proc.poll() is None
        faults = [m for m in seen if m["type"] == "fault" and m["error"]]
        assert faults and "I2C error" in faults[0]["error"]
        # After the loss, a later command drives again: the retry recovered.
        after = seen[seen.index(faults[0]) :]
        assert any(
            m["type"] == "telemetry" and m["throttle"] == pytest.approx(0.4) and m["fault"] is None
            for m in after
        )
        assert status is not None
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=15)
    finally:
        proc.kill()
    assert proc.returncode == 0
    assert "AT EXIT neutral True" in out


# -- the per-frame budget bench --


def test_budget_bench_pilotnet_has_the_papers_shapes_and_drives(tmp_path):
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import pi_budget
    finally:
        sys.path.remove(str(ROOT / "bench"))
    from rolle.pipeline.model import validate_model

    path = pi_budget.build_pilotnet(tmp_path / "pilotnet.onnx")
    model = validate_model(path)
    assert -1.0 <= model.predict(np.full((3, 66, 200), 128, np.float32)) <= 1.0
    assert pi_budget.pilotnet_macs() == 26_876_342  # 27 M multiply-adds per frame


def test_picamera2_broken_by_the_venvs_numpy_names_the_reinstall(monkeypatch):
    module = types.ModuleType("picamera2")

    def numpy_mismatch(name):
        raise ValueError("numpy.dtype size changed, may indicate binary incompatibility")

    module.__getattr__ = numpy_mismatch
    monkeypatch.setitem(sys.modules, "picamera2", module)
    with pytest.raises(CameraError, match="pip install --force-reinstall simplejpeg"):
        PiCamera().open()
