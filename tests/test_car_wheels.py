"""rolle.car.wheels against FakeBus: every way it stops the car is hw's one way to neutral."""

from __future__ import annotations

import pytest
from test_actuators import TICK, channel_order

from rolle.car.wheels import Wheels
from rolle.config import SteeringConfig, ThrottleConfig
from rolle.hw.actuators import Steering, Throttle
from rolle.hw.fakebus import FakeBus, pulse_us
from rolle.hw.pca9685 import PCA9685


def wheels(faults: list) -> tuple[FakeBus, Wheels]:
    bus = FakeBus()
    pwm = PCA9685(bus)
    w = Wheels(
        pwm,
        Steering(pwm, SteeringConfig()),
        Throttle(pwm, ThrottleConfig()),
        on_fault=faults.append,
        on_recovered=lambda: None,
    )
    return bus, w


def test_arming_starts_the_chip_and_writes_neutral_throttle_before_the_steering():
    bus, w = wheels([])
    w.arm()
    assert channel_order(bus) == [8, 0]
    assert bus.devices[0x40].output_us(8) == pytest.approx(1500, abs=TICK)


def test_the_last_writes_are_neutral_even_after_two_failed_attempts():
    bus, w = wheels([])
    w.arm()
    w.write(1.0, 1.0)
    bus.fail_next(4)  # two whole attempts fail, each after the driver's own retry
    w.safe_stop()
    assert pulse_us(bus, 8) == pytest.approx(1500, abs=TICK)
    assert pulse_us(bus, 0) == pytest.approx(1500, abs=TICK)


def test_a_chip_reset_while_idle_is_a_fault_and_is_woken_at_neutral():
    faults: list = []
    bus, w = wheels(faults)
    w.arm()
    w.write(0.5, 0.8)
    bus.devices[0x40].power_on()  # a brown-out: asleep, outputs off
    bus.log.clear()
    w.check_bus(retry=False)
    assert len(faults) == 1 and "asleep" in str(faults[0])
    dev = bus.devices[0x40]
    assert not dev.sleeping
    assert dev.output_us(8) == pytest.approx(1500, abs=TICK)
    assert channel_order(bus)[-2:] == [8, 0]
    assert w.values == (0.0, 0.0)
