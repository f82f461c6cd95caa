"""Driver for the NXP PCA9685 16-channel, 12-bit PWM controller (Adafruit board)."""

from __future__ import annotations

import time

from rolle.hw.bus import Bus

# Register table (datasheet rev. 4, section 7.3).
MODE1 = 0x00
MODE2 = 0x01
LED0_ON_L = 0x06  # four registers per channel: ON_L, ON_H, OFF_L, OFF_H
ALL_LED_ON_L = 0xFA
PRESCALE = 0xFE

# MODE1 bits.
RESTART = 0x80
EXTCLK = 0x40
AI = 0x20  # register auto-increment
SLEEP = 0x10
ALLCALL = 0x01
# MODE2 bits.
OUTDRV = 0x04  # totem-pole outputs, as servos and ESCs want
FULL_BIT = 0x10  # bit 4 of ON_H / OFF_H: full on / full off

TICKS = 4096
DEFAULT_ADDRESS = 0x40
DEFAULT_OSCILLATOR_HZ = 25_000_000.0
PRESCALE_MIN = 3
PRESCALE_MAX = 255


def channel_register(channel: int) -> int:
    if not 0 <= channel <= 15:
        raise ValueError(f"PCA9685 channel {channel} is outside 0..15")
    return LED0_ON_L + 4 * channel


def prescale_for(frequency_hz: float, oscillator_hz: float = DEFAULT_OSCILLATOR_HZ) -> int:
    value = round(oscillator_hz / (TICKS * frequency_hz)) - 1
    if not PRESCALE_MIN <= value <= PRESCALE_MAX:
        raise ValueError(
            f"PWM frequency {frequency_hz:g} Hz needs prescale {value}, outside 3..255"
        )
    return value


def period_us(prescale: int, oscillator_hz: float = DEFAULT_OSCILLATOR_HZ) -> float:
    """The real PWM period the chip produces for a prescale value."""
    return (prescale + 1) * TICKS / oscillator_hz * 1e6


def needs_init(mode1: int) -> bool:
    """A chip asleep (power-on, reset, `no_pulse`) or without auto-increment was not set up by us:
    its outputs are off or its block writes would not reach a channel's four registers."""
    return bool(mode1 & SLEEP) or not mode1 & AI


def decode_channel(regs: list[int], period: float) -> float:
    """ON_L, ON_H, OFF_L, OFF_H to the high time in microseconds (0 when full off)."""
    on_l, on_h, off_l, off_h = regs
    if off_h & FULL_BIT:
        return 0.0
    if on_h & FULL_BIT:
        return period
    on = on_l | (on_h & 0x0F) << 8
    off = off_l | (off_h & 0x0F) << 8
    return ((off - on) % TICKS) * period / TICKS


class PCA9685:
    """Owns one chip on a bus. Every channel update is one 4-byte block write.

    An I2C error is retried once; a second failure is raised to the caller, whose
    job is to stop the car.
    """

    def __init__(
        self,
        bus: Bus,
        address: int = DEFAULT_ADDRESS,
        frequency_hz: float = 60.0,
        oscillator_hz: float = DEFAULT_OSCILLATOR_HZ,
    ) -> None:
        self.bus = bus
        self.address = address
        self.oscillator_hz = oscillator_hz
        self.prescale = prescale_for(frequency_hz, oscillator_hz)
        self.period_us = period_us(self.prescale, oscillator_hz)

    @property
    def frequency_hz(self) -> float:
        return 1e6 / self.period_us

    def init(self) -> None:
        """Sleep, set the prescale (only accepted in sleep), wake, restart, auto-increment on."""
        self._retry(self.bus.write_byte_data, self.address, MODE1, SLEEP | ALLCALL)
        self._retry(self.bus.write_byte_data, self.address, PRESCALE, self.prescale)
        self._retry(self.bus.write_byte_data, self.address, MODE2, OUTDRV)
        self._retry(self.bus.write_byte_data, self.address, MODE1, AI | ALLCALL)
        time.sleep(0.0005)  # the oscillator needs 500 us to settle before RESTART
        self._retry(self.bus.write_byte_data, self.address, MODE1, RESTART | AI | ALLCALL)

    def probe(self) -> int:
        """Read MODE1; raises OSError when nothing answers at the address."""
        return self._retry(self.bus.read_byte_data, self.address, MODE1)

    def ensure_awake(self) -> int:
        """Starts a chip that is not running (see `needs_init`); returns MODE1 as it is then.

        A chip already running keeps its PWM period, and this driver adopts that period
        (PRESCALE read back), so the pulses written are the pulses meant even when another
        process, with another frequency in its config, started the chip.
        """
        mode1 = self.probe()
        if needs_init(mode1):
            self.init()
            return self.probe()
        prescale = self._retry(self.bus.read_byte_data, self.address, PRESCALE)
        if PRESCALE_MIN <= prescale <= PRESCALE_MAX and prescale != self.prescale:
            self.prescale = prescale
            self.period_us = period_us(prescale, self.oscillator_hz)
        return mode1

    def ticks_for(self, pulse_us: float) -> int:
        ticks = round(pulse_us * TICKS / self.period_us)
        return max(0, min(TICKS - 1, ticks))

    def set_pulse_us(self, channel: int, pulse_us: float) -> None:
        off = self.ticks_for(pulse_us)
        data = [0x00, 0x00, off & 0xFF, off >> 8]
        self._retry(self.bus.write_i2c_block_data, self.address, channel_register(channel), data)

    def full_off(self, channel: int) -> None:
        self._retry(
            self.bus.write_i2c_block_data,
            self.address,
            channel_register(channel),
            [0, 0, 0, FULL_BIT],
        )

    def pulse_us(self, channel: int) -> float:
        """Read back the channel's registers and decode the high time."""
        regs = self._retry(self.bus.read_i2c_block_data, self.address, channel_register(channel), 4)
        return decode_channel(list(regs), self.period_us)

    def _retry(self, fn, *args):
        try:
            return fn(*args)
        except OSError:
            return fn(*args)
