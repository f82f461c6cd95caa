"""The one path to the actuators: every pulse the car writes goes through `Wheels`.

It knows nothing of pilots or modes. It writes, reports a failed write once (the
driver already retried), and on every exit path leaves neutral pulses as the last
writes. Runs on the event loop thread (the bus writes take well under a millisecond).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from rolle.hw.actuators import SAFE_ATTEMPTS, Outputs, Steering, Throttle
from rolle.hw.pca9685 import PCA9685, needs_init

log = logging.getLogger("rolle.car")


class Wheels:
    def __init__(
        self,
        pwm: PCA9685,
        steering: Steering,
        throttle: Throttle,
        on_fault: Callable[[OSError], None],
        on_recovered: Callable[[], None],
    ) -> None:
        self.pwm, self.steering, self.throttle = pwm, steering, throttle
        self.outputs = Outputs(pwm, steering, throttle)
        self.on_fault, self.on_recovered = on_fault, on_recovered
        self.fault: str | None = None

    @property
    def values(self) -> tuple[float, float]:
        """(steering, throttle) in force."""
        return self.steering.value, self.throttle.value

    @property
    def pulses(self) -> dict:
        """The pulses last written (no bus read)."""
        return {
            "steering_us": _us(self.steering.pulse_us),
            "throttle_us": _us(self.throttle.pulse_us),
        }

    def read_back(self) -> dict:
        """The pulses the chip holds, read over the bus."""
        try:
            return {
                "steering_us": round(self.pwm.pulse_us(self.steering.cfg.channel), 1),
                "throttle_us": round(self.pwm.pulse_us(self.throttle.cfg.channel), 1),
            }
        except OSError:
            return {"steering_us": None, "throttle_us": None}

    def write(self, steering: float, throttle: float) -> bool:
        """Steering and throttle to the chip. False (and the fault reported) on a bus error."""
        return self._do(lambda: (self.steering.set(steering), self.throttle.set(throttle)))

    def steer(self, steering: float) -> bool:
        return self._do(lambda: self.steering.set(steering))

    def neutral(self) -> bool:
        """Throttle first: it is the one that matters."""
        return self._do(self._neutral)

    def _neutral(self) -> None:
        self.outputs.write_neutral(1)

    def arm(self) -> None:
        """Start the chip, then neutral before anything else (the ESC arms on it)."""
        self.pwm.init()
        self._neutral()

    def safe_stop(self) -> None:
        """The last writes of every exit path: neutral pulses, tried SAFE_ATTEMPTS times."""

        def failed(attempt: int, exc: OSError) -> None:
            log.error("could not write neutral pulses (attempt %d): %s", attempt, exc)

        try:
            self.outputs.write_neutral(SAFE_ATTEMPTS, on_error=failed)
        except OSError:
            pass  # logged above; nothing more can be written

    def check_bus(self, retry: bool) -> None:
        """Reads MODE1: a bus or chip lost while nobody drives is found before the next command."""
        try:
            mode1 = self.pwm.probe()
        except OSError as exc:
            if not self.fault:
                self._failed(exc)
            return
        if needs_init(mode1) and not self.fault:
            # The chip lost power or was reset: its outputs are off. Wake it, back at neutral.
            self._failed(OSError("the PCA9685 is asleep (power loss or reset?)"))
            self._do(lambda: self.outputs.write_neutral(1, wake=True))
        elif self.fault and retry:
            self.neutral()

    def _do(self, action: Callable[[], object]) -> bool:
        try:
            action()
        except OSError as exc:
            self._failed(exc)
            return False
        if self.fault:
            self.fault = None
            self.on_recovered()
        return True

    def _failed(self, exc: OSError) -> None:
        self.fault = f"I2C error talking to the PCA9685: {exc}"
        log.error("%s; stopping the car", self.fault)
        try:
            self._neutral()
        except OSError:
            pass  # the bus is gone; nothing more can be written
        self.on_fault(exc)


def _us(value: float | None) -> float | None:
    return None if value is None else round(value, 1)
