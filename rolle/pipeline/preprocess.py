"""The one preprocessing function shared by driving and training.

Input is an upright BGR frame (the mounting rotation was applied at capture).
Output is PilotNet's input: the Y, U and V planes of the cropped frame resized to
200x66, float32 values 0..255, shape 3x66x200. Normalisation happens inside the
model, so the same bytes go into training and onnxruntime.
"""

from __future__ import annotations

import cv2
import numpy as np

from rolle.config import PreprocessConfig

MODEL_W, MODEL_H = 200, 66
INPUT_SHAPE = (3, MODEL_H, MODEL_W)
DEFAULT = PreprocessConfig()


def crop_rows(height: int, crop_top: float, crop_bottom: float) -> tuple[int, int]:
    top = int(round(height * crop_top))
    bottom = height - int(round(height * crop_bottom))
    return top, max(top + 1, bottom)


def preprocess(image_bgr: np.ndarray, cfg: PreprocessConfig = DEFAULT) -> np.ndarray:
    """Upright BGR uint8 H x W x 3 -> float32 3 x 66 x 200 YUV planes (0..255)."""
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise ValueError(f"expected an H x W x 3 BGR image, got shape {image_bgr.shape}")
    top, bottom = crop_rows(image_bgr.shape[0], cfg.crop_top, cfg.crop_bottom)
    cropped = image_bgr[top:bottom]
    small = cv2.resize(cropped, (MODEL_W, MODEL_H), interpolation=cv2.INTER_AREA)
    yuv = cv2.cvtColor(small, cv2.COLOR_BGR2YUV)  # OpenCV frames are BGR: convert from BGR, not RGB
    return np.ascontiguousarray(yuv.transpose(2, 0, 1), dtype=np.float32)


def preprocess_batch(images, cfg: PreprocessConfig = DEFAULT) -> np.ndarray:
    return (
        np.stack([preprocess(im, cfg) for im in images])
        if len(images)
        else np.zeros((0, *INPUT_SHAPE), np.float32)
    )
