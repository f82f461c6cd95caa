"""The one place that builds the hardware: bus, PCA9685, actuators and camera.

The config names real or simulated hardware, explicitly, never by fallback. The
daemon, `rolle doctor`, `rolle calibrate`, `rolle neutral`, the simulator's own tools
and bench all build through these functions, so a bus is opened, probed and reported
the same way everywhere.

The camera sources (OpenCV, numpy) are imported only when a camera is opened:
`rolle neutral`, which systemd runs after the daemon died, must start fast and must
not depend on them.
"""

from __future__ import annotations

import errno
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from rolle.config import Config
from rolle.errors import UserError
from rolle.hw.actuators import Steering, Throttle
from rolle.hw.bus import Bus, open_smbus
from rolle.hw.pca9685 import PCA9685
from rolle.hw.wiring import actuators, emulated_bus, pca9685, start

if TYPE_CHECKING:
    from rolle.hw.camera import CameraSource


class HardwareError(UserError):
    """Real hardware that is configured but not there; the message names the fix."""


@dataclass
class Hardware:
    backend: str
    bus: Bus
    pwm: PCA9685
    steering: Steering
    throttle: Throttle
    camera: CameraSource
    sim: Any = None  # rolle.sim.simulator.Simulator when simulated

    def close(self) -> None:
        try:
            self.camera.close()
        finally:
            self.bus.close()


def open_bus(cfg: Config) -> Bus:
    """smbus2 on I2C bus `hw.i2c_bus` for a real car; an emulated PCA9685 for the simulator."""
    if cfg.hw.backend == "pi":
        return open_smbus(cfg.hw.i2c_bus)
    return emulated_bus(cfg)


def probe(cfg: Config, pwm: PCA9685) -> int:
    """Reads MODE1 once; a chip that does not answer is a HardwareError naming the fix."""
    try:
        return pwm.probe()
    except OSError as exc:
        if exc.errno == errno.EACCES:
            raise HardwareError(
                f"permission denied on I2C bus {cfg.hw.i2c_bus}: add the user to the i2c group"
            ) from None
        raise HardwareError(
            f"no PCA9685 answers at 0x{cfg.hw.pca9685_address:02x} on I2C bus {cfg.hw.i2c_bus} ({exc.strerror or exc}): "
            "check VCC, GND, SDA, SCL and the address jumpers (i2cdetect -y 1)"
        ) from None


def started_actuators(cfg: Config, bus: Bus | None = None) -> tuple[Bus, Steering, Throttle]:
    """A chip started and set to neutral with the actuators on it: the simulator's tools use this."""
    bus = bus if bus is not None else open_bus(cfg)
    return (bus, *start(cfg, bus))


def open_camera(cfg: Config, bus: Bus | None = None, track: str | None = None):
    """The camera source the config names, and the simulator behind it (or None)."""
    from rolle.hw import camera as cameras

    c = cfg.camera
    if c.source == "sim":
        from rolle.sim.simulator import Simulator

        sim = Simulator(cfg, bus if bus is not None else open_bus(cfg), track)
        return sim.camera, sim
    if c.source == "pattern":
        return cameras.PatternCamera(c.width, c.height, c.fps), None
    if c.source == "replay":
        from rolle.pipeline.replay import ReplayCamera

        return ReplayCamera(c.device), None
    if c.source == "opencv":
        return cameras.OpenCVCamera(c.device, c.width, c.height, c.fps), None
    return cameras.PiCamera(c.width, c.height, c.fps, c.exposure_us, c.awb_mode), None


def build(
    cfg: Config,
    *,
    bus: Bus | None = None,
    camera: CameraSource | None = None,
    track: str | None = None,
) -> Hardware:
    """The bus, chip, actuators and camera the config names. Nothing is opened twice."""
    bus = bus if bus is not None else open_bus(cfg)
    pwm = pca9685(cfg, bus)
    try:
        probe(cfg, pwm)
    except HardwareError:
        bus.close()
        raise
    steering, throttle = actuators(cfg, pwm)
    sim = None
    if camera is None:
        camera, sim = open_camera(cfg, bus, track)
    return Hardware(cfg.hw.backend, bus, pwm, steering, throttle, camera, sim)
