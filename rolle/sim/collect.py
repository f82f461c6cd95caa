"""`rolle collect`: the expert drives a track in simulated time and one run is recorded,
in the run format, exactly as a person's run recorded through the page would be.

Each frame's label is the expert's clean command; the car receives that command plus
optional steering noise, after the car's latency chain (loop.py), so the run also
shows how to recover from a bad line. The expert's throttle follows its grip-aware
speed profile, up to the configured autonomous throttle (or --throttle).
The seed picks the lighting, the shadows, the textures, the starting point and the noise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from rolle import config
from rolle.cliargs import positive_float
from rolle.config import Config
from rolle.errors import UserError
from rolle.hw.camera import Capture
from rolle.hw.wiring import emulated_actuators
from rolle.pipeline.runwriter import RunWriter, run_meta
from rolle.sim.evaluate import track_help
from rolle.sim.expert import SteeringNoise
from rolle.sim.loop import ClosedLoop
from rolle.sim.scoring import ExpertDriver
from rolle.sim.simulator import Simulator
from rolle.sim.track import DEFAULT_TRACK, Track, load_track

DEFAULT_NOISE = 0.2  # the standard deviation of the injected steering weave
DEFAULT_SECONDS = 120.0


class RecordedDrive:
    """A drive in simulated time recorded as one run, set up as the car sets itself up:
    the actuators and the fake PCA9685, the simulator, the capture step with its
    rotation, and the run's writer. `rolle collect` and `rolle dagger` differ only in who
    steers and what each row says."""

    def __init__(
        self, cfg: Config, track: Track, source: str, *, seed: int, start_index: int
    ) -> None:
        self.cfg = cfg
        self.source = source
        bus, self.steering, self.throttle = emulated_actuators(cfg)
        self.sim = Simulator(
            cfg,
            bus,
            track,
            seed=seed,
            realtime=False,
            reset_off_path=True,
            start_index=start_index,
        )
        self.capture = Capture(self.sim.camera, cfg.camera.rotation)
        self.meta = run_meta(cfg, source)
        self.writer: RunWriter | None = None

    def start(self, data_dir: str | Path, sim_meta: dict) -> RunWriter:
        """Opens the camera and creates the run, with `sim_meta` as run.json's `sim`."""
        self.capture.open()
        self.meta["sim"] = sim_meta
        self.writer = RunWriter.create(
            data_dir,
            self.meta,
            jpeg_quality=self.cfg.record.jpeg_quality,
            flush_interval_s=self.cfg.record.flush_interval_s,
        )
        return self.writer

    def run(self, seconds: float, decide, record, skip_busy: bool = True):
        """Drives `seconds` of frames through the car's latency chain (loop.ClosedLoop);
        a drive that fails leaves its run marked as aborted, never half-closed."""
        frames = max(1, round(seconds * self.cfg.camera.fps))
        loop = ClosedLoop(
            self.cfg, self.sim, self.steering, self.throttle, self.capture, skip_busy=skip_busy
        )
        try:
            return loop.run(frames, decide, record)
        except BaseException as exc:
            self.writer.abort(f"{self.source} stopped: {exc!r}")
            raise
        finally:
            self.capture.close()

    def close(self, **results) -> dict:
        """Finishes run.json (`sim` gains the odometer, the laps and `results`); returns it
        with the run's folder under "path"."""
        sim = self.sim
        done = self.writer.close(
            sim={
                **self.meta["sim"],
                "distance_m": round(sim.distance_m, 3),
                "laps": sim.laps,
                **results,
            }
        )
        return {**done, "path": str(self.writer.path)}


def collect(
    cfg: Config,
    track: str | Track,
    seconds: float,
    data_dir: str | Path,
    seed: int = 0,
    noise: float = DEFAULT_NOISE,
) -> dict:
    """Record one run; returns the finished run.json contents (with its path under "path")."""
    if not 0 <= noise <= 1:
        raise UserError(f"--noise must lie between 0 and 1, got {noise:g}")
    rng = np.random.default_rng([seed, 0x636F6C6C])  # "coll"
    track = load_track(track)
    drive = RecordedDrive(cfg, track, "collect", seed=seed, start_index=int(rng.integers(track.n)))
    sim = drive.sim
    expert = ExpertDriver(sim, cfg)
    weave = SteeringNoise(rng, noise)
    writer = drive.start(
        data_dir,
        {
            "track": sim.track.name,
            "seed": seed,
            "noise": noise,
            "driver": "expert",
            "randomize": cfg.sim.randomize,
        },
    )
    dt = 1.0 / cfg.camera.fps

    def decide(frame):
        label, thr = expert.decide()
        decide.label = label
        return max(-1.0, min(1.0, label + weave.sample(dt))), thr

    def record(frame, _command, thr):
        writer.write(frame.t, frame.image, decide.label, thr, "manual")

    stats = drive.run(seconds, decide, record, skip_busy=False)
    return drive.close(
        interventions=sim.interventions,
        mean_abs_cte_m=round(stats.mean_abs_cte, 4),
        lap_times_s=[round(t, 3) for t in sim.laps_timer.times],
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--track",
        metavar="NAME_OR_FILE",
        default=DEFAULT_TRACK,
        help=f"{track_help()} (default: {DEFAULT_TRACK})",
    )
    p.add_argument(
        "--seconds",
        type=positive_float,
        default=DEFAULT_SECONDS,
        help=f"simulated seconds to record (default: {DEFAULT_SECONDS:g})",
    )
    p.add_argument(
        "--data-dir",
        metavar="DIR",
        help="where the run is written (default: record.data_dir, ~/.local/share/rolle)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed for the world's look, the start and the noise (default: 0)",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="rolle.toml for camera, calibration and [sim] settings (default: built-in defaults)",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=None,
        help=f"steering noise injected while recording clean labels, 0 to 1 (default: {DEFAULT_NOISE:g})",
    )
    p.add_argument(
        "--throttle",
        type=float,
        default=None,
        help="the expert's highest throttle, -1 to 1 (default: autopilot.throttle, 0.3)",
    )
    p.add_argument(
        "--randomize",
        action="store_true",
        help="a randomised world for this seed, as [sim] randomize = true (default: off)",
    )


def collect_command(args) -> int:
    cfg = config.load(args.config)
    if args.throttle is not None:
        if not -1.0 <= args.throttle <= 1.0:
            raise UserError(f"--throttle must lie between -1 and 1, got {args.throttle:g}")
        cfg = cfg.replace(autopilot={"throttle": args.throttle})
    if args.randomize:
        cfg = cfg.replace(sim={"randomize": True})
    data_dir = Path(args.data_dir).expanduser() if args.data_dir else cfg.record.resolved_data_dir()
    noise = DEFAULT_NOISE if args.noise is None else args.noise
    meta = collect(cfg, args.track, args.seconds, data_dir, args.seed, noise)
    sim = meta["sim"]
    print(
        f"run {meta['id']}: {meta['frames']} frames, {meta['duration_s']:.1f} s on {sim['track']}, "
        f"{sim['distance_m']:.1f} m, {sim['interventions']} interventions",
        file=sys.stderr,
    )
    print(meta["path"])
    return 0
