import cv2
import numpy as np
import pytest

from rolle.config import PreprocessConfig
from rolle.hw.camera import Capture, PatternCamera, rotate
from rolle.pipeline.preprocess import preprocess


def test_output_is_yuv_planes_of_model_size():
    x = preprocess(np.zeros((240, 320, 3), np.uint8))
    assert x.shape == (3, 66, 200) and x.dtype == np.float32


def test_colour_order_is_bgr_in():
    red_bgr = np.zeros((240, 320, 3), np.uint8)
    red_bgr[..., 2] = 255  # OpenCV's red is the last channel
    y, u, v = preprocess(red_bgr, PreprocessConfig(crop_top=0.0))
    assert v.mean() > 200  # V (red difference) is high for red
    assert u.mean() < 128
    assert y.mean() == pytest.approx(76, abs=2)  # 0.299 * 255


def test_crop_removes_top_rows():
    img = np.zeros((240, 320, 3), np.uint8)
    img[:120] = 255  # a white sky
    x = preprocess(img, PreprocessConfig(crop_top=0.5))
    assert x[0].max() < 1.0  # nothing of the sky survives


def test_mounting_rotation_is_applied_once_at_capture():
    cam = PatternCamera(64, 48, paced=False)
    raw, _, _ = PatternCamera(64, 48, paced=False).read()
    frame = Capture(cam, rotation=180).read()
    assert np.array_equal(frame.image, cv2.rotate(raw, cv2.ROTATE_180))
    assert np.array_equal(rotate(rotate(raw, 180), 180), raw)
    assert frame.index == 0 and frame.t > 0
