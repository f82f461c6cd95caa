"""Reviewing a recorded run: its log as JSON columns, its frames one by one, its exclusions.

The page's run view reads a whole run's log at once (20,000 frames for ten minutes
at 32 fps), then asks for frames as the user scrubs. `build_log` parses a log into a
`RunLog`: its JSON columns gzip-compressed (made once, about a quarter of the size) and
the frame index the frame route needs. It calls a caller's `gate` between slices of
work; rolle.readers runs it in a low-priority process of its own and keeps the results,
within a budget of bytes, until the file changes. Exclusions are written to
run.json (`"excluded": [[first, last], ...]`, inclusive frame numbers); nothing is
ever deleted. Each change keeps the exclusions it replaced in run.json's
`"excluded_undo"` (oldest first), so Undo works after the run is reopened, on any page.
"""

from __future__ import annotations

import bisect
import json
import os
import threading
import zlib
from array import array
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from rolle.errors import UserError
from rolle.pipeline.runreader import (
    UNDO_KEY,
    Columns,
    RunError,
    excluded_count,
    excluded_ranges,
    merge_ranges,
    parse_columns,
    undo_history,
)
from rolle.pipeline.runstore import run_path
from rolle.pipeline.runwriter import image_name, write_json_atomic

MAX_RANGES = 10_000  # far more than a person selects; a bound on what a request may ask
MAX_UNDO = 100  # steps kept; and at most MAX_RANGES ranges in them all together
SLICE = 4096  # values turned into JSON, or kilobytes compressed, between two gates
SEND_CHUNK = 64 * 1024  # a response is written this much at a time


class FrameNotFound(KeyError):
    """No such frame in the run (or its image is missing)."""


class BadRanges(UserError, ValueError):
    """Exclusions that are not [first, last] frame pairs inside the run; one line for the user."""


class NothingToUndo(UserError):
    """Undo asked of a run whose exclusions have no earlier state kept."""


def _no_gate() -> None:
    pass


@dataclass
class RunLog:
    key: tuple[int, int]  # size and mtime of driving_log.csv when it was read
    frames: array  # the frame column
    images: dict[int, str] | None  # None: each frame's image is images/<frame>.jpg, frames rising
    gz: bytes  # the JSON columns, gzip-compressed
    size: int  # the JSON columns' length uncompressed

    @property
    def first(self) -> int | None:
        return self.frames[0] if self.frames else None

    @property
    def last(self) -> int | None:
        return self.frames[-1] if self.frames else None

    @property
    def nbytes(self) -> int:
        """About what it holds in memory (what the cache counts)."""
        index = 0 if self.images is None else sum(100 + len(v) for v in self.images.values())
        return len(self.gz) + self.frames.itemsize * len(self.frames) + index + 512

    def image(self, frame: int) -> str | None:
        """The frame's image path in the run folder; None when the log has no such frame."""
        if self.images is not None:
            return self.images.get(frame)
        i = bisect.bisect_left(self.frames, frame)
        return image_name(frame) if i < len(self.frames) and self.frames[i] == frame else None

    def chunks(self, gzipped: bool) -> Iterator[bytes | memoryview]:
        """The body in pieces of at most SEND_CHUNK: a slow client holds no more than that."""
        if gzipped:
            view = memoryview(self.gz)
            for i in range(0, len(view), SEND_CHUNK):
                yield view[i : i + SEND_CHUNK]
            return
        unzip = zlib.decompressobj(wbits=31)
        pending = self.gz
        while pending:
            out = unzip.decompress(pending, SEND_CHUNK)
            pending = unzip.unconsumed_tail
            if out:
                yield out
        tail = unzip.flush()
        if tail:
            yield tail


def log_key(run_dir: Path) -> tuple[int, int]:
    """What says that driving_log.csv changed: its size and mtime."""
    st = os.stat(run_dir / "driving_log.csv")
    return st.st_size, st.st_mtime_ns


def _json_array(values: list, gate: Callable[[], None]) -> str:
    parts = []
    for i in range(0, len(values), SLICE):
        gate()
        parts.append(json.dumps(values[i : i + SLICE], separators=(",", ":"))[1:-1])
    return "[" + ",".join(parts) + "]"


def _compress(body: bytes, gate: Callable[[], None]) -> bytes:
    z = zlib.compressobj(6, zlib.DEFLATED, 31)  # gzip framing, as Content-Encoding: gzip wants
    out = []
    step = SLICE * 256
    for i in range(0, len(body), step):
        gate()
        out.append(z.compress(body[i : i + step]))
    out.append(z.flush())
    return b"".join(out)


def build_log(run_dir: Path, gate: Callable[[], None] = _no_gate) -> RunLog:
    """Parse a run's driving_log.csv into a RunLog, calling `gate()` between slices.

    A log that cannot be parsed gives empty columns and `error` (the page shows why
    instead of a blank view).
    """
    log = run_dir / "driving_log.csv"
    key = log_key(run_dir)
    text = log.read_text(encoding="utf-8", errors="replace")
    try:
        c = parse_columns(text, str(run_dir), gate=gate)
    except RunError as exc:
        return unreadable_log(key, str(exc))
    del text
    return _as_log(key, c, None, gate)


def unreadable_log(key: tuple[int, int], error: str) -> RunLog:
    """The answer for a log that cannot be read: empty columns and `error`."""
    return _as_log(key, Columns([], [], [], [], [], [], None), error, _no_gate)


def _as_log(key: tuple[int, int], c: Columns, error: str | None, gate) -> RunLog:
    columns: dict = {
        "frame": c.frame,
        "timestamp": c.timestamp,
        "steering": c.steering,
        "throttle": c.throttle,
        "mode": c.mode,
    }
    if c.predicted is not None and any(v is not None for v in c.predicted):
        columns["predicted"] = c.predicted
    if c.predicted_throttle is not None and any(v is not None for v in c.predicted_throttle):
        columns["predicted_throttle"] = c.predicted_throttle
    fields = [f"{json.dumps(k)}:{_json_array(v, gate)}" for k, v in columns.items()]
    if error:
        fields.append(f'"error":{json.dumps(error)}')
    body = ("{" + ",".join(fields) + "}").encode()
    gate()
    frames = array("q", c.frame)
    rising = all(map(int.__lt__, c.frame, c.frame[1:]))
    standard = rising and all(map(str.__eq__, c.image, map(image_name, c.frame)))
    images = None if standard else dict(zip(c.frame, c.image, strict=True))
    return RunLog(key, frames, images, _compress(body, gate), len(body))


_meta_lock = threading.Lock()  # one read-modify-write of a run.json at a time


def frame_jpeg(run_dir: Path, log: RunLog, frame: int) -> tuple[bytes, str]:
    """One frame's JPEG and its entity tag, read at once (a frame is about 15 KB);
    FrameNotFound outside the run or when its image is gone."""
    image = log.image(frame)
    if image is None:
        raise FrameNotFound(frame)
    path = run_dir / image
    if not path.is_file():
        raise FrameNotFound(frame)
    try:
        st = path.stat()
        data = path.read_bytes()
    except FileNotFoundError:
        raise FrameNotFound(frame) from None
    return data, f'"{st.st_mtime_ns:x}-{st.st_size:x}"'


def check_ranges(raw, first: int | None, last: int | None) -> list[tuple[int, int]]:
    """User input -> merged inclusive ranges, or BadRanges naming the first problem."""
    if not isinstance(raw, list):
        raise BadRanges("'ranges' must be a list of [first, last] frame pairs")
    if len(raw) > MAX_RANGES:
        raise BadRanges(f"too many ranges ({len(raw)}; the limit is {MAX_RANGES})")
    for i, r in enumerate(raw, start=1):
        if not isinstance(r, list) or len(r) != 2:
            raise BadRanges(f"range {i} is not a [first, last] pair of frame numbers")
        a, b = r
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (a, b)):
            raise BadRanges(f"range {i}: frame numbers must be whole numbers, got {r!r}")
        if a > b:
            raise BadRanges(f"range {i}: first frame {a} comes after last frame {b}")
        if first is None or a < first or b > last:
            inside = "the run has no frames" if first is None else f"frames {first}..{last}"
            raise BadRanges(f"range {i}: [{a}, {b}] lies outside the run ({inside})")
    return merge_ranges(raw)


def set_excluded(data_dir: Path, run_id: str, log: RunLog, raw) -> dict:
    """Validate and store a run's exclusions in run.json; returns them with the kept count.
    The exclusions they replace go on the run's undo history (a change to the same
    exclusions is no step).

    `log` is the run's parsed log. The caller makes sure the run is not being recorded:
    the recorder rewrites run.json when a run ends.
    """
    ranges = check_ranges(raw, log.first, log.last)
    meta_path = run_path(data_dir, run_id) / "run.json"
    with _meta_lock:
        meta = _read_meta(meta_path, run_id)
        history = undo_history(meta)
        try:
            before = excluded_ranges(meta)
        except RunError:  # exclusions written by hand and unreadable: nothing to go back to
            before = None
        if before is not None and before != ranges:
            history.append([list(r) for r in before])
        _store(meta, ranges, history)
        write_json_atomic(meta_path, meta)
    return _answer(log, ranges, history)


def undo_excluded(data_dir: Path, run_id: str, log: RunLog) -> dict:
    """Put back the exclusions the last change replaced (NothingToUndo without one).

    `log` is the run's parsed log, as for `set_excluded`."""
    meta_path = run_path(data_dir, run_id) / "run.json"
    with _meta_lock:
        meta = _read_meta(meta_path, run_id)
        history = undo_history(meta)
        if not history:
            raise NothingToUndo(f"run {run_id}: there is no change of its exclusions to undo")
        ranges = check_ranges(history.pop(), log.first, log.last)
        _store(meta, ranges, history)
        write_json_atomic(meta_path, meta)
    return _answer(log, ranges, history)


def _store(meta: dict, ranges: list[tuple[int, int]], history: list[list]) -> None:
    if ranges:
        meta["excluded"] = [list(r) for r in ranges]
    else:
        meta.pop("excluded", None)
    del history[: max(0, len(history) - MAX_UNDO)]
    while history and sum(len(step) for step in history) > MAX_RANGES:
        del history[0]
    if history:
        meta[UNDO_KEY] = history
    else:
        meta.pop(UNDO_KEY, None)


def _answer(log: RunLog, ranges: list[tuple[int, int]], history: list[list]) -> dict:
    excluded = excluded_count(ranges, log.frames)
    return {
        "excluded": [list(r) for r in ranges],
        "frames": len(log.frames),
        "kept_frames": len(log.frames) - excluded,
        "excluded_frames": excluded,
        "undo": len(history),
    }


def _read_meta(meta_path: Path, run_id: str) -> dict:
    if not meta_path.is_file():
        return {"id": run_id}
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        # Writing over it would lose what it said: refuse, and let the user look.
        raise RunError(f"run {run_id}: run.json cannot be read; exclusions not saved") from None
    if not isinstance(meta, dict):
        raise RunError(f"run {run_id}: run.json is not a JSON object; exclusions not saved")
    return meta
