"""The Pi camera v2 behind the lens: what turns the rendered scene into the frame the
car's software receives.

In the order light takes: the lens (vignetting is drawn by the renderer; barrel and
pincushion distortion here), the sensor (an exposure that integrates the car's motion
into blur, rows read out one after another, photon and read noise that grow with the
analogue gain), the ISP (auto-exposure and auto white balance, both chasing the
scene with a lag), and optionally a JPEG encoder. Every effect is switched by its own
`[sim]` key. The timing of a frame is here too: its timestamp is the middle of its
exposure, and it reaches the application `sensing_delay()` later.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

from rolle.config import Config
from rolle.sim.camera import CameraModel

# The Pi camera v2 (Sony IMX219, 3.04 mm lens), plumb-bob model in normalised image
# coordinates: Ubiquity Robotics' calibration of its full field of view mode
# (github.com/UbiquityRobotics/raspicam_node, camera_info/camerav2_410x308.yaml).
PI_CAMERA_V2_DISTORTION = (0.1639958, -0.2718400, 0.0010558, -0.0016656)  # k1, k2, p1, p2

DAYLIGHT_EXPOSURE_S = 0.002  # what the AE picks in full sun (sim.light = 1) at gain 1
MAX_GAIN = 8.0  # the IMX219's analogue gain tops out at 10.7; libcamera's normal mode uses ~8
AE_TARGET = 110.0  # the mean level the AE aims for, 0..255
AE_LAG_S = 0.3  # the AE converges over about ten frames
AWB_LAG_S = 1.0
AWB_STRENGTH = 0.5  # how much of the red/blue imbalance the AWB takes for the light's colour
SHOT_NOISE = 0.02  # variance per level per unit of gain, in 8-bit levels
READ_NOISE = 0.6  # standard deviation per unit of gain, in 8-bit levels
NOISE_BANK_SIGMA = 16.0
# The noise bank is the band plus this many pixels each way: a frame's noise is a window of
# it at a random offset, its sign flipped at random. A bank twice the frame's size each
# way, as before, was 780 KB that the renderer and the model then pushed out of the CPU's
# caches every frame: a 60 s eval ran 3-6% slower for it (bench/sim.py).
NOISE_BANK_MARGIN = 64


@lru_cache(maxsize=8)
def distortion_maps(width: int, height: int, f: float) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of the distorted (delivered) image, where it lies in the pinhole
    image: fixed-point maps for cv2.remap. Built once per camera geometry."""
    k = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    d = np.array([*PI_CAMERA_V2_DISTORTION, 0.0])
    uu, vv = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1)[:, None, :]
    und = cv2.undistortPoints(pts, k, d, P=k).reshape(height, width, 2).astype(np.float32)
    map1, map2 = cv2.convertMaps(und[..., 0], und[..., 1], cv2.CV_16SC2)
    return map1, map2


@lru_cache(maxsize=32)
def _source_rows(width: int, height: int, f: float, rows: tuple[int, int]) -> tuple[int, int]:
    map1, _ = distortion_maps(width, height, f)
    ys = map1[rows[0] : rows[1], :, 1]  # the integer part of each source row
    return max(0, int(ys.min()) - 1), min(height, int(ys.max()) + 3)


class Sensor:
    """Exposure, blur, noise, AE, AWB, distortion and JPEG for one simulated camera."""

    def __init__(self, cfg: Config, cam: CameraModel, seed: int = 0) -> None:
        s = cfg.sim
        self.cam = cam
        self.latency = s.latency
        self.readout_s, self.capture_s = s.readout_s, s.capture_s
        self.period_s = 1.0 / cfg.camera.fps
        self.light = s.light
        self.blur, self.noise = s.motion_blur, s.noise
        self.auto_exposure, self.white_balance = s.auto_exposure, s.white_balance
        self.distortion, self.rolling_shutter = s.lens_distortion, s.rolling_shutter
        self.jpeg_quality = cfg.record.jpeg_quality if s.jpeg else 0
        self.fixed_exposure_s = cfg.camera.exposure_us / 1e6 if cfg.camera.exposure_us else 0.0
        self.min_exposure_s = min(s.min_exposure_s, 0.95 * self.period_s)
        self.max_exposure_s = 0.95 * self.period_s
        # The sensor reads rows top to bottom; mounted upside down, the upright frame's
        # bottom row is read first. On its side the readout runs across the upright
        # frame's columns, which this model does not draw: no rolling shutter then.
        self.readout_sign = {0: 1.0, 180: -1.0}.get(cfg.camera.rotation, 0.0)
        self.rng = np.random.default_rng([seed, 0x73656E73])  # "sens"
        self.reset()
        self._bank: np.ndarray | None = None

    def reset(self) -> None:
        """Back to the state at power-on: the AE and AWB start from full daylight."""
        self.sensitivity = 1.0 / self.light if self.auto_exposure else 1.0
        self.exposure_s, self.gain = self._split(self.sensitivity)
        self.awb = np.ones(3, np.float32)

    # -- timing --

    def sensing_delay(self) -> float:
        """From the middle of a frame's exposure (its timestamp) to the application having
        it: half the exposure, the rest of the readout, the ISP and the copy."""
        if not self.latency:
            return 0.0
        return self.exposure_s / 2 + self.readout_s / 2 + self.capture_s

    # -- exposure --

    def _split(self, sensitivity: float) -> tuple[float, float]:
        """Exposure time and gain for a sensitivity (1: full daylight at gain 1): exposure
        first, up to the frame period, then gain. A fixed exposure leaves gain at 1, as
        picamera2 does with the AE off; a minimum exposure brings the gain below 1 (an ND
        filter, in effect)."""
        if self.fixed_exposure_s:
            return self.fixed_exposure_s, 1.0
        want = sensitivity * DAYLIGHT_EXPOSURE_S
        e = min(self.max_exposure_s, max(self.min_exposure_s, want, 5e-5))
        low = 0.05 if self.min_exposure_s else 1.0
        return e, min(MAX_GAIN, max(low, want / e))

    @property
    def multiplier(self) -> float:
        """How much brighter the delivered frame is than the rendered scene at light 1."""
        return self.light * self.exposure_s * self.gain / DAYLIGHT_EXPOSURE_S

    def _meter(self, bgr: tuple[float, float, float], dt: float) -> None:
        """The ISP's AE and AWB look at this frame's mean colour (before their own gains)
        and adjust for the next frame."""
        b, g, r = bgr
        if self.auto_exposure and not self.fixed_exposure_s:
            level = max(1.0, (0.114 * b + 0.587 * g + 0.299 * r) * self.multiplier)
            a = 1.0 - math.exp(-dt / AE_LAG_S)
            want = self.sensitivity * AE_TARGET / level
            want = min(MAX_GAIN * self.max_exposure_s / DAYLIGHT_EXPOSURE_S, max(1e-3, want))
            self.sensitivity *= (want / self.sensitivity) ** a
            self.exposure_s, self.gain = self._split(self.sensitivity)
        if self.white_balance:
            # Grey world along the daylight locus: red against blue, green untouched.
            k = math.sqrt(max(r, 1.0) / max(b, 1.0)) ** AWB_STRENGTH
            k = min(1.6, max(0.6, k))
            want = np.array([k, 1.0, 1.0 / k], np.float32)
            self.awb += (want - self.awb) * np.float32(1.0 - math.exp(-dt / AWB_LAG_S))

    # -- the frame --

    def source_rows(self, rows: tuple[int, int] | None) -> tuple[int, int] | None:
        """The pinhole rows the renderer must draw so that `rows` of the delivered frame
        come out complete once the lens has distorted them."""
        if rows is None or not self.distortion:
            return rows
        return _source_rows(self.cam.width, self.cam.height, self.cam.f, rows)

    def develop(
        self, scene: np.ndarray, rows: tuple[int, int] | None, dt: float | None = None
    ) -> np.ndarray:
        """The pinhole scene (blurred already, see Renderer.render) through the lens's
        distortion, the sensor's noise and the ISP's gains; the AE and AWB then meter it
        for the next frame. Returns a new array; outside `rows` it is black."""
        first, end = rows if rows is not None else (0, self.cam.height)
        if self.distortion:
            map1, map2 = distortion_maps(self.cam.width, self.cam.height, self.cam.f)
            out = np.empty_like(scene)
            out[:first] = 0
            out[end:] = 0
            cv2.remap(
                scene,
                map1[first:end],
                map2[first:end],
                cv2.INTER_LINEAR,
                dst=out[first:end],
                borderMode=cv2.BORDER_REPLICATE,
            )
        else:
            out = scene.copy()
        band = out[first:end]
        # The scene's mean colour, as the ISP's statistics see it before its gains.
        mean = cv2.mean(band[::4, ::4])[:3]
        m = self.multiplier
        gains = self.awb * np.float32(m) if self.white_balance else np.full(3, m, np.float32)
        if np.any(np.abs(gains - 1.0) > 1e-3):
            cv2.transform(band, np.diag(gains).astype(np.float32), dst=band)  # saturates
        if self.noise:
            level = min(255.0, float(np.dot(mean, gains)) / 3)
            self._add_noise(band, level)
        if self.jpeg_quality:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        self._meter(mean, self.period_s if dt is None else dt)
        return out

    def _add_noise(self, band: np.ndarray, level: float) -> None:
        """Photon and read noise at this frame's gain, from a bank of pre-drawn noise (the
        ISP's demosaic and scaling leave it a little correlated)."""
        h, w = band.shape[:2]
        bank = self._bank
        if (
            bank is None
            or bank.shape[0] < h + NOISE_BANK_MARGIN
            or bank.shape[1] < w + NOISE_BANK_MARGIN
        ):
            rows = max(h, 0 if bank is None else bank.shape[0] - NOISE_BANK_MARGIN)
            cols = max(w, 0 if bank is None else bank.shape[1] - NOISE_BANK_MARGIN)
            shape = (rows + NOISE_BANK_MARGIN, cols + NOISE_BANK_MARGIN, 3)
            n = self.rng.normal(0, NOISE_BANK_SIGMA, shape).astype(np.float32)
            n = cv2.GaussianBlur(n, (3, 3), 0.6)
            n *= NOISE_BANK_SIGMA / max(1e-6, float(n.std()))
            self._bank = bank = np.clip(n + 128, 0, 255).astype(np.uint8)
        g = self.gain
        sigma = math.sqrt(SHOT_NOISE * level * g + (READ_NOISE * g) ** 2)
        oy, ox, flip = self.rng.integers(0, (bank.shape[0] - h + 1, bank.shape[1] - w + 1, 2))
        k = sigma / NOISE_BANK_SIGMA * (-1.0 if flip else 1.0)
        window = bank[int(oy) : int(oy) + h, int(ox) : int(ox) + w]
        cv2.addWeighted(band, 1.0, window, k, -128.0 * k, dst=band)
