"""Writes one run in the run format: run.json, driving_log.csv, images/<frame>.jpg.

Synchronous and single-threaded: the daemon calls it from its writer thread,
`rolle collect` calls it directly. Crash safety comes from the order of writes:
an image file is complete before its row is queued, rows reach the file (and,
with `fsync`, the disk, images first) at least every `flush_interval_s`, so a
kill or power loss keeps everything up to the last flush.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

from rolle import __version__
from rolle.config import Config, as_dict
from rolle.pipeline.runreader import CSV_HEADER

if TYPE_CHECKING:
    import numpy as np

RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")


def valid_run_id(run_id: str) -> bool:
    """A run id is a name, never a path: no dots, no slashes, nothing encoded."""
    return bool(RUN_ID.fullmatch(run_id))


def image_name(frame: int) -> str:
    """Where a run keeps frame `frame`'s JPEG, relative to its folder."""
    return f"images/{frame:06d}.jpg"


def run_meta(cfg: Config, source: str) -> dict:
    """What run.json records at the start: camera, preprocessing, calibration, version."""
    return {
        "software": {"name": "rolle", "version": __version__},
        "source": source,
        "camera": {
            "width": cfg.camera.width,
            "height": cfg.camera.height,
            "fps": cfg.camera.fps,
            "source": cfg.camera.source,
            "rotation_applied_deg": cfg.camera.rotation,
        },
        "preprocess": as_dict(cfg.preprocess),
        "calibration": {
            "steering": as_dict(cfg.steering),
            "throttle": as_dict(cfg.throttle),
            "pwm_frequency_hz": cfg.hw.pwm_frequency_hz,
        },
    }


def new_run_id(runs_dir: Path, now: float | None = None) -> str:
    stamp = datetime.fromtimestamp(now or time.time()).strftime("%Y%m%d-%H%M%S")
    run_id, n = stamp, 1
    while (runs_dir / run_id).exists():
        n += 1
        run_id = f"{stamp}-{n}"
    return run_id


def write_json_atomic(path: Path, data: dict, fsync: bool = True) -> None:
    tmp = path.with_suffix(".json.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2)
        f.flush()
        if fsync:
            os.fsync(f.fileno())
    os.replace(tmp, path)


class RunWriter:
    """One run being written. Use `RunWriter.create(...)`, then `write(...)`, then `close()`."""

    def __init__(
        self,
        path: Path,
        meta: dict,
        jpeg_quality: int,
        flush_interval_s: float,
        fsync: bool,
        sync: bool = True,
    ):
        self.path = path
        self.id = path.name
        self.meta = meta
        self.jpeg_quality = jpeg_quality
        self.flush_interval_s = flush_interval_s
        self.fsync = fsync
        self.frames = 0
        self.dropped = 0
        self.bytes = 0
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.closed = False
        (path / "images").mkdir(parents=True, exist_ok=False)
        self._csv_file = open(path / "driving_log.csv", "w", encoding="utf-8", newline="")
        self._csv_file.write(",".join(CSV_HEADER) + "\n")
        self._rows = io.StringIO()
        self._row_writer = csv.writer(self._rows, lineterminator="\n")
        self._unsynced_images: list[int] = []
        self._last_flush = time.monotonic()
        if sync:
            self.flush()

    @classmethod
    def create(
        cls,
        data_dir: str | os.PathLike,
        meta: dict,
        *,
        jpeg_quality: int = 90,
        flush_interval_s: float = 0.5,
        fsync: bool = True,
        run_id: str | None = None,
        sync: bool = True,
    ) -> RunWriter:
        """Makes the run's folder, run.json and the CSV header.

        With `sync=False` nothing waits for the disk here (the daemon creates runs on its
        event loop, and an fsync on a busy card can take longer than the failsafe allows):
        call `sync()` from the thread that writes the frames before the first one.
        """
        runs = Path(data_dir) / "runs"
        runs.mkdir(parents=True, exist_ok=True)
        run_id = run_id or new_run_id(runs)
        if not valid_run_id(run_id):
            raise ValueError(f"invalid run id {run_id!r}")
        path = runs / run_id
        path.mkdir()  # if this fails, nothing was made here: nothing to clean up
        try:
            started = datetime.now(UTC).astimezone().isoformat(timespec="milliseconds")
            meta = {"id": run_id, "started": started, **meta, "frames": 0, "dropped": 0}
            write_json_atomic(path / "run.json", meta, fsync=fsync and sync)
            return cls(path, meta, jpeg_quality, flush_interval_s, fsync, sync)
        except OSError:
            # A start that failed (disk full, no file handles) leaves no empty run behind.
            # Only what this method makes is removed, by path: that needs no file handle.
            for leftover in ("driving_log.csv", "run.json", "run.json.tmp"):
                try:
                    (path / leftover).unlink()
                except OSError:
                    pass
            for folder in (path / "images", path):
                try:
                    folder.rmdir()
                except OSError:
                    pass
            raise

    def image_name(self, frame: int) -> str:
        return image_name(frame)

    def write(
        self,
        timestamp: float,
        image_bgr: np.ndarray,
        steering: float,
        throttle: float,
        mode: str,
        predicted: float | None = None,
        predicted_throttle: float | None = None,
    ) -> int:
        """Encode and store one frame, then queue its row. Returns the run's frame number.

        `mode` is manual, autonomous or takeover; `predicted` is the model's steering for
        this frame (None without a model: the column stays empty), `predicted_throttle`
        its throttle (None for a steering-only model).
        """
        import cv2  # here: what only reads runs (rolle.readers' process) never loads OpenCV

        ok, jpg = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise OSError("JPEG encoding failed")
        return self.write_jpeg(
            timestamp, jpg.tobytes(), steering, throttle, mode, predicted, predicted_throttle
        )

    def write_jpeg(
        self,
        timestamp: float,
        jpeg: bytes,
        steering: float,
        throttle: float,
        mode: str,
        predicted: float | None = None,
        predicted_throttle: float | None = None,
    ) -> int:
        frame = self.frames
        name = self.image_name(frame)
        fd = os.open(self.path / name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(jpeg)
            while view:
                view = view[os.write(fd, view) :]
            if self.fsync:
                self._unsynced_images.append(os.dup(fd))
        finally:
            os.close(fd)
        # The image is complete on the filesystem: only now may its row exist.
        self._row_writer.writerow(
            [
                frame,
                f"{timestamp:.6f}",
                name,
                f"{steering:.6f}",
                f"{throttle:.6f}",
                mode,
                # A reader refuses a non-finite number: an unusable prediction stays empty.
                _optional(predicted),
                _optional(predicted_throttle),
            ]
        )
        self.frames += 1
        self.bytes += len(jpeg)
        self.first_t = timestamp if self.first_t is None else self.first_t
        self.last_t = timestamp
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()
        return frame

    def sync(self) -> None:
        """To disk: what `create(..., sync=False)` left in the page cache."""
        self.flush()
        if self.fsync:
            fd = os.open(self.path / "run.json", os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def update_meta(self, changes: dict) -> None:
        """Merge keys into run.json now (atomically), e.g. an autonomy session that just ended."""
        self.meta.update(changes)
        write_json_atomic(self.path / "run.json", self.meta)

    def flush(self) -> None:
        """Images to disk first, then their rows: the CSV never names an image that is not there."""
        for fd in self._unsynced_images:
            try:
                os.fdatasync(fd)
            finally:
                os.close(fd)
        self._unsynced_images.clear()
        rows = self._rows.getvalue()
        if rows:
            self._csv_file.write(rows)
            self._rows.seek(0)
            self._rows.truncate()
        self._csv_file.flush()
        if self.fsync:
            os.fdatasync(self._csv_file.fileno())
        self._last_flush = time.monotonic()

    @property
    def duration_s(self) -> float:
        if self.first_t is None or self.last_t is None:
            return 0.0
        return self.last_t - self.first_t

    def close(self, **extra) -> dict:
        """Flush, close and finish run.json with the run's totals. Safe to call twice."""
        if self.closed:
            return self.meta
        self.closed = True
        try:
            self.flush()
        finally:
            self._csv_file.close()
        self.meta.update(
            frames=self.frames,
            dropped=self.dropped,
            duration_s=round(self.duration_s, 3),
            ended=datetime.now(UTC).astimezone().isoformat(timespec="milliseconds"),
            interrupted=False,
            **extra,
        )
        write_json_atomic(self.path / "run.json", self.meta)
        return self.meta

    def abort(self, reason: str) -> None:
        """After a write error: keep every complete row, record why the run ended early."""
        if self.closed:
            return
        self.closed = True
        try:
            for fd in self._unsynced_images:
                os.close(fd)
            self._unsynced_images.clear()
            # Rows whose images were written are still good; a failing disk may refuse them.
            try:
                self._csv_file.write(self._rows.getvalue())
                self._csv_file.flush()
            except OSError:
                pass
        finally:
            try:
                self._csv_file.close()
            except OSError:
                pass
        self.meta.update(frames=self.frames, dropped=self.dropped, interrupted=True, error=reason)
        try:
            write_json_atomic(self.path / "run.json", self.meta)
        except OSError:
            pass


def _optional(value: float | None) -> str:
    """A prediction's field: 6 decimals, empty without one. A reader refuses a non-finite
    number, so an unusable prediction stays empty too."""
    return f"{value:.6f}" if value is not None and math.isfinite(value) else ""
