"""`rolle train RUN... --out FILE.onnx`: read runs, train PilotNet, export, report.

torch is imported only inside the command, so a car without the `rolle[train]`
extra gets a one-line hint instead of a traceback.
"""

from __future__ import annotations

import argparse
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

from rolle import __version__, parentdeath
from rolle.cliargs import fraction, positive_float, positive_int
from rolle.config import as_dict, load
from rolle.errors import UserError
from rolle.train.feed import ProgressFeed

# PyTorch's own index for its CPU-only build: a bare `pip install torch` on Linux takes the
# CUDA build (several GB), which training a model this small does not need.
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"


# Below this many frames (about 30 s at 32 fps) `rolle train` warns. Measured with simulator
# data (docs/learning.md, "How much data"): 160 frames already failed on one of five tracks,
# 320 and 960 drove all five. The simulator's clean tiles are the easy case, so the line sits
# at three times the least data that drove everything, rounded.
FEW_FRAMES = 1000

GUIDE = """\
how much data drives, measured: `rolle collect` data from one track, default settings but
--epochs 2, then `rolle eval --seconds 120` on the 3 shipped and 2 unseen tracks:
  5 s driving, 160 frames       best val MSE 0.0007   100% autonomy on 4 tracks, 80% on sbend
  10 s driving, 320 frames      best val MSE 0.023    100% on all 5
  30 s driving, 960 frames      best val MSE 0.0018   100% on all 5
and the shipped model, the defaults (10 epochs) on 30 min of driving on 15 tracks (57,600
frames): val MSE 0.0057, 100% on 18 tracks, within 0.11 m of the centre line on average.
On this little data the validation MSE says little (5 s had the lowest and drove worst):
judge a model with `rolle eval` or on the car. The simulator is the easy case; a real
camera needs more data than these. Fewer than 1,000 frames gets a warning.
"""


def small_data_warning(frames: int) -> str:
    return (
        f"warning: only {frames:,} frames ({frames / 32:.0f} s at 32 fps) to learn from: in the "
        "simulator 5 s of driving failed on one track in five and 30 s drove all five, and a "
        f"real car needs more; record at least {FEW_FRAMES:,} frames (rolle train --help)"
    )


def install_hint() -> str:
    """The two commands that install training, for the Python that runs this."""
    pip = f"{sys.executable} -m pip" if sys.prefix != sys.base_prefix else "python3 -m pip"
    return (
        f"{pip} install torch --index-url {TORCH_CPU_INDEX} (the CPU build), then "
        f"{pip} install 'rolle[train]'; for an NVIDIA GPU see docs/learning.md"
    )


def require_training_extra() -> None:
    missing = []
    for name in ("torch", "onnx"):
        try:
            __import__(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise UserError(f"rolle train needs {' and '.join(missing)}: {install_hint()}")


def out_path(text: str) -> Path:
    out = Path(text)
    if out.suffix != ".onnx":
        raise UserError(f"--out {text}: the model file must end in .onnx")
    if out.is_dir():
        raise UserError(f"--out {text} is a folder, not a file")
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def frame_kinds(sources: list[dict]) -> dict[str, int]:
    """Frames of each kind over all sources: manual, takeover, autonomous used / left out, excluded."""
    from rolle.train.data import KINDS

    return {k: int(sum(src[k] for src in sources)) for k in KINDS}


def describe_kinds(kinds: dict[str, int], takeover_weight: float) -> str:
    used = [f"{kinds['manual']} manual", f"{kinds['takeover']} takeover"]
    if kinds["takeover"]:
        used[-1] += f" (weighted {takeover_weight:g})"
    if kinds["autonomous_used"]:
        used.append(f"{kinds['autonomous_used']} autonomous")
    out = []
    if kinds["autonomous_left_out"]:
        out.append(f"{kinds['autonomous_left_out']} autonomous")
    if kinds["excluded"]:
        out.append(f"{kinds['excluded']} excluded")
    return ", ".join(used) + (f"; left out {', '.join(out)}" if out else "")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = GUIDE
    p.add_argument(
        "runs",
        nargs="+",
        metavar="RUN",
        help="run folders or run zips, folders of runs, Udacity simulator logs or Donkeycar "
        "tubs, in any mix",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="FILE.onnx",
        help="the model to write; FILE.report.json, FILE.loss.png and FILE.hist.png go beside it",
    )
    p.add_argument(
        "--epochs",
        type=positive_int,
        default=10,
        help="passes of --samples-per-epoch samples; the epoch with the lowest validation MSE "
        "is the one exported",
    )
    p.add_argument(
        "--samples-per-epoch",
        type=positive_int,
        default=20000,
        help="augmented samples drawn from the training frames per epoch",
    )
    p.add_argument("--lr", type=positive_float, default=1e-4, help="Adam's learning rate")
    p.add_argument("--batch", type=positive_int, default=64, help="samples per training step")
    p.add_argument(
        "--val-split",
        type=fraction,
        default=0.2,
        help="share of the frames held out for validation, in blocks of about 10 s",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="fixes the split, the first weights and every augmentation",
    )
    p.add_argument(
        "--balance",
        action="store_true",
        help="draw no steering bin more often than the median bin, so the straight-ahead "
        "peak and a favourite side stop drowning the curves",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="rolle.toml whose preprocess crop the model learns with (default: the built-in "
        "crop, crop_top 0.2)",
    )
    p.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="where to train: auto takes a CUDA GPU when torch sees one, else the CPU",
    )
    from rolle.train.data import TAKEOVER_WEIGHT

    p.add_argument(
        "--include-autonomous",
        action="store_true",
        help="also learn from frames the autopilot drove (default: left out, their labels "
        "are a model's own guesses)",
    )
    p.add_argument(
        "--takeover-weight",
        type=positive_float,
        default=TAKEOVER_WEIGHT,
        metavar="W",
        help="how much a takeover frame (a correction of the model) counts in the loss "
        "against a manual one",
    )
    p.add_argument(
        "--outputs",
        choices=("steering", "steering,throttle"),
        default="steering",
        help="what the model predicts: steering (the car drives at the constant autonomous "
        "throttle) or steering,throttle (the model chooses its speed, under that throttle "
        "as a cap; the runs' recorded throttle is the label)",
    )
    p.add_argument(
        "--throttle-weight",
        type=positive_float,
        default=0.5,
        metavar="W",
        help="with --outputs steering,throttle: the throttle's weight in the loss against "
        "the steering's 1 (default 0.5: steering keeps the car on the road)",
    )
    p.add_argument(
        "--throttle-smooth-s",
        type=float,
        default=None,
        metavar="S",
        help="a person's recorded throttle is averaged over this many seconds before it is "
        "learned (default 1.0; 0: as recorded; the simulator expert's is never smoothed)",
    )
    p.add_argument(
        "--no-augment",
        action="store_true",
        help="learn from the frames as recorded: no flips, shifts, tilts, shadows or "
        "brightness changes (default: augmented)",
    )
    p.add_argument(
        "--progress",
        metavar="FILE",
        help="append one JSON line per progress step to FILE (epoch, batch, loss, val_loss, "
        "samples_per_s, eta_s, device): what the daemon's training jobs read (default: none)",
    )


def train_command(args) -> int:
    parentdeath.from_env()  # started by a daemon's training job: end with the daemon
    require_training_extra()
    import torch

    from rolle.train import card as cards
    from rolle.train import device as devices
    from rolle.train.augment import NONE, Augment
    from rolle.train.data import TAKEOVER_WEIGHT, THROTTLE_SMOOTH_S, load_dataset
    from rolle.train.export import OPSET, export_onnx, model_metadata
    from rolle.train.model import PilotNet, parameter_count
    from rolle.train.progress import Progress, clock
    from rolle.train.report import write_report
    from rolle.train.trainer import Settings, train

    cfg = load(getattr(args, "config", None))
    out = out_path(args.out)
    device = devices.pick(getattr(args, "device", "auto"))
    settings = Settings(
        epochs=args.epochs,
        samples_per_epoch=args.samples_per_epoch,
        lr=args.lr,
        batch=args.batch,
        val_split=args.val_split,
        seed=args.seed,
        balance=bool(getattr(args, "balance", False)),
        outputs=2 if getattr(args, "outputs", "steering") == "steering,throttle" else 1,
        throttle_weight=getattr(args, "throttle_weight", 0.5),
        augment=NONE if getattr(args, "no_augment", False) else Augment(),
    )
    smooth_s = getattr(args, "throttle_smooth_s", None)
    if smooth_s is not None and not 0.0 <= smooth_s <= 10.0:
        raise UserError(f"--throttle-smooth-s must lie between 0 and 10, got {smooth_s:g}")
    feed = ProgressFeed(getattr(args, "progress", None), settings, str(device))

    t0 = time.monotonic()
    loading = Progress(1)

    def loaded(done: int, total: int) -> None:
        loading.total = total
        loading.update(done, f"reading frames {done}/{total}")
        feed.loading(done, total)

    include_autonomous = bool(getattr(args, "include_autonomous", False))
    takeover_weight = getattr(args, "takeover_weight", TAKEOVER_WEIGHT)
    data = load_dataset(
        args.runs,
        cfg.preprocess,
        include_autonomous=include_autonomous,
        progress=loaded,
        takeover_weight=takeover_weight,
        throttle_smooth_s=THROTTLE_SMOOTH_S if smooth_s is None else smooth_s,
    )
    loading.close()
    load_s = time.monotonic() - t0
    if len(data) < 10:
        raise UserError(f"only {len(data)} frames to learn from: record at least 10")
    kinds = frame_kinds(data.sources)
    print(
        f"read {len(data)} frames from {len(data.sources)} source(s) in {load_s:.1f} s: "
        + describe_kinds(kinds, takeover_weight),
        file=sys.stderr,
    )
    if len(data) < FEW_FRAMES:
        print(small_data_warning(len(data)), file=sys.stderr)
    print(devices.describe(device), file=sys.stderr)

    bar = Progress(settings.epochs * settings.samples_per_epoch)
    last = {"val": None}

    def on_batch(epoch: int, seen: int, running: float) -> None:
        val = f"  val {last['val']:.4f}" if last["val"] is not None else ""
        done = (epoch - 1) * settings.samples_per_epoch + seen
        bar.update(done, f"epoch {epoch}/{settings.epochs}  train {running:.4f}{val}")
        feed.batch(epoch, seen, running)

    def on_epoch(epoch: int, train_mse: float, val_mse: float, seconds: float) -> None:
        last["val"] = val_mse
        rate = settings.samples_per_epoch / seconds if seconds > 0 else 0.0
        bar.print(
            f"epoch {epoch}/{settings.epochs}: train MSE {train_mse:.5f}  val MSE {val_mse:.5f}"
            f"  ({seconds:.1f} s, {rate:.0f} samples/s)"
        )
        feed.epoch(epoch, train_mse, val_mse, rate)

    try:
        result = train(data, settings, on_batch=on_batch, on_epoch=on_epoch, device=device)
    except ValueError as exc:  # a split that cannot be made from this little data
        raise UserError(str(exc)) from None
    finally:
        bar.close()

    created = datetime.now(UTC).astimezone().isoformat(timespec="seconds")
    diff = export_onnx(result.model, out, model_metadata(cfg.preprocess, settings.seed, created))

    per_run = {}
    for i, src in enumerate(data.sources):
        per_run[i] = src | {
            "train_frames": int((data.run[result.train_idx] == i).sum()),
            "val_frames": int((data.run[result.val_idx] == i).sum()),
        }
    report = {
        "model": out.name,
        "created": created,
        "software": {"rolle": __version__, "torch": torch.__version__},
        "architecture": "PilotNet (Bojarski et al. 2016), ELU, output clamped to [-1, 1]",
        "parameters": parameter_count(PilotNet(settings.outputs)),
        "outputs": "steering,throttle" if settings.outputs == 2 else "steering",
        "onnx": {"opset": OPSET, "max_abs_diff_vs_torch": diff},
        "seed": settings.seed,
        "epochs": settings.epochs,
        "best_epoch": result.best_epoch,
        "best_val_mse": result.val_mse[result.best_epoch - 1],
        "train_mse": result.train_mse,
        "val_mse": result.val_mse,
        "val_throttle_mse": result.val_throttle_mse or None,
        "epoch_seconds": [round(s, 2) for s in result.epoch_seconds],
        "hyperparameters": {
            "lr": settings.lr,
            "batch": settings.batch,
            "samples_per_epoch": settings.samples_per_epoch,
            "val_split": settings.val_split,
            "balance": settings.balance,
            "loss": "MSE" if kinds["takeover"] == 0 or takeover_weight == 1 else "weighted MSE",
            "takeover_weight": takeover_weight,
            "throttle_weight": settings.throttle_weight if settings.outputs == 2 else None,
            "throttle_smooth_s": THROTTLE_SMOOTH_S if smooth_s is None else smooth_s,
            "include_autonomous": include_autonomous,
            "optimizer": "Adam",
            "augment_on": settings.augment != NONE,
            "augment": settings.augment.as_dict(),
            "split": "contiguous time blocks",
        },
        "preprocess": as_dict(cfg.preprocess),
        "samples": {
            "frames": len(data),
            "train_frames": int(len(result.train_idx)),
            "val_frames": int(len(result.val_idx)),
            "gap_frames_unused": int(len(data) - len(result.train_idx) - len(result.val_idx)),
            **kinds,
            "augmented_per_epoch": settings.samples_per_epoch,
            "augmented_total": result.samples_seen,
        },
        "steering_histogram": {
            "edges": result.hist_before["edges"],
            "before": result.hist_before["counts"],
            "after": result.hist_after["counts"],
        },
        "sources": list(per_run.values()),
        "seconds": {
            "load": round(load_s, 1),
            "train": round(result.seconds, 1),
            "total": round(time.monotonic() - t0, 1),
        },
        "threads": torch.get_num_threads(),
        "device": str(device),
    }
    paths = write_report(out, report)
    # What the model predicts, its output's columns (as its `rolle.outputs` metadata says).
    outputs = ["steering", "throttle"] if settings.outputs == 2 else ["steering"]
    card = cards.write(cards.card_path(out), cards.from_report(report, out, outputs))
    feed.done(out, card)
    print(
        f"wrote {out} (best epoch {result.best_epoch}, val MSE "
        f"{report['best_val_mse']:.5f}, {clock(time.monotonic() - t0)} in all)"
    )
    print(f"report: {paths['json']}, {paths['loss']}, {paths['hist']}, card: {card}")
    return 0
