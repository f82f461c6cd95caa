"""Training data: every frame decoded and preprocessed once, then streamed as augmented batches.

Frames are kept as the model's input, uint8 [3, 66, 200] YUV planes (40 KB a
frame, 1 GB for 25,000 frames), so an epoch never decodes a JPEG again and
nothing is written to disk. Batches are drawn at random from the training
indices, optionally weighted to flatten the steering histogram, and augmented
on the fly.

Which frames: those a person steered, `manual` and `takeover` (autonomous mode with the
pilot correcting the model: the corrections DAgger learns from); `autonomous` frames
only when asked, and never the frames run.json excludes. Each frame carries a loss
weight: takeover frames count TAKEOVER_WEIGHT times a manual frame in the loss.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from rolle.config import PreprocessConfig
from rolle.pipeline.importers import open_sources
from rolle.pipeline.preprocess import INPUT_SHAPE, preprocess
from rolle.pipeline.runreader import Run, RunError
from rolle.train.augment import Augment, augment_batch

HIST_BINS = 21  # as rolle.pipeline.runreader.steering_histogram: a bin centred on straight ahead
# How much a takeover frame counts in the loss against a manual one. Still provisional: in the
# DAgger measurement (docs/learning.md) weights 1, 2 and 4 all scored 100% held out, no winner.
TAKEOVER_WEIGHT = 2.0
# A person's throttle is averaged over this long, centred (docs/learning.md: against a keyboard
# driver's taps, bench/throttle_smoothing.py, label MAE 0.069 at 1 s against 0.100 at 0.5 s,
# and at the braking points 0.052 against 0.045; 2 s, 0.062, starts to blur those points).
THROTTLE_SMOOTH_S = 1.0


@dataclass
class Dataset:
    images: np.ndarray  # uint8 [N, 3, 66, 200]
    steering: np.ndarray  # float32 [N]
    run: np.ndarray  # int [N]: index into sources
    timestamps: np.ndarray  # float64 [N]
    sources: list[dict] = field(default_factory=list)
    weights: np.ndarray | None = None  # float32 [N]: each frame's weight in the loss (default 1)
    # float32 [N]: the throttle each frame was driven with (smoothed: `smooth_throttle`)
    throttle: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.weights is None:
            self.weights = np.ones(len(self.steering), np.float32)
        if self.throttle is None:
            self.throttle = np.zeros(len(self.steering), np.float32)

    def __len__(self) -> int:
        return len(self.steering)


KINDS = ("manual", "takeover", "autonomous_used", "autonomous_left_out", "excluded")


def _frames(run: Run, include_autonomous: bool) -> tuple[list, dict]:
    """The frames to learn from, and how many of each kind the run had."""
    # Frames the autopilot steered carry the model's own guesses as labels: learning
    # from them would teach a model its own mistakes.
    chosen, kinds = [], dict.fromkeys(KINDS, 0)
    kinds["excluded"] = run.excluded_frames  # the importers already left them out
    for s in run.samples:
        if s.mode == "autonomous":
            kinds["autonomous_used" if include_autonomous else "autonomous_left_out"] += 1
            if not include_autonomous:
                continue
        else:
            kinds["takeover" if s.mode == "takeover" else "manual"] += 1
        chosen.append(s)
    return chosen, kinds


def _nothing_to_learn(sources: list[dict]) -> str:
    left_out = sum(src["autonomous_left_out"] for src in sources)
    excluded = sum(src["excluded"] for src in sources)
    why = []
    if left_out:
        why.append(f"{left_out} autopilot frames left out (--include-autonomous uses them)")
    if excluded:
        why.append(f"{excluded} frames excluded in run.json")
    return "no manually driven frames to learn from" + (f": {'; '.join(why)}" if why else "")


def load_dataset(
    paths,
    preprocess_cfg: PreprocessConfig,
    include_autonomous: bool = False,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    takeover_weight: float = TAKEOVER_WEIGHT,
    throttle_smooth_s: float = THROTTLE_SMOOTH_S,
) -> Dataset:
    """Read runs (folders, zips, Udacity logs, Donkeycar tubs) into memory, preprocessed.

    Each source's entry counts its frames by kind: manual, takeover, autonomous_used,
    autonomous_left_out and excluded. The throttle of a run a person drove is smoothed
    over `throttle_smooth_s` (`smooth_throttle`); the simulator's expert's is kept as is.
    """
    runs = open_sources(paths)
    try:
        selections = [_frames(r, include_autonomous) for r in runs]
        sources = []
        jobs = []
        for ri, (run, (samples, kinds)) in enumerate(zip(runs, selections, strict=True)):
            sources.append(
                {
                    "path": run.source,
                    "id": run.id,
                    "format": run.meta.get("format", "rolle"),
                    "frames": len(samples),
                    **kinds,
                }
            )
            jobs.extend((ri, run, s) for s in samples)
        total = len(jobs)
        if total == 0:
            raise RunError(_nothing_to_learn(sources))
        images = np.empty((total, *INPUT_SHAPE), np.uint8)
        steering = np.empty(total, np.float32)
        run_ids = np.empty(total, np.int32)
        stamps = np.empty(total, np.float64)
        weights = np.ones(total, np.float32)
        throttle = np.empty(total, np.float32)
        for i, (ri, _run, s) in enumerate(jobs):
            steering[i] = s.steering
            throttle[i] = s.throttle
            run_ids[i] = ri
            stamps[i] = s.timestamp
            if s.mode == "takeover":
                weights[i] = takeover_weight
        for ri, run in enumerate(runs):
            sim = run.meta.get("sim") if isinstance(run.meta.get("sim"), dict) else {}
            if sim.get("driver") == "expert" or sim.get("labels") == "expert":
                continue  # the simulator expert's speed profile: nothing to smooth
            mine = np.flatnonzero(run_ids == ri)
            throttle[mine] = smooth_throttle(stamps[mine], throttle[mine], throttle_smooth_s)

        def decode(i: int) -> int:
            _ri, run, s = jobs[i]
            # OpenCV releases the GIL while decoding and resizing: threads really run in parallel.
            images[i] = preprocess(run.load_image(s), preprocess_cfg).astype(np.uint8)
            return i

        n_workers = workers or min(4, os.cpu_count() or 1)
        with ThreadPoolExecutor(n_workers) as pool:
            for done, _ in enumerate(pool.map(decode, range(total)), start=1):
                if progress and (done % 256 == 0 or done == total):
                    progress(done, total)
        return Dataset(images, steering, run_ids, stamps, sources, weights, throttle)
    finally:
        for run in runs:
            run.close()


def smooth_throttle(timestamps: np.ndarray, throttle: np.ndarray, window_s: float) -> np.ndarray:
    """A person's throttle as a centred moving average over `window_s` seconds (0: as is).

    A thumb on a trigger or a key held and let go gives a throttle that jumps between a
    few values many times a second; a model cannot learn when the jumps come, only the
    speed they average to, and it learns that faster from the average. Centred, so a
    braking point stays where it was. Frames in timestamp order; gaps split nothing (the
    window is by time, not by frame count)."""
    t = np.asarray(timestamps, np.float64)
    y = np.asarray(throttle, np.float64)
    if window_s <= 0 or len(y) < 2:
        return y.astype(np.float32)
    order = np.argsort(t, kind="stable")
    ts, ys = t[order], y[order]
    sums = np.concatenate([[0.0], np.cumsum(ys)])
    lo = np.searchsorted(ts, ts - window_s / 2, side="left")
    hi = np.searchsorted(ts, ts + window_s / 2, side="right")
    out = np.empty_like(ys)
    out[order] = (sums[hi] - sums[lo]) / (hi - lo)
    return out.astype(np.float32)


def balance_weights(steering: np.ndarray, bins: int = HIST_BINS) -> np.ndarray:
    """Sampling weights that cut every steering bin down to the median bin size.

    The straight-ahead peak of a normal run (and a driver's favourite side) then
    stops drowning the curves, yet a frame from a sparse bin is never drawn more
    often than a frame from a median one: rare frames are not repeated a
    thousand times.
    """
    which = np.clip(((steering + 1.0) / 2.0 * bins).astype(int), 0, bins - 1)
    counts = np.bincount(which, minlength=bins).astype(np.float64)
    cap = np.median(counts[counts > 0])
    per_bin = np.minimum(counts, cap)
    w = per_bin[which] / counts[which]
    return w / w.sum()


def batches(
    data: Dataset,
    indices: np.ndarray,
    batch_size: int,
    n_samples: int,
    rng: np.random.Generator,
    aug: Augment,
    weights: np.ndarray | None = None,
    loss_weights: bool = False,
    throttle: bool = False,
) -> Iterator[tuple[np.ndarray, ...]]:
    """Yield augmented (x float32 [B, 3, 66, 200], y float32 [B]) until n_samples are drawn.

    `weights` are the chances of drawing each index (balancing); with `loss_weights`
    each batch also carries its frames' loss weights, (x, y, w float32 [B]); with
    `throttle`, last, their throttle (which no augmentation changes: a mirrored or
    shifted road asks for the same speed).
    """
    if len(indices) == 0:
        raise ValueError("no training frames")
    cdf = None
    if weights is not None:
        cdf = np.cumsum(weights)
        cdf /= cdf[-1]
    left = n_samples
    while left > 0:
        n = min(batch_size, left)
        if cdf is None:
            pick = indices[rng.integers(0, len(indices), size=n)]
        else:
            pick = indices[np.minimum(np.searchsorted(cdf, rng.random(n)), len(indices) - 1)]
        x = data.images[pick].astype(np.float32)
        y = data.steering[pick].copy()
        out = augment_batch(x, y, rng, aug)
        if loss_weights:
            out = (*out, data.weights[pick])
        if throttle:
            out = (*out, data.throttle[pick].copy())
        yield out
        left -= n
