"""What is wired to what: the PCA9685 on its bus, the servo and the ESC on their channels.

Plain construction from the config, no probing and no policy: rolle/hardware.py builds
the real car from these, and the simulator's tools (rolle/sim, rolle/gym) build their
emulated chip from them without the composition module.
"""

from __future__ import annotations

from rolle.config import Config
from rolle.hw.actuators import Outputs, Steering, Throttle
from rolle.hw.bus import Bus
from rolle.hw.fakebus import FakeBus
from rolle.hw.pca9685 import PCA9685


def emulated_bus(cfg: Config) -> FakeBus:
    """The simulator's bus: an emulated PCA9685 at the configured address and oscillator."""
    return FakeBus(addresses=(cfg.hw.pca9685_address,), oscillator_hz=cfg.hw.oscillator_hz)


def pca9685(cfg: Config, bus: Bus) -> PCA9685:
    """The driver for the configured chip on `bus` (no bus traffic yet)."""
    return PCA9685(bus, cfg.hw.pca9685_address, cfg.hw.pwm_frequency_hz, cfg.hw.oscillator_hz)


def actuators(cfg: Config, pwm: PCA9685) -> tuple[Steering, Throttle]:
    return Steering(pwm, cfg.steering), Throttle(pwm, cfg.throttle)


def start(cfg: Config, bus: Bus) -> tuple[Steering, Throttle]:
    """The chip on `bus` started and at neutral (throttle first), and the actuators on it."""
    pwm = pca9685(cfg, bus)
    pwm.init()
    steering, throttle = actuators(cfg, pwm)
    Outputs(pwm, steering, throttle).write_neutral(1)
    return steering, throttle


def emulated_actuators(cfg: Config) -> tuple[FakeBus, Steering, Throttle]:
    """The simulator's tools: an emulated chip, started at neutral, and its actuators.

    Always emulated, whatever `[hw] backend` says: a simulation never writes to a real car.
    """
    bus = emulated_bus(cfg)
    return (bus, *start(cfg, bus))
