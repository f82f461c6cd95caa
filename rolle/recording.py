"""Recording in the daemon: a bounded queue and a writer thread per run.

The event loop only ever does `put_nowait`: when the disk cannot keep up, the
frame is dropped and counted, and control never waits. JPEG encoding and all
file writes happen in the writer thread (rolle.pipeline.runwriter.RunWriter).

A frame is queued at capture, with the values in force then; the model's steering
for it comes later, from the drive loop. The writer thread waits briefly for it
(`predicted`), so each row carries the prediction made from its own image, or an
empty field when the drive loop skipped the frame or no model was loaded.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
from collections.abc import Callable
from pathlib import Path

from rolle.car import codes
from rolle.config import Config
from rolle.hw.camera import Frame
from rolle.pipeline.runwriter import RunWriter, run_meta

log = logging.getLogger("rolle.recording")

_END = object()
PREDICTION_WAIT_S = 0.5  # longer than any inference the car would keep driving with


class Predictions:
    """The model's steering per frame index, handed from the drive loop to the writer thread."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._values: dict[int, tuple[float | None, float | None]] = {}
        self._done_upto = -1  # every frame up to here has its prediction or was skipped

    def put(self, index: int, value: float | None, throttle: float | None = None) -> None:
        with self._cond:
            self._values[index] = (value, throttle)
            self._done_upto = max(self._done_upto, index)
            self._cond.notify_all()

    def take(
        self, index: int, timeout: float = PREDICTION_WAIT_S
    ) -> tuple[float | None, float | None]:
        """(steering, throttle) the model predicted for frame `index`, (None, None) without."""
        with self._cond:
            self._cond.wait_for(lambda: self._done_upto >= index, timeout)
            for old in [k for k in self._values if k < index]:
                del self._values[old]  # frames this run never recorded
            return self._values.pop(index, (None, None))


class Recorder:
    def __init__(
        self,
        cfg: Config,
        data_dir: Path,
        loop: asyncio.AbstractEventLoop,
        notify: Callable[[dict], None] = lambda msg: None,
        source: str = "daemon",
        writer_factory=RunWriter.create,
    ) -> None:
        self.cfg = cfg
        self.data_dir = Path(data_dir)
        self.loop = loop
        self.notify = notify
        self.source = source
        self.writer_factory = writer_factory
        self.active = False
        self.run_id: str | None = None
        self.dropped = 0
        self._writer: RunWriter | None = None
        self._queue: queue.Queue | None = None
        self._predictions: Predictions | None = None
        self._threads: dict[str, threading.Thread] = {}

    @property
    def frames(self) -> int:
        return self._writer.frames if self._writer is not None else 0

    def busy(self, run_id: str) -> bool:
        """True while a run is recording or its writer is still finishing."""
        t = self._threads.get(run_id)
        return (self.active and run_id == self.run_id) or (t is not None and t.is_alive())

    def start(self) -> str:
        """Starts a run; OSError (a full disk, no file handles) when it cannot."""
        if self.active:
            return self.run_id  # type: ignore[return-value]
        rc = self.cfg.record
        writer = self.writer_factory(
            self.data_dir,
            run_meta(self.cfg, self.source),
            jpeg_quality=rc.jpeg_quality,
            flush_interval_s=rc.flush_interval_s,
            sync=False,  # on the event loop: the writer's thread syncs the new run
        )
        q: queue.Queue = queue.Queue(maxsize=rc.queue_frames)
        predictions = Predictions()
        self._writer, self._queue, self._predictions = writer, q, predictions
        self.run_id, self.dropped, self.active = writer.id, 0, True
        thread = threading.Thread(
            target=self._work,
            args=(writer, q, predictions),
            name=f"recorder-{writer.id}",
            daemon=True,
        )
        self._threads[writer.id] = thread
        thread.start()
        log.info("recording run %s in %s", writer.id, writer.path)
        self.notify({"type": "recording", "on": True, "run": writer.id, "code": None})
        return writer.id

    def offer(
        self,
        frame: Frame,
        steering: float,
        throttle: float,
        mode: str,
        expect_prediction: bool = False,
    ) -> None:
        """Never blocks: a full queue means the disk is behind, and the frame is dropped."""
        if not self.active or self._queue is None:
            return
        try:
            self._queue.put_nowait(
                (
                    "frame",
                    frame.index,
                    frame.t,
                    frame.image,
                    steering,
                    throttle,
                    mode,
                    expect_prediction,
                )
            )
        except queue.Full:
            self.dropped += 1

    def predicted(self, index: int, value: float | None, throttle: float | None = None) -> None:
        """The model's steering for frame `index` (None: no prediction for it), and its
        throttle (None: a steering-only model)."""
        if self._predictions is not None:
            self._predictions.put(index, value, throttle)

    def note(self, key: str, item: dict) -> None:
        """Appends `item` to the run.json list `key` (autonomy sessions, laps) of the run."""
        if not self.active or self._queue is None:
            return
        try:
            self._queue.put_nowait(("note", key, item))
        except queue.Full:
            log.warning("run %s: could not note %s (the writer is behind)", self.run_id, key)

    def stop(self, reason: str | None = None) -> None:
        if not self.active:
            return
        self.active = False
        run_id, q = self.run_id, self._queue
        self._queue = None
        self.dropped += self._put_end(q)
        if self._writer is not None:
            self._writer.dropped = self.dropped  # read by the writer thread when it closes the run
        self.notify(
            {"type": "recording", "on": False, "run": run_id, "reason": reason, "code": None}
        )

    @staticmethod
    def _put_end(q: queue.Queue | None) -> int:
        """Queue the end marker without waiting; returns how many frames made room for it."""
        dropped = 0
        while q is not None:
            try:
                q.put_nowait(_END)
                break
            except queue.Full:
                try:  # the end marker matters more than the oldest unwritten frame
                    q.get_nowait()
                    dropped += 1
                except queue.Empty:
                    pass
        return dropped

    def _work(self, writer: RunWriter, q: queue.Queue, predictions: Predictions) -> None:
        notes: dict[str, list] = {}
        try:
            writer.sync()
            while True:
                item = q.get()
                if item is _END:
                    break
                if item[0] == "note":
                    _, key, value = item
                    notes.setdefault(key, []).append(value)
                    writer.update_meta({key: notes[key]})
                    continue
                _, index, t, image, steering, throttle, mode, expect = item
                predicted, thr = predictions.take(index) if expect else (None, None)
                writer.write(t, image, steering, throttle, mode, predicted, thr)
        except Exception as exc:  # a full disk, a pulled USB stick: stop recording, keep the car
            log.error("recording %s failed: %s", writer.id, exc)
            if self.active and self.run_id == writer.id:
                writer.dropped = self.dropped
            writer.abort(str(exc))
            self.loop.call_soon_threadsafe(self._write_failed, writer.id, exc)
            return
        meta = writer.close()
        log.info(
            "run %s saved: %d frames, %.1f s, %s",
            writer.id,
            meta.get("frames", 0),
            meta.get("duration_s") or 0.0,
            writer.path,
        )

    def _write_failed(self, run_id: str, exc: BaseException) -> None:
        if self.active and self.run_id == run_id:
            self.active = False
            self._queue = None
        code = (
            codes.storage_or(exc, codes.RECORDING_FAILED)
            if isinstance(exc, OSError)
            else codes.RECORDING_FAILED
        )
        reason = f"recording stopped: {exc}"
        self.notify(
            {"type": "recording", "on": False, "run": run_id, "reason": reason, "code": code}
        )
        self.notify({"type": "fault", "code": codes.RECORDING_FAILED, "error": reason})

    def close_sync(self) -> None:
        """Stop and wait for every writer to finish: the runs are complete on disk."""
        self.stop("daemon stopping")
        for t in list(self._threads.values()):
            t.join(10.0)
