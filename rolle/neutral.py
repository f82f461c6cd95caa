"""`rolle neutral`: the car stopped by a process that is not the daemon.

A PCA9685 keeps producing the last pulses it was given for as long as it has power,
so a daemon that dies (SIGKILL, the OOM killer, a frozen loop killed by systemd's
watchdog) leaves the throttle wherever it was. The systemd unit therefore runs
`rolle neutral --config FILE` as `ExecStopPost`, which systemd runs after the service
stops for any reason. It opens the bus, writes neutral throttle and centred
steering, and then, if `hw.stopped_output = "no_pulse"`, puts the chip to sleep so
the ESC sees no pulse at all (its registers still hold neutral, so whatever wakes
the chip wakes it at neutral).

It must not fail for a reason that has nothing to do with stopping the car: it reads
only the keys in NEEDS, each checked on its own, and a config broken anywhere else
(a typo in [camera], a bad value, even a TOML syntax error elsewhere) costs one
warning line, not the stop. A needed key that cannot be used takes its default, and
the warning names it; only `hw.backend` must be readable, since it says whether
there is a car at all. It imports no camera code (no OpenCV, no numpy), so it starts
fast. A chip that is already running keeps its PWM period (the driver reads it back),
so a wrong or broken `hw.pwm_frequency_hz` cannot turn neutral into a throttle pulse.
"""

from __future__ import annotations

import argparse
import sys

from rolle import config as config_mod
from rolle import hardware
from rolle.config import Config
from rolle.hw import pca9685 as chip
from rolle.hw.actuators import SAFE_ATTEMPTS, Outputs
from rolle.hw.bus import Bus

# What neutral needs from the config; everything else takes its default.
NEEDS = {
    "hw": (
        "backend",
        "i2c_bus",
        "pca9685_address",
        "pwm_frequency_hz",
        "oscillator_hz",
        "stopped_output",
    ),
    "steering": ("channel", "center_us", "left_us", "right_us"),
    "throttle": (
        "neutral_override",
        "neutral_min_us",
        "neutral_max_us",
        "channel",
        "reverse_us",
        "forward_us",
        "neutral_us",
    ),
}
REQUIRED = ("hw.backend",)


def stop_outputs(cfg: Config, bus: Bus, attempts: int = SAFE_ATTEMPTS) -> str:
    """Neutral throttle, centred steering, then (no_pulse) the chip asleep. Returns what it did.

    A chip found asleep (never started, or it lost power) is started first. Raises
    OSError when the bus still fails after `attempts` tries.
    """
    pwm = hardware.pca9685(cfg, bus)
    steering, throttle = hardware.actuators(cfg, pwm)
    same = cfg.steering.channel == cfg.throttle.channel
    # Sharing a channel, the centre would overwrite neutral: the throttle alone, then.
    outputs = Outputs(pwm, _Unwired() if same else steering, throttle)
    outputs.write_neutral(attempts, wake=True)
    done = f"throttle ch {cfg.throttle.channel} = {throttle.pulse_us:.0f} us, " + (
        "steering not written (same channel)"
        if same
        else f"steering ch {cfg.steering.channel} = {steering.pulse_us:.0f} us"
    )
    if cfg.hw.stopped_output == "no_pulse":
        mode1 = pwm.probe()
        # RESTART is written as 0 (no effect); every other bit stays as it was.
        bus.write_byte_data(pwm.address, chip.MODE1, (mode1 & ~chip.RESTART & 0xFF) | chip.SLEEP)
        return f"{done} in the registers; PCA9685 asleep: no pulses"
    return f"{done}: the PCA9685 holds these pulses"


class _Unwired:
    def neutral(self) -> None:
        pass


def run_neutral(cfg: Config) -> str:
    """Opens the configured bus and stops the outputs; HardwareError if it cannot."""
    bus = hardware.open_bus(cfg)
    try:
        return stop_outputs(cfg, bus)
    except OSError as exc:
        raise hardware.HardwareError(
            f"could not write neutral to the PCA9685 at 0x{cfg.hw.pca9685_address:02x} on I2C "
            f"bus {cfg.hw.i2c_bus} ({exc.strerror or exc}): switch the ESC off"
        ) from None
    finally:
        bus.close()


def read_config(path: str | None) -> tuple[Config, str | None]:
    """The keys neutral needs, and one warning line when the file has errors (None if not)."""
    if path is None:
        return Config().validate(), None
    got = config_mod.load_keys(path, NEEDS, REQUIRED)
    if got.error is None:
        return got.config, None
    warning = f"{got.error}; neutral used only the keys it needs"
    if got.defaulted:
        warning += f", with defaults for {', '.join(got.defaulted)}"
    return got.config, warning


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", metavar="FILE", help="rolle.toml (default: the built-in simulator config)"
    )


def neutral_command(args) -> int:
    cfg, warning = read_config(args.config)
    try:
        done = run_neutral(cfg)
    finally:  # written (or failed) first: a closed stderr must not stop the stop
        if warning:
            _say(f"rolle neutral: warning: {warning}", sys.stderr)
    note = " (hw.backend = sim: a fake bus, not a car)" if cfg.hw.backend == "sim" else ""
    _say(f"rolle neutral: {done}{note}", sys.stdout)
    return 0


def _say(line: str, stream) -> None:
    try:
        print(line, file=stream, flush=True)
    except (OSError, ValueError):
        pass  # nobody is listening (systemd's journal gone at shutdown): the pulses are written
