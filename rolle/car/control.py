"""The control core: every rule that decides throttle, steering or neutral, in one room.

The drive path, end to end. A front-end's message (a websocket `drive`, a serial Pilot
line, an MQTT topic) is parsed by its adapter (rolle/server.py, rolle/pilot/,
rolle/mqtt.py) into a call on its link's `Session` (rolle/car/session.py). The session
hands the call to the car's facade (rolle/car/api.py: models, runs, telemetry, laps),
which asks this core. The core checks the lease (one pilot at a time), the latch (no
driving after a stop until the throttle is centred), the mode and a takeover, and then
writes the wheels (rolle/car/wheels.py), which turn the values into calibrated pulses
(rolle/hw/actuators.py) and write them to the PCA9685 (rolle/hw/pca9685.py) over I2C.
The model's steps (`autonomous_step`) and the watchdogs (`expire`, `check_alive`)
arrive the same way from the daemon's tasks. Every stop, failsafe and fault is one
`halt`, and every way to neutral is hw's `Outputs.write_neutral`: throttle first.

The core is a plain state machine. It runs no loop and sets no timer: time comes from
the injected `clock`, and whoever runs it (the facade) calls `expire` when the
`lease_deadline` it was told of has passed, and `check_alive` a few times per frame
period. So every rule is tested without an event loop (tests/test_control.py).

Rules it keeps for all front-ends alike:

- One pilot at a time: the first session that sends a control message holds the lease
  until it goes silent for `command_timeout_s`, releases, or its link drops.
- Only `drive` keeps a manual car's throttle alive; in autonomous mode `drive` or
  `heartbeat` (the dead-man signal).
- Stop is honoured from anyone, at once. After a stop or any failsafe the throttle is
  latched neutral until the pilot centres it (a `drive` with throttle 0).
- In autonomous mode a `drive` with `takeover` steers for as long as such messages
  arrive (each takeover is one intervention); without it the model drives.
- An autonomous car needs fresh frames and a model that keeps steering, else it stops.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

from rolle.car import codes
from rolle.car.autonomy import AutonomyCounter
from rolle.car.codes import Refused
from rolle.car.throttle import model_throttle
from rolle.car.wheels import Wheels
from rolle.config import Config
from rolle.hw.actuators import Steering, Throttle
from rolle.hw.pca9685 import PCA9685

log = logging.getLogger("rolle.car")

MANUAL, AUTONOMOUS = "manual", "autonomous"
MODES = (MANUAL, AUTONOMOUS)


class BusFault(RuntimeError):
    """The I2C bus failed twice in a row: the car is stopped and the daemon should exit."""


def command_value(name: str, value: Any) -> float:
    """A command value: a real, finite number (not a bool, string, NaN or infinity), in [-1, 1]."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not _finite(value):
        raise Refused(codes.BAD_MESSAGE, f"'{name}' must be a finite number")
    return max(-1.0, min(1.0, float(value)))


def _finite(value: int | float) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a float
        return False


def frame_timeout_s(fps: float) -> float:
    """How long an autonomous car may go without a frame, or without the model steering."""
    return max(0.25, 4.0 / fps)


def _ignore(*_args: object) -> None:
    pass


class Control:
    """The car's lease, latch, mode, takeover, watchdogs and wheels.

    `notice(msg)` hears every notice (control, mode, failsafe, fault, session);
    `lease_changed(deadline)` hears each new lease deadline (None: no deadline);
    `session_ended(summary)` hears each autonomous session that ends; `fatal(exc)` hears
    a bus fault the daemon must exit on (`[hw] on_bus_error = "exit"`).
    """

    def __init__(
        self,
        cfg: Config,
        pwm: PCA9685,
        steering: Steering,
        throttle: Throttle,
        *,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
        notice: Callable[[dict], None] = _ignore,
        lease_changed: Callable[[float | None], None] = _ignore,
        session_ended: Callable[[dict], None] = _ignore,
        fatal: Callable[[BaseException], None] = _ignore,
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.notice, self.lease_changed = notice, lease_changed
        self.session_ended, self.fatal = session_ended, fatal
        self.wheels = Wheels(pwm, steering, throttle, self._bus_failed, self._bus_recovered)
        self.autonomy = AutonomyCounter(clock=clock, wall=wall)
        self.mode = MANUAL
        self.latched = False
        self.holder: str | None = None  # the session that holds the lease
        self.lease_deadline: float | None = None
        self.autopilot_throttle = cfg.autopilot.throttle
        self._latch_told = False
        now = clock()
        self._frame_at = now
        self._model_at = now  # when the model last steered (or was given the wheel)
        self._ramp = (0.0, now)  # a predicted throttle's last value and when

    # -- the lease --

    def claim(self, session_id: str) -> None:
        """The lease for `session_id`; refused (`another_pilot`) while another holds it."""
        if self.holder is None:
            self.holder = session_id
            self._kick()
            log.info("%s takes control", session_id)
            self.notice({"type": "control", "pilot": session_id})
        elif self.holder != session_id:
            raise Refused(
                codes.ANOTHER_PILOT, "another pilot holds control; this connection can only watch"
            )

    def _kick(self) -> None:
        self.lease_deadline = self.clock() + self.cfg.failsafe.command_timeout_s
        self.lease_changed(self.lease_deadline)

    def _end_lease(self) -> str | None:
        holder, self.holder = self.holder, None
        self.lease_deadline = None
        self.lease_changed(None)
        return holder

    def expire(self) -> None:
        """The lease's watchdog: a pilot silent for `command_timeout_s` is stopped."""
        if self.holder is None or self.lease_deadline is None:
            return
        if self.clock() < self.lease_deadline:
            self.lease_changed(self.lease_deadline)  # woken early: wait on
            return
        timeout = self.cfg.failsafe.command_timeout_s
        self.halt(
            codes.NO_COMMAND,
            f"no command from the pilot for {timeout:g} s: throttle neutral",
            release=True,
        )

    def release(self, session_id: str, code: str, text: str) -> None:
        """A link gone or giving up control: neutral at once if it held control."""
        if self.holder == session_id:
            self.halt(code, f"{text}: throttle neutral", release=True)

    # -- the one halt --

    def halt(self, code: str, reason: str, *, release: bool, write: bool = True) -> None:
        """Every stop, failsafe and fault: manual mode, neutral, the throttle latched,
        everyone told. `write=False` when the wheels already failed to write."""
        was = self.mode
        self.mode = MANUAL
        self._end_autonomy()
        if write:
            self.wheels.neutral()
        self.latched, self._latch_told = True, False
        if release and self.holder is not None:
            log.info("%s releases control", self._end_lease())
        if code in (codes.STOP_PRESSED, codes.SHUTDOWN):
            log.info("stopped: %s", reason)
        else:
            log.warning("failsafe: %s", reason)
        self.notice({"type": "failsafe", "code": code, "reason": reason})
        if release:
            self.notice({"type": "control", "pilot": self.holder})
        if was != self.mode:
            self.notice({"type": "mode", "mode": self.mode})

    def stop(self, text: str = "stop pressed") -> None:
        """Emergency stop: honoured from anyone, at once. It takes no control."""
        self.halt(codes.STOP_PRESSED, text, release=False)

    def shutting_down(self) -> None:
        self.halt(codes.SHUTDOWN, "the daemon is stopping", release=True)

    def safe_stop(self) -> None:
        """The last writes of every exit path: no lease timer, manual, neutral pulses."""
        self.lease_deadline = None
        self.lease_changed(None)
        self.mode = MANUAL
        self.autonomy.end()
        self.wheels.safe_stop()

    def _end_autonomy(self) -> None:
        summary = self.autonomy.end()
        if summary is None:
            return
        log.info(
            "autonomous session: %.1f s, %d interventions, autonomy %.1f%%",
            summary["autonomous_s"],
            summary["interventions"],
            summary["autonomy"],
        )
        self.notice({"type": "session", **summary})
        self.session_ended(summary)

    # -- a pilot's messages --

    def drive(self, session_id: str, steering: Any, throttle: Any, takeover: bool = False) -> None:
        steering = command_value("steering", steering)
        throttle = command_value("throttle", throttle)
        self.claim(session_id)
        self._kick()
        if self.wheels.fault and self.cfg.hw.on_bus_error == "exit":
            return
        if self.latched:
            if throttle != 0.0:
                # The wheels still steer; the throttle stays neutral until it is centred.
                self.wheels.steer(steering)
                if not self._latch_told:  # once per latch
                    self._latch_told = True
                    raise Refused(
                        codes.STOP_LATCHED,
                        "the car was stopped: centre the throttle (let go of the controls) to drive again",
                    )
                return
            self.latched = False
        if self.mode == MANUAL:
            self.wheels.write(steering, throttle)
            return
        if takeover:
            if self.autonomy.takeover(True):
                current = self.autonomy.current
                log.info("takeover %d by %s", current.interventions if current else 0, session_id)
            self.wheels.write(steering, throttle)
        elif self.autonomy.taking_over:
            self.autonomy.takeover(False)
            self._model_has_wheel()  # the model steers again from the next frame

    def heartbeat(self, session_id: str) -> None:
        self.claim(session_id)
        if self.mode == AUTONOMOUS:  # in manual mode only drive keeps the throttle alive
            self._kick()
            if self.autonomy.taking_over:  # hands off the wheel: the model steers again
                self.autonomy.takeover(False)
                self._model_has_wheel()

    def set_mode(self, session_id: str, mode: Any, *, model_loaded: bool) -> None:
        if mode not in MODES:
            raise Refused(codes.BAD_MESSAGE, f"mode must be 'manual' or 'autonomous', got {mode!r}")
        self.claim(session_id)
        if mode == AUTONOMOUS:
            if not model_loaded:
                raise Refused(
                    codes.NO_MODEL,
                    "no model loaded: upload or activate a model before switching to autonomous",
                )
            if self.latched:
                raise Refused(
                    codes.STOP_LATCHED,
                    "the car was stopped: centre the throttle before switching to autonomous",
                )
        if mode == self.mode:
            return
        self.mode = mode
        if mode == AUTONOMOUS:
            self.autonomy.start()
            self._model_has_wheel()
        else:
            self._end_autonomy()
            self.wheels.neutral()
        log.info("mode %s (%s)", mode, session_id)
        self.notice({"type": "mode", "mode": mode})

    def set_autopilot_throttle(self, session_id: str, value: Any) -> None:
        value = command_value("throttle", value)
        self.claim(session_id)
        self.autopilot_throttle = value

    def calibrate(self, session_id: str, new: Config) -> None:
        """New pulse points (`new`, a checked config), applied at once to the wheels."""
        if self.mode == AUTONOMOUS:
            raise Refused(codes.CALIBRATING, "calibrate in manual mode: the model is driving")
        self.claim(session_id)
        self.cfg = new
        w = self.wheels
        w.steering.cfg, w.throttle.cfg = new.steering, new.throttle
        # Re-write the values in force through the new calibration, so the wheels show it now.
        w.write(*w.values)

    # -- the model --

    def _model_has_wheel(self) -> None:
        now = self.clock()
        self._model_at = now
        self._ramp = (max(0.0, self.wheels.throttle.value), now)

    def model_given(self) -> None:
        """A model was activated: it gets a full timeout to steer."""
        self._model_at = self.clock()

    def model_may_steer(self) -> bool:
        """True when a model's answer would reach the wheels now."""
        return self.mode == AUTONOMOUS and self.holder is not None and not self.autonomy.taking_over

    def autonomous_throttle(self, predicted: float | None) -> float:
        """The throttle an autonomous step writes, for the model's predicted throttle.

        None (a steering-only model): `autopilot_throttle`, constant, as in the paper.
        A number: clipped to [0, cap], cap = `autopilot_throttle` (the wheels further
        bound it by `[throttle] max_forward`); it rises no faster than
        `[autopilot] throttle_rise_per_s` since the last step and falls at once. The
        caller has checked that `predicted` is finite (`autonomous_step` does).
        """
        if predicted is None:
            return self.autopilot_throttle
        now = self.clock()
        last, at = self._ramp
        value = model_throttle(  # the rule, shared with the simulator's eval
            predicted,
            previous=last,
            dt_s=now - at,
            cap=self.autopilot_throttle,
            rise_per_s=self.cfg.autopilot.throttle_rise_per_s,
        )
        self._ramp = (value, now)
        return value

    def autonomous_step(self, steering: float, throttle: float | None = None) -> bool:
        """The model's answer for a frame: `steering` in [-1, 1], and its predicted
        `throttle` or None (steering-only models drive at `autopilot_throttle`).

        True when the wheels were written. A non-finite value is the model's fault: in
        autonomous mode the car halts (`model_failed`), as for NaN steering.
        """
        for name, value in (("steering", steering), ("throttle", throttle)):
            if value is not None and not _finite(value):
                self.model_failed(codes.MODEL_FAILED, f"model returned {name} {value}")
                return False
        if not self.model_may_steer():
            return False
        steering = max(-1.0, min(1.0, float(steering)))
        if not self.wheels.write(steering, self.autonomous_throttle(throttle)):
            return False
        self._model_at = self.clock()
        return True

    def model_failed(self, code: str, error: object) -> None:
        reason = f"the model failed ({error}): throttle neutral, manual mode"
        log.error(reason)
        if self.mode == AUTONOMOUS:
            self.halt(code, reason, release=False)
        else:
            self.notice({"type": "fault", "code": code, "error": reason})

    # -- the watchdogs --

    def frame_captured(self) -> float:
        """The camera delivered a frame; returns the time it was seen."""
        self._frame_at = now = self.clock()
        return now

    def check_alive(self) -> None:
        """Autonomous mode needs fresh frames and a model that keeps steering; else halt.

        A model gets as long as a pilot does (`command_timeout_s`): the car never drives
        on a stale command, human or model, for longer than that.
        """
        if self.mode != AUTONOMOUS:
            return
        now = self.clock()
        frames = frame_timeout_s(self.cfg.camera.fps)
        steering = max(frames, self.cfg.failsafe.command_timeout_s)
        if now - self._frame_at > frames:
            self.halt(
                codes.CAMERA_FAILED,
                f"camera failed (no frame for {now - self._frame_at:.2f} s): throttle neutral, manual mode",
                release=False,
            )
        elif not self.autonomy.taking_over and now - self._model_at > steering:
            self.halt(
                codes.MODEL_STALLED,
                f"the model has not steered for {now - self._model_at:.2f} s: throttle neutral, manual mode",
                release=False,
            )

    def camera_failed(self, exc: BaseException) -> None:
        reason = f"camera failed ({exc}): throttle neutral, manual mode"
        if self.mode == AUTONOMOUS:
            self.halt(codes.CAMERA_FAILED, reason, release=False)
        else:
            self.notice({"type": "fault", "code": codes.CAMERA_FAILED, "error": reason})

    # -- the bus --

    def arm(self) -> None:
        self.wheels.arm()

    def check_bus(self) -> None:
        self.wheels.check_bus(retry=self.cfg.hw.on_bus_error == "retry")

    def _bus_failed(self, exc: OSError) -> None:
        message = self.wheels.fault or f"I2C error talking to the PCA9685: {exc}"
        self.notice({"type": "fault", "code": codes.BUS_FAULT, "error": message})
        # The wheels have tried neutral already: the halt writes nothing more.
        self.halt(codes.BUS_FAULT, message, release=True, write=False)
        if self.cfg.hw.on_bus_error == "exit":
            self.fatal(BusFault(message))

    def _bus_recovered(self) -> None:
        self.notice({"type": "fault", "code": codes.BUS_FAULT, "error": None})
