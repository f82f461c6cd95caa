"""Augmentation of preprocessed batches, in memory, while training runs.

It works on the model's own input (float32 [N, 3, 66, 200] YUV planes, 0..255):
flipping, shifting and darkening commute with the crop and resize, so there is no
need to go back to the full camera frame, and a batch costs a few milliseconds.

- flip: mirror left-right and negate steering (the paper's; it also cancels a
  driver's left or right bias, since every frame's mirror is equally likely);
- shadow: darken one side of a random line across the frame (the paper's);
- brightness: scale the whole frame's light;
- shift: move the picture sideways a few pixels and correct steering, which
  approximates a small heading error and teaches the way back;
- tilt: move the picture up or down a few rows, steering unchanged: a camera knocked
  a few degrees up or down on its mount. Turning a camera about its horizontal axis
  moves the whole picture alike whatever the depth (to first order in the angle), so
  this is the same scene from the same car, and the right steering is the same. The
  rows that come into view are the edge row repeated (the stored frames hold only the
  crop); about 1.6 model rows a degree with the default camera and crop.

Darkening by f is done as RGB scaling would do it: Y times f, and U and V pulled
towards their neutral 128 by the same f, since YUV is linear in RGB.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

NEUTRAL_CHROMA = 128.0


@dataclass(frozen=True)
class Augment:
    flip_p: float = 0.5
    brightness: tuple[float, float] = (0.55, 1.35)
    shadow_p: float = 0.5
    shadow_factor: tuple[float, float] = (0.45, 0.85)
    shift_px: int = 8  # in the 200-pixel-wide model input
    shift_steering_per_px: float = 0.005  # steering added per pixel the picture moves right
    tilt_px: int = 5  # rows up or down in the 66-row input: about +-3 degrees of camera pitch
    tilt_p: float = 0.5  # share of the frames tilted (the rest keep the camera as it was)

    def as_dict(self) -> dict:
        return asdict(self)


NONE = Augment(
    flip_p=0.0,
    brightness=(1.0, 1.0),
    shadow_p=0.0,
    shift_px=0,
    shift_steering_per_px=0.0,
    tilt_px=0,
)


def flip(x: np.ndarray, y: np.ndarray, which: np.ndarray) -> None:
    """Mirror the chosen frames in place and negate their steering."""
    x[which] = x[which][..., ::-1]
    y[which] = -y[which]


def darken(planes: np.ndarray, factor: np.ndarray) -> None:
    """Scale light in place: planes [N, 3, H, W], factor [N, H, W] or [N, 1, 1]."""
    planes[..., 0, :, :] *= factor
    planes[..., 1:, :, :] -= NEUTRAL_CHROMA
    planes[..., 1:, :, :] *= np.expand_dims(factor, -3)
    planes[..., 1:, :, :] += NEUTRAL_CHROMA


def shadow_masks(n: int, h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """n boolean [h, w] masks, each one side of a random line from the top edge to the bottom."""
    top = rng.uniform(0, w, size=(n, 1, 1))
    bottom = rng.uniform(0, w, size=(n, 1, 1))
    rows = np.linspace(0.0, 1.0, h, dtype=np.float64)[None, :, None]
    cols = np.arange(w, dtype=np.float64)[None, None, :]
    left_of_line = cols < top + (bottom - top) * rows
    flip_side = rng.random(n) < 0.5
    return left_of_line ^ flip_side[:, None, None]


def shift(x: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Move each frame's picture px[i] pixels right (negative: left), repeating the edge column."""
    w = x.shape[-1]
    out = np.empty_like(x)
    # A slice copy per frame: ten times faster than one gather over the whole batch.
    for i, s in enumerate(int(v) for v in px):
        s = max(-w + 1, min(w - 1, s))
        if s > 0:
            out[i, ..., s:] = x[i, ..., : w - s]
            out[i, ..., :s] = x[i, ..., :1]
        elif s < 0:
            out[i, ..., : w + s] = x[i, ..., -s:]
            out[i, ..., w + s :] = x[i, ..., -1:]
        else:
            out[i] = x[i]
    return out


def tilt(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Move each frame's picture rows[i] rows down (negative: up), repeating the edge row."""
    # The sideways shift on the frames with rows and columns swapped: its output keeps the
    # swapped view's memory layout, so swapping back gives an ordinary C-ordered batch.
    return shift(x.swapaxes(-1, -2), rows).swapaxes(-1, -2)


def augment_batch(
    x: np.ndarray, y: np.ndarray, rng: np.random.Generator, aug: Augment
) -> tuple[np.ndarray, np.ndarray]:
    """One augmented batch: x float32 [N, 3, H, W] (changed in place or replaced), y float32 [N]."""
    n, _, h, w = x.shape
    if aug.shift_px > 0:
        px = rng.integers(-aug.shift_px, aug.shift_px + 1, size=n)
        x = shift(x, px)
        y = y + px.astype(np.float32) * np.float32(aug.shift_steering_per_px)
    if aug.tilt_px > 0:
        rows = rng.integers(-aug.tilt_px, aug.tilt_px + 1, size=n)
        if aug.tilt_p < 1.0:
            rows[rng.random(n) >= aug.tilt_p] = 0
        x = tilt(x, rows)
    if aug.flip_p > 0:
        flip(x, y, rng.random(n) < aug.flip_p)
    lo, hi = aug.brightness
    if (lo, hi) != (1.0, 1.0):
        darken(x, rng.uniform(lo, hi, size=n).astype(np.float32)[:, None, None])
    if aug.shadow_p > 0:
        which = np.flatnonzero(rng.random(n) < aug.shadow_p)
        if len(which):
            masks = shadow_masks(len(which), h, w, rng)
            f = rng.uniform(*aug.shadow_factor, size=len(which)).astype(np.float32)
            factor = np.where(masks, f[:, None, None], np.float32(1.0)).astype(np.float32)
            part = x[which]
            darken(part, factor)
            x[which] = part
    np.clip(x, 0.0, 255.0, out=x)
    return x, np.clip(y, -1.0, 1.0).astype(np.float32)
