import pytest
from helpers import TICK

from rolle import hardware
from rolle.config import Config, SteeringConfig, ThrottleConfig
from rolle.hw import pca9685 as chip
from rolle.hw.actuators import Outputs, Steering, Throttle
from rolle.hw.fakebus import FakeBus, pulse_us
from rolle.hw.pca9685 import PCA9685


@pytest.fixture
def pwm():
    p = PCA9685(FakeBus())
    p.init()
    return p


@pytest.mark.parametrize(
    ("value", "us"),
    [(-1, 1200), (-0.5, 1350), (0, 1500), (0.25, 1575), (1, 1800), (-7, 1200), (7, 1800)],
)
def test_steering_maps_values_to_calibrated_pulses(pwm, value, us):
    s = Steering(pwm, SteeringConfig())
    s.set(value)
    assert pulse_us(pwm.bus, 0) == pytest.approx(us, abs=TICK)


def test_steering_asymmetric_calibration_keeps_centre_exact(pwm):
    s = Steering(pwm, SteeringConfig(left_us=1000, center_us=1450, right_us=1700))
    assert s.pulse_for(0) == 1450
    assert s.pulse_for(-1) == 1000
    assert s.pulse_for(0.5) == 1575


def test_steering_inversion_swaps_sides(pwm):
    s = Steering(pwm, SteeringConfig(invert=True))
    assert s.pulse_for(-1) == 1800
    assert s.pulse_for(1) == 1200


def test_reversed_servo_is_just_calibration(pwm):
    s = Steering(pwm, SteeringConfig(left_us=1800, center_us=1500, right_us=1200))
    assert s.pulse_for(-1) == 1800


@pytest.mark.parametrize(
    ("value", "us"), [(-1, 1250), (-0.5, 1375), (0, 1500), (0.5, 1625), (1, 1750)]
)
def test_throttle_applies_limits(pwm, value, us):
    t = Throttle(pwm, ThrottleConfig(max_forward=0.5, max_reverse=0.5))
    t.set(value)
    assert pulse_us(pwm.bus, 8) == pytest.approx(us, abs=TICK)


def test_throttle_full_range_and_inversion(pwm):
    t = Throttle(pwm, ThrottleConfig(max_forward=1.0, max_reverse=1.0))
    assert t.pulse_for(1) == 2000 and t.pulse_for(-1) == 1000
    inv = Throttle(pwm, ThrottleConfig(max_forward=1.0, max_reverse=1.0, invert=True))
    assert inv.pulse_for(1) == 1000


def test_neutral_is_exact(pwm):
    t = Throttle(pwm, ThrottleConfig(neutral_us=1520))
    t.set(0.7)
    t.neutral()
    assert t.value == 0.0
    assert pulse_us(pwm.bus, 8) == pytest.approx(1520, abs=TICK)


def test_non_finite_value_is_refused(pwm):
    with pytest.raises(ValueError):
        Steering(pwm, SteeringConfig()).set(float("nan"))


# -- the one way to neutral: Outputs.write_neutral and PCA9685.ensure_awake --


def channel_order(bus: FakeBus) -> list[int]:
    """The channels of the 4-byte block writes, in the order they were written."""
    return [(w.register - chip.LED0_ON_L) // 4 for w in bus.log if len(w.data) == 4]


def driving_outputs() -> tuple[FakeBus, Outputs]:
    bus = FakeBus()
    pwm = PCA9685(bus)
    pwm.init()
    steering, throttle = Steering(pwm, SteeringConfig()), Throttle(pwm, ThrottleConfig())
    steering.set(1.0)
    throttle.set(1.0)
    bus.log.clear()
    return bus, Outputs(pwm, steering, throttle)


def test_write_neutral_writes_the_throttle_first_then_centres_the_steering():
    bus, outputs = driving_outputs()
    outputs.write_neutral()
    assert channel_order(bus) == [8, 0]
    assert pulse_us(bus, 8) == pytest.approx(1500, abs=TICK)
    assert pulse_us(bus, 0) == pytest.approx(1500, abs=TICK)
    assert outputs.throttle.value == 0.0 and outputs.steering.value == 0.0


def test_write_neutral_tries_again_on_a_bus_error():
    bus, outputs = driving_outputs()
    bus.fail_next(4)  # two attempts fail, each after the driver's own retry
    heard = []
    outputs.write_neutral(3, on_error=lambda attempt, exc: heard.append(attempt))
    assert heard == [1, 2]
    assert pulse_us(bus, 8) == pytest.approx(1500, abs=TICK)


def test_write_neutral_raises_the_last_error_when_every_attempt_fails():
    bus, outputs = driving_outputs()
    bus.fail_always()
    heard = []
    with pytest.raises(OSError, match="injected"):
        outputs.write_neutral(3, on_error=lambda attempt, exc: heard.append(attempt))
    assert heard == [1, 2, 3]


def test_ensure_awake_starts_a_chip_that_lost_power_and_neutral_follows():
    bus = FakeBus()  # power-on: asleep, outputs off
    pwm = PCA9685(bus)
    outputs = Outputs(pwm, Steering(pwm, SteeringConfig()), Throttle(pwm, ThrottleConfig()))
    outputs.write_neutral(wake=True)
    dev = bus.devices[0x40]
    assert not dev.sleeping and dev.regs[chip.MODE1] & chip.AI
    assert dev.output_us(8) == pytest.approx(1500, abs=TICK)
    assert channel_order(bus) == [8, 0]


def test_ensure_awake_leaves_a_running_chip_running_and_writes_nothing():
    bus, outputs = driving_outputs()
    mode1 = outputs.ensure_awake()
    assert mode1 & chip.AI and not mode1 & chip.SLEEP
    assert bus.log == []


def test_ensure_awake_adopts_the_period_a_running_chip_was_started_with():
    bus = FakeBus()
    PCA9685(bus, frequency_hz=50.0).init()  # started by another process, at 50 Hz
    pwm = PCA9685(bus, frequency_hz=60.0)
    pwm.ensure_awake()
    assert pwm.frequency_hz == pytest.approx(50.0, rel=0.01)
    Throttle(pwm, ThrottleConfig()).neutral()
    assert pulse_us(bus, 8) == pytest.approx(1500, abs=TICK)


def test_the_simulators_set_up_writes_the_throttle_before_the_steering():
    bus, _steering, _throttle = hardware.started_actuators(Config())
    assert channel_order(bus) == [8, 0]
    assert pulse_us(bus, 8) == pytest.approx(1500, abs=TICK)
