"""The camera-like frames every model answers before it may drive, beside the all-zero input.

A model that is harmless on a blank input can still be hostile on anything a camera
shows (it can test its input for "not all zero"). So the validator also shows it a road
as a car's camera would see one, and sensor noise. Both are drawn here, the same bytes
every time (the validator's verdict is kept per file), at the camera's default size.

These frames make the common tricks fail early, with a one-line reason at upload. They
are not the defence: a model can wait for a sight no validator shows. The sandbox
process every model runs in (`rolle.sandbox`) is.
"""

from __future__ import annotations

import cv2
import numpy as np

WIDTH, HEIGHT = 320, 240  # [camera] width and height by default
SEED = 26


def road_frame(width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """A grey road with white edges and a dashed centre line running to the horizon,
    lawn on each side, sky above, and a little sensor grain: upright BGR uint8."""
    img = np.empty((height, width, 3), np.uint8)
    horizon = int(height * 0.35)
    img[:horizon] = (225, 190, 150)  # sky
    img[horizon:] = (60, 140, 70)  # lawn
    vx = width // 2
    near_l, near_r = int(width * 0.05), int(width * 0.95)
    far_l, far_r = vx - width // 40, vx + width // 40
    road = np.array([[near_l, height], [far_l, horizon], [far_r, horizon], [near_r, height]])
    cv2.fillPoly(img, [road.astype(np.int32)], (110, 110, 115))
    for (x0, y0), (x1, y1) in (
        ((near_l, height), (far_l, horizon)),
        ((near_r, height), (far_r, horizon)),
    ):
        cv2.line(img, (x0, y0), (x1, y1), (235, 235, 235), max(2, width // 80))
    for i in range(8):  # dashes, shorter towards the horizon
        a, b = i / 8, (i + 0.5) / 8
        ya, yb = int(height - a * (height - horizon)), int(height - b * (height - horizon))
        cv2.line(img, (vx, ya), (vx, yb), (220, 220, 220), max(1, int(4 * (1 - a))))
    grain = np.random.default_rng(SEED).integers(-10, 11, img.shape, dtype=np.int16)
    return np.clip(img + grain, 0, 255).astype(np.uint8)  # int16: a few ms, not 60


def noise_frame(width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """Every pixel uniform in 0..255: upright BGR uint8."""
    return np.random.default_rng(SEED + 1).integers(0, 256, (height, width, 3), dtype=np.uint8)


def camera_like() -> list[tuple[str, np.ndarray]]:
    """(label, upright BGR frame) for the validator, after its all-zero input."""
    return [("road", road_frame()), ("noise", noise_frame())]
