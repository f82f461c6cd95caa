"""Small synthetic runs for tests and benchmarks: a grey road on a lawn that bends with steering.

Not a simulator: each frame is drawn on its own, the road bending left for negative
steering and right for positive, so a model has something real (and mirror
symmetric) to learn in a few hundred frames. Needs no torch.
"""

from __future__ import annotations

import os

import numpy as np

from rolle.config import Config
from rolle.pipeline.runwriter import RunWriter, run_meta


def road_frame(
    steering: float, rng: np.random.Generator, width: int = 320, height: int = 240
) -> np.ndarray:
    """One upright BGR frame whose road curves the way `steering` says."""
    lawn = np.array([60, 140, 70], np.float32) * rng.uniform(0.8, 1.2)
    img = np.empty((height, width, 3), np.float32)
    img[:] = lawn
    img += rng.normal(0, 8, (height, width, 1)).astype(np.float32)
    horizon = int(height * 0.35)
    img[:horizon] = (220, 200, 170)  # sky, cropped away by the default preprocessing
    ys = np.arange(horizon, height)
    depth = (height - ys) / (height - horizon)  # 0 at the bottom, 1 at the horizon
    centre = width / 2 + steering * width * 0.45 * depth**2
    half = 0.42 * width * (1 - depth) + 10
    cols = np.arange(width)[None, :]
    road = np.abs(cols - centre[:, None]) < half[:, None]
    grey = 125 * rng.uniform(0.8, 1.2)
    rows = img[horizon:]
    rows[road] = grey + rng.normal(0, 4, (int(road.sum()), 1))
    return np.clip(img, 0, 255).astype(np.uint8)


def write_road_run(
    data_dir: str | os.PathLike,
    frames: int,
    seed: int = 0,
    fps: float = 20.0,
    run_id: str | None = None,
    mode: str = "manual",
    bias: float = 0.0,
    varying_throttle: bool = False,
) -> RunWriter:
    """Record a run of `frames` synthetic frames with smoothly varying steering; returns the
    closed writer. The throttle is 0.3, or with `varying_throttle` slower the sharper the
    curve (0.8 straight ahead, 0.2 at full lock), as a driver who knows the grip would."""
    rng = np.random.default_rng(seed)
    writer = RunWriter.create(data_dir, run_meta(Config(), "synthetic"), fsync=False, run_id=run_id)
    t0 = 1_700_000_000.0 + seed * 10_000
    phase = rng.uniform(0, 2 * np.pi)
    for i in range(frames):
        s = float(np.clip(0.8 * np.sin(phase + i / (fps * 2.0)) + bias, -1.0, 1.0))
        thr = 0.8 - 0.6 * abs(s) if varying_throttle else 0.3
        writer.write(t0 + i / fps, road_frame(s, rng), s, thr, mode)
    writer.close()
    return writer


def write_road_runs(data_dir, runs: int, frames: int, seed: int = 0) -> list:
    return [
        write_road_run(data_dir, frames, seed=seed + i, run_id=f"road-{seed + i}")
        for i in range(runs)
    ]
