"""A link's handle on the car: what one front-end connection (a websocket, the serial
Pilot, the MQTT bridge) may ask. The car decides; every refusal is a `Refused`."""

from __future__ import annotations

from rolle.car import codes


class Session:
    """One link's handle on the car (a websocket, the serial Pilot, the MQTT bridge)."""

    def __init__(self, car, session_id: str) -> None:  # car: rolle.car.api.Car
        self._car = car
        self.id = session_id

    def drive(self, steering: float, throttle: float, takeover: bool = False) -> None:
        self._car._drive(self.id, steering, throttle, takeover)

    def heartbeat(self) -> None:
        self._car._heartbeat(self.id)

    def set_mode(self, mode: str) -> None:
        self._car._set_mode(self.id, mode)

    def record(self, on: bool) -> None:
        self._car._record(self.id, on)

    def set_autopilot_throttle(self, value: float) -> None:
        self._car._set_autopilot_throttle(self.id, value)

    def mark_lap(self) -> None:
        self._car._mark_lap(self.id)

    def reset_sim(self) -> None:
        self._car._reset_sim(self.id)

    def calibrate(
        self, steering: dict | None, throttle: dict | None, confirm_throttle: bool = False
    ) -> dict:
        return self._car._calibrate(self.id, steering, throttle, confirm_throttle)

    async def save_calibration(self) -> str:
        return await self._car._save_calibration(self.id)

    async def activate_model(self, name: str) -> None:
        self._car._claim(self.id)
        await self._car.activate_model(name)

    def stop(self, text: str = "stop pressed") -> None:
        self._car.stop(self.id, text)

    def release(self, code: str, text: str) -> None:
        """The link is gone or gave up control: neutral at once if it held control."""
        self._car._release(self.id, code, text)

    def close(self, code: str = codes.PILOT_DISCONNECTED, text: str = "pilot disconnected") -> None:
        self.release(code, text)
        self._car.disconnect(self.id)

    @property
    def control(self) -> str:
        holder = self._car.holder
        return "none" if holder is None else ("you" if holder == self.id else "other")
