import errno

import pytest

from rolle.hw import pca9685 as chip
from rolle.hw.fakebus import FakeBus, Write, channel_writes, pulse_us
from rolle.hw.pca9685 import PCA9685


def test_init_sequence_is_byte_exact():
    bus = FakeBus()
    PCA9685(bus, 0x40, frequency_hz=60).init()
    assert [(w.address, w.register, w.data) for w in bus.log] == [
        (0x40, 0x00, (0x11,)),  # MODE1: sleep + allcall, the oscillator stops
        (0x40, 0xFE, (101,)),  # PRESCALE: round(25 MHz / (4096 * 60 Hz)) - 1
        (0x40, 0x01, (0x04,)),  # MODE2: totem-pole outputs
        (0x40, 0x00, (0x21,)),  # MODE1: wake, auto-increment
        (0x40, 0x00, (0xA1,)),  # MODE1: restart
    ]
    dev = bus.devices[0x40]
    assert dev.regs[chip.PRESCALE] == 101
    assert not dev.sleeping
    assert dev.regs[chip.MODE1] & chip.AI


def test_prescale_uses_calibrated_oscillator():
    assert chip.prescale_for(60, 25_000_000) == 101
    assert chip.prescale_for(60, 26_500_000) == 107
    with pytest.raises(ValueError):
        chip.prescale_for(10)


def test_prescale_write_is_ignored_while_awake():
    bus = FakeBus()
    pwm = PCA9685(bus)
    pwm.init()
    bus.write_byte_data(0x40, chip.PRESCALE, 3)
    assert bus.devices[0x40].regs[chip.PRESCALE] == 101


def test_set_pulse_is_one_four_byte_block_write():
    bus = FakeBus()
    pwm = PCA9685(bus)
    pwm.init()
    bus.log.clear()
    pwm.set_pulse_us(8, 1500)
    assert len(bus.log) == 1
    w = bus.log[0]
    assert w.register == chip.LED0_ON_L + 4 * 8 and len(w.data) == 4
    assert pulse_us(bus, 8) == pytest.approx(1500, abs=pwm.period_us / 4096)
    assert pwm.pulse_us(8) == pytest.approx(1500, abs=pwm.period_us / 4096)


def test_block_write_without_auto_increment_hits_one_register():
    bus = FakeBus()
    bus.write_byte_data(0x40, chip.MODE1, 0x01)  # awake, AI off
    bus.write_i2c_block_data(0x40, chip.LED0_ON_L, [1, 2, 3, 4])
    regs = bus.devices[0x40].regs
    assert regs[chip.LED0_ON_L] == 4 and regs[chip.LED0_ON_L + 1] == 0


def test_sleep_after_running_sets_restart_and_outputs_stop():
    bus = FakeBus()
    pwm = PCA9685(bus)
    pwm.init()
    pwm.set_pulse_us(0, 1500)
    bus.write_byte_data(0x40, chip.MODE1, chip.SLEEP | chip.AI)
    dev = bus.devices[0x40]
    assert dev.regs[chip.MODE1] & chip.RESTART
    assert dev.output_us(0) == 0.0
    assert dev.pulse_us(0) > 0  # the registers keep the pulse for the restart


def test_full_off_reads_back_as_zero():
    bus = FakeBus()
    pwm = PCA9685(bus)
    pwm.init()
    pwm.set_pulse_us(3, 1200)
    pwm.full_off(3)
    assert pwm.pulse_us(3) == 0.0


def test_i2c_error_is_retried_once():
    bus = FakeBus()
    pwm = PCA9685(bus)
    pwm.init()
    bus.fail_next(1)
    pwm.set_pulse_us(0, 1600)
    assert pulse_us(bus, 0) == pytest.approx(1600, abs=5)


def test_second_i2c_error_is_raised():
    bus = FakeBus()
    pwm = PCA9685(bus)
    pwm.init()
    bus.fail_next(2)
    with pytest.raises(OSError):
        pwm.set_pulse_us(0, 1600)


def test_no_device_at_address_is_remote_io_error():
    bus = FakeBus(addresses=(0x41,))
    with pytest.raises(OSError) as info:
        PCA9685(bus, 0x40).probe()
    assert info.value.errno == errno.EREMOTEIO


def test_channel_writes_decode_history():
    bus = FakeBus()
    pwm = PCA9685(bus)
    pwm.init()
    for us in (1500, 1600, 1400):
        pwm.set_pulse_us(8, us)
    assert [round(v, -1) for v in channel_writes(bus, 8)] == [1500, 1600, 1400]
    assert isinstance(bus.log[-1], Write)


def test_the_fake_bus_log_stays_bounded_and_keeps_the_newest_writes(monkeypatch):
    from rolle.hw import fakebus

    monkeypatch.setattr(fakebus, "LOG_KEEP", 50)
    bus = FakeBus()
    pwm = PCA9685(bus)
    pwm.init()
    for i in range(1000):  # a simulator daemon left running writes a pulse every frame
        pwm.set_pulse_us(8, 1000 + i)
        assert len(bus.log) <= 100
    assert len(bus.log) >= 50
    assert channel_writes(bus, 8)[-1] == pytest.approx(1999, abs=pwm.period_us / 4096)
    assert pulse_us(bus, 8) == pytest.approx(1999, abs=pwm.period_us / 4096)
