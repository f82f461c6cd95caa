"""Camera sources behind one interface, and the capture step that makes frames upright.

A source's `read()` blocks until its next image and returns it with its capture
time (Unix seconds). Sources pace themselves to their frame rate. `Capture` wraps
any source: it stamps and numbers each frame and applies the mounting rotation,
once, so everything downstream is upright.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np

from rolle.errors import UserError


class CameraError(UserError, RuntimeError):
    """The camera cannot deliver frames; the message names the fix where one is known."""


@dataclass(frozen=True)
class Frame:
    index: int  # counts from 0 per daemon start
    t: float  # capture time, Unix seconds
    image: np.ndarray  # upright BGR uint8, H x W x 3
    info: dict[str, Any] = field(default_factory=dict)  # source extras (the simulator's pose)


class CameraSource(Protocol):
    width: int
    height: int
    fps: float

    def open(self) -> None: ...

    def read(self) -> tuple[np.ndarray, float, dict]: ...

    def close(self) -> None: ...


_ROTATIONS = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}


def rotate(image: np.ndarray, degrees: int) -> np.ndarray:
    """Rotate clockwise by the mounting rotation; 0 returns the image itself."""
    if degrees == 0:
        return image
    return cv2.rotate(image, _ROTATIONS[degrees])


class Capture:
    """Stamps, numbers and uprights frames from a source. Runs in the capture thread."""

    def __init__(self, source: CameraSource, rotation: int = 0) -> None:
        if rotation not in (0, 90, 180, 270):
            raise ValueError(f"rotation must be 0, 90, 180 or 270, got {rotation}")
        self.source, self.rotation = source, rotation
        self._next = 0

    def open(self) -> None:
        self.source.open()

    def read(self) -> Frame:
        image, t, info = self.source.read()
        frame = Frame(self._next, t, rotate(image, self.rotation), info)
        self._next += 1
        return frame

    def close(self) -> None:
        self.source.close()


class Pacer:
    """Sleeps so that reads come at a steady rate on a fixed time grid.

    A read that comes a little late (a busy core) is caught up on the next ones, so
    the long-run rate stays the configured one; far behind (a suspended process),
    the grid starts again rather than bursting.
    """

    CATCH_UP_S = 1.0

    def __init__(self, fps: float) -> None:
        self.period = 1.0 / fps
        self.next: float | None = None

    def wait(self) -> None:
        now = time.perf_counter()
        if self.next is None or now - self.next > self.CATCH_UP_S:
            self.next = now
        elif now < self.next:
            time.sleep(self.next - now)
        self.next = self.next + self.period


class PatternCamera:
    """A synthetic moving test pattern, for a daemon with no camera and no simulator."""

    def __init__(self, width: int = 320, height: int = 240, fps: float = 32.0, paced: bool = True):
        self.width, self.height, self.fps = width, height, fps
        self._pacer = Pacer(fps) if paced else None
        self._n = 0
        yy, xx = np.mgrid[0:height, 0:width]
        self._base = np.dstack(
            [
                (xx * 255 // max(1, width - 1)),
                (yy * 255 // max(1, height - 1)),
                np.full_like(xx, 96),
            ]
        ).astype(np.uint8)

    def open(self) -> None:
        self._n = 0

    def read(self):
        if self._pacer:
            self._pacer.wait()
        t = time.time()
        img = self._base.copy()
        x = (self._n * 4) % self.width
        cv2.rectangle(
            img, (x, 0), (min(self.width - 1, x + 20), self.height - 1), (255, 255, 255), -1
        )
        cv2.putText(
            img, f"{self._n}", (8, self.height - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 2
        )
        cv2.arrowedLine(
            img, (self.width // 2, self.height - 30), (self.width // 2, 30), (0, 0, 255), 3
        )
        self._n += 1
        return img, t, {}

    def close(self) -> None:
        pass


class OpenCVCamera:
    """A V4L2 / USB camera through OpenCV."""

    def __init__(self, device: str = "0", width: int = 320, height: int = 240, fps: float = 32.0):
        self.device = int(device) if str(device).isdigit() else device
        self.width, self.height, self.fps = width, height, fps
        self._cap: Any = None  # cv2.VideoCapture once open

    def open(self) -> None:
        cap = cv2.VideoCapture(
            self.device, cv2.CAP_V4L2 if isinstance(self.device, int) else cv2.CAP_ANY
        )
        if not cap.isOpened():
            raise CameraError(
                f"cannot open camera {self.device!r}: check the cable and that /dev/video* exists (ls /dev/video*)"
            )
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # newest frame, never a stale queue
        self._cap = cap

    def read(self):
        if self._cap is None:
            raise CameraError("camera is not open")
        ok, img = self._cap.read()
        t = time.time()
        if not ok or img is None:
            raise CameraError(f"camera {self.device!r} stopped delivering frames")
        if img.shape[1] != self.width or img.shape[0] != self.height:
            img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return img, t, {}

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class PiCamera:
    """The Pi camera through picamera2 (Debian's python3-picamera2), imported only here.

    It asks for the sensor mode with the widest field of view that reaches the
    frame rate (the small modes of the v2 camera are centre crops), and a frame
    that does not arrive within CAPTURE_TIMEOUT_S is a CameraError rather than a
    read that blocks forever.
    """

    CAPTURE_TIMEOUT_S = 2.0
    AWB_MODES = {
        "auto": 0,
        "incandescent": 1,
        "tungsten": 2,
        "fluorescent": 3,
        "indoor": 4,
        "daylight": 5,
        "cloudy": 6,
    }

    def __init__(self, width=320, height=240, fps=32.0, exposure_us=0, awb_mode="auto"):
        self.width, self.height, self.fps = width, height, fps
        self.exposure_us, self.awb_mode = exposure_us, awb_mode
        self.sensor_mode: dict | None = None  # the mode chosen at open, for the log and doctor
        self._cam = None

    def open(self) -> None:
        try:
            from picamera2 import Picamera2
        except ImportError:
            raise CameraError(
                "picamera2 is not importable: sudo apt install python3-picamera2, and create the venv "
                "with --system-site-packages"
            ) from None
        except ValueError as exc:
            # Debian's simplejpeg was built for an older numpy than the venv's.
            raise CameraError(
                f"picamera2 does not import ({exc}): in the venv run "
                "pip install --force-reinstall simplejpeg"
            ) from None
        try:
            cam = Picamera2()
        except (IndexError, RuntimeError) as exc:
            if "busy" in str(exc).lower():
                raise CameraError(
                    f"the Pi camera is in use by another program ({exc}): stop it first "
                    "(is the rolle service running? sudo systemctl stop rolle)"
                ) from None
            raise CameraError(
                f"no Pi camera found ({exc or type(exc).__name__}): check the ribbon cable and "
                "rpicam-hello --list-cameras"
            ) from None
        try:
            self._configure(cam)
            cam.start()
        except Exception as exc:
            cam.close()
            raise CameraError(
                f"the Pi camera does not start at {self.width}x{self.height}: {exc}"
            ) from None
        self._cam = cam

    def _controls(self) -> dict[str, Any]:
        frame_us = int(1e6 / self.fps)
        controls: dict[str, Any] = {"FrameDurationLimits": (frame_us, frame_us)}
        if self.exposure_us:
            controls.update(AeEnable=False, ExposureTime=int(self.exposure_us))
        if self.awb_mode in self.AWB_MODES:
            controls["AwbMode"] = self.AWB_MODES[self.awb_mode]
        return controls

    def _configure(self, cam) -> None:
        # picamera2's "RGB888" is B, G, R in memory: exactly OpenCV's order.
        main = {"size": (self.width, self.height), "format": "RGB888"}
        mode = self._widest_mode(cam)
        config = None
        if mode is not None:
            try:
                config = cam.create_video_configuration(
                    main=main,
                    controls=self._controls(),
                    buffer_count=2,
                    sensor={"output_size": mode["size"], "bit_depth": mode["bit_depth"]},
                )
                self.sensor_mode = mode
            except TypeError:  # a picamera2 older than the sensor= argument
                config = None
        if config is None:
            config = cam.create_video_configuration(
                main=main, controls=self._controls(), buffer_count=2
            )
        cam.configure(config)

    def _widest_mode(self, cam) -> dict | None:
        """The sensor mode that sees the most of the sensor at our frame rate; None if unknown."""
        try:
            modes = [
                m
                for m in cam.sensor_modes
                if m.get("fps", 0) >= self.fps and m.get("crop_limits") and m.get("size")
            ]
        except Exception:  # listing modes is a nicety; the default mode still drives
            return None
        if not modes:
            return None

        def key(m):
            _x, _y, w, h = m["crop_limits"]
            size_w, size_h = m["size"]
            return (-(w * h), size_w * size_h)

        return dict(min(modes, key=key))

    def read(self):
        if self._cam is None:
            raise CameraError("camera is not open")
        job = self._cam.capture_request(wait=False)
        try:
            request = job.get_result(timeout=self.CAPTURE_TIMEOUT_S)
        except TimeoutError:
            cancel = getattr(self._cam, "cancel_all_and_flush", None)
            if cancel is not None:
                cancel()  # the stale job would otherwise hold a buffer when frames resume
            raise CameraError(
                f"the Pi camera delivered no frame in {self.CAPTURE_TIMEOUT_S:g} s"
            ) from None
        try:
            img = request.make_array("main")
            meta = request.get_metadata()
        finally:
            request.release()
        t = time.time()
        sensor_ns = meta.get("SensorTimestamp")
        if sensor_ns:  # CLOCK_MONOTONIC nanoseconds when the first row was read out
            t = t - (time.monotonic_ns() - sensor_ns) / 1e9
        return img, t, {}

    def close(self) -> None:
        if self._cam is not None:
            cam, self._cam = self._cam, None
            try:
                cam.stop()
            finally:
                cam.close()
