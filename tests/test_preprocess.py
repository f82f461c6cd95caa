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


@pytest.mark.parametrize(
    "shape",
    [(192, 320), (240, 320), (384, 640), (300, 401), (198, 300), (132, 400), (66, 320), (50, 150)],
)
def test_resize_gives_the_bytes_of_opencvs_uint8_area_resize(shape):
    """The float32 fast path rounds to exactly what cv2.resize(uint8, INTER_AREA) gives, for
    fractional ratios, a whole ratio one way, whole ratios both ways and enlarging."""
    rng = np.random.default_rng(sum(shape))
    noise = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    smooth = cv2.GaussianBlur(noise, (0, 0), 3)  # many near-ties between neighbours
    flat = np.full((*shape, 3), (17, 128, 255), np.uint8)
    for img in (noise, smooth, flat):
        want = cv2.resize(img, (200, 66), interpolation=cv2.INTER_AREA)
        want = cv2.cvtColor(want, cv2.COLOR_BGR2YUV).transpose(2, 0, 1).astype(np.float32)
        np.testing.assert_array_equal(preprocess(img, PreprocessConfig(crop_top=0.0)), want)


def test_resize_of_a_rendered_frame_is_byte_exact():
    from rolle.config import Config
    from rolle.hardware import started_actuators
    from rolle.sim.simulator import Simulator

    cfg = Config()
    bus, _, throttle = started_actuators(cfg)
    sim = Simulator(cfg, bus, "oval", realtime=False)
    throttle.set(0.4)
    for _ in range(5):
        sim.step(0.3)
        frame = sim.expose()
        crop = frame[48:]
        want = cv2.resize(crop, (200, 66), interpolation=cv2.INTER_AREA)
        want = cv2.cvtColor(want, cv2.COLOR_BGR2YUV).transpose(2, 0, 1).astype(np.float32)
        np.testing.assert_array_equal(preprocess(frame), want)
