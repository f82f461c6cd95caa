"""Steering servo and ESC: values in [-1, 1] to calibrated pulse widths; the one way to neutral.

The mapping is piecewise linear through three calibrated points, so centre and
neutral are exact whatever the servo's asymmetry. -1 is full left / full reverse.

`Outputs` is the chip with its two channels, and `Outputs.write_neutral` is how
everything stops the car: the daemon's wheels, `rolle calibrate`, `rolle neutral`
and the simulator's set-up. Throttle first, then steering.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Protocol

from rolle.config import SteeringConfig, ThrottleConfig
from rolle.hw.pca9685 import PCA9685

SAFE_ATTEMPTS = 3  # a safe stop's tries, each after the driver's own retry
RETRY_S = 0.05  # between them: a glitching bus gets a moment


def clamp(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"actuator value must be finite, got {value!r}")
    return max(-1.0, min(1.0, float(value)))


def three_point(value: float, low_us: float, mid_us: float, high_us: float) -> float:
    """-1 -> low, 0 -> mid, +1 -> high, linear on each side."""
    v = clamp(value)
    if v >= 0:
        return mid_us + v * (high_us - mid_us)
    return mid_us + v * (mid_us - low_us)


class Steering:
    def __init__(self, pwm: PCA9685, cfg: SteeringConfig) -> None:
        self.pwm, self.cfg = pwm, cfg
        self.value = 0.0
        self.pulse_us: float | None = None  # the last pulse written, None before the first

    def pulse_for(self, value: float) -> float:
        v = -clamp(value) if self.cfg.invert else clamp(value)
        return three_point(v, self.cfg.left_us, self.cfg.center_us, self.cfg.right_us)

    def set(self, value: float) -> float:
        us = self.pulse_for(value)
        self.pwm.set_pulse_us(self.cfg.channel, us)
        self.value, self.pulse_us = clamp(value), us
        return us

    def center(self) -> None:
        self.set(0.0)

    def neutral(self) -> None:
        """Centred: the steering's neutral."""
        self.center()


class Throttle:
    def __init__(self, pwm: PCA9685, cfg: ThrottleConfig) -> None:
        self.pwm, self.cfg = pwm, cfg
        self.value = 0.0
        self.pulse_us: float | None = None

    def limited(self, value: float) -> float:
        v = clamp(value)
        return v * self.cfg.max_forward if v >= 0 else v * self.cfg.max_reverse

    def pulse_for(self, value: float) -> float:
        v = self.limited(value)
        if self.cfg.invert:
            v = -v
        return three_point(v, self.cfg.reverse_us, self.cfg.neutral_us, self.cfg.forward_us)

    def set(self, value: float) -> float:
        us = self.pulse_for(value)
        self.pwm.set_pulse_us(self.cfg.channel, us)
        self.value, self.pulse_us = clamp(value), us
        return us

    def neutral_pulse_us(self) -> float:
        """The failsafe's pulse: neutral_us, never outside the calibrated reverse..forward range.

        A validated config already keeps it there; this holds for any ThrottleConfig,
        so no failsafe or arming can write a pulse the calibration never allowed.
        """
        c = self.cfg
        low, high = sorted((c.reverse_us, c.forward_us))
        return min(high, max(low, c.neutral_us))

    def neutral(self) -> None:
        # Record neutral first: even if the write fails, nobody may believe we are driving.
        self.value = 0.0
        us = self.neutral_pulse_us()
        self.pwm.set_pulse_us(self.cfg.channel, us)
        self.pulse_us = us


class Channel(Protocol):
    """An output that knows its safe pulse: `Throttle` (neutral), `Steering` (centred),
    or `rolle calibrate`'s raw channels."""

    def neutral(self) -> None: ...


class Outputs:
    """The PCA9685 and the car's two channels."""

    def __init__(self, pwm: PCA9685, steering: Channel, throttle: Channel) -> None:
        self.pwm, self.steering, self.throttle = pwm, steering, throttle

    def ensure_awake(self) -> int:
        """Starts the chip if it is not running (power lost, reset, asleep); MODE1 then."""
        return self.pwm.ensure_awake()

    def write_neutral(
        self,
        attempts: int = SAFE_ATTEMPTS,
        *,
        wake: bool = False,
        on_error: Callable[[int, OSError], None] | None = None,
    ) -> None:
        """Neutral throttle, then centred steering (after `ensure_awake` if `wake`).

        The whole is tried up to `attempts` times; `on_error(attempt, exc)` hears each
        failure, and the last one is raised.
        """
        for attempt in range(1, attempts + 1):
            try:
                if wake:
                    self.ensure_awake()
                self.throttle.neutral()  # throttle first: it is the one that matters
                self.steering.neutral()
                return
            except OSError as exc:
                if on_error is not None:
                    on_error(attempt, exc)
                if attempt == attempts:
                    raise
                time.sleep(RETRY_S)
