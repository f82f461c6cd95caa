"""Finding 1's other half: a car that stops when the daemon dies.

`rolle neutral` (the unit's ExecStopPost) against the simulator's FakeBus, registers
read back; and end to end: a daemon driving forward on a chip that outlives it
(tests/fakecar.py) is SIGKILLed, the chip keeps the forward pulse, as a real PCA9685
does, and the unit's own stop command puts it back to neutral.
"""

from __future__ import annotations

import asyncio
import shlex
import signal
import subprocess
import sys
import time

import aiohttp
import fakecar
import pytest
from conftest import TOKEN
from helpers import TICK

from rolle import cli, hardware, service
from rolle.config import Config
from rolle.hw import pca9685 as chip
from rolle.hw.fakebus import FakeBus, output_us, pulse_us
from rolle.neutral import run_neutral, stop_outputs


def driving(cfg: Config) -> FakeBus:
    """A chip as a dead daemon left it: awake, throttle forward, wheels right."""
    bus, steering, throttle = hardware.started_actuators(cfg)
    throttle.set(0.8)
    steering.set(1.0)
    assert pulse_us(bus, 8) > 1650 and pulse_us(bus, 0) > 1750
    return bus


def test_neutral_writes_neutral_throttle_and_centred_steering():
    cfg = Config()
    bus = driving(cfg)
    assert "the PCA9685 holds these pulses" in stop_outputs(cfg, bus)
    assert output_us(bus, 8) == pytest.approx(1500, abs=TICK)
    assert output_us(bus, 0) == pytest.approx(1500, abs=TICK)


def test_no_pulse_puts_the_chip_to_sleep_with_neutral_in_its_registers():
    cfg = Config().replace(hw={"stopped_output": "no_pulse"})
    bus = driving(cfg)
    assert "asleep: no pulses" in stop_outputs(cfg, bus)
    assert output_us(bus, 8) == 0.0 and output_us(bus, 0) == 0.0  # the ESC sees no pulse
    assert pulse_us(bus, 8) == pytest.approx(1500, abs=TICK)  # a wake-up resumes at neutral
    mode1 = bus.read_byte_data(0x40, chip.MODE1)
    assert mode1 & chip.SLEEP and mode1 & chip.AI


def test_a_chip_that_lost_power_is_woken_at_neutral():
    cfg = Config()
    bus = FakeBus()  # power-on state: asleep, outputs off
    stop_outputs(cfg, bus)
    assert output_us(bus, 8) == pytest.approx(1500, abs=TICK)


def test_a_flaky_bus_is_retried(monkeypatch):
    cfg = Config()
    bus = driving(cfg)
    bus.fail_next(3)  # the first attempt fails even after the driver's own retry
    monkeypatch.setattr(hardware, "open_bus", lambda cfg: bus)
    run_neutral(cfg)
    assert output_us(bus, 8) == pytest.approx(1500, abs=TICK)


def test_no_chip_is_a_one_line_error_and_exit_2(monkeypatch, capsys):
    monkeypatch.setattr(hardware, "open_bus", lambda cfg: FakeBus(addresses=(0x41,)))
    assert cli.main(["neutral"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rolle neutral: error: could not write neutral to the PCA9685 at 0x40")
    assert "\n" not in err


def test_stopped_output_is_checked_in_the_config():
    from rolle.config import ConfigError

    with pytest.raises(ConfigError, match="hw.stopped_output = 'off' is not one of"):
        Config().replace(hw={"stopped_output": "off"})


# -- a config broken anywhere but where neutral reads: neutral all the same --


def neutral_with(tmp_path, monkeypatch, capsys, text: str, bus: FakeBus | None = None):
    """`rolle neutral --config FILE` on a driving chip: (exit code, stdout, stderr, the bus)."""
    path = tmp_path / "rolle.toml"
    path.write_text(text)
    bus = bus if bus is not None else driving(Config())
    monkeypatch.setattr(hardware, "open_bus", lambda cfg: bus)
    code = cli.main(["neutral", "--config", str(path)])
    out, err = capsys.readouterr()
    return code, out, err, bus


def test_a_typo_in_camera_still_writes_neutral_with_one_warning_line(tmp_path, monkeypatch, capsys):
    code, out, err, bus = neutral_with(
        tmp_path, monkeypatch, capsys, '[camera]\nsorce = "sim"\n[throttle]\nneutral_us = 1540\n'
    )
    assert code == 0
    assert output_us(bus, 8) == pytest.approx(1540, abs=TICK)  # the file's neutral, not a default
    assert output_us(bus, 0) == pytest.approx(1500, abs=TICK)
    (line,) = err.splitlines()
    assert line.startswith("rolle neutral: warning: ")
    assert "unknown key camera.sorce (did you mean 'source'?)" in line
    assert "neutral used only the keys it needs" in line
    assert "throttle ch 8 = 1540 us" in out


def test_bad_values_outside_what_neutral_reads_cost_a_warning_not_the_stop(
    tmp_path, monkeypatch, capsys
):
    text = (
        "[throttle]\nchannel = 3\nmax_forward = 7.0\n[steering]\nchannel = 5\ninvert = 1\n"
        '[autopilot]\nthreads = 99\n[server]\nport = "http"\n'
    )
    bus = FakeBus()
    code, _out, err, bus = neutral_with(tmp_path, monkeypatch, capsys, text, bus)
    assert code == 0
    assert output_us(bus, 3) == pytest.approx(1500, abs=TICK)
    assert output_us(bus, 5) == pytest.approx(1500, abs=TICK)
    assert len(err.splitlines()) == 1 and "warning" in err


def test_a_toml_syntax_error_elsewhere_is_read_around(tmp_path, monkeypatch, capsys):
    text = (
        "[camera]\nwidth = 320\nheight = = 240\n[sim\nlight = 2\n"
        "[throttle]\nchannel = 4\nneutral_us = 1460.0  # my ESC\n[steering]\ncenter_us = 1520\n"
    )
    code, _out, err, bus = neutral_with(tmp_path, monkeypatch, capsys, text, FakeBus())
    assert code == 0
    assert output_us(bus, 4) == pytest.approx(1460, abs=TICK)
    assert output_us(bus, 0) == pytest.approx(1520, abs=TICK)
    (line,) = err.splitlines()
    assert "is not valid TOML" in line


def test_a_needed_key_that_cannot_be_used_takes_its_default_and_is_named(
    tmp_path, monkeypatch, capsys
):
    text = '[throttle]\nneutral_us = 1950\n[steering]\ncenter_us = "straight"\n'
    code, _out, err, bus = neutral_with(tmp_path, monkeypatch, capsys, text)
    assert code == 0
    assert output_us(bus, 8) == pytest.approx(1500, abs=TICK)  # never the 1950 of the file
    assert output_us(bus, 0) == pytest.approx(1500, abs=TICK)
    (line,) = err.splitlines()
    assert "with defaults for steering.center_us, throttle.neutral_us" in line


def test_without_a_readable_backend_neutral_says_so_and_exits_2(tmp_path, monkeypatch, capsys):
    code, _out, err, _bus = neutral_with(tmp_path, monkeypatch, capsys, '[hw]\nbackend = "pii"\n')
    assert code == 2
    (line,) = err.splitlines()
    assert "hw.backend cannot be used" in line and "'sim', 'pi'" in line


def test_a_running_chip_keeps_its_period_whatever_the_config_says(tmp_path, monkeypatch, capsys):
    cfg = Config().replace(hw={"pwm_frequency_hz": 50.0})
    bus = driving(cfg)  # the daemon ran the chip at 50 Hz; the file now says 60
    code, _out, _err, bus = neutral_with(
        tmp_path, monkeypatch, capsys, "[hw]\npwm_frequency_hz = 60.0\n", bus
    )
    assert code == 0
    assert output_us(bus, 8) == pytest.approx(1500, abs=TICK)


def test_steering_on_the_throttles_channel_is_not_written_over_neutral(
    tmp_path, monkeypatch, capsys
):
    text = "[steering]\nchannel = 8\ncenter_us = 1800\nleft_us = 1700\nright_us = 1900\n"
    code, out, _err, bus = neutral_with(tmp_path, monkeypatch, capsys, text)
    assert code == 0
    assert output_us(bus, 8) == pytest.approx(1500, abs=TICK)
    assert "steering not written (same channel)" in out


def test_rolle_neutral_imports_no_camera_code(tmp_path):
    """Neither numpy nor OpenCV: ExecStopPost must start fast on a Pi and not need them."""
    config = tmp_path / "rolle.toml"
    config.write_text('[camera]\nsorce = "sim"\n')
    probe = (
        "import sys\n"
        "from rolle import cli\n"
        f"code = cli.main(['neutral', '--config', {str(config)!r}])\n"
        "heavy = sorted({'numpy', 'cv2', 'onnxruntime', 'aiohttp'} & set(sys.modules))\n"
        "print('CODE', code, 'HEAVY', heavy)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, cwd=tmp_path
    )
    assert "CODE 0 HEAVY []" in done.stdout, done.stdout + done.stderr


async def test_a_sigkilled_daemon_leaves_forward_throttle_and_the_units_stop_command_ends_it(
    tmp_path,
):
    chip_file = tmp_path / "pca9685.regs"
    config = tmp_path / "rolle.toml"
    config.write_text(
        f'[server]\nhost = "127.0.0.1"\nport = 0\ntoken = "{TOKEN}"\n'
        f'[record]\ndata_dir = "{tmp_path / "data"}"\n'
    )
    daemon = fakecar.start("serve", "--config", str(config), chip=chip_file)
    try:
        url = await asyncio.to_thread(fakecar.ready_url, daemon)
        async with aiohttp.ClientSession() as s:
            ws = await s.ws_connect(f"{url}/ws", headers={"Authorization": f"Bearer {TOKEN}"})
            deadline = time.monotonic() + 10
            while fakecar.chip_pulse_us(chip_file, 8) < 1650:
                assert time.monotonic() < deadline, "the daemon never drove"
                await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.8})
                await asyncio.sleep(0.05)
            daemon.send_signal(signal.SIGKILL)  # mid-drive, as the OOM killer would
            daemon.wait(10)
            await ws.close()
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait()
    time.sleep(0.6)  # longer than the failsafe: nobody is left to write neutral
    assert fakecar.chip_pulse_us(chip_file, 8) > 1650  # the chip still drives (finding 1)

    # What systemd runs after the main process died: the unit's ExecStopPost, with this
    # wrapper standing in for the venv's rolle so that it opens the file chip.
    unit = service.render_unit(
        config, "root", command=[sys.executable, str(fakecar.HERE), "--chip", str(chip_file), "--"]
    )
    (line,) = [x for x in unit.splitlines() if x.startswith("ExecStopPost=")]
    argv = shlex.split(line.removeprefix("ExecStopPost="))
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert fakecar.chip_pulse_us(chip_file, 8) == pytest.approx(1500, abs=TICK)
    assert fakecar.chip_pulse_us(chip_file, 0) == pytest.approx(1500, abs=TICK)
