"""`rolle dagger`: DAgger in the simulator. The model drives, the expert labels every frame
it sees and takes the wheel where the car would leave the path, the labelled frames join
every earlier round's, and the model is trained again.

    rolle dagger --track FILE --model START.onnx --rounds K --out FILE.onnx

One round:

1. **Drive.** The current model steers the simulated car for `--seconds` of simulated
   time on each `--track`, with the daemon's autopilot step
   (`rolle.pipeline.model.autopilot_steering`) through the car's latency chain, as in
   `rolle eval`. Each round drives a fresh world (seed below 1000, drawn from `--seed`)
   from a random start.
2. **Label.** Every frame is labelled with the expert's clean steering for the state it
   shows (pure pursuit on the true centreline, as `rolle collect` labels) and with the
   throttle of its grip-aware speed profile (the `throttle` column). A start model that
   predicts throttle drives with its own under the cap and rise rate the car applies
   (rolle.car.throttle), and every round trains a model of the same kind.
3. **Take over** (the `Supervisor` below): when the car, holding its present course for
   `TakeoverRule.horizon_s`, would have its centre beyond `edge_share` of the way from the
   centreline to the path's edge, the expert takes the wheel (one intervention); it hands
   back once the car is within `back_share` of that distance of the centreline and heads
   along the path within `back_heading_deg`, after at least `min_s`. A car that leaves the
   path all the same is put back as in `rolle eval` (counted as a put-back, and as an
   intervention unless a takeover was already running).
4. **Record** a run in the run format: `mode` is `autonomous` where the model drove and
   `takeover` where the expert did, `predicted` is the model's steering for every frame,
   `steering` is the expert's label for every frame (for autonomous rows too: in the
   simulator the expert labels what the model drove; run.json's `sim.labels` says so).
5. **Train** PilotNet from scratch, as `rolle train` does, on the start data (`--data`,
   frames a person drove) plus every round's frames: all of them, autonomous rows
   included, or with `--only-takeovers` only the expert's (the loop on a real car).

torch is imported only inside the command, like `rolle train`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from rolle.cliargs import positive_float, positive_int
from rolle.config import Config, PreprocessConfig, load
from rolle.errors import UserError
from rolle.train.data import TAKEOVER_WEIGHT

DEFAULT_SECONDS = 60.0  # per track and round: 1,920 frames at 32 fps
DEFAULT_EPOCHS = 5
DEFAULT_SAMPLES = 10_000


@dataclass(frozen=True)
class TakeoverRule:
    """When the expert takes the wheel from the model, and when it gives it back.

    A student beside a real car grabs the controls when it is about to leave the path,
    not once it has: the car's course is projected `horizon_s` ahead (its centre's
    velocity across the path), and the expert takes over when that would put the centre
    beyond `edge_share` of the half-width. It hands back when the car is near the line
    and heads along it again, and never after less than `min_s` (no flicker).
    """

    horizon_s: float = 0.5
    edge_share: float = 0.8
    back_share: float = 0.25
    back_heading_deg: float = 10.0
    min_s: float = 0.5


class Supervisor:
    """The expert watching the model drive: who steers this frame."""

    def __init__(self, sim, rule: TakeoverRule) -> None:
        self.sim, self.rule = sim, rule
        self.taking_over = False
        self.since = 0.0
        self.takeovers = 0
        self.put_backs = 0
        self._hint: int | None = None
        self._seen_put_backs = sim.interventions

    def expert_drives(self) -> bool:
        """Decide for the state the current frame shows; True while the expert steers."""
        sim, rule = self.sim, self.rule
        if sim.interventions != self._seen_put_backs:
            # The car left the path and was put back, at rest on the line: the model
            # drives again. Leaving the path with no takeover running is an intervention.
            self.put_backs += sim.interventions - self._seen_put_backs
            if not self.taking_over:
                self.takeovers += sim.interventions - self._seen_put_backs
            self._seen_put_backs = sim.interventions
            self.taking_over = False
            self._hint = None
        track = sim.track
        x, y = sim.car.centre
        i = track.nearest(x, y, self._hint)
        self._hint = i
        half = track.width / 2
        cte = sim.cte
        vx, vy, _ = sim.motion()
        across = vx * track.normal[i][0] + vy * track.normal[i][1]  # m/s towards the left
        if not self.taking_over:
            if abs(cte + across * rule.horizon_s) > rule.edge_share * half:
                self.taking_over, self.since = True, sim.t
                self.takeovers += 1
        elif sim.t - self.since >= rule.min_s:
            heading = math.remainder(sim.car.s.yaw - track.yaw(i), 2 * math.pi)
            if abs(cte) <= rule.back_share * half and abs(math.degrees(heading)) <= (
                rule.back_heading_deg
            ):
                self.taking_over = False
        return self.taking_over


def round_world(seed: int, round_no: int, track_no: int, n_points: int) -> tuple[int, int]:
    """(world seed, start index) for one drive: a world below 1000 (no evaluation world)."""
    rng = np.random.default_rng([seed, round_no, track_no, 0x64616767])  # "dagg"
    return int(rng.integers(1000)), int(rng.integers(n_points))


def drive(
    cfg: Config,
    track,
    model_path: str | Path,
    seconds: float,
    data_dir: str | Path,
    *,
    world_seed: int = 0,
    start_index: int = 0,
    rule: TakeoverRule | None = None,
    round_no: int = 0,
) -> dict:
    """One drive by the model under the expert's supervision, recorded as one run.

    Returns the run's run.json contents plus "path", "modes" (every recorded frame's mode,
    in order) and the drive's figures under "sim".
    """
    from rolle.car.throttle import model_throttle
    from rolle.pipeline.model import SteeringModel, autopilot_prediction
    from rolle.sim.collect import RecordedDrive
    from rolle.sim.evaluate import autonomy
    from rolle.sim.scoring import ExpertDriver
    from rolle.sim.track import load_track

    rule = rule or TakeoverRule()
    track = load_track(track)
    model = SteeringModel(model_path, threads=cfg.autopilot.threads)
    crop = model.trained_preprocess or cfg.preprocess
    drive = RecordedDrive(cfg, track, "dagger", seed=world_seed, start_index=start_index)
    sim = drive.sim
    expert = ExpertDriver(sim, cfg)  # its steering and its grip-aware throttle: both labels
    supervisor = Supervisor(sim, rule)
    writer = drive.start(
        data_dir,
        {
            "track": sim.track.name,
            "seed": world_seed,
            "driver": "dagger",
            "model": Path(model_path).name,
            "round": round_no,
            "labels": "expert",  # every row's steering and throttle, autonomous rows' too
            "takeover_rule": asdict(rule),
            "randomize": cfg.sim.randomize,
        },
    )
    cap, dt = cfg.autopilot.throttle, 1.0 / cfg.camera.fps
    modes: list[str] = []
    now = {"thr": 0.0}

    def decide(frame):
        now["label"], now["label_thr"] = expert.decide()
        now["predicted"], now["predicted_thr"] = autopilot_prediction(model, frame.image, crop)
        predicted_thr = now["predicted_thr"]
        now["mode"] = "takeover" if supervisor.expert_drives() else "autonomous"
        if now["mode"] == "takeover":
            now["thr"] = 0.0  # the model's throttle rises afresh when it drives again
            return now["label"], now["label_thr"]
        if predicted_thr is not None:  # as the car drives it (rolle.car.throttle)
            now["thr"] = model_throttle(
                predicted_thr,
                previous=now["thr"],
                dt_s=dt,
                cap=cap,
                rise_per_s=cfg.autopilot.throttle_rise_per_s,
            )
            return now["predicted"], now["thr"]
        return now["predicted"], cap

    def record(frame, _command, _throttle_value):
        writer.write(
            frame.t,
            frame.image,
            now["label"],
            now["label_thr"],
            now["mode"],
            now["predicted"],
            now["predicted_thr"],
        )
        modes.append(now["mode"])

    stats = drive.run(seconds, decide, record)
    takeover_frames = modes.count("takeover")
    result = drive.close(
        interventions=supervisor.takeovers,
        put_backs=supervisor.put_backs,
        takeover_frames=takeover_frames,
        autonomy=round(autonomy(supervisor.takeovers, stats.seconds), 2),
        mean_abs_cte_m=round(stats.mean_abs_cte, 4),
        seconds=round(stats.seconds, 3),
    )
    return {**result, "modes": modes}


@dataclass(frozen=True)
class TrainSettings:
    """How each round trains (trainer.Settings' fields that DAgger exposes)."""

    epochs: int = DEFAULT_EPOCHS
    samples_per_epoch: int = DEFAULT_SAMPLES
    lr: float = 1e-4
    batch: int = 64
    val_split: float = 0.2
    takeover_weight: float = TAKEOVER_WEIGHT  # in the loss, as `rolle train --takeover-weight`
    # Learn only from the frames the expert drove, as `rolle train` learns from a real car's
    # takeover runs (autonomous rows left out): HG-DAgger, the loop a student runs on the car.
    only_takeovers: bool = False
    warm_start: bool = False
    outputs: int = 1  # 2: steering and throttle (rolle dagger takes the start model's kind)


def _concat(a, b):
    """Two datasets as one (b's run numbers after a's), each frame keeping its loss weight."""
    from rolle.train.data import Dataset

    if a is None:
        return b
    return Dataset(
        images=np.concatenate([a.images, b.images]),
        steering=np.concatenate([a.steering, b.steering]),
        run=np.concatenate([a.run, b.run + len(a.sources)]),
        timestamps=np.concatenate([a.timestamps, b.timestamps]),
        sources=a.sources + b.sources,
        weights=np.concatenate([a.weights, b.weights]),
        throttle=np.concatenate([a.throttle, b.throttle]),
    )


def train_round(data, settings: TrainSettings, seed: int, init: dict | None = None):
    """Train PilotNet on the aggregate (from `init` weights when given); trainer.Result."""
    from rolle.train import trainer

    s = trainer.Settings(
        epochs=settings.epochs,
        samples_per_epoch=settings.samples_per_epoch,
        lr=settings.lr,
        batch=settings.batch,
        val_split=settings.val_split,
        seed=seed,
        outputs=settings.outputs,
    )
    return trainer.train(data, s, init=init)


def export(model, out: Path, crop: PreprocessConfig, seed: int, round_no: int) -> None:
    from rolle.train.export import export_onnx, model_metadata

    export_onnx(model, out, model_metadata(crop, seed, **{"rolle.dagger.round": str(round_no)}))


def run_dagger(
    cfg: Config,
    tracks: list,
    start_model: str | Path,
    rounds: int,
    out: str | Path,
    *,
    seconds: float = DEFAULT_SECONDS,
    seed: int = 0,
    work: str | Path | None = None,
    start_data: list[str] | None = None,
    settings: TrainSettings | None = None,
    rule: TakeoverRule | None = None,
    emit=None,
) -> list[dict]:
    """K rounds of drive, label, aggregate, train; returns one dict per round (what it prints)."""
    from rolle.pipeline.model import validate_model
    from rolle.sim.evaluate import autonomy
    from rolle.sim.track import load_track
    from rolle.train.data import load_dataset
    from rolle.train.export import read_weights

    settings = settings or TrainSettings()
    out = Path(out)
    work = Path(work) if work is not None else out.with_name(out.stem + ".dagger")
    tracks = [load_track(t) for t in tracks]
    crop = validate_model(start_model).trained_preprocess or cfg.preprocess
    weight = settings.takeover_weight
    data = load_dataset(start_data, crop, takeover_weight=weight) if start_data else None
    init = read_weights(start_model) if settings.warm_start else None
    driver = Path(start_model)
    lines = []
    for k in range(1, rounds + 1):
        t0, c0 = time.monotonic(), time.process_time()
        drives = []
        for j, track in enumerate(tracks):
            world, start = round_world(seed, k, j, track.n)
            drives.append(
                drive(
                    cfg,
                    track,
                    driver,
                    seconds,
                    work,
                    world_seed=world,
                    start_index=start,
                    rule=rule,
                    round_no=k,
                )
            )
        t1, c1 = time.monotonic(), time.process_time()
        keep = [
            m for d in drives for m in d["modes"] if m == "takeover" or not settings.only_takeovers
        ]
        model_path = work / f"round-{k}.onnx"
        if keep:
            paths = [
                d["path"] for d in drives if "takeover" in d["modes"] or not settings.only_takeovers
            ]
            new = load_dataset(
                paths, crop, include_autonomous=not settings.only_takeovers, takeover_weight=weight
            )
            if len(keep) != len(new):  # pragma: no cover - load_dataset reads every row, in order
                raise RuntimeError("the recorded rows and the loaded frames differ")
            data = _concat(data, new)
            result = train_round(data, settings, seed, init)
            export(result.model, model_path, crop, seed, k)
            if settings.warm_start:
                init = {name: v.clone() for name, v in result.model.state_dict().items()}
            trained = {
                "best_val_mse": round(result.val_mse[result.best_epoch - 1], 6),
                "best_epoch": result.best_epoch,
            }
        else:  # nothing new to learn from: the driver stays (from scratch, the same data and
            # seed would train it again)
            model_path.write_bytes(driver.read_bytes())
            trained = {"best_val_mse": None, "best_epoch": None}
        t2, c2 = time.monotonic(), time.process_time()
        sims = [d["sim"] for d in drives]
        frames = sum(d["frames"] for d in drives)
        drove_s = sum(s["seconds"] for s in sims)
        interventions = sum(s["interventions"] for s in sims)
        line = {
            "round": k,
            "driver": driver.name,
            "frames": frames,
            "takeover_frames": sum(s["takeover_frames"] for s in sims),
            "interventions": interventions,
            "put_backs": sum(s["put_backs"] for s in sims),
            "autonomy": round(autonomy(interventions, drove_s), 2),
            "mean_abs_cte_m": round(
                sum(s["mean_abs_cte_m"] * s["seconds"] for s in sims) / drove_s, 4
            ),
            "distance_m": round(sum(s["distance_m"] for s in sims), 3),
            "aggregate_frames": 0 if data is None else len(data),
            **trained,
            "model": str(model_path),
            "runs": [d["path"] for d in drives],
            "drive_s": round(t1 - t0, 1),
            "train_s": round(t2 - t1, 1),
            # CPU seconds, every thread: on a shared machine the wall times above grow, these do not.
            "drive_cpu_s": round(c1 - c0, 1),
            "train_cpu_s": round(c2 - c1, 1),
        }
        lines.append(line)
        if emit:
            emit(line)
        driver = model_path
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(driver.read_bytes())
    return lines


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--track",
        action="append",
        required=True,
        metavar="NAME_OR_FILE",
        help="a track file or a shipped track to drive each round; give it again for more "
        "tracks (each is driven --seconds every round)",
    )
    p.add_argument(
        "--model",
        required=True,
        metavar="START.onnx",
        help="the model that drives the first round",
    )
    p.add_argument(
        "--rounds",
        type=int,
        required=True,
        metavar="K",
        help="rounds of drive, label, aggregate and train",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="FILE.onnx",
        help="the last round's model; FILE.dagger.json (every round) goes beside it",
    )
    p.add_argument(
        "--seconds",
        type=positive_float,
        default=DEFAULT_SECONDS,
        help="simulated seconds driven on each track per round (32 frames a second)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="picks each drive's world (seeds below 1000) and start point, and the training seed",
    )
    p.add_argument(
        "--data",
        action="append",
        default=None,
        metavar="RUN",
        help="start data to aggregate from the first round on: runs as `rolle train` takes "
        "them (default: none, only the rounds' frames)",
    )
    p.add_argument(
        "--work",
        metavar="DIR",
        help="where each round's run and model go (default: FILE.dagger/ beside --out)",
    )
    p.add_argument(
        "--epochs",
        type=positive_int,
        default=DEFAULT_EPOCHS,
        help="training epochs per round, from scratch on all the frames so far",
    )
    p.add_argument(
        "--samples-per-epoch",
        type=positive_int,
        default=DEFAULT_SAMPLES,
        help="augmented samples drawn per epoch",
    )
    p.add_argument("--lr", type=positive_float, default=1e-4, help="Adam's learning rate")
    p.add_argument(
        "--only-takeovers",
        action="store_true",
        help="learn only from the frames the expert drove, as `rolle train` learns from a real "
        "car's takeover runs (the autonomous rows are still recorded)",
    )
    p.add_argument(
        "--takeover-weight",
        type=positive_float,
        default=TAKEOVER_WEIGHT,
        metavar="W",
        help="how much a takeover frame (the expert's correction) counts in the loss against "
        "any other frame, as `rolle train --takeover-weight`",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="rolle.toml: autonomous throttle, camera, [sim] (default: built-in defaults)",
    )


def dagger_command(args) -> int:
    from rolle.pipeline.model import validate_model
    from rolle.sim.track import load_track
    from rolle.train.cli import out_path, require_training_extra

    if args.rounds < 1:
        raise UserError(f"--rounds must be at least 1, got {args.rounds}")
    cfg = load(args.config)
    for t in args.track:
        load_track(t)
    start = validate_model(args.model, threads=cfg.autopilot.threads)
    if not str(args.out).endswith(".onnx"):
        raise UserError(f"--out {args.out}: the model file must end in .onnx")
    require_training_extra()
    if args.data:
        from rolle.pipeline.importers import open_sources

        for run in open_sources(args.data):  # a bad run is a one-line error before any drive
            run.close()
    out = out_path(args.out)
    settings = TrainSettings(
        epochs=args.epochs,
        samples_per_epoch=args.samples_per_epoch,
        lr=args.lr,
        takeover_weight=args.takeover_weight,
        only_takeovers=args.only_takeovers,
        outputs=len(start.outputs),
    )

    def emit(line: dict) -> None:
        print(json.dumps(line), flush=True)

    started = time.monotonic()
    lines = run_dagger(
        cfg,
        args.track,
        args.model,
        args.rounds,
        out,
        seconds=args.seconds,
        seed=args.seed,
        work=args.work,
        start_data=args.data,
        settings=settings,
        emit=emit,
    )
    summary = {
        "model": out.name,
        "start_model": str(args.model),
        "tracks": args.track,
        "seconds_per_track": args.seconds,
        "seed": args.seed,
        "start_data": args.data or [],
        "settings": asdict(settings),
        "takeover_rule": asdict(TakeoverRule()),
        "rounds": lines,
        "seconds": round(time.monotonic() - started, 1),
    }
    report = out.with_name(out.stem + ".dagger.json")
    report.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {out} after {args.rounds} rounds; every round: {report}", file=sys.stderr)
    return 0
