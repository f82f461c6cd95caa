"""Driving data people already have, read as RollE runs.

Three formats, each as a folder or a zip:

- a RollE run (`driving_log.csv` with the header `frame,timestamp,image,...`, with or
  without the `predicted` column), read by `rolle.pipeline.runreader.open_run`;
- Udacity's self-driving-car simulator: `driving_log.csv` with no header and the
  columns center, left, right, steering, throttle, brake, speed; images in `IMG/`;
- a Donkeycar tub v2: `manifest.json`, `catalog_N.catalog` (JSON lines with
  `cam/image_array`, `user/angle`, `user/throttle`), images in `images/`.

Every reader returns a `Run` whose samples carry steering in RollE's signs
(-1 full left, +1 full right; both simulators already use them) and upright images.
Frames a RollE run's run.json excludes, and records a Donkeycar tub marks deleted,
are left out of the samples and counted in `Run.excluded_frames`: what training and
scoring read is exactly what the user kept.
Errors are `RunError` with one line naming the file and the row.
"""

from __future__ import annotations

import csv
import json
import math
import re
import zipfile
from datetime import datetime
from pathlib import Path, PurePosixPath

from rolle.pipeline.runreader import (
    CSV_HEADER,
    CSV_HEADER_V1,
    CSV_HEADER_V2,
    Run,
    RunError,
    Sample,
    merge_ranges,
    open_run,
)

UDACITY_COLUMNS = ["center", "left", "right", "steering", "throttle", "brake", "speed"]
_ROLLE_WORDS = set(CSV_HEADER) - set(UDACITY_COLUMNS)  # frame, timestamp, image, mode, predicted
UDACITY_HZ = 10.0  # used for timing only when an image name carries no timestamp
DONKEY_HZ = 20.0
_UDACITY_STAMP = re.compile(r"(\d{4})_(\d{2})_(\d{2})_(\d{2})_(\d{2})_(\d{2})_(\d{3})")


class _Files:
    """Read access to a folder or a zip, by '/'-separated names relative to the data's root."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.zip: zipfile.ZipFile | None = None
        self.prefix = ""
        self.names: set[str] = set()
        if path.is_file():
            try:
                self.zip = zipfile.ZipFile(path)
                self.names = set(self.zip.namelist())
            except (zipfile.BadZipFile, OSError) as exc:
                raise RunError(f"{path}: not a readable zip ({exc})") from None

    def find_root(self, marker: str) -> bool:
        """For a zip: the folder (top level or one down) holding `marker`."""
        if self.zip is None:
            return (self.path / marker).is_file()
        hits = sorted(n for n in self.names if n.endswith(marker) and n.count("/") <= 1)
        hits = [n for n in hits if n == marker or n.endswith("/" + marker)]
        if not hits:
            return False
        self.prefix = hits[0][: -len(marker)]
        return True

    def exists(self, name: str) -> bool:
        if self.zip is None:
            return (self.path / name).is_file()
        return self.prefix + name in self.names

    def text(self, name: str) -> str:
        try:
            if self.zip is None:
                return (self.path / name).read_text(encoding="utf-8", errors="replace")
            return self.zip.read(self.prefix + name).decode("utf-8", errors="replace")
        except (zipfile.BadZipFile, EOFError, OSError, KeyError) as exc:
            raise RunError(f"{self.path}: cannot read {name} ({exc})") from None

    def run(self, run_id: str, meta: dict, samples: list[Sample]) -> Run:
        if self.zip is not None:
            return Run(
                run_id,
                str(self.path),
                meta,
                samples,
                _zip=self.zip,
                _prefix=self.prefix,
                _names=self.names,
            )
        return Run(run_id, str(self.path), meta, samples, _root=self.path)

    def close(self) -> None:
        if self.zip is not None:
            self.zip.close()


def detect_format(path: str | Path) -> str:
    """'rolle', 'udacity' or 'donkeycar' for a folder or zip; RunError if it is none of them."""
    files = _Files(Path(path)) if Path(path).exists() else None
    if files is None:
        raise RunError(f"{path}: no such run folder or zip")
    try:
        return _detect(files)
    finally:
        files.close()


def _detect(files: _Files) -> str:
    if files.find_root("driving_log.csv"):
        first = files.text("driving_log.csv").splitlines()[:1]
        fields = next(csv.reader(first), []) if first else []
        # A RollE header names its own columns; Udacity's seven are all different words,
        # so a RollE run with a mistyped header is still told what its header should be.
        if not fields or _ROLLE_WORDS & {f.strip() for f in fields}:
            return "rolle"  # open_run names an empty log or a wrong header precisely
        if len(fields) == len(UDACITY_COLUMNS):
            return "udacity"
        if len(fields) in (len(CSV_HEADER), len(CSV_HEADER_V2), len(CSV_HEADER_V1)):
            return "rolle"
        raise RunError(
            f"{files.path}: driving_log.csv starts with {len(fields)} columns: neither a RollE run "
            f"({','.join(CSV_HEADER)}) nor a Udacity log ({','.join(UDACITY_COLUMNS)})"
        )
    if files.find_root("manifest.json"):
        return "donkeycar"
    raise RunError(
        f"{files.path}: not a RollE run, a Udacity simulator log or a Donkeycar tub "
        "(no driving_log.csv or manifest.json)"
    )


def open_source(path: str | Path) -> Run:
    """Open one run, Udacity log or Donkeycar tub (folder or zip) as a Run."""
    p = Path(path)
    if not p.exists():
        raise RunError(f"{p}: no such run folder or zip")
    files = _Files(p)
    try:
        kind = _detect(files)
        if kind == "rolle":
            files.close()
            run = open_run(p, check_images=False)
            try:
                run.meta.setdefault("format", "rolle")
                run.drop_excluded()
                _check(run, None)
            except BaseException:
                run.close()
                raise
            return run
        run = _read_udacity(files) if kind == "udacity" else _read_donkeycar(files)
    except BaseException:
        files.close()
        raise
    _check(run, files)
    return run


def open_sources(paths) -> list[Run]:
    """Open every path; a plain folder that holds sources (a data dir's runs/) opens each of them."""
    runs: list[Run] = []
    try:
        for path in paths:
            p = Path(path)
            if p.is_dir() and not _is_source_dir(p):
                children = sorted(c for c in p.iterdir() if c.is_dir() and _is_source_dir(c))
                if not children:
                    raise RunError(
                        f"{p}: not a RollE run, a Udacity simulator log or a Donkeycar tub, "
                        "and it holds none"
                    )
                runs.extend(open_source(c) for c in children)
            else:
                runs.append(open_source(p))
    except BaseException:
        for run in runs:
            run.close()
        raise
    return runs


def _is_source_dir(p: Path) -> bool:
    return (p / "driving_log.csv").is_file() or (p / "manifest.json").is_file()


def _check(run: Run, files: _Files | None) -> None:
    """Frames to read and every kept frame's image there; a run excluded whole is allowed."""
    problem = None
    if not run.samples and not run.excluded_frames:
        problem = f"{run.source}: the run has no frames"
    for s in run.samples:
        if problem is None and not run.has_image(s):
            problem = f"{run.source}: frame {s.frame}: image {s.image} is missing"
    if problem is not None:
        if files is not None:
            files.close()
        raise RunError(problem)


def _number(text: str, what: str, where: str, lo: float, hi: float) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise RunError(f"{where}: {what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise RunError(f"{where}: {what} is {v}, not a finite number")
    if not lo <= v <= hi:
        raise RunError(f"{where}: {what} {v:g} lies outside [{lo:g}, {hi:g}]")
    return v


def _udacity_time(name: str) -> float | None:
    m = _UDACITY_STAMP.search(name)
    if not m:
        return None
    y, mo, d, h, mi, s, ms = (int(g) for g in m.groups())
    try:
        return datetime(y, mo, d, h, mi, s, ms * 1000).timestamp()
    except ValueError:
        return None


def _read_udacity(files: _Files) -> Run:
    text = files.text("driving_log.csv")
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n") and len(lines) > 1:
        lines = lines[:-1]  # a row cut off mid-write, as runreader.py forgives
    samples: list[Sample] = []
    for lineno, row in enumerate(csv.reader(lines), start=1):
        if not row:
            continue
        where = f"{files.path}: driving_log.csv line {lineno}"
        if len(row) != len(UDACITY_COLUMNS):
            raise RunError(f"{where} has {len(row)} fields, expected {len(UDACITY_COLUMNS)}")
        if lineno == 1 and not _is_number(row[3]):
            if [c.strip() for c in row] != UDACITY_COLUMNS:
                raise RunError(
                    f"{files.path}: driving_log.csv header is {','.join(c.strip() for c in row)!r}, "
                    f"expected no header or {','.join(UDACITY_COLUMNS)!r}"
                )
            continue  # Udacity's sample data ships with this header
        # The simulator writes absolute paths from the recording machine: only the name is ours.
        name = re.split(r"[\\/]", row[0].strip())[-1]
        if not name:
            raise RunError(f"{where}: the center image is empty")
        steering = _number(row[3], "steering", where, -1.0, 1.0)
        throttle = _number(row[4], "throttle", where, -1.0, 1.0)
        ts = _udacity_time(name)
        samples.append(
            Sample(
                len(samples),
                ts if ts is not None else len(samples) / UDACITY_HZ,
                f"IMG/{name}",
                steering,
                throttle,
                "manual",
            )
        )
    meta = {"format": "udacity", "frames": len(samples)}
    return files.run(files.path.stem if files.zip else files.path.name, meta, samples)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _read_donkeycar(files: _Files) -> Run:
    lines = [ln.strip() for ln in files.text("manifest.json").splitlines() if ln.strip()]
    try:
        catalogs = json.loads(lines[4])
        paths = list(catalogs["paths"])
        deleted = {int(i) for i in catalogs.get("deleted_indexes", [])}
    except (IndexError, json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise RunError(
            f"{files.path}: manifest.json is not a Donkeycar tub v2 manifest "
            "(its fifth line must list the catalog paths)"
        ) from None
    samples: list[Sample] = []
    skipped: list[int] = []
    position = 0
    for cat in paths:
        cat_name = str(PurePosixPath(str(cat)).name)
        if not files.exists(cat_name):
            raise RunError(f"{files.path}: {cat_name}, listed in manifest.json, is missing")
        cat_lines = files.text(cat_name).splitlines(keepends=True)
        for lineno, line in enumerate(cat_lines, start=1):
            if not line.strip():
                continue
            where = f"{files.path}: {cat_name} line {lineno}"
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                if lineno == len(cat_lines) and not line.endswith("\n"):
                    break  # a record cut off by a crash
                raise RunError(f"{where} is not JSON") from None
            if not isinstance(rec, dict):
                raise RunError(f"{where} is not a JSON object")
            index = rec.get("_index", position)
            position += 1
            if index in deleted:
                skipped.append(int(index))
                continue
            for key in ("cam/image_array", "user/angle", "user/throttle"):
                if key not in rec:
                    raise RunError(f"{where} has no {key!r}")
            steering = _number(rec["user/angle"], "user/angle", where, -1.0, 1.0)
            throttle = _number(rec["user/throttle"], "user/throttle", where, -1.0, 1.0)
            ms = rec.get("_timestamp_ms")
            ts = float(ms) / 1000.0 if isinstance(ms, int | float) else len(samples) / DONKEY_HZ
            # Donkeycar's "local" and "local_angle" modes are its autopilot steering.
            mode = "manual" if rec.get("user/mode", "user") == "user" else "autonomous"
            image = f"images/{PurePosixPath(str(rec['cam/image_array'])).name}"
            samples.append(Sample(int(index), ts, image, steering, throttle, mode))
    # The tub's soft deletes are RollE's exclusions: the records stay on disk, unread.
    meta = {"format": "donkeycar", "frames": len(samples) + len(skipped)}
    if skipped:
        meta["excluded"] = [list(r) for r in merge_ranges((i, i) for i in skipped)]
    run = files.run(files.path.stem if files.zip else files.path.name, meta, samples)
    run.excluded_frames = len(skipped)
    return run
