"""The car API: everything a front-end may ask of the running car, and nothing more.

The websocket server, the serial Pilot and the MQTT bridge are adapters over this one
interface. Each link opens a `Session`; a session asks, the car decides. Every refusal
is a `Refused` with a stable code, every notice carries one, and whatever goes wrong
the answer is neutral throttle.

Rules the car keeps for all front-ends alike:

- One pilot at a time: the first session that sends a control message holds the
  lease until it goes silent for `command_timeout_s`, releases or its link drops.
- The watchdog is a timer, not a frame tick. Only `drive` keeps a manual car's
  throttle alive; in autonomous mode `drive` or `heartbeat` (the dead-man signal).
- Stop is honoured from anyone, at once. After a Stop or any failsafe the throttle is
  latched neutral until the pilot centres it (a `drive` with throttle 0), so a stale
  command or a held key never resumes driving by itself.
- In autonomous mode a `drive` with `takeover` steers the car for as long as such
  messages arrive (each takeover counts as one intervention); without it the model drives.

Everything here runs on the event loop's thread.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rolle import __version__
from rolle.car import calibration, codes
from rolle.car.autonomy import AutonomyCounter, LapTimer
from rolle.car.autopilot import Autopilot, ModelReplaced, ModelStalled
from rolle.car.codes import Refused
from rolle.car.lease import Lease
from rolle.car.session import Session
from rolle.car.throttle import model_throttle
from rolle.car.wheels import Wheels
from rolle.config import Config
from rolle.errors import UserError
from rolle.hw.actuators import Steering, Throttle
from rolle.hw.camera import Frame
from rolle.hw.pca9685 import PCA9685
from rolle.mailbox import Latest

log = logging.getLogger("rolle.car")

MODES = ("manual", "autonomous")


class BusFault(RuntimeError):
    """The I2C bus failed twice in a row: the car is stopped and the daemon should exit."""


def command_value(name: str, value: Any) -> float:
    """A command value: a real, finite number (not a bool, string, NaN or infinity)."""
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


class FpsMeter:
    def __init__(self, window_s: float = 1.0) -> None:
        self.window_s = window_s
        self._times: collections.deque[float] = collections.deque()

    def tick(self, t: float) -> None:
        self._times.append(t)
        self._trim(t)

    def fps(self, now: float) -> float:
        self._trim(now)
        return float(len(self._times)) / self.window_s

    def _trim(self, now: float) -> None:
        while self._times and self._times[0] < now - self.window_s:
            self._times.popleft()


class Car:
    """The running car: its wheels, mode, pilot lease, autopilot, recording and telemetry."""

    def __init__(
        self,
        cfg: Config,
        pwm: PCA9685,
        steering: Steering,
        throttle: Throttle,
        *,
        models,  # rolle.modelstore.ModelStore
        runs,  # rolle.car.runs.Runs
        sim=None,  # the simulator (state, map_png, map_transform, reset) or None
        config_file: Path | None = None,
    ) -> None:
        self.cfg = cfg
        self.models = models
        self.runs = runs
        self.sim = sim
        self.config_file = config_file
        self.wheels = Wheels(pwm, steering, throttle, self._bus_failed, self._bus_recovered)
        self.autopilot = Autopilot()
        self.autopilot_throttle = cfg.autopilot.throttle
        self.predicted_throttle: float | None = None  # the model's last, as it answered
        self._model_drove: tuple[float, float] | None = None  # (throttle, monotonic time)
        self.mode = "manual"
        self.lease = Lease(cfg.failsafe.command_timeout_s, self._timed_out)
        self.latched = False
        self.recorder = None  # rolle.recording.Recorder, bound by the daemon
        self.autonomy = AutonomyCounter()
        self.laps = LapTimer()
        self.links: dict[str, dict] = {}  # link state by name ("mqtt"), shown on the page
        self.telemetry: Latest[dict] = Latest()
        self.view: Latest[tuple[bytes | None, dict]] = Latest()  # JPEG + telemetry, for viewers
        self.viewers = 0  # adapters count their viewers; JPEGs are encoded only while > 0
        self.camera_fps = FpsMeter()
        self.fatal: asyncio.Future | None = None  # set when the daemon must exit non-zero
        self._sessions: dict[str, Session] = {}
        self._listeners: list[Callable[[dict], None]] = []
        self._latch_told = False
        self._frame_at = time.monotonic()
        self._model_at = time.monotonic()  # when the model last steered (or was given the wheel)
        self._sim_lap: dict | None = None
        self._next_id = 0

    # -- links --

    def connect(self, kind: str, name: str = "") -> Session:
        self._next_id += 1
        session_id = f"{kind}-{self._next_id}" if not name else f"{kind}:{name}"
        if session_id in self._sessions:
            session_id = f"{session_id}#{self._next_id}"
        session = Session(self, session_id)
        self._sessions[session_id] = session
        return session

    def subscribe(self, listener: Callable[[dict], None]) -> Callable[[], None]:
        """Notices (control, mode, failsafe, fault, recording, model, ...) for `listener`."""
        self._listeners.append(listener)
        return lambda: self._listeners.remove(listener) if listener in self._listeners else None

    def notice(self, msg: dict) -> None:
        """Tell every listener; a listener's failure is logged, never the car's."""
        for listener in list(self._listeners):
            try:
                listener(msg)
            except Exception:
                log.exception("a notice listener failed")

    def set_link(self, name: str, state: dict | None) -> None:
        if state is None:
            self.links.pop(name, None)
        else:
            self.links[name] = state

    # -- start and stop (the daemon) --

    def bind(self, loop: asyncio.AbstractEventLoop, recorder) -> None:
        self.fatal = loop.create_future()
        self.recorder = recorder

    def arm(self) -> None:
        self.wheels.arm()

    def shutting_down(self) -> None:
        """The daemon is stopping: neutral now, and every front-end told while it can still hear."""
        self._halt(codes.SHUTDOWN, "the daemon is stopping", release=True)

    def safe_stop(self) -> None:
        """The last writes of every exit path."""
        self.lease.cancel()
        self.mode = "manual"
        self.autonomy.end()
        self.wheels.safe_stop()

    def close(self) -> None:
        self.autopilot.close()

    # -- the lease and the watchdog --

    @property
    def holder(self) -> str | None:
        """The session that holds control, or None."""
        return self.lease.holder

    def _claim(self, session_id: str) -> None:
        if self.lease.claim(session_id):
            log.info("%s takes control", session_id)
            self.notice({"type": "control", "pilot": session_id})

    def _timed_out(self) -> None:
        timeout = self.cfg.failsafe.command_timeout_s
        self._halt(
            codes.NO_COMMAND,
            f"no command from the pilot for {timeout:g} s: throttle neutral",
            release=True,
        )

    def _release(self, session_id: str, code: str, text: str) -> None:
        if self.holder != session_id:
            return
        self._halt(code, f"{text}: throttle neutral", release=True)

    def _halt(self, code: str, reason: str, *, release: bool) -> None:
        """Every stop and failsafe: manual mode, neutral, the throttle latched, everyone told."""
        was = self.mode
        self.mode = "manual"
        self._end_session()
        self.wheels.neutral()
        self.latched, self._latch_told = True, False
        if release and self.holder is not None:
            log.info("%s releases control", self.lease.end())
        if code in (codes.STOP_PRESSED, codes.SHUTDOWN):
            log.info("stopped: %s", reason)
        else:
            log.warning("failsafe: %s", reason)
        self.notice({"type": "failsafe", "code": code, "reason": reason})
        if release:
            self.notice({"type": "control", "pilot": self.holder})
        if was != self.mode:
            self.notice({"type": "mode", "mode": self.mode})

    # -- control messages --

    def _drive(self, session_id: str, steering: float, throttle: float, takeover: bool) -> None:
        steering = command_value("steering", steering)
        throttle = command_value("throttle", throttle)
        self._claim(session_id)
        self.lease.kick()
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
        if self.mode == "manual":
            self.wheels.write(steering, throttle)
            return
        if takeover:
            if self.autonomy.takeover(True):
                log.info("takeover %d by %s", self.autonomy.current.interventions, session_id)
            self.wheels.write(steering, throttle)
        elif self.autonomy.taking_over:
            self.autonomy.takeover(False)
            self._model_at = time.monotonic()  # the model has the wheel again from the next frame

    def _heartbeat(self, session_id: str) -> None:
        self._claim(session_id)
        if self.mode == "autonomous":  # in manual mode only drive keeps the throttle alive
            self.lease.kick()
            if self.autonomy.taking_over:  # hands off the wheel: the model steers again
                self.autonomy.takeover(False)
                self._model_at = time.monotonic()

    def _set_mode(self, session_id: str, mode: str) -> None:
        if mode not in MODES:
            raise Refused(codes.BAD_MESSAGE, f"mode must be 'manual' or 'autonomous', got {mode!r}")
        self._claim(session_id)
        if mode == "autonomous":
            if self.autopilot.model is None:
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
        if mode == "autonomous":
            self.autonomy.start()
            self._model_at = time.monotonic()
        else:
            self._end_session()
            self.wheels.neutral()
        log.info("mode %s (%s)", mode, session_id)
        self.notice({"type": "mode", "mode": mode})

    def _end_session(self) -> None:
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
        if self.recorder is not None:
            self.recorder.note("autonomy_sessions", summary)

    def _record(self, session_id: str, on: bool) -> None:
        if not isinstance(on, bool):
            raise Refused(codes.BAD_MESSAGE, "record needs 'on': true or false")
        self._claim(session_id)
        if self.recorder is None:
            raise Refused(codes.RECORDING_FAILED, "recording is not available")
        if not on:
            if self.recorder.active and self.autonomy.current is not None:
                # The session goes on, the run ends: the run keeps what it saw of it.
                so_far = self.autonomy.current.summary(time.monotonic())
                self.recorder.note("autonomy_sessions", {**so_far, "open": True})
            self.recorder.stop()
            return
        try:
            self.recorder.start()
        except OSError as exc:
            raise Refused(
                codes.storage_or(exc, codes.RECORDING_FAILED),
                f"cannot start recording: {exc.strerror or exc}",
            ) from None

    def _set_autopilot_throttle(self, session_id: str, value: float) -> None:
        value = command_value("throttle", value)
        self._claim(session_id)
        self.autopilot_throttle = value

    def _mark_lap(self, session_id: str) -> None:
        self._claim(session_id)
        lap = self.laps.mark()
        if lap is not None:
            log.info("lap %d: %.2f s", len(self.laps.marks) - 1, lap)
        if self.recorder is not None and self.recorder.active:
            self.recorder.note(
                "laps", {"frame": self.recorder.frames, "t": round(time.time(), 3), "lap_s": lap}
            )
        self.notice(
            {
                "type": "lap",
                "lap_s": None if lap is None else round(lap, 2),
                "count": len(self.laps.marks) - 1,
            }
        )

    def _reset_sim(self, session_id: str) -> None:
        if self.sim is None:
            raise Refused(codes.NOT_SIM, "reset is only for the simulator")
        self._claim(session_id)
        self.sim.reset()

    def stop(self, source: str = "", text: str = "stop pressed") -> None:
        """Emergency stop: honoured from anyone, at once. It takes no control."""
        self._halt(codes.STOP_PRESSED, text, release=False)

    # -- calibration --

    def calibration(self) -> dict:
        return calibration.as_answer(self.cfg, self.config_file)

    def _calibrate(
        self, session_id: str, steering: dict | None, throttle: dict | None, confirm: bool
    ) -> dict:
        """Live calibration from the page: new pulse points, applied at once to the wheels."""
        calibration.check_request(steering, throttle, confirm)
        if self.mode == "autonomous":
            raise Refused(codes.CALIBRATING, "calibrate in manual mode: the model is driving")
        self._claim(session_id)
        self.cfg = new = calibration.calibrated(self.cfg, steering, throttle)
        w = self.wheels
        w.steering.cfg, w.throttle.cfg = new.steering, new.throttle
        # Re-write the values in force through the new calibration, so the wheels show it now.
        w.write(*w.values)
        return self.calibration()

    async def _save_calibration(self, session_id: str) -> str:
        self._claim(session_id)
        path = await calibration.save(self.cfg, self.config_file)
        log.info("calibration saved to %s", path)
        return path

    # -- models --

    async def activate_model(self, name: str) -> None:
        try:
            path = self.models.path(name)
        except KeyError:
            raise Refused(codes.MODEL_NOT_FOUND, f"no model named {name!r}") from None
        await self.use_model(path)

    async def use_model(self, path: Path) -> None:
        """Start a model's sandbox process (which validates it), then give it the autopilot;
        the model it replaces keeps driving until then, and its process ends."""
        try:
            model = await self.models.start(path, self.cfg.preprocess)
        except UserError as exc:  # ModelError from validation, ModelBusy (code busy)
            raise Refused(getattr(exc, "code", None) or codes.BAD_MODEL, str(exc)) from None
        self.models.active = model.name
        self.autopilot.use(model)
        self._model_at = time.monotonic()
        log.info("model %s active (process %d)", model.name, model.pid)
        self.notice({"type": "model", "model": model.name})

    def stage_upload(self, filename: str) -> Path:
        """Where an upload is written while it arrives (beside the models, under its name)."""
        try:
            return self.models.staging(self.models.upload_name(filename))
        except UserError as exc:
            raise Refused(codes.BAD_MODEL, str(exc)) from None

    async def keep_upload(self, staged: Path) -> str:
        """Validate a staged upload (in a separate process) and keep it. Returns its name."""
        try:
            name = await self.models.keep(staged)
        except OSError as exc:
            raise Refused(
                codes.storage_or(exc, codes.BAD_MODEL),
                f"could not store the model: {exc.strerror or exc}",
            ) from None
        except UserError as exc:  # ModelError from validation, ModelBusy (code busy)
            raise Refused(getattr(exc, "code", None) or codes.BAD_MODEL, str(exc)) from None
        log.info("model %s uploaded", name)
        if name == self.models.active:
            # A new version of the model that drives: it drives from now on (its sandbox
            # process starts as an activation's does; the old version drives until then),
            # never the old one under the new one's name.
            await self.use_model(self.models.path(name))
        return name

    async def delete_model(self, name: str) -> None:
        """Delete an uploaded model; the shipped ones and the active one are refused."""
        try:
            await asyncio.to_thread(self.models.delete, name)
        except OSError as exc:
            raise Refused(
                codes.STORAGE, f"could not delete {name}: {exc.strerror or exc}"
            ) from None
        log.info("model %s deleted", name)

    def _model_failed(self, code: str, exc: BaseException) -> None:
        reason = f"the model failed ({exc}): throttle neutral, manual mode"
        log.error(reason)
        if self.mode == "autonomous":
            self._halt(code, reason, release=False)
        else:
            self.notice({"type": "fault", "code": code, "error": reason})
        if self.autopilot.model is None:  # its process was killed, or died
            self.models.active = None
            self.notice({"type": "model", "model": None})

    # -- the bus --

    def _bus_failed(self, exc: OSError) -> None:
        message = self.wheels.fault or f"I2C error talking to the PCA9685: {exc}"
        self.lease.end()
        self.mode = "manual"
        self._end_session()
        self.latched, self._latch_told = True, False
        self.notice({"type": "fault", "code": codes.BUS_FAULT, "error": message})
        self.notice({"type": "failsafe", "code": codes.BUS_FAULT, "reason": message})
        self.notice({"type": "control", "pilot": None})
        if self.cfg.hw.on_bus_error == "exit" and self.fatal is not None and not self.fatal.done():
            self.fatal.set_exception(BusFault(message))

    def _bus_recovered(self) -> None:
        self.notice({"type": "fault", "code": codes.BUS_FAULT, "error": None})

    def check_bus(self) -> None:
        self.wheels.check_bus(retry=self.cfg.hw.on_bus_error == "retry")

    # -- frames --

    def recorded_values(self) -> tuple[float, float, str]:
        """(steering, throttle, mode column) in force now, for the frame being captured."""
        steering, throttle = self.wheels.values
        mode = "takeover" if self.autonomy.taking_over else self.mode
        return steering, throttle, mode

    def frame_captured(self) -> None:
        """The camera delivered a frame (called by the capture task, whatever the model does)."""
        now = time.monotonic()
        self._frame_at = now
        self.camera_fps.tick(now)

    async def on_frame(self, frame: Frame) -> None:
        """For each newest frame: the autopilot's step, then the telemetry."""
        predicted = latency_ms = predicted_throttle = None
        model = self.autopilot.model
        drove, self._model_drove = self._model_drove, None
        if model is not None:
            try:
                predicted, predicted_throttle = await self.autopilot.predict(frame.image)
                throttle = self._throttle_for(predicted_throttle, drove)
            except ModelReplaced:  # the new model steers from the next frame
                pass
            except ModelStalled as exc:
                self._model_failed(codes.MODEL_STALLED, exc)
            except Exception as exc:  # any model failure: the failsafe, never a crash
                self._model_failed(codes.MODEL_FAILED, exc)
            else:
                if (
                    self.mode == "autonomous"
                    and self.autopilot.model is model
                    and self.holder is not None
                    and not self.autonomy.taking_over
                    and self.wheels.write(predicted, throttle)
                ):
                    self._model_at = time.monotonic()
                    self._model_drove = (throttle, self._model_at)
                    latency_ms = (time.time() - frame.t) * 1000.0
        self.predicted_throttle = predicted_throttle
        if self.recorder is not None:
            self.recorder.predicted(frame.index, predicted, predicted_throttle)
        self.publish(frame, predicted, latency_ms)

    def _throttle_for(self, predicted: float | None, drove: tuple[float, float] | None) -> float:
        """The constant autonomous throttle, or a two-output model's own under its cap and
        rise rate (rolle.car.throttle), rising from 0 when the model did not drive last frame."""
        if predicted is None:
            return self.autopilot_throttle
        previous, at = drove if drove is not None else (0.0, time.monotonic())
        return model_throttle(
            predicted,
            previous=previous,
            dt_s=time.monotonic() - at,
            cap=self.autopilot_throttle,
            rise_per_s=self.cfg.autopilot.throttle_rise_per_s,
        )

    def check_alive(self) -> None:
        """Autonomous mode needs fresh frames and a model that keeps steering; else stop.

        A model gets as long as a pilot does (`command_timeout_s`): the car never drives on
        a stale command, human or model, for longer than that.
        """
        if self.mode != "autonomous":
            return
        now = time.monotonic()
        frames = frame_timeout_s(self.cfg.camera.fps)
        steering = max(frames, self.cfg.failsafe.command_timeout_s)
        if now - self._frame_at > frames:
            self._halt(
                codes.CAMERA_FAILED,
                f"camera failed (no frame for {now - self._frame_at:.2f} s): throttle neutral, manual mode",
                release=False,
            )
        elif not self.autonomy.taking_over and now - self._model_at > steering:
            self._halt(
                codes.MODEL_STALLED,
                f"the model has not steered for {now - self._model_at:.2f} s: throttle neutral, manual mode",
                release=False,
            )

    def camera_failed(self, exc: BaseException) -> None:
        reason = f"camera failed ({exc}): throttle neutral, manual mode"
        if self.mode == "autonomous":
            self._halt(codes.CAMERA_FAILED, reason, release=False)
        else:
            self.notice({"type": "fault", "code": codes.CAMERA_FAILED, "error": reason})

    # -- what the car reports --

    def snapshot(self, read_back: bool = False) -> dict:
        """The car's state: the body of /api/status and the core of every telemetry message."""
        rec = self.recorder
        steering, throttle = self.wheels.values
        recording = bool(rec and rec.active)
        return {
            "mode": self.mode,
            "recording": recording,
            "run": rec.run_id if recording else None,
            "steering": steering,
            "throttle": throttle,
            "pwm": self.wheels.read_back() if read_back else self.wheels.pulses,
            "fps": round(self.camera_fps.fps(time.monotonic()), 1),
            "model": self.autopilot.name,
            "pilot": self.holder is not None,
            "fault": self.wheels.fault,
            "autopilot_throttle": self.autopilot_throttle,
            "predicted_throttle": self.predicted_throttle,
            "model_predicts_throttle": self.autopilot.predicts_throttle,
            "command_timeout_s": self.cfg.failsafe.command_timeout_s,
            "recorded_frames": rec.frames if rec else 0,
            "dropped_frames": rec.dropped if rec else 0,
            "latched": self.latched,
            **self.autonomy.fields(),
            # The simulator times laps from its start line; a real car only by hand.
            "lap": (self._sim_lap if self.sim is not None else None) or self.laps.fields(),
            "mqtt": self.links.get("mqtt"),
        }

    def status(self) -> dict:
        """/api/status: the snapshot with the pulses read back from the chip."""
        return {
            **self.snapshot(read_back=True),
            "sim": self.sim is not None,
            "version": __version__,
        }

    def publish(
        self, frame: Frame | None, predicted: float | None = None, latency_ms: float | None = None
    ) -> None:
        now = time.time()
        if frame is not None and latency_ms is None:
            # Manual mode: how old the frame is when its telemetry leaves (capture to publish).
            latency_ms = (now - frame.t) * 1000.0
        pose = frame.info.get("sim") if frame is not None else None
        if isinstance(pose, dict) and isinstance(pose.get("lap"), dict):
            self._sim_lap = pose["lap"]
        msg = {
            "type": "telemetry",
            "t": frame.t if frame else now,
            "frame": frame.index if frame else None,
            **self.snapshot(),
            "predicted": predicted,
            "latency_ms": None if latency_ms is None else round(latency_ms, 2),
            "inference_ms": None
            if self.autopilot.inference_ms is None or self.autopilot.model is None
            else round(self.autopilot.inference_ms, 2),
        }
        if pose is not None:
            msg["sim"] = pose
        self.telemetry.put(msg)

    def hello(self, session: Session) -> dict:
        return {
            "type": "hello",
            "version": __version__,
            "client": session.id,
            "sim": self.sim is not None,
            "command_timeout_s": self.cfg.failsafe.command_timeout_s,
            "status": self.status(),
        }
