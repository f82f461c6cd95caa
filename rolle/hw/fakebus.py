"""A fake I2C bus with an emulated PCA9685, for the simulator and the tests.

It behaves like the chip rather than echoing: a register file per device,
auto-increment only when MODE1.AI is set, PRESCALE writes ignored unless the
chip sleeps, MODE1.RESTART set when a running chip is put to sleep, and outputs
off while sleeping. Every write is logged in order. It is chosen explicitly,
never as a fallback for a missing real bus.
"""

from __future__ import annotations

import errno
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from rolle.hw import pca9685 as chip

SMBUS_BLOCK_MAX = 32


@dataclass(frozen=True)
class Write:
    t: float
    address: int
    register: int
    data: tuple[int, ...]


class FakePCA9685:
    def __init__(self, oscillator_hz: float = chip.DEFAULT_OSCILLATOR_HZ) -> None:
        self.oscillator_hz = oscillator_hz
        self.regs = bytearray(256)
        self.power_on()

    def power_on(self) -> None:
        self.regs[:] = bytes(256)
        self.regs[chip.MODE1] = chip.SLEEP | chip.ALLCALL
        self.regs[chip.MODE2] = chip.OUTDRV
        self.regs[chip.PRESCALE] = 0x1E
        for ch in range(16):
            self.regs[chip.channel_register(ch) + 3] = chip.FULL_BIT
        self.regs[chip.ALL_LED_ON_L + 3] = chip.FULL_BIT

    @property
    def sleeping(self) -> bool:
        return bool(self.regs[chip.MODE1] & chip.SLEEP)

    def write(self, register: int, value: int) -> None:
        value &= 0xFF
        if register == chip.PRESCALE:
            if self.sleeping:
                self.regs[register] = value
            return  # the chip blocks PRESCALE writes while awake
        if register == chip.MODE1:
            old = self.regs[chip.MODE1]
            new = value & ~chip.RESTART
            restart = old & chip.RESTART
            if not (old & chip.SLEEP) and (value & chip.SLEEP) and self._any_running():
                restart = chip.RESTART
            if value & chip.RESTART and not (value & chip.SLEEP):
                restart = 0  # writing 1 clears it and restarts the PWM channels
            self.regs[chip.MODE1] = new | restart
            return
        if chip.ALL_LED_ON_L <= register <= chip.ALL_LED_ON_L + 3:
            self.regs[register] = value
            offset = register - chip.ALL_LED_ON_L
            for ch in range(16):
                self.regs[chip.channel_register(ch) + offset] = value
            return
        if 0xFB < register < chip.PRESCALE or register == 0xFF:
            return  # reserved / test mode: ignored
        self.regs[register] = value

    def next_register(self, register: int) -> int:
        if not self.regs[chip.MODE1] & chip.AI:
            return register
        return (register + 1) & 0xFF

    def _any_running(self) -> bool:
        return any(
            not (self.regs[chip.channel_register(ch) + 3] & chip.FULL_BIT) for ch in range(16)
        )

    @property
    def period_us(self) -> float:
        return chip.period_us(self.regs[chip.PRESCALE], self.oscillator_hz)

    def pulse_us(self, channel: int) -> float:
        base = chip.channel_register(channel)
        return chip.decode_channel(list(self.regs[base : base + 4]), self.period_us)

    def output_us(self, channel: int) -> float:
        """What the pin actually produces: nothing while the chip sleeps."""
        return 0.0 if self.sleeping else self.pulse_us(channel)


# The write log keeps the newest LOG_KEEP writes at least and at most twice as many: a
# simulator daemon left running for days writes a pulse or two every frame.
LOG_KEEP = 100_000


class FakeBus:
    """Implements smbus2's methods. Devices answer only at their addresses."""

    def __init__(
        self, addresses=(chip.DEFAULT_ADDRESS,), oscillator_hz: float = chip.DEFAULT_OSCILLATOR_HZ
    ):
        self.devices = {a: FakePCA9685(oscillator_hz) for a in addresses}
        self.log: list[Write] = []
        self.reads = 0
        self.closed = False
        self._lock = threading.Lock()
        self._fail_next: list[OSError] = []
        self._fail_always: OSError | None = None
        self._listeners: list[Callable[[Write], None]] = []

    # -- fault injection --
    def fail_next(self, count: int = 1, exc: OSError | None = None) -> None:
        """The next `count` calls raise OSError (EIO by default)."""
        with self._lock:
            for _ in range(count):
                self._fail_next.append(exc or OSError(errno.EIO, "Input/output error (injected)"))

    def fail_always(self, exc: OSError | None = None) -> None:
        """Every call raises until `heal()`: a cable pulled out mid-drive."""
        with self._lock:
            self._fail_always = exc or OSError(errno.EREMOTEIO, "Remote I/O error (injected)")

    def heal(self) -> None:
        with self._lock:
            self._fail_always = None
            self._fail_next.clear()

    def _log(self, w: Write) -> None:
        """Appends to the log (under the lock), dropping the oldest half past 2 * LOG_KEEP."""
        self.log.append(w)
        if len(self.log) > 2 * LOG_KEEP:
            del self.log[: len(self.log) - LOG_KEEP]

    def on_write(self, callback) -> None:
        """callback(Write) after every successful write, from the writer's thread."""
        self._listeners.append(callback)

    # -- smbus2 API --
    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        with self._lock:
            dev = self._device(i2c_addr)
            dev.write(register, value)
            w = Write(time.perf_counter(), i2c_addr, register, (value & 0xFF,))
            self._log(w)
        self._notify(w)

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        with self._lock:
            dev = self._device(i2c_addr)
            self.reads += 1
            return dev.regs[register & 0xFF]

    def write_i2c_block_data(self, i2c_addr: int, register: int, data) -> None:
        data = [int(b) & 0xFF for b in data]
        if len(data) > SMBUS_BLOCK_MAX:
            raise ValueError(f"Data length cannot exceed {SMBUS_BLOCK_MAX} bytes")
        with self._lock:
            dev = self._device(i2c_addr)
            reg = register & 0xFF
            for b in data:
                dev.write(reg, b)
                reg = dev.next_register(reg)
            w = Write(time.perf_counter(), i2c_addr, register, tuple(data))
            self._log(w)
        self._notify(w)

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        with self._lock:
            dev = self._device(i2c_addr)
            self.reads += 1
            out, reg = [], register & 0xFF
            for _ in range(length):
                out.append(dev.regs[reg])
                reg = dev.next_register(reg)
            return out

    def close(self) -> None:
        self.closed = True

    def _device(self, address: int) -> FakePCA9685:
        if self._fail_always is not None:
            raise self._fail_always
        if self._fail_next:
            raise self._fail_next.pop(0)
        dev = self.devices.get(address)
        if dev is None:
            raise OSError(errno.EREMOTEIO, f"Remote I/O error: no device at 0x{address:02x}")
        return dev

    def _notify(self, w: Write) -> None:
        for cb in self._listeners:
            cb(w)


# -- helpers for tests and the simulator: registers back to microseconds --


def pulse_us(bus: FakeBus, channel: int, address: int = chip.DEFAULT_ADDRESS) -> float:
    """The pulse width a channel's registers hold, in microseconds (0 when full off)."""
    with bus._lock:
        return bus.devices[address].pulse_us(channel)


def output_us(bus: FakeBus, channel: int, address: int = chip.DEFAULT_ADDRESS) -> float:
    """The pulse the pin produces: 0 while the chip sleeps. The simulator reads this."""
    with bus._lock:
        return bus.devices[address].output_us(channel)


def channel_writes(bus: FakeBus, channel: int, address: int = chip.DEFAULT_ADDRESS) -> list[float]:
    """Every pulse written to one channel by 4-byte block writes, in order, in microseconds."""
    dev = bus.devices[address]
    base = chip.channel_register(channel)
    out = []
    for w in list(bus.log):
        if w.address == address and w.register == base and len(w.data) == 4:
            out.append(chip.decode_channel(list(w.data), dev.period_us))
    return out
