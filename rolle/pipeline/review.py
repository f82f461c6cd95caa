"""Reviewing a recorded run: its log as JSON columns, its frames one by one, its exclusions.

The page's run view reads a whole run's log at once (20,000 frames for ten minutes
at 32 fps), then asks for frames as the user scrubs. The parsed log is kept per run
until its file changes, so scrubbing never reparses it. Exclusions are written to
run.json (`"excluded": [[first, last], ...]`, inclusive frame numbers); nothing is
ever deleted. Each change keeps the exclusions it replaced in run.json's
`"excluded_undo"` (oldest first), so Undo works after the run is reopened, on any page.
"""

from __future__ import annotations

import gzip
import json
import threading
from collections import OrderedDict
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
from rolle.pipeline.runwriter import write_json_atomic

MAX_RANGES = 10_000  # far more than a person selects; a bound on what a request may ask
MAX_UNDO = 100  # steps kept; and at most MAX_RANGES ranges in them all together
_CACHED_RUNS = 4


class FrameNotFound(KeyError):
    """No such frame in the run (or its image is missing)."""


class BadRanges(UserError, ValueError):
    """Exclusions that are not [first, last] frame pairs inside the run; one line for the user."""


class NothingToUndo(UserError):
    """Undo asked of a run whose exclusions have no earlier state kept."""


@dataclass
class RunLog:
    key: tuple[int, int]  # size and mtime of driving_log.csv when it was read
    frames: list[int]
    images: dict[int, str]
    body: bytes  # the JSON columns, ready to send
    _gzipped: bytes | None = None

    def gzipped(self) -> bytes:
        """The body gzip-compressed (about a quarter of the size), made once per parse."""
        if self._gzipped is None:
            self._gzipped = gzip.compress(self.body, compresslevel=6, mtime=0)
        return self._gzipped

    @property
    def first(self) -> int | None:
        return self.frames[0] if self.frames else None

    @property
    def last(self) -> int | None:
        return self.frames[-1] if self.frames else None


_cache: OrderedDict[Path, RunLog] = OrderedDict()
_cache_lock = threading.Lock()
_meta_lock = threading.Lock()  # one read-modify-write of a run.json at a time


def run_log(data_dir: Path, run_id: str) -> RunLog:
    """The run's log, parsed once per change of the file (RunNotFound for an unknown run)."""
    p = run_path(data_dir, run_id)
    log = p / "driving_log.csv"
    st = log.stat()
    key = (st.st_size, st.st_mtime_ns)
    with _cache_lock:
        hit = _cache.get(p)
        if hit is not None and hit.key == key:
            _cache.move_to_end(p)
            return hit
    parsed = _parse(p, log, key)
    with _cache_lock:
        _cache[p] = parsed
        _cache.move_to_end(p)
        while len(_cache) > _CACHED_RUNS:
            _cache.popitem(last=False)
    return parsed


def _parse(p: Path, log: Path, key: tuple[int, int]) -> RunLog:
    text = log.read_text(encoding="utf-8", errors="replace")
    try:
        c = parse_columns(text, str(p))
        error = None
    except RunError as exc:  # the page shows why instead of a blank view
        c, error = Columns([], [], [], [], [], [], None), str(exc)
    columns: dict = {
        "frame": c.frame,
        "timestamp": c.timestamp,
        "steering": c.steering,
        "throttle": c.throttle,
        "mode": c.mode,
    }
    if c.predicted is not None and any(v is not None for v in c.predicted):
        columns["predicted"] = c.predicted
    if error:
        columns["error"] = error
    body = json.dumps(columns, separators=(",", ":")).encode()
    return RunLog(key, c.frame, dict(zip(c.frame, c.image, strict=True)), body)


def log_body(data_dir: Path, run_id: str, gzipped: bool) -> bytes:
    """The log's JSON columns, gzip-compressed when asked (both kept until the file changes)."""
    log = run_log(data_dir, run_id)
    return log.gzipped() if gzipped else log.body


def frame_file(data_dir: Path, run_id: str, frame: int) -> Path:
    """The JPEG of one frame; FrameNotFound outside the run."""
    log = run_log(data_dir, run_id)
    image = log.images.get(frame)
    if image is None:
        raise FrameNotFound(frame)
    path = run_path(data_dir, run_id) / image
    if not path.is_file():
        raise FrameNotFound(frame)
    return path


def frame_jpeg(data_dir: Path, run_id: str, frame: int) -> tuple[bytes, str]:
    """One frame's JPEG and its entity tag, read at once (a frame is about 15 KB)."""
    path = frame_file(data_dir, run_id, frame)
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


def set_excluded(data_dir: Path, run_id: str, raw) -> dict:
    """Validate and store a run's exclusions in run.json; returns them with the kept count.
    The exclusions they replace go on the run's undo history (a change to the same
    exclusions is no step).

    The caller makes sure the run is not being recorded: the recorder rewrites run.json
    when a run ends.
    """
    log = run_log(data_dir, run_id)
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


def undo_excluded(data_dir: Path, run_id: str) -> dict:
    """Put back the exclusions the last change replaced (NothingToUndo without one)."""
    log = run_log(data_dir, run_id)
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
