"""`rolle doctor` against FakeBus and fake cameras, with each hardware mistake injected.

Each test makes one mistake a builder could make (a wire, an address, a disabled
interface, a missing package) and checks that the doctor's line for it says
FAIL with the fix, that the other lines still run, and that it exits non-zero.
"""

from __future__ import annotations

import errno
import io
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import pytest
import smbus2
from onnx import TensorProto, helper
from test_hardware_startup import FakePicamera2, picamera2  # noqa: F401 (fixture)

from rolle import config, configfile, doctor
from rolle.hw.camera import PatternCamera
from rolle.hw.fakebus import FakeBus

ROOT = Path(__file__).resolve().parents[1]


def write_config(tmp_path: Path, **sections) -> Path:
    base = {
        "camera": {"source": "pattern"},
        "server": {"host": "127.0.0.1", "port": 0},
        "record": {"data_dir": str(tmp_path / "data")},
    }
    for name, values in sections.items():
        base[name] = {**base.get(name, {}), **values}
    path = tmp_path / "rolle.toml"
    path.write_text(configfile.dumps(config.Config().replace(**base)), encoding="utf-8")
    return path


def pi_sections(**extra):
    sections = {"hw": {"backend": "pi"}, "camera": {"source": "picamera2"}}
    for name, values in extra.items():
        sections[name] = {**sections.get(name, {}), **values}
    return sections


def run(path, **inject):
    """Runs the doctor with healthy fakes unless told otherwise; returns (code, {check: line})."""
    out = io.StringIO()
    inject.setdefault("open_bus", lambda cfg: FakeBus(addresses=(cfg.hw.pca9685_address,)))
    inject.setdefault("ntp_synced", lambda: True)
    inject.setdefault("port_in_use", lambda host, port: False)
    inject.setdefault("listener", lambda cfg: doctor.Listener(False, None, None))
    inject.setdefault("throttled", lambda: 0)
    inject.setdefault("camera_seconds", 0.5)
    code = doctor.run_doctor(None if path is None else str(path), out=out, **inject)
    lines = {}
    for line in out.getvalue().splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0] in ("ok", "FAIL", "warn", "skip"):
            lines[parts[1].rstrip(":")] = line
    return code, lines, out.getvalue()


def status(lines, name):
    return lines[name].split()[0]


def raising(exc):
    def fail(*args, **kwargs):
        raise exc

    return fail


def tiny_model(path: Path) -> Path:
    """A valid steering model: the mean of the input, squashed by tanh, as [N, 1]."""
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3, 66, 200])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 1])
    nodes = [
        helper.make_node("ReduceMean", ["x"], ["m"], axes=[1, 2, 3], keepdims=0),
        helper.make_node("Unsqueeze", ["m", "one"], ["m1"]),
        helper.make_node("Tanh", ["m1"], ["y"]),
    ]
    one = helper.make_tensor("one", TensorProto.INT64, [1], [1])
    graph = helper.make_graph(nodes, "tiny", [x], [y], initializer=[one])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, path)
    return path


# -- all well --


def test_a_healthy_simulated_car_passes_every_check(tmp_path):
    code, lines, text = run(write_config(tmp_path))
    assert code == 0, text
    for name in ("config", "server", "i2c", "pca9685", "camera", "model", "storage", "clock"):
        assert status(lines, name) == "ok", text
    assert "MODE1 reads back 0x11" in lines["pca9685"]
    assert "pattern delivers 320x240" in lines["camera"]
    assert text.rstrip().endswith("all checks passed.")


def test_a_healthy_real_car_passes_with_fake_chip_and_fake_pi_camera(tmp_path, picamera2):  # noqa: F811
    code, lines, text = run(write_config(tmp_path, **pi_sections()))
    assert code == 0, text
    assert "real car, camera picamera2 320x240 at 32 fps" in lines["config"]
    assert "picamera2 delivers 320x240" in lines["camera"]
    assert "timestamped at capture" in lines["camera"]
    assert status(lines, "power") == "ok"


# -- the I2C bus --


def test_disabled_i2c_interface_names_raspi_config(tmp_path, monkeypatch):
    monkeypatch.setattr(smbus2, "SMBus", raising(FileNotFoundError(errno.ENOENT, "No such file")))
    code, lines, text = run(
        write_config(tmp_path, **pi_sections()), open_bus=doctor.default_open_bus
    )
    assert code == 1
    assert status(lines, "i2c") == "FAIL"
    assert "/dev/i2c-1 does not exist" in lines["i2c"]
    assert "sudo raspi-config nonint do_i2c 0" in lines["i2c"]
    assert status(lines, "pca9685") == "skip"


def test_bus_permission_denied_names_the_i2c_group(tmp_path, monkeypatch):
    monkeypatch.setattr(
        smbus2, "SMBus", raising(PermissionError(errno.EACCES, "Permission denied"))
    )
    code, lines, _ = run(write_config(tmp_path, **pi_sections()), open_bus=doctor.default_open_bus)
    assert code == 1
    assert status(lines, "i2c") == "FAIL"
    assert "sudo adduser $USER i2c" in lines["i2c"]


def test_permission_denied_at_the_chip_names_the_i2c_group(tmp_path):
    def denied_bus(cfg):
        bus = FakeBus()
        bus.fail_always(OSError(errno.EACCES, "Permission denied"))
        return bus

    code, lines, _ = run(write_config(tmp_path), open_bus=denied_bus)
    assert code == 1
    assert status(lines, "pca9685") == "FAIL"
    assert "permission denied" in lines["pca9685"] and "i2c group" in lines["pca9685"]


# -- the PCA9685 --


def test_no_device_at_the_address_names_the_wires(tmp_path):
    code, lines, _ = run(write_config(tmp_path), open_bus=lambda cfg: FakeBus(addresses=()))
    assert code == 1
    line = lines["pca9685"]
    assert status(lines, "pca9685") == "FAIL"
    assert "no PCA9685 answers at 0x40 on bus 1" in line
    for wire in ("VCC", "GND", "SDA", "SCL"):
        assert wire in line
    # The other checks still ran.
    assert status(lines, "camera") == "ok"


def test_board_at_another_address_is_found_and_named(tmp_path):
    code, lines, _ = run(write_config(tmp_path), open_bus=lambda cfg: FakeBus(addresses=(0x41,)))
    assert code == 1
    assert "something answers at 0x41" in lines["pca9685"]
    assert "hw.pca9685_address" in lines["pca9685"]


def test_board_answering_only_at_all_call_points_at_the_jumpers(tmp_path):
    code, lines, _ = run(write_config(tmp_path), open_bus=lambda cfg: FakeBus(addresses=(0x70,)))
    assert code == 1
    assert "all-call address 0x70" in lines["pca9685"] and "jumpers" in lines["pca9685"]


def test_another_chip_at_the_address_is_not_taken_for_a_pca9685(tmp_path):
    def other_chip(cfg):
        bus = FakeBus()
        bus.devices[0x40].regs[0xFE] = 0x00  # a PCA9685's PRESCALE never reads below 3
        return bus

    code, lines, _ = run(write_config(tmp_path), open_bus=other_chip)
    assert code == 1
    assert "is not a PCA9685" in lines["pca9685"]


def test_configured_address_is_the_one_probed(tmp_path):
    path = write_config(tmp_path, hw={"pca9685_address": 0x41})
    code, lines, text = run(path, open_bus=lambda cfg: FakeBus(addresses=(0x41,)))
    assert code == 0, text
    assert "answers at 0x41" in lines["pca9685"]


# -- the camera --


def test_camera_missing_names_the_ribbon_cable(tmp_path, picamera2):  # noqa: F811
    picamera2.open_error = IndexError("list index out of range")
    code, lines, _ = run(write_config(tmp_path, **pi_sections()))
    assert code == 1
    assert status(lines, "camera") == "FAIL"
    assert "no Pi camera found" in lines["camera"] and "ribbon cable" in lines["camera"]
    assert status(lines, "pca9685") == "ok"


def test_picamera2_not_installed_names_apt_and_the_venv_flag(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "picamera2", None)
    code, lines, _ = run(write_config(tmp_path, **pi_sections()))
    assert code == 1
    assert "sudo apt install python3-picamera2" in lines["camera"]
    assert "--system-site-packages" in lines["camera"]


def test_camera_slower_than_configured_fails_with_the_measured_rate(tmp_path):
    path = write_config(tmp_path, camera={"fps": 32.0})
    slow = lambda cfg, bus: PatternCamera(320, 240, fps=10.0)  # noqa: E731
    code, lines, _ = run(path, open_camera=slow)
    assert code == 1
    assert status(lines, "camera") == "FAIL"
    assert "camera.fps is 32" in lines["camera"]
    measured = float(lines["camera"].split(" fps")[0].split()[-1])
    assert 7.0 < measured < 12.0


def test_camera_at_the_wrong_resolution_fails(tmp_path):
    wrong = lambda cfg, bus: PatternCamera(640, 480, fps=32.0)  # noqa: E731
    code, lines, _ = run(write_config(tmp_path), open_camera=wrong)
    assert code == 1
    assert "frames are 640x480" in lines["camera"]


def test_camera_that_opens_but_never_delivers_is_named_not_hung(tmp_path, monkeypatch):
    class Silent(PatternCamera):
        def read(self):
            time.sleep(30)

    monkeypatch.setattr(doctor, "FIRST_FRAME_TIMEOUT_S", 0.3)
    started = time.perf_counter()
    code, lines, _ = run(write_config(tmp_path), open_camera=lambda cfg, bus: Silent())
    assert time.perf_counter() - started < 5
    assert code == 1
    assert "delivered no frame" in lines["camera"]


def test_camera_timestamps_far_from_the_clock_fail(tmp_path):
    class Stale(PatternCamera):
        def read(self):
            image, t, info = super().read()
            return image, t - 3600.0, info

    code, lines, _ = run(write_config(tmp_path), open_camera=lambda cfg, bus: Stale())
    assert code == 1
    assert "timestamps" in lines["camera"]


def test_black_picture_is_a_warning_about_the_lens_cap(tmp_path):
    class Dark(PatternCamera):
        def read(self):
            image, t, info = super().read()
            return np.zeros_like(image), t, info

    code, lines, _ = run(write_config(tmp_path), open_camera=lambda cfg, bus: Dark())
    assert code == 0
    assert status(lines, "camera") == "warn" and "lens cap" in lines["camera"]


# -- the model, the clock, the rest --


def test_configured_model_that_loads_is_timed(tmp_path):
    model = tiny_model(tmp_path / "tiny.onnx")
    code, lines, text = run(write_config(tmp_path, autopilot={"model": str(model)}))
    assert code == 0, text
    assert "tiny.onnx loads and answers in" in lines["model"]


def test_configured_model_that_is_not_onnx_fails(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    code, lines, _ = run(write_config(tmp_path, autopilot={"model": str(bad)}))
    assert code == 1
    assert status(lines, "model") == "FAIL" and "bad.onnx" in lines["model"]


def test_configured_model_that_is_missing_fails(tmp_path):
    code, lines, _ = run(write_config(tmp_path, autopilot={"model": str(tmp_path / "no.onnx")}))
    assert code == 1
    assert "does not exist" in lines["model"]


def test_invalid_config_fails_first_and_skips_the_hardware(tmp_path):
    path = tmp_path / "rolle.toml"
    path.write_text("[hw]\nbakend = 'pi'\n")
    code, lines, _ = run(path)
    assert code == 1
    assert status(lines, "config") == "FAIL"
    assert "did you mean 'backend'" in lines["config"]
    assert status(lines, "i2c") == "skip" and status(lines, "camera") == "skip"


def test_clock_in_1970_fails_because_recordings_need_timestamps(tmp_path):
    code, lines, _ = run(write_config(tmp_path), clock=lambda: 0.0)
    assert code == 1
    assert status(lines, "clock") == "FAIL" and "1970" in lines["clock"]


def test_clock_without_network_time_is_a_warning_only(tmp_path):
    code, lines, _ = run(write_config(tmp_path), ntp_synced=lambda: False)
    assert code == 0
    assert status(lines, "clock") == "warn" and "not synchronised" in lines["clock"]


def test_running_service_is_named_and_its_camera_left_alone(tmp_path, picamera2):  # noqa: F811
    # On the car (a simulator's config once stood here: in the simulator this is no problem).
    service = doctor.Listener(True, False, "pid 812 (rolle-venv/bin/rolle serve --config ...)")
    code, lines, _ = run(
        write_config(tmp_path, **pi_sections()),
        port_in_use=lambda host, port: True,
        listener=lambda cfg: service,
    )
    assert code == 1
    assert "sudo systemctl stop rolle" in lines["server"] and "pid 812" in lines["server"]
    assert status(lines, "camera") == "skip"


# -- a laptop with the simulator running --

RUNNING_SIM = doctor.Listener(True, True, "pid 4242 (python3 -m rolle serve)")


@pytest.mark.parametrize(
    "listener",
    [RUNNING_SIM, doctor.Listener(True, None, None)],
    ids=["it-says-simulator", "it-does-not-say"],
)
def test_in_the_simulator_a_running_rolle_daemon_is_no_problem_and_the_camera_is_checked(
    tmp_path, listener
):
    code, lines, text = run(
        write_config(tmp_path), port_in_use=lambda host, port: True, listener=lambda c: listener
    )
    assert code == 0, text
    assert status(lines, "server") == "ok"
    assert "the RollE simulator runs on port 0" in lines["server"]
    assert "holds no hardware" in lines["server"] and "--port 0" in lines["server"]
    assert status(lines, "camera") == "ok"
    assert "systemctl" not in text and text.rstrip().endswith("all checks passed.")


def test_in_the_simulator_another_program_on_the_port_is_named_with_advice_for_a_laptop(tmp_path):
    other = doctor.Listener(False, None, "pid 77 (python3 -m http.server 8080)")
    code, lines, text = run(
        write_config(tmp_path), port_in_use=lambda host, port: True, listener=lambda c: other
    )
    assert code == 1 and status(lines, "server") == "FAIL"
    assert "in use by pid 77 (python3 -m http.server 8080)" in lines["server"]
    assert "--port 0" in lines["server"] and "systemctl" not in text
    assert status(lines, "camera") == "ok"  # the simulated camera is this process's own


def test_checking_the_car_while_the_simulator_runs_asks_to_stop_the_simulator(
    tmp_path,
    picamera2,  # noqa: F811
):
    code, lines, text = run(
        write_config(tmp_path, **pi_sections()),
        port_in_use=lambda host, port: True,
        listener=lambda c: RUNNING_SIM,
    )
    assert code == 1 and status(lines, "server") == "FAIL"
    assert "the RollE simulator runs on port 0 (pid 4242" in lines["server"]
    assert "Ctrl+C" in lines["server"] and "systemctl" not in text
    assert status(lines, "camera") == "ok"


def test_the_simulators_config_checked_beside_a_running_car_daemon_points_at_the_cars_config(
    tmp_path,
):
    car = doctor.Listener(True, False, None)
    code, lines, _ = run(
        write_config(tmp_path), port_in_use=lambda host, port: True, listener=lambda c: car
    )
    assert status(lines, "server") == "warn"
    assert "rolle doctor --config ~/rolle.toml" in lines["server"]
    assert status(lines, "camera") == "skip"


async def test_a_running_simulator_daemon_is_recognised_by_asking_it(start_daemon, tmp_path):
    import asyncio

    from conftest import TOKEN

    async with start_daemon() as d:
        cfg = config.Config().replace(server={"host": "127.0.0.1", "port": d.daemon.port})
        named = await asyncio.to_thread(
            doctor.default_listener, cfg.replace(server={"token": TOKEN})
        )
        assert named.rolle and named.sim is True
        assert named.who.startswith(f"pid {os.getpid()} (")  # this test's process holds it
        # Without the right token it still answers as RollE, though it does not say more.
        unnamed = await asyncio.to_thread(
            doctor.default_listener, cfg.replace(server={"token": "not-the-token"})
        )
        assert unnamed.rolle and unnamed.sim is None
        path = write_config(
            tmp_path, server={"port": d.daemon.port, "token": TOKEN}, camera={"source": "sim"}
        )
        code, lines, text = await asyncio.to_thread(
            run,
            path,
            port_in_use=doctor.default_port_in_use,
            listener=doctor.default_listener,
        )
    # The camera's frame rate is this machine's business; what matters: the check ran.
    assert status(lines, "server") == "ok", text
    assert f"the RollE simulator runs on port {d.daemon.port}" in lines["server"]
    assert status(lines, "camera") in ("ok", "FAIL", "warn") and "systemctl" not in text


def test_with_no_config_named_the_doctor_checks_the_one_rolle_serve_reads(tmp_path):
    user = tmp_path / "xdg" / "rolle" / "rolle.toml"
    user.parent.mkdir(parents=True)
    user.write_text(write_config(tmp_path).read_text())
    code, lines, text = run(None, environ={"XDG_CONFIG_HOME": str(tmp_path / "xdg")})
    assert text.splitlines()[0] == f"rolle doctor: checking {user} (the per-user config)"
    assert code == 0, text
    code, lines, text = run(None, environ={"XDG_CONFIG_HOME": str(tmp_path / "none")})
    assert text.splitlines()[0] == "rolle doctor: checking the built-in config"
    code, lines, text = run(None, environ={"ROLLE_CONFIG": str(tmp_path / "nosuch.toml")})
    assert code == 1 and "(from $ROLLE_CONFIG) does not exist" in lines["config"]
    assert status(lines, "camera") == "skip"


def test_under_voltage_is_a_warning_naming_the_power_supply(tmp_path, picamera2):  # noqa: F811
    code, lines, _ = run(write_config(tmp_path, **pi_sections()), throttled=lambda: 0x50005)
    assert code == 0
    assert status(lines, "power") == "warn"
    assert "under-voltage now" in lines["power"] and "5 V" in lines["power"]


def test_unwritable_data_dir_fails(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as root: permissions are not enforced")
        code, lines, _ = run(write_config(tmp_path, record={"data_dir": str(ro / "data")}))
    finally:
        ro.chmod(0o700)
    assert code == 1
    assert "not writable" in lines["storage"]


@pytest.mark.skipif(os.path.exists("/dev/i2c-1"), reason="this machine has an I2C bus")
def test_doctor_command_on_a_machine_without_the_car(tmp_path):
    """No fakes: on this machine the example car config must fail on the bus and camera."""
    example = (ROOT / "deploy" / "rolle-pi.toml").read_text()
    path = tmp_path / "rolle.toml"
    path.write_text(example.replace("port = 8080", "port = 0"))  # whatever else runs here
    proc = subprocess.run(
        [sys.executable, "-m", "rolle", "doctor", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 1
    fails = [line for line in proc.stdout.splitlines() if line.split()[:1] == ["FAIL"]]
    assert any("/dev/i2c-1 does not exist" in line for line in fails)
    assert any(line.split()[1] == "camera:" for line in fails)
    assert "problems found" in proc.stdout


def test_simulator_without_a_configured_model_reports_the_shipped_one_it_starts_with(tmp_path):
    code, lines, text = run(write_config(tmp_path))
    assert code == 0, text
    line = lines["model"]
    assert "none configured" not in line
    assert "pilotnet.onnx loads and answers in" in line
    assert "active at start in the simulator" in line and 'hw.backend = "pi"' in line


def test_real_car_without_a_configured_model_says_it_starts_with_none(tmp_path, picamera2):  # noqa: F811
    code, lines, text = run(write_config(tmp_path, **pi_sections()))
    assert code == 0, text
    line = lines["model"]
    assert status(lines, "model") == "ok"
    assert "a real car starts with no model" in line and "autopilot.model" in line
    assert "pilotnet.onnx" in line  # where to find one


def test_simulator_without_a_shipped_model_warns_that_autonomous_is_refused(tmp_path):
    code, lines, text = run(write_config(tmp_path), shipped_model=lambda: None)
    assert code == 0, text
    assert status(lines, "model") == "warn" and "upload one" in lines["model"]
