"""Open-loop scoring: a model's steering against the recorded human's, frame by frame.

The frames that count are the ones `rolle train` would learn from: not excluded, and
driven by a person (manual or takeover; autonomous frames' labels are a model's own
guesses) unless autonomous frames are asked for. MSE and mean absolute error are over
those frames; the page also gets the prediction for every frame, to draw the curve.

Each frame goes through the car's own preprocessing with the crop the model was
trained with (its ONNX metadata), else the crop recorded in the run's run.json, else
the defaults: the numbers are what the model would have answered on the car.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from rolle.config import PreprocessConfig
from rolle.pipeline.model import SteeringModel
from rolle.pipeline.preprocess import preprocess
from rolle.pipeline.runreader import Run, Sample, is_excluded, open_run

BATCH = 32  # small enough that a paused job stops within a few tens of milliseconds
DISAGREEMENTS = 10
APART_S = 2.0  # two listed moments are at least this far apart: one stretch, one entry


def crop_for(model: SteeringModel, run_meta: dict) -> PreprocessConfig:
    """The crop to score with: the model's training crop, else the run's, else the default."""
    trained = getattr(model, "trained_preprocess", None)
    if trained is not None:
        return trained
    recorded = run_meta.get("preprocess")
    if isinstance(recorded, dict):
        try:
            cfg = PreprocessConfig(
                crop_top=float(recorded.get("crop_top", PreprocessConfig.crop_top)),
                crop_bottom=float(recorded.get("crop_bottom", PreprocessConfig.crop_bottom)),
            )
            cfg.validate()
            return cfg
        except (TypeError, ValueError):
            pass
    return PreprocessConfig()


def counts(sample: Sample, include_autonomous: bool = False) -> bool:
    """Whether a (kept) frame's label is a person's steering."""
    return include_autonomous or sample.mode != "autonomous"


def predict(
    run: Run,
    samples: Sequence[Sample],
    model: SteeringModel,
    cfg: PreprocessConfig,
    *,
    workers: int = 1,
    batch: int = BATCH,
    progress: Callable[[int, int], None] | None = None,
    gate: Callable[[], None] | None = None,
) -> np.ndarray:
    """The model's steering for each sample, float32. `gate()` runs before each batch (it may wait).

    With one worker everything runs in the calling thread; with more, frames are decoded
    and preprocessed in a pool while the model answers the batch before.
    """
    return predict_both(
        run, samples, model, cfg, workers=workers, batch=batch, progress=progress, gate=gate
    )[0]


def predict_both(
    run: Run,
    samples: Sequence[Sample],
    model: SteeringModel,
    cfg: PreprocessConfig,
    *,
    workers: int = 1,
    batch: int = BATCH,
    progress: Callable[[int, int], None] | None = None,
    gate: Callable[[], None] | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """`predict`, with the model's throttle for each sample (None for a steering-only model)."""
    total = len(samples)
    out = np.empty(total, np.float32)
    thr = np.empty(total, np.float32) if getattr(model, "predicts_throttle", False) else None

    def answer(start: int, x: np.ndarray) -> None:
        if thr is None:
            out[start : start + len(x)] = model.predict_batch(x)
            return
        steer, throttle = model.predict_both_batch(x)
        out[start : start + len(x)] = steer
        thr[start : start + len(x)] = throttle

    def prepared(s: Sample) -> np.ndarray:
        return preprocess(run.load_image(s), cfg)

    starts = range(0, total, batch)
    if workers <= 1:
        for start in starts:
            if gate:
                gate()
            part = samples[start : start + batch]
            answer(start, np.stack([prepared(s) for s in part]))
            if progress:
                progress(start + len(part), total)
        return out, thr
    with ThreadPoolExecutor(workers, thread_name_prefix="score") as pool:
        pending = [pool.submit(prepared, s) for s in samples[0:batch]]
        for start in starts:
            if gate:
                gate()
            x = np.stack([f.result() for f in pending])
            nxt = start + batch
            pending = [pool.submit(prepared, s) for s in samples[nxt : nxt + batch]]
            answer(start, x)
            if progress:
                progress(start + len(x), total)
    return out, thr


def errors(human: np.ndarray, predicted: np.ndarray) -> tuple[float | None, float | None]:
    """(MSE, mean absolute error) in float64; (None, None) for no frames."""
    if len(human) == 0:
        return None, None
    diff = predicted.astype(np.float64) - human.astype(np.float64)
    return float(np.mean(diff * diff)), float(np.mean(np.abs(diff)))


def disagreements(
    samples: Sequence[Sample],
    predicted: np.ndarray,
    t0: float,
    n: int = DISAGREEMENTS,
    apart_s: float = APART_S,
) -> list[dict]:
    """The n frames where model and human differ most, each at least apart_s from the others.

    Each moment's `t` is seconds from `t0`, the run's first frame: the samples may start
    later (a trimmed start, autonomous frames), and the page shows a frame's time from there.
    """
    if not samples:
        return []
    human = np.array([s.steering for s in samples])
    gap = np.abs(predicted.astype(np.float64) - human)
    picked: list[int] = []
    for i in np.argsort(-gap, kind="stable"):
        if len(picked) == n:
            break
        t = samples[i].timestamp
        if all(abs(t - samples[j].timestamp) >= apart_s for j in picked):
            picked.append(int(i))
    return [
        {
            "frame": samples[i].frame,
            "t": round(samples[i].timestamp - t0, 3),
            "steering": samples[i].steering,
            "predicted": round(float(predicted[i]), 6),
            "error": round(float(gap[i]), 6),
        }
        for i in picked
    ]


def score_samples(
    run: Run,
    model: SteeringModel,
    include_autonomous: bool = False,
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """`rolle score`: the counted frames of a run whose exclusions were already dropped."""
    samples = [s for s in run.samples if counts(s, include_autonomous)]
    predicted, thr = predict_both(
        run, samples, model, crop_for(model, run.meta), workers=workers, progress=progress
    )
    mse, mae = errors(np.array([s.steering for s in samples]), predicted)
    out = {"run": run.id, "frames": len(samples), "mse": mse, "mae": mae}
    if thr is not None:
        out["throttle_mse"], out["throttle_mae"] = errors(
            np.array([s.throttle for s in samples]), thr
        )
    return out


def score_run_dir(
    run_dir: Path,
    model: SteeringModel | Path,
    threads: int = 1,
    progress: Callable[[int, int], None] | None = None,
    gate: Callable[[], None] | None = None,
) -> dict:
    """The page's score: every frame predicted (for the curve), errors over the counted ones.

    `model` is a model file (loaded here), or anything that answers like a SteeringModel
    (`name`, `trained_preprocess`, `predict_batch`): the daemon's scoring jobs pass a model
    running in its sandbox process.
    """
    if isinstance(model, str | Path):
        model = SteeringModel(model, threads=threads)
    with open_run(run_dir, check_images=False) as run:
        ranges = run.excluded
        samples = run.samples
        predicted, thr = predict_both(
            run, samples, model, crop_for(model, run.meta), progress=progress, gate=gate
        )
        mask = np.array(
            [counts(s) and not is_excluded(ranges, s.frame) for s in samples], dtype=bool
        )
        human = np.array([s.steering for s in samples])
        mse, mae = errors(human[mask], predicted[mask])
        kept = [s for s, m in zip(samples, mask, strict=True) if m]
        throttle = {}
        if thr is not None:  # a model that predicts throttle: its error against the driver's
            recorded = np.array([s.throttle for s in samples])
            t_mse, t_mae = errors(recorded[mask], thr[mask])
            throttle = {
                "throttle_mse": t_mse,
                "throttle_mae": t_mae,
                "predicted_throttle": [round(float(v), 6) for v in thr],
            }
        return {
            "run": run.id,
            "model": model.name,
            "frames": int(mask.sum()),
            "mse": mse,
            "mae": mae,
            "excluded": [list(r) for r in ranges],
            "frame": [s.frame for s in samples],
            "predicted": [round(float(v), 6) for v in predicted],
            "disagreements": disagreements(
                kept, predicted[mask], samples[0].timestamp if samples else 0.0
            ),
            **throttle,
        }


def pooled(results: list[dict]) -> dict:
    """The line over all runs: errors over every counted frame together, not a mean of runs."""
    frames = sum(r["frames"] for r in results)
    counted = [r for r in results if r["frames"]]
    line = {"run": "all", "runs": len(results), "frames": frames, "mse": None, "mae": None}
    if frames:
        line["mse"] = math.fsum(r["mse"] * r["frames"] for r in counted) / frames
        line["mae"] = math.fsum(r["mae"] * r["frames"] for r in counted) / frames
        if counted and all("throttle_mse" in r for r in counted):
            for key in ("throttle_mse", "throttle_mae"):
                line[key] = math.fsum(r[key] * r["frames"] for r in counted) / frames
    return line
