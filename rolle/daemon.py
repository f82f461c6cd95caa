"""The daemon: the composition root. It builds the car, owns the tasks, starts the front-ends.

Start order: hardware (arm the ESC with neutral first), recorder, model, then the
camera, drive loop, watchdog, viewer encoder and the front-ends (the web server, a
serial Pilot, the MQTT bridge). One TaskGroup holds every task; every exit path ends
with neutral pulses as the last writes to the PCA9685.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import secrets
import signal
import socket
import sys
import time
from pathlib import Path

import cv2

from rolle import accesstoken, configsearch, realtime
from rolle import config as config_mod
from rolle.car import BusFault, Car
from rolle.car.runs import Runs
from rolle.config import Config
from rolle.drive import drive_loop, watchdog_loop
from rolle.errors import UserError
from rolle.hardware import Hardware, build
from rolle.hw.camera import Capture, Frame
from rolle.mailbox import Latest
from rolle.modelstore import ModelStore
from rolle.pipeline import runimport, runstore
from rolle.recording import Recorder
from rolle.sdnotify import Notifier, watchdog_task
from rolle.threads import OwnThread

log = logging.getLogger("rolle.daemon")
# How long a stopping daemon waits for its camera and JPEG threads (a world build is <= 2 s).
EXIT_GRACE_S = 3.0


class _Shutdown(Exception):
    """Raised inside the TaskGroup to stop every task in order."""


class Daemon:
    def __init__(
        self,
        cfg: Config,
        hw: Hardware,
        *,
        token: str | None = None,
        data_dir: Path | None = None,
        config_path: Path | None = None,
    ):
        """`config_path` is the file the page's Save writes (None: Save is refused);
        `rolle serve` passes the one it read, else the per-user config (configsearch)."""
        self.cfg = cfg
        self.hw = hw
        self.sim = hw.sim
        self.realtime = False  # whether the loop's thread runs at SCHED_FIFO (rolle/realtime.py)
        self.token = token or cfg.server.token or secrets.token_urlsafe(16)
        self.data_dir = Path(data_dir) if data_dir else cfg.record.resolved_data_dir()
        config_file = Path(config_path) if config_path else None
        self.frames: Latest[Frame] = Latest()
        self.models = ModelStore.from_config(cfg, self.data_dir)
        self.car = Car(
            cfg,
            hw.pwm,
            hw.steering,
            hw.throttle,
            models=self.models,
            runs=Runs(self.data_dir),
            sim=hw.sim,
            config_file=config_file,
        )
        self.recorder: Recorder | None = None
        self.notifier = Notifier.from_environment()  # systemd's, when it started us
        self.web_app = None  # the web front-end's aiohttp app, once started
        self.port: int | None = None
        self._stop: asyncio.Event | None = None
        # Capture and the viewers' JPEGs each get a thread of their own, shared with nothing.
        self._camera_thread = OwnThread("camera")
        self._encoder_thread = OwnThread("jpeg")

    @property
    def url(self) -> str:
        host = self.cfg.server.host
        shown = "localhost" if host in ("0.0.0.0", "::", "") else host
        return f"http://{shown}:{self.port}/?token={self.token}"

    def request_stop(self) -> None:
        if self._stop is not None:
            self._stop.set()

    # -- tasks --

    async def _camera_task(self, capture: Capture) -> None:
        car = self.car
        loop = asyncio.get_running_loop()
        failures = 0
        while True:
            try:
                frame = await loop.run_in_executor(self._camera_thread, capture.read)
            except (
                Exception
            ) as exc:  # the camera is hardware: a failure stops the car, then we retry
                failures += 1
                log.error("camera read failed: %s", exc)
                car.camera_failed(exc)
                if failures >= 20:
                    raise
                await asyncio.sleep(min(1.0, 0.05 * failures))
                continue
            failures = 0
            car.frame_captured()
            # The values in force at capture, taken before anything reacts to this frame.
            self.recorder.offer(
                frame, *car.recorded_values(), expect_prediction=car.autopilot.model is not None
            )
            self.frames.put(frame)

    async def _viewer_task(self) -> None:
        """Encodes each newest frame once, for all viewers, only while someone watches."""
        car = self.car
        loop = asyncio.get_running_loop()
        seq = 0
        quality = [cv2.IMWRITE_JPEG_QUALITY, self.cfg.server.jpeg_quality]
        while True:
            telemetry, seq = await car.telemetry.next(seq)
            if car.viewers <= 0:
                continue
            frame = self.frames.peek()
            jpeg = None
            if frame is not None and frame.index == telemetry.get("frame"):
                ok, buf = await loop.run_in_executor(
                    self._encoder_thread, cv2.imencode, ".jpg", frame.image, quality
                )
                jpeg = buf.tobytes() if ok else None
            telemetry = dict(
                telemetry, sent_age_ms=round((time.time() - telemetry["t"]) * 1000.0, 2)
            )
            car.view.put((jpeg, telemetry))

    async def _close_camera(self, capture: Capture) -> None:
        """Closed beside a read that may still be blocked; a camera that hangs cannot hold us."""
        closing = asyncio.ensure_future(asyncio.to_thread(capture.close))
        done, _ = await asyncio.wait({closing}, timeout=5.0)
        if not done:
            log.warning("the camera did not close within 5 s")
        elif closing.exception() is not None:
            log.warning("camera close failed: %s", closing.exception())

    async def _bus_check_task(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.hw.bus_check_s)
            self.car.check_bus()

    async def _watch_fatal(self) -> None:
        await self.car.fatal

    async def _wait_stop(self) -> None:
        await self._stop.wait()
        self.notifier.stopping()
        self.car.shutting_down()
        raise _Shutdown

    async def _arm(self) -> None:
        """Wake the chip, then neutral before anything else, held so the ESC arms."""
        await asyncio.to_thread(self.car.arm)
        if self.cfg.throttle.arm_seconds and self.cfg.hw.backend == "pi":
            await asyncio.sleep(self.cfg.throttle.arm_seconds)

    async def _first_model(self) -> None:
        """The config's model; else, in the simulator only, the shipped one.

        A real car starts with no model unless its config names one: a model trained in
        the simulator must never drive a real car by surprise.
        """
        if self.cfg.autopilot.model:
            await self.car.use_model(Path(self.cfg.autopilot.model))
        elif (
            self.cfg.hw.backend == "sim"
            and self.cfg.autopilot.shipped_model
            and (shipped := self.models.default()) is not None
        ):
            await self.car.use_model(shipped)

    async def run(self, started: asyncio.Future | None = None) -> int:
        """Runs until request_stop() (exit 0) or a fault (raises). Neutral is always written last.
        The loop's thread runs at a real-time priority meanwhile, where that is allowed
        (`[hw] realtime`), and gets its own policy back at the end."""
        saved = realtime.take() if self.cfg.hw.realtime else None
        self.realtime = saved is not None
        log.info("control loop: %s", "SCHED_FIFO priority 1" if saved else "normal priority")
        try:
            return await self._run(started)
        finally:
            realtime.give_back(saved)
            self.realtime = False

    async def _run(self, started: asyncio.Future | None) -> int:
        loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        car = self.car
        self.recorder = Recorder(
            self.cfg,
            self.data_dir,
            loop,
            notify=car.notice,
            source="sim" if self.sim else self.cfg.hw.backend,
        )
        car.bind(loop, self.recorder)
        car.runs.busy = self.recorder.busy
        capture = Capture(self.hw.camera, self.cfg.camera.rotation)
        try:
            await self._arm()
            recovered = await asyncio.to_thread(runstore.recover_interrupted, self.data_dir)
            await asyncio.to_thread(runimport.sweep, self.data_dir)  # cut-off received runs
            for run_id in recovered:
                log.warning(
                    "run %s was interrupted (crash or power loss); kept what was flushed", run_id
                )
            await self._first_model()
            await loop.run_in_executor(self._camera_thread, capture.open)
            bound: asyncio.Future = loop.create_future()
            from rolle import server

            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._watch_fatal(), name="failsafe")
                tg.create_task(self._camera_task(capture), name="camera")
                tg.create_task(drive_loop(car, self.frames), name="drive")
                tg.create_task(watchdog_loop(car), name="watchdog")
                tg.create_task(self._viewer_task(), name="viewers")
                if self.cfg.hw.bus_check_s:
                    tg.create_task(self._bus_check_task(), name="bus check")
                self.web_app = server.make_app(car, self.token)
                tg.create_task(
                    server.serve(self.web_app, self.cfg.server.host, self.cfg.server.port, bound),
                    name="server",
                )
                if self.cfg.pilot.serial:  # a RollE Pilot plugged into the Pi: same failsafe
                    from rolle.pilot.local import run_serial_pilot

                    tg.create_task(run_serial_pilot(self.cfg.pilot, car), name="serial pilot")
                if self.cfg.mqtt.broker:  # the paper's topics on a broker; it reconnects by itself
                    from rolle.mqtt import run_mqtt_bridge

                    tg.create_task(run_mqtt_bridge(self.cfg.mqtt, car), name="mqtt")
                self.port = await bound
                self.notifier.ready(f"serving on port {self.port}")
                tg.create_task(watchdog_task(self.notifier), name="systemd watchdog")
                if started is not None and not started.done():
                    started.set_result(self)
                tg.create_task(self._wait_stop(), name="stop")
        except* _Shutdown:
            pass
        finally:
            car.safe_stop()
            if self.recorder is not None:
                await asyncio.to_thread(self.recorder.close_sync)
            await self._close_camera(capture)
            car.close()
            self._camera_thread.shutdown(wait=False, cancel_futures=True)
            self._encoder_thread.shutdown(wait=False, cancel_futures=True)
            car.safe_stop()  # the very last bus writes: neutral
            # Let a call still running in OpenCV (a world being built, a frame encoded)
            # finish, a little while: the interpreter's exit ends daemon threads inside C++
            # code with an abort ("FATAL: exception not rethrown", exit -6). Bounded, so a
            # stuck camera still cannot keep a stopped daemon alive; the car is at neutral.
            for t in (self._camera_thread, self._encoder_thread):
                if not await asyncio.to_thread(t.join, EXIT_GRACE_S):
                    log.warning("%s thread still busy at exit", t.name)
        return 0


def _install_signals(daemon: Daemon) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, daemon.request_stop)


async def _main(daemon: Daemon, notes: list[str]) -> int:
    """Runs the daemon; once it listens, prints the ready line, then `notes` (the config
    file, the token), after it so that the first line stays the ready line."""
    _install_signals(daemon)
    started: asyncio.Future = asyncio.get_running_loop().create_future()

    async def announce():
        d = await started
        print(f"RollE {'simulator' if d.sim else 'car'} ready: {d.url}", flush=True)
        if d.cfg.server.host in ("0.0.0.0", "::", ""):
            # A phone on the car's Wi-Fi cannot use "localhost"; the Pi answers to its mDNS name.
            name = socket.gethostname()
            print(
                f"  from another device: http://{name}.local:{d.port}/?token={d.token}", flush=True
            )
        for note in notes:
            print(f"  {note}", flush=True)

    task = asyncio.create_task(announce())
    try:
        return await daemon.run(started)
    finally:
        task.cancel()


def load_serve_config(args, path: Path | None = None) -> Config:
    """The config file `path` (None: the built-in defaults) with the command line's changes."""
    cfg = config_mod.load(path)
    server = {}
    if args.host:
        server["host"] = args.host
    if args.port is not None:
        server["port"] = args.port
    token = args.token or os.environ.get("ROLLE_TOKEN")
    if token:
        server["token"] = token
    changes: dict = {}
    if server:
        changes["server"] = server
    if args.data_dir:
        changes["record"] = {"data_dir": args.data_dir}
    if args.model:
        changes["autopilot"] = {"model": args.model}
    if args.sim or args.track:
        changes["hw"] = {"backend": "sim"}
        changes["camera"] = {
            "source": "sim"
            if cfg.camera.source in ("sim", "picamera2", "opencv")
            else cfg.camera.source
        }
    if args.track:
        changes["sim"] = {"track": args.track}
    return cfg.replace(**changes) if changes else cfg


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        metavar="FILE",
        help="rolle.toml to run with; rolle.example.toml in the repository explains every "
        f"key (default: ${configsearch.ENV}, else ~/.config/rolle/rolle.toml if it exists, "
        "else the built-in config, which is the simulator)",
    )
    p.add_argument(
        "--sim",
        action="store_true",
        help="use the built-in simulator, whatever the config says (default: off)",
    )
    p.add_argument(
        "--host",
        help="address to listen on; 127.0.0.1 keeps the page to this machine "
        "(default: server.host, 0.0.0.0: every interface)",
    )
    p.add_argument(
        "--port",
        type=int,
        help="TCP port of the page; 0 picks a free one (default: server.port, 8080)",
    )
    token = p.add_mutually_exclusive_group()
    token.add_argument(
        "--token",
        help="the page's access token (default: $ROLLE_TOKEN, else server.token, else the "
        "one kept in the data dir's token file, made at the first start)",
    )
    token.add_argument(
        "--new-token",
        action="store_true",
        help="make a new access token and keep it in place of the old one: old bookmarks "
        "and links stop working (default: off, keep the token)",
    )
    p.add_argument(
        "--data-dir",
        metavar="DIR",
        help="where runs and uploaded models are kept (default: record.data_dir, "
        "else ~/.local/share/rolle)",
    )
    p.add_argument(
        "--model",
        metavar="FILE",
        help="an .onnx steering model to activate at start (default: autopilot.model; "
        "with none, the simulator starts with the shipped pilotnet.onnx and a real car "
        "with no model)",
    )
    p.add_argument(
        "--track",
        metavar="FILE",
        help="simulator track: a JSON file or a shipped track's name; implies --sim "
        "(default: sim.track, the paper's track)",
    )
    p.add_argument(
        "--log-level",
        choices=("debug", "info", "warning", "error"),
        default="info",
        type=str.lower,
        help="how much the daemon logs to stderr (default: info)",
    )


def serve_command(args) -> int:
    import tempfile

    from rolle import ports

    logging.basicConfig(
        level=getattr(logging, getattr(args, "log_level", "info").upper()),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    found = configsearch.find(args.config)
    cfg = load_serve_config(args, found.path)
    if args.new_token and cfg.server.token:
        raise UserError(
            "--new-token replaces the kept token, but this one is fixed ($ROLLE_TOKEN or "
            "server.token): unset it, or change it there"
        )
    log.debug("config %s, data dir %s", found.path or "built-in", cfg.record.resolved_data_dir())
    if args.model and not Path(args.model).is_file():
        raise UserError(f"model file {args.model} does not exist")
    option = "--port" if args.port is not None else "--port (or server.port)"
    try:  # a port in use is the commonest first error: say it before opening any hardware
        ports.try_bind(cfg.server.host, cfg.server.port)
    except OSError as exc:
        raise UserError(ports.listen_error(exc, cfg.server.host, cfg.server.port, option)) from None
    # Before the hardware: a car that cannot save what it records should not start driving.
    data_dir = cfg.record.resolved_data_dir()
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=data_dir):
            pass
    except OSError as exc:
        raise UserError(
            f"the data dir {data_dir} is not writable ({exc.strerror or exc}): choose another "
            "with --data-dir or record.data_dir"
        ) from None
    notes = [found.describe()]
    if older := configsearch.older_save(found, data_dir):
        notes.append(older)
    token = cfg.server.token
    if not token:
        path = accesstoken.token_file(data_dir)
        try:
            token, made = accesstoken.kept(data_dir, new=args.new_token)
        except OSError as exc:
            raise UserError(
                f"cannot keep the access token in {path}: {exc.strerror or exc} "
                "(--token or server.token give one instead)"
            ) from None
        notes.append(
            f"access token: a new one, kept in {path} for the next starts"
            if made
            else f"access token: the one kept in {path} (--new-token replaces it)"
        )
    hw = build(cfg, track=cfg.sim.track or None)
    daemon = Daemon(cfg, hw, token=token, config_path=found.save_to)
    try:
        return asyncio.run(_main(daemon, notes))
    except BaseException as exc:
        cause = _first(exc, (BusFault, UserError))
        if isinstance(cause, BusFault):
            print(f"rolle serve: stopped the car: {cause}", file=sys.stderr)
            return 3
        if isinstance(cause, UserError):
            text = str(cause)
            if isinstance(cause.__cause__, OSError):  # the server could not listen
                text = ports.listen_error(cause.__cause__, cfg.server.host, cfg.server.port, option)
            print(f"rolle serve: error: {text}", file=sys.stderr)
            return 2
        raise
    finally:
        hw.close()


def _first(exc: BaseException, kinds: tuple) -> BaseException | None:
    """The first exception of the given kinds inside a (nested) exception group."""
    if isinstance(exc, kinds):
        return exc
    if isinstance(exc, BaseExceptionGroup):
        for inner in exc.exceptions:
            found = _first(inner, kinds)
            if found is not None:
                return found
    return None
