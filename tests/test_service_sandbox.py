"""The unit's sandbox: how systemd rates it, and the daemon working inside it.

`systemd-analyze security --offline=yes` rates the unit as written. Then the sandbox's
file-system half is rebuilt here without systemd (a mount namespace: everything
read-only but the unit's ReadWritePaths, a private temporary folder, no capabilities,
no new privileges) and the daemon is run inside it as the unit runs it: it starts, drives,
records a run, saves a calibration to its config file, stops on SIGTERM, and the unit's
`rolle neutral` then stops the chip. The device list and the system-call filter need
systemd itself to apply them, which these tests cannot start.
"""

from __future__ import annotations

import asyncio
import os
import re
import shlex
import shutil
import subprocess
import sys

import aiohttp
import fakecar
import pytest
from conftest import TOKEN, next_json
from helpers import TICK
from test_service import args

from rolle import service

ROOT = fakecar.ROOT

analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze missing (apt-get install systemd)",
)
namespaces = pytest.mark.skipif(
    os.geteuid() != 0 or not (shutil.which("unshare") and shutil.which("setpriv")),
    reason="rebuilding the unit's sandbox needs root, unshare and setpriv (util-linux)",
)


def unit_lines(text: str, key: str) -> list[str]:
    return [x.split("=", 1)[1] for x in text.splitlines() if x.startswith(f"{key}=")]


def exposure(unit) -> float:
    done = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", done.stdout + done.stderr)
    assert m, done.stdout + done.stderr
    return float(m.group(1))


@analyze
@pytest.mark.parametrize("user", ["pi", "root"])
def test_systemd_analyze_rates_the_unit_4_or_better(tmp_path, user):
    unit = tmp_path / "rolle.service"
    unit.write_text(
        service.render_unit(
            "/home/pi/rolle.toml", user, command=["/home/pi/rolle-venv/bin/rolle"], groups=("i2c",)
        )
    )
    assert exposure(unit) <= 4.0


@analyze
def test_the_rating_means_something_an_unsandboxed_unit_is_unsafe(tmp_path):
    text = service.render_unit("/home/pi/rolle.toml", "pi", command=["/usr/bin/rolle"])
    bare = text.split("# The sandbox")[0] + "\n[Install]\nWantedBy=multi-user.target\n"
    unit = tmp_path / "rolle.service"
    unit.write_text(bare)
    assert exposure(unit) > 9.0


def test_the_unit_allows_the_cars_devices_and_no_others():
    text = service.render_unit("/home/pi/rolle.toml", "pi", command=["/usr/bin/rolle"])
    assert unit_lines(text, "DevicePolicy") == ["closed"]
    allowed = {x.split()[0] for x in unit_lines(text, "DeviceAllow")}
    # I2C (/dev/i2c-*), cameras (/dev/video*, v4l-subdev*, media*, dma_heap/*, the Pi's
    # VideoCore), a Pilot on USB serial (/dev/ttyACM*, /dev/ttyUSB*).
    assert allowed == {
        "char-i2c",
        "char-video4linux",
        "char-media",
        "char-dma_heap",
        "char-vchiq",
        "char-vcsm-cma",
        "char-ttyACM",
        "char-ttyUSB",
    }
    for key, value in [
        ("ProtectSystem", "strict"),
        ("ProtectHome", "read-only"),
        ("NoNewPrivileges", "yes"),
        ("PrivateTmp", "yes"),
        ("CapabilityBoundingSet", ""),
    ]:
        assert unit_lines(text, key) == [value], key


def test_only_the_config_folder_and_the_data_folder_are_writable():
    text = service.render_unit(
        "/home/pi/car/rolle.toml", "pi", command=["/usr/bin/rolle"], data_dir="/srv/runs"
    )
    assert unit_lines(text, "ReadWritePaths") == ["/home/pi/car /srv/runs"]
    # A data folder inside the config's folder is not named twice.
    text = service.render_unit("/home/pi/rolle.toml", "pi", command=["/usr/bin/rolle"])
    assert unit_lines(text, "ReadWritePaths") == ["/home/pi"]


def test_install_service_makes_the_data_folder_the_unit_mounts(tmp_path, capsys):
    config = tmp_path / "car" / "rolle.toml"
    config.parent.mkdir()
    data = tmp_path / "runs" / "rolle"
    config.write_text(f'[record]\ndata_dir = "{data}"\n')
    service.install_service_command(args(config=config, unit_dir=tmp_path))
    assert data.is_dir()
    text = (tmp_path / "rolle.service").read_text()
    assert unit_lines(text, "ReadWritePaths") == [f"{config.parent} {data}"]
    assert "sandboxed: it may write only" in capsys.readouterr().out


# -- the daemon inside the rebuilt file-system sandbox --


def sandboxed(argv: list[str], writable: list[str], private_tmp) -> list[str]:
    """argv inside a mount namespace where only `writable` (and a private tmp) can be
    written, with no capabilities and no new privileges, as the unit would run it."""
    binds = "".join(f"mount --bind {shlex.quote(d)} {shlex.quote(d)} && " for d in writable)
    script = (
        f"mount --make-rprivate / && {binds}"
        f"mount -t tmpfs -o mode=1777 tmpfs {shlex.quote(str(private_tmp))} && "
        "mount -o remount,bind,ro / && "
        'exec setpriv --no-new-privs --bounding-set=-all --inh-caps=-all -- "$@"'
    )
    return ["unshare", "--mount", "--", "sh", "-c", script, "sandbox", *argv]


@namespaces
async def test_the_daemon_drives_records_saves_and_stops_inside_the_units_sandbox(tmp_path):
    home = tmp_path / "home"
    config, data, private_tmp = home / "rolle.toml", home / "data", tmp_path / "private-tmp"
    for d in (home, data, private_tmp):
        d.mkdir()
    config.write_text(
        '# the car\n[hw]\nbus_check_s = 0.0\n[camera]\nsource = "pattern"\n'
        f'[server]\nhost = "127.0.0.1"\nport = 0\ntoken = "{TOKEN}"\n'
        f'[record]\ndata_dir = "{data}"\n'
    )
    chip = data / "pca9685.regs"
    wrapper = [sys.executable, str(fakecar.HERE), "--chip", str(chip), "--"]
    unit = service.render_unit(config, "root", command=wrapper, data_dir=data)
    (writable,) = unit_lines(unit, "ReadWritePaths")
    writable_dirs = shlex.split(writable)
    assert writable_dirs == [str(home)]

    # The sandbox is real: nothing outside its writable folders can be written.
    probe = sandboxed(
        [sys.executable, "-c", f"open({str(tmp_path / 'outside')!r}, 'w')"],
        writable_dirs,
        private_tmp,
    )
    denied = subprocess.run(probe, capture_output=True, text=True, timeout=60)
    assert denied.returncode != 0 and "Read-only file system" in denied.stderr

    argv = shlex.split(unit_lines(unit, "ExecStart")[0])
    env = {**os.environ, "TMPDIR": str(private_tmp)}
    daemon = subprocess.Popen(
        sandboxed(argv, writable_dirs, private_tmp),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env=env,
    )
    try:
        url = await asyncio.to_thread(fakecar.ready_url, daemon)
        async with aiohttp.ClientSession() as s:
            ws = await s.ws_connect(f"{url}/ws", headers={"Authorization": f"Bearer {TOKEN}"})
            await ws.send_json({"type": "record", "on": True})
            for _ in range(20):
                await ws.send_json({"type": "drive", "steering": 0.2, "throttle": 0.8})
                await asyncio.sleep(0.05)
            assert fakecar.chip_pulse_us(chip, 8) > 1650
            await ws.send_json({"type": "record", "on": False})
            await ws.send_json({"type": "calibrate", "steering": {"left_us": 1250.0}, "save": True})
            answer = await next_json(ws, "calibration", timeout=10)
            assert answer["saved_to"] == str(config)
            await ws.close()
        assert fakecar.stop(daemon) == 0, daemon.stderr.read()[-3000:]
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait()
    assert "left_us = 1250.0" in config.read_text()
    assert (home / "rolle.toml.bak").exists()
    assert any((data / "runs").iterdir()), "no run was recorded"

    # The unit's ExecStopPost, in the same sandbox, on a chip left driving.
    from rolle.hw.actuators import Throttle
    from rolle.hw.pca9685 import PCA9685

    cfg_chip = fakecar.shared_bus(chip, service.config_mod.Config())
    pwm = PCA9685(cfg_chip)
    Throttle(pwm, service.config_mod.Config().throttle).set(0.8)
    assert fakecar.chip_pulse_us(chip, 8) > 1650
    stop = shlex.split(unit_lines(unit, "ExecStopPost")[0])
    done = subprocess.run(
        sandboxed(stop, writable_dirs, private_tmp), capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert fakecar.chip_pulse_us(chip, 8) == pytest.approx(1500, abs=TICK)
