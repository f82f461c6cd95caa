"""The car API: everything a front-end may ask of the running car, and nothing more.

The websocket server, the serial Pilot and the MQTT bridge are adapters over this one
interface. Each link opens a `Session`; a session asks, the car decides. Every refusal
is a `Refused` with a stable code, every notice carries one, and whatever goes wrong
the answer is neutral throttle.

`Car` is the facade: it holds the models, the runs, the telemetry and the laps, and asks
its control core (rolle/car/control.py, where the drive path and the safety rules are
written down) for every decision about throttle, steering or neutral. It runs the
core's lease deadline on an event-loop timer.

Everything here runs on the event loop's thread.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from rolle import __version__
from rolle.car import calibration, codes
from rolle.car.autonomy import AutonomyCounter, LapTimer
from rolle.car.autopilot import Autopilot, ModelReplaced, ModelStalled
from rolle.car.codes import Refused
from rolle.car.control import BusFault, Control, command_value, frame_timeout_s
from rolle.car.session import Session
from rolle.car.wheels import Wheels
from rolle.config import Config
from rolle.errors import UserError
from rolle.hw.actuators import Steering, Throttle
from rolle.hw.camera import Frame
from rolle.hw.pca9685 import PCA9685
from rolle.mailbox import Latest

log = logging.getLogger("rolle.car")

__all__ = ["BusFault", "Car", "FpsMeter", "command_value", "frame_timeout_s"]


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
    """The running car: its models, runs, telemetry and laps, over the control core."""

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
        self.models = models
        self.runs = runs
        self.sim = sim
        self.config_file = config_file
        self.control = Control(
            cfg,
            pwm,
            steering,
            throttle,
            notice=self.notice,
            lease_changed=self._lease_changed,
            session_ended=self._session_ended,
            fatal=self._fatal,
        )
        self.autopilot = Autopilot()
        self.predicted_throttle: float | None = None  # the model's last, as it answered
        self.recorder: Any = None  # rolle.recording.Recorder, bound by the daemon
        self.laps = LapTimer()
        self.links: dict[str, dict] = {}  # link state by name ("mqtt"), shown on the page
        self.telemetry: Latest[dict] = Latest()
        self.view: Latest[tuple[bytes | None, dict]] = Latest()  # JPEG + telemetry, for viewers
        self._viewers = 0  # adapters count their viewers; JPEGs are encoded only while > 0
        self.camera_fps = FpsMeter()
        self.fatal: asyncio.Future | None = None  # set when the daemon must exit non-zero
        self._sessions: dict[str, Session] = {}
        self._listeners: list[Callable[[dict], None]] = []
        self._lease_timer: asyncio.TimerHandle | None = None
        self._sim_lap: dict | None = None
        self._next_id = 0

    # -- the core's state, read-only --

    @property
    def cfg(self) -> Config:
        return self.control.cfg

    @property
    def mode(self) -> str:
        return self.control.mode

    @property
    def latched(self) -> bool:
        return self.control.latched

    @property
    def holder(self) -> str | None:
        """The session that holds control, or None."""
        return self.control.holder

    @property
    def wheels(self) -> Wheels:
        return self.control.wheels

    @property
    def autonomy(self) -> AutonomyCounter:
        return self.control.autonomy

    @property
    def autopilot_throttle(self) -> float:
        return self.control.autopilot_throttle

    @property
    def viewers(self) -> int:
        """How many watch the camera (the daemon encodes JPEGs only while someone does)."""
        return self._viewers

    def watch(self) -> Callable[[], None]:
        """One more viewer of the camera, until the returned call (made once) ends it."""
        self._viewers += 1
        ended = False

        def unwatch() -> None:
            nonlocal ended
            if not ended:
                ended = True
                self._viewers -= 1

        return unwatch

    def may_read_runs(self) -> bool:
        """The scoring gate: heavy run work (scoring, parsing logs) waits while the model
        drives, so that it never slows a car that drives itself."""
        return self.mode != "autonomous"

    def check_may_score(self) -> None:
        if not self.may_read_runs():
            raise Refused(
                codes.BUSY, "the car is driving autonomously; score when it is back in manual"
            )

    # -- runs --

    @property
    def data_dir(self) -> Path:
        """Where the runs are kept."""
        return self.runs.data_dir

    async def list_runs(self) -> list[dict]:
        return await self.runs.list()

    def run_path(self, run_id: str) -> Path:
        """The folder of a run; Refused (`not_found`) for an unknown or unsafe id."""
        return self.runs.path(run_id)

    def run_busy(self, run_id: str) -> bool:
        """True while the run is being recorded."""
        return self.runs.busy(run_id)

    def check_run_idle(self, run_id: str) -> None:
        if self.run_busy(run_id):
            raise Refused(codes.BUSY, "that run is being recorded; stop recording first")

    def run_zip(self, run_id: str) -> Iterator[bytes]:
        """The run as zip chunks; each `next()` reads files, so call it in a thread."""
        return self.runs.zip_chunks(run_id)

    async def delete_run(self, run_id: str) -> None:
        await self.runs.delete(run_id)

    async def run_digest(self, run_id: str) -> str:
        """The run's content digest (rolle.pipeline.runimport), read in a thread."""
        from rolle.pipeline import runimport

        return await asyncio.to_thread(runimport.run_digest, self.run_path(run_id))

    def incoming_run(self) -> Path:
        """A private file, beside the runs, for a run that another daemon sends."""
        from rolle.pipeline import runimport

        return runimport.incoming(self.data_dir)

    async def receive_run(self, run_id: str, zip_path: Path, digest: str | None) -> bool:
        """Keep a run another daemon sent (a zip in `zip_path`); False if it was already
        kept with this content. Refused: `bad_run` if unreadable, `busy` while recording."""
        from rolle.pipeline import runimport

        if self.run_busy(run_id):
            raise Refused(codes.BUSY, f"run {run_id} is being recorded here")
        try:
            stored = await asyncio.to_thread(
                runimport.receive, self.data_dir, run_id, zip_path, digest
            )
        except runimport.BadRun as exc:
            raise Refused(codes.BAD_RUN, str(exc)) from None
        log.info("run %s %s", run_id, "received" if stored else "already here, unchanged")
        return stored

    # -- links --

    def connect(self, kind: str, name: str = "") -> Session:
        self._next_id += 1
        session_id = f"{kind}-{self._next_id}" if not name else f"{kind}:{name}"
        if session_id in self._sessions:
            session_id = f"{session_id}#{self._next_id}"
        session = Session(self, session_id)
        self._sessions[session_id] = session
        return session

    def disconnect(self, session_id: str) -> None:
        self._sessions.pop(session_id, None)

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
        self.control.arm()

    def shutting_down(self) -> None:
        """The daemon is stopping: neutral now, and every front-end told while it can still hear."""
        self.control.shutting_down()

    def safe_stop(self) -> None:
        """The last writes of every exit path."""
        self.control.safe_stop()

    def close(self) -> None:
        self.autopilot.close()

    # -- the core's hooks --

    def _lease_changed(self, deadline: float | None) -> None:
        """The lease's watchdog is a timer (`call_later`), not a frame tick: a pilot that
        stops sending is stopped `command_timeout_s` after its last command."""
        if self._lease_timer is not None:
            self._lease_timer.cancel()
            self._lease_timer = None
        if deadline is not None:
            delay = max(0.0, deadline - self.control.clock())
            self._lease_timer = asyncio.get_running_loop().call_later(delay, self._lease_due)

    def _lease_due(self) -> None:
        self._lease_timer = None
        self.control.expire()

    def _session_ended(self, summary: dict) -> None:
        if self.recorder is not None:
            self.recorder.note("autonomy_sessions", summary)

    def _fatal(self, exc: BaseException) -> None:
        if self.fatal is not None and not self.fatal.done():
            self.fatal.set_exception(exc)

    # -- control messages (from a Session) --

    def _claim(self, session_id: str) -> None:
        self.control.claim(session_id)

    def _release(self, session_id: str, code: str, text: str) -> None:
        self.control.release(session_id, code, text)

    def _drive(self, session_id: str, steering: float, throttle: float, takeover: bool) -> None:
        self.control.drive(session_id, steering, throttle, takeover)

    def _heartbeat(self, session_id: str) -> None:
        self.control.heartbeat(session_id)

    def _set_mode(self, session_id: str, mode: str) -> None:
        self.control.set_mode(session_id, mode, model_loaded=self.autopilot.model is not None)

    def _record(self, session_id: str, on: bool) -> None:
        if not isinstance(on, bool):
            raise Refused(codes.BAD_MESSAGE, "record needs 'on': true or false")
        self._claim(session_id)
        if self.recorder is None:
            raise Refused(codes.RECORDING_FAILED, "recording is not available")
        if not on:
            current = self.autonomy.current
            if self.recorder.active and current is not None:
                # The session goes on, the run ends: the run keeps what it saw of it.
                so_far = current.summary(self.control.clock())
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
        self.control.set_autopilot_throttle(session_id, value)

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
        self.control.stop(text)

    # -- calibration --

    def calibration(self) -> dict:
        return calibration.as_answer(self.cfg, self.config_file)

    def _calibrate(
        self, session_id: str, steering: dict | None, throttle: dict | None, confirm: bool
    ) -> dict:
        """Live calibration from the page: new pulse points, applied at once to the wheels."""
        calibration.check_request(steering, throttle, confirm)
        new = calibration.calibrated(self.cfg, steering, throttle)
        self.control.calibrate(session_id, new)
        return self.calibration()

    async def _save_calibration(self, session_id: str) -> str:
        self._claim(session_id)
        path = await calibration.save(self.cfg, self.config_file)
        log.info("calibration saved to %s", path)
        return path

    # -- models --

    async def activate_model(self, name: str) -> None:
        await self.use_model(self.model_path(name))

    async def use_model(self, path: Path) -> None:
        """Start a model's sandbox process (which validates it), then give it the autopilot;
        the model it replaces keeps driving until then, and its process ends."""
        try:
            model = await self.models.start(path, self.cfg.preprocess)
        except UserError as exc:  # ModelError from validation, ModelBusy (code busy)
            raise Refused(getattr(exc, "code", None) or codes.BAD_MODEL, str(exc)) from None
        self.models.active = model.name
        self.autopilot.use(model)
        self.control.model_given()
        log.info("model %s active (process %d)", model.name, model.pid)
        self.notice({"type": "model", "model": model.name})

    @property
    def active_model(self) -> str | None:
        return self.models.active

    async def list_models(self) -> list[dict]:
        """The models (shipped and uploaded); the listing reads files, so in a thread."""
        return await asyncio.to_thread(self.models.list)

    def model_path(self, name: str) -> Path:
        try:
            return self.models.path(name)
        except KeyError:
            raise Refused(codes.MODEL_NOT_FOUND, f"no model named {name!r}") from None

    def scorer(self, path: Path, stopping: Callable[[], bool]):
        """A model in a sandbox process of its own, to score runs with (a context manager)."""
        return self.models.scorer(path, stopping=stopping)

    def discard_upload(self, staged: Path) -> None:
        self.models.discard(staged)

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
        self.control.model_failed(code, exc)
        if self.autopilot.model is None:  # its process was killed, or died
            self.models.active = None
            self.notice({"type": "model", "model": None})

    # -- the bus --

    def check_bus(self) -> None:
        self.control.check_bus()

    # -- frames --

    def recorded_values(self) -> tuple[float, float, str]:
        """(steering, throttle, mode column) in force now, for the frame being captured."""
        steering, throttle = self.wheels.values
        mode = "takeover" if self.autonomy.taking_over else self.mode
        return steering, throttle, mode

    def frame_captured(self) -> None:
        """The camera delivered a frame (called by the capture task, whatever the model does)."""
        self.camera_fps.tick(self.control.frame_captured())

    async def on_frame(self, frame: Frame) -> None:
        """For each newest frame: the autopilot's step, then the telemetry.

        The core decides what reaches the wheels: `control.autonomous_step(steering,
        throttle)`, throttle None for a steering-only model (the constant
        `autopilot_throttle`), or the model's predicted throttle.
        """
        predicted = latency_ms = predicted_throttle = None
        model = self.autopilot.model
        if model is not None:
            try:
                predicted, predicted_throttle = await self.autopilot.predict(frame.image)
            except ModelReplaced:  # the new model steers from the next frame
                pass
            except ModelStalled as exc:
                self._model_failed(codes.MODEL_STALLED, exc)
            except Exception as exc:  # any model failure: the failsafe, never a crash
                self._model_failed(codes.MODEL_FAILED, exc)
            else:
                if self.autopilot.model is model and self.control.autonomous_step(
                    predicted, predicted_throttle
                ):
                    latency_ms = (time.time() - frame.t) * 1000.0
        self.predicted_throttle = predicted_throttle
        if self.recorder is not None:
            self.recorder.predicted(frame.index, predicted, predicted_throttle)
        self.publish(frame, predicted, latency_ms)

    def check_alive(self) -> None:
        """Autonomous mode needs fresh frames and a model that keeps steering; else stop."""
        self.control.check_alive()

    def camera_failed(self, exc: BaseException) -> None:
        self.control.camera_failed(exc)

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
            "fps": round(self.camera_fps.fps(self.control.clock()), 1),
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
