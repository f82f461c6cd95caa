"""The one reader of recorded runs, from a run folder or a downloaded zip.

The recorder, the runs API, the replay camera and training all read runs here.
Errors are `RunError` with a one-line message that names the file and the row.
"""

from __future__ import annotations

import bisect
import csv
import itertools
import json
import math
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from rolle.errors import UserError

if TYPE_CHECKING:
    import numpy as np

CSV_HEADER = [
    "frame",
    "timestamp",
    "image",
    "steering",
    "throttle",
    "mode",
    "predicted",
    "predicted_throttle",
]
# Runs recorded before the `predicted` column: read alike, with `predicted` None.
CSV_HEADER_V1 = CSV_HEADER[:6]
# Runs recorded before the `predicted_throttle` column: read alike, with it None.
CSV_HEADER_V2 = CSV_HEADER[:7]
HEADERS = (CSV_HEADER, CSV_HEADER_V2, CSV_HEADER_V1)
# `takeover`: autonomous mode with the pilot's hands on the wheel; its labels are a person's.
MODES = ("manual", "autonomous", "takeover")


class RunError(UserError, ValueError):
    """A run that cannot be read; one line for the user."""


@dataclass(frozen=True)
class Sample:
    frame: int
    timestamp: float
    image: str  # relative to the run folder: images/000042.jpg
    steering: float
    throttle: float
    mode: str
    predicted: float | None = None  # the model's steering for this frame, if a model ran
    predicted_throttle: float | None = None  # its throttle, if the model predicts one


@dataclass
class Run:
    id: str
    source: str
    meta: dict
    samples: list[Sample]
    _root: Path | None = None
    _zip: zipfile.ZipFile | None = None
    _prefix: str = ""
    _names: set[str] = field(default_factory=set)
    # Frames left out of `samples` because run.json (or a tub's deleted_indexes) excludes them.
    excluded_frames: int = 0

    @property
    def interrupted(self) -> bool:
        return bool(self.meta.get("interrupted")) or "ended" not in self.meta

    @property
    def excluded(self) -> list[tuple[int, int]]:
        """run.json's exclusions: sorted, merged, inclusive (first, last) frame ranges."""
        return excluded_ranges(self.meta, self.source)

    def drop_excluded(self) -> None:
        """Keep only the frames run.json does not exclude; count the others in excluded_frames."""
        ranges = self.excluded
        if not ranges:
            return
        kept = [s for s in self.samples if not is_excluded(ranges, s.frame)]
        self.excluded_frames += len(self.samples) - len(kept)
        self.samples = kept

    def has_image(self, sample: Sample) -> bool:
        if self._zip is not None:
            return self._prefix + sample.image in self._names
        return self._root is not None and (self._root / sample.image).is_file()

    def image_bytes(self, sample: Sample) -> bytes:
        try:
            if self._zip is not None:
                return self._zip.read(self._prefix + sample.image)
            if self._root is None:
                raise FileNotFoundError(sample.image)
            return (self._root / sample.image).read_bytes()
        except (KeyError, FileNotFoundError):
            raise RunError(
                f"{self.source}: frame {sample.frame}: image {sample.image} is missing"
            ) from None
        except zipfile.BadZipFile as exc:
            raise RunError(f"{self.source}: corrupt zip entry {sample.image}: {exc}") from None

    def load_image(self, sample: Sample) -> np.ndarray:
        """The upright BGR image of a sample."""
        import cv2  # here, not at the top: rolle.readers' process never decodes a frame
        import numpy as np

        data = np.frombuffer(self.image_bytes(sample), np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if img is None:
            raise RunError(
                f"{self.source}: frame {sample.frame}: {sample.image} is not a readable JPEG"
            )
        return img

    @property
    def duration_s(self) -> float:
        if len(self.samples) < 2:
            return 0.0
        return self.samples[-1].timestamp - self.samples[0].timestamp

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()
            self._zip = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass(frozen=True)
class Columns:
    """driving_log.csv by column, as parsed."""

    frame: list[int]
    timestamp: list[float]
    image: list[str]
    steering: list[float]
    throttle: list[float]
    mode: list[str]
    predicted: list[float | None] | None  # None: a six-column run from before the column
    predicted_throttle: list[float | None] | None = None  # None: a run from before the column

    def __len__(self) -> int:
        return len(self.frame)


class _Slow(Exception):
    """The quick column checks found something: the row-by-row parse names it."""


def _header_and_lines(text: str, source: str) -> tuple[list[str], list[str]]:
    lines = text.splitlines(keepends=True)
    if not lines:
        raise RunError(f"{source}: driving_log.csv is empty")
    if lines and not lines[-1].endswith("\n") and len(lines) > 1:
        lines = lines[:-1]  # a row the crash cut off mid-write
    header = [h.strip() for h in next(csv.reader(lines[:1]))]
    if header not in HEADERS:
        raise RunError(
            f"{source}: driving_log.csv header is {','.join(header)!r}, expected {','.join(CSV_HEADER)!r}"
            f" (or, from older runs, {','.join(CSV_HEADER_V2)!r} or {','.join(CSV_HEADER_V1)!r})"
        )
    return header, lines[1:]


def _columns(lines: list[str], width: int) -> list:
    """The fields by column. RollE never quotes a field, so unquoted logs are split in one go."""
    text = "".join(lines)
    if '"' in text:
        body = [r for r in csv.reader(lines) if r]
        if any(len(r) != width for r in body):
            raise _Slow
        return list(zip(*body, strict=True)) if body else [()] * width
    rows = [line.rstrip("\r\n") for line in lines]
    rows = [r for r in rows if r]
    if any(r.count(",") != width - 1 for r in rows):
        raise _Slow
    fields = ",".join(rows).split(",") if rows else []
    return [fields[k::width] for k in range(width)]


SLICE_LINES = 4096  # rows parsed between two calls of a caller's `gate` (a few ms of work)


def parse_columns(
    text: str, source: str, gate: Callable[[], None] | None = None, slice_lines: int = SLICE_LINES
) -> Columns:
    """Parse driving_log.csv (either header) column by column, with every row's checks.

    A last line cut off by a crash is dropped; any other bad row is a RunError naming its
    line. The checks run over whole columns (a 20,000-frame log in a few tens of
    milliseconds); only when one fails are the rows walked one by one to name the line.
    With a `gate`, the rows are parsed `slice_lines` at a time and `gate()` is called
    before each slice: the caller's place to pause, or to stop by raising.
    """
    header, lines = _header_and_lines(text, source)
    if gate is None or '"' in text:  # a quoted field may span lines: never cut between them
        slice_lines = max(1, len(lines))
    parts = []
    for start in range(0, max(1, len(lines)), slice_lines):
        if gate is not None:
            gate()
        parts.append(_parse_slice(header, lines[start : start + slice_lines], start, source))
    if len(parts) == 1:
        return parts[0]
    chain = itertools.chain.from_iterable
    names = ("frame", "timestamp", "image", "steering", "throttle", "mode")
    joined = {n: list(chain(getattr(p, n) for p in parts)) for n in names}
    six_columns = parts[0].predicted is None
    seven_columns = parts[0].predicted_throttle is None
    return Columns(
        **joined,
        predicted=None if six_columns else list(chain(p.predicted or [] for p in parts)),
        predicted_throttle=None
        if seven_columns
        else list(chain(p.predicted_throttle or [] for p in parts)),
    )


def _parse_slice(header: list[str], lines: list[str], first: int, source: str) -> Columns:
    """Rows `first`.. of the log's body (0: the line after the header)."""
    width = len(header)
    try:
        cols = _columns(lines, width)
        frame = list(map(int, cols[0]))
        ts, steering, throttle = (list(map(float, cols[k])) for k in (1, 3, 4))
        predicted = predicted_throttle = None
        if width >= len(CSV_HEADER_V2):
            predicted = [float(v) if v != "" else None for v in cols[6]]
        if width == len(CSV_HEADER):
            predicted_throttle = [float(v) if v != "" else None for v in cols[7]]
        isfinite = math.isfinite
        if not (
            all(map(isfinite, ts)) and all(map(isfinite, steering)) and all(map(isfinite, throttle))
        ):
            raise _Slow
        for optional in (predicted, predicted_throttle):
            if optional is not None and not all(isfinite(v) for v in optional if v is not None):
                raise _Slow
        if frame and not (
            -1.0 <= min(steering) <= max(steering) <= 1.0
            and -1.0 <= min(throttle) <= max(throttle) <= 1.0
        ):
            raise _Slow
        images = list(cols[2])
        if any(i.startswith("/") or (".." in i and ".." in i.split("/")) for i in images):
            raise _Slow
    except (_Slow, ValueError):
        # raises, naming the line
        _check_rows(header, list(csv.reader(lines)), source, first_line=first + 2)
        raise AssertionError("a column check failed that no row check explains") from None
    return Columns(
        frame, ts, images, steering, throttle, list(cols[5]), predicted, predicted_throttle
    )


def parse_log(text: str, source: str, gate: Callable[[], None] | None = None) -> list[Sample]:
    """Parse driving_log.csv (either header) into samples; see parse_columns."""
    c = parse_columns(text, source, gate)
    predicted = c.predicted if c.predicted is not None else itertools.repeat(None)
    thr = c.predicted_throttle if c.predicted_throttle is not None else itertools.repeat(None)
    return list(
        map(Sample, c.frame, c.timestamp, c.image, c.steering, c.throttle, c.mode, predicted, thr)
    )


def _check_rows(header: list[str], rows: list[list[str]], source: str, first_line: int = 2) -> None:
    """Row by row, the first bad row as a RunError with its line number."""
    width = len(header)
    has_predicted = width >= len(CSV_HEADER_V2)
    has_thr = width == len(CSV_HEADER)
    isfinite = math.isfinite
    for lineno, row in enumerate(rows, start=first_line):
        if not row:
            continue
        if len(row) != width:
            raise RunError(
                f"{source}: driving_log.csv line {lineno} has {len(row)} fields, expected {width}"
            )
        try:
            int(row[0])
            ts, steering, throttle = float(row[1]), float(row[3]), float(row[4])
            predicted = float(row[6]) if has_predicted and row[6] != "" else None
            thr = float(row[7]) if has_thr and row[7] != "" else None
        except ValueError:
            raise RunError(
                f"{source}: driving_log.csv line {lineno} has a non-numeric field"
            ) from None
        if not (isfinite(ts) and isfinite(steering) and isfinite(throttle)) or any(
            v is not None and not isfinite(v) for v in (predicted, thr)
        ):
            names = ("timestamp", "steering", "throttle", "predicted", "predicted_throttle")
            name, v = next(
                (n, v)
                for n, v in zip(names, (ts, steering, throttle, predicted, thr), strict=True)
                if v is not None and not isfinite(v)
            )
            raise RunError(
                f"{source}: driving_log.csv line {lineno}: {name} is {v}, not a finite number"
            )
        if not (-1.0 <= steering <= 1.0 and -1.0 <= throttle <= 1.0):
            raise RunError(
                f"{source}: driving_log.csv line {lineno}: steering and throttle must lie in [-1, 1]"
            )
        image = row[2]
        if image.startswith("/") or ".." in image.split("/"):
            raise RunError(
                f"{source}: driving_log.csv line {lineno}: image path {image!r} leaves the run folder"
            )


def open_run(
    path: str | Path, check_images: bool = True, gate: Callable[[], None] | None = None
) -> Run:
    """Open a run folder or a run zip; checks that every row's image exists.

    `gate` is called between slices of the log's parse (see parse_columns)."""
    p = Path(path)
    if p.is_dir():
        run = _open_folder(p, gate)
    elif p.is_file():
        run = _open_zip(p, gate)
    else:
        raise RunError(f"{p}: no such run folder or zip")
    if not run.samples:
        run.close()
        raise RunError(f"{run.source}: the run has no frames")
    if check_images:
        for s in run.samples:
            if not run.has_image(s):
                run.close()
                raise RunError(f"{run.source}: frame {s.frame}: image {s.image} is missing")
    return run


def _read_meta(text: str | None, source: str) -> dict:
    if text is None:
        return {}
    try:
        meta = json.loads(text)
    except json.JSONDecodeError:
        return {"interrupted": True}  # run.json cut off mid-rewrite: the CSV is still the truth
    if not isinstance(meta, dict):
        raise RunError(f"{source}: run.json is not a JSON object")
    return meta


def _open_folder(root: Path, gate: Callable[[], None] | None = None) -> Run:
    log = root / "driving_log.csv"
    if not log.is_file():
        raise RunError(f"{root}: not a run folder (no driving_log.csv)")
    meta_path = root / "run.json"
    meta = _read_meta(
        meta_path.read_text(encoding="utf-8") if meta_path.is_file() else None, str(root)
    )
    samples = parse_log(log.read_text(encoding="utf-8", errors="replace"), str(root), gate)
    return Run(
        id=str(meta.get("id", root.name)), source=str(root), meta=meta, samples=samples, _root=root
    )


def _open_zip(p: Path, gate: Callable[[], None] | None = None) -> Run:
    try:
        zf = zipfile.ZipFile(p)
        names = set(zf.namelist())
    except (zipfile.BadZipFile, OSError) as exc:
        raise RunError(f"{p}: not a readable zip ({exc})") from None
    logs = sorted(n for n in names if n.endswith("driving_log.csv") and n.count("/") <= 1)
    if not logs:
        zf.close()
        raise RunError(f"{p}: the zip holds no driving_log.csv")
    prefix = logs[0][: -len("driving_log.csv")]
    try:
        log_text = zf.read(logs[0]).decode("utf-8", errors="replace")
        meta_text = (
            zf.read(prefix + "run.json").decode("utf-8") if prefix + "run.json" in names else None
        )
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        zf.close()
        raise RunError(f"{p}: corrupt zip ({exc})") from None
    meta = _read_meta(meta_text, str(p))
    samples = parse_log(log_text, str(p), gate)
    run_id = str(meta.get("id", prefix.rstrip("/") or p.stem))
    return Run(
        id=run_id, source=str(p), meta=meta, samples=samples, _zip=zf, _prefix=prefix, _names=names
    )


def steering_histogram(values, bins: int = 21) -> dict:
    """Counts of steering values over [-1, 1]; the paper's Fig. 9 shows why this matters.

    The bins of numpy.histogram (`range=(-1, 1)`: each bin holds its left edge, the last
    its right edge too, values outside are not counted), in plain Python: what only reads
    runs needs no numpy."""
    step = 2.0 / bins
    edges = [i * step - 1.0 for i in range(bins)] + [1.0]  # as numpy.linspace makes them
    counts = [0] * bins
    for v in values:
        v = float(v)
        if -1.0 <= v <= 1.0:
            counts[min(bins - 1, bisect.bisect_right(edges, v) - 1)] += 1
    return {"edges": [round(e, 4) for e in edges], "counts": counts}


def merge_ranges(ranges: Iterable[tuple[int, int]]) -> list[tuple[int, int]]:
    """Inclusive ranges sorted, with overlapping and touching ones joined: [[5,9],[0,5]] -> [(0,9)]."""
    out: list[tuple[int, int]] = []
    for a, b in sorted((int(a), int(b)) for a, b in ranges):
        if out and a <= out[-1][1] + 1:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def excluded_ranges(meta: dict, source: str = "run.json") -> list[tuple[int, int]]:
    """The `excluded` key of run.json: inclusive [first, last] frame pairs; RunError if malformed."""
    raw = meta.get("excluded")
    if raw is None:
        return []
    ok = isinstance(raw, list) and all(
        isinstance(r, list | tuple)
        and len(r) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in r)
        and r[0] <= r[1]
        for r in raw
    )
    if not ok:
        raise RunError(
            f"{source}: run.json 'excluded' must be a list of [first, last] frame numbers"
        )
    return merge_ranges(raw)


UNDO_KEY = "excluded_undo"  # run.json: the exclusions each change replaced, oldest first


def undo_history(meta: dict) -> list[list[list[int]]]:
    """The run's undo history of its exclusions (run.json `excluded_undo`): well-formed
    steps only, oldest first. A run from before the history existed has none."""
    raw = meta.get(UNDO_KEY)
    if not isinstance(raw, list):
        return []
    steps = []
    for step in raw:
        try:
            steps.append([list(r) for r in excluded_ranges({"excluded": step})])
        except RunError:
            continue
    return steps


def is_excluded(ranges: list[tuple[int, int]], frame: int) -> bool:
    """Whether `frame` lies in one of the merged, sorted inclusive `ranges`."""
    i = bisect.bisect_right(ranges, (frame, math.inf)) - 1
    return i >= 0 and ranges[i][0] <= frame <= ranges[i][1]


def excluded_count(ranges: list[tuple[int, int]], frames: Iterable[int]) -> int:
    return sum(1 for f in frames if is_excluded(ranges, f))
