"""Runs on disk: listing, details, recovery after a crash, deletion, and zips built on the fly.

Exclusions (run.json's `excluded`) never delete anything: the counts and the
histogram here are of the kept frames, and the zip holds every file.
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from collections.abc import Iterator
from pathlib import Path

from rolle.pipeline.runreader import (
    MODES,
    RunError,
    excluded_ranges,
    is_excluded,
    open_run,
    steering_histogram,
    undo_history,
)
from rolle.pipeline.runwriter import valid_run_id, write_json_atomic

CHUNK = 64 * 1024


class RunNotFound(KeyError):
    pass


def runs_dir(data_dir: Path) -> Path:
    return Path(data_dir) / "runs"


def run_path(data_dir: Path, run_id: str) -> Path:
    """The folder of a run, or RunNotFound: an id is a name, never a path."""
    if not valid_run_id(run_id):
        raise RunNotFound(run_id)
    p = runs_dir(data_dir) / run_id
    if not (p / "driving_log.csv").is_file():
        raise RunNotFound(run_id)
    return p


def _read_meta(p: Path) -> dict:
    try:
        meta = json.loads((p / "run.json").read_text(encoding="utf-8"))
        return meta if isinstance(meta, dict) else {}
    except (OSError, ValueError):
        return {}


def _count_rows(csv_path: Path) -> int:
    with open(csv_path, "rb") as f:
        data = f.read()
    lines = data.count(b"\n")
    return max(0, lines - 1)  # the header; a cut-off last line has no newline and is not counted


_bytes_cache: dict[Path, tuple[tuple, int]] = {}


def _folder_bytes(p: Path) -> int:
    """The run's size on disk; remembered until a file is added, removed or the log grows."""
    try:
        key = (
            p.stat().st_mtime_ns,
            (p / "images").stat().st_mtime_ns,
            (p / "driving_log.csv").stat().st_size,
        )
    except OSError:
        key = None
    hit = _bytes_cache.get(p)
    if key is not None and hit is not None and hit[0] == key:
        return hit[1]
    total = _walk_bytes(p)
    if key is not None:
        _bytes_cache[p] = (key, total)
    return total


def _walk_bytes(p: Path) -> int:
    total = 0
    for root, _dirs, files in os.walk(p):
        for name in files:
            try:
                total += os.stat(os.path.join(root, name)).st_size
            except OSError:
                pass
    return total


def _excluded_in(meta: dict, frames: int) -> int:
    """Frames run.json excludes, for a RollE run numbered 0..frames-1 (malformed: 0, details says why)."""
    try:
        ranges = excluded_ranges(meta)
    except RunError:
        return 0
    return sum(max(0, min(b, frames - 1) - max(a, 0) + 1) for a, b in ranges)


def summary(p: Path, active: bool = False) -> dict:
    meta = _read_meta(p)
    frames = meta.get("frames") if "ended" in meta and not active else None
    if frames is None:
        frames = _count_rows(p / "driving_log.csv")
    excluded = _excluded_in(meta, int(frames))
    return {
        "id": p.name,
        "frames": int(frames),
        "excluded_frames": excluded,
        "kept_frames": int(frames) - excluded,
        "started": meta.get("started"),
        "duration_s": meta.get("duration_s"),
        "bytes": _folder_bytes(p),
        "interrupted": bool(meta.get("interrupted")) or ("ended" not in meta and not active),
        "recording": active,
        "dropped": meta.get("dropped", 0),
        "source": meta.get("source"),
    }


def list_runs(data_dir: Path, busy=lambda run_id: False) -> list[dict]:
    """Every run, newest first; `busy(id)` is true for a run still being written."""
    root = runs_dir(data_dir)
    if not root.is_dir():
        return []
    out = []
    for p in root.iterdir():
        if p.is_dir() and valid_run_id(p.name) and (p / "driving_log.csv").is_file():
            out.append(summary(p, active=busy(p.name)))
    out.sort(key=lambda r: (r["started"] or "", r["id"]), reverse=True)
    return out


def details(data_dir: Path, run_id: str, active: bool = False, gate=None) -> dict:
    """GET /api/runs/{id}; `gate` is called between slices of the log's parse."""
    p = run_path(data_dir, run_id)
    info = summary(p, active)
    try:
        run = open_run(p, check_images=False, gate=gate)
    except RunError as exc:
        return unreadable_details(p, info, str(exc))
    with run:
        try:
            ranges = run.excluded
        except RunError as exc:
            ranges = []
            info["error"] = str(exc)
        kept = [s for s in run.samples if not is_excluded(ranges, s.frame)]
        steer = [s.steering for s in kept]
        throttle = [s.throttle for s in kept]
        modes = dict.fromkeys(MODES, 0)
        for s in kept:
            modes[s.mode] = modes.get(s.mode, 0) + 1
        if info["duration_s"] is None:
            info["duration_s"] = round(run.duration_s, 3)
        info.update(
            meta=run.meta,
            frames=len(run.samples),
            excluded=[list(r) for r in ranges],
            kept_frames=len(kept),
            excluded_frames=len(run.samples) - len(kept),
            # Counts of the kept frames by who steered: the share of corrections (takeover).
            modes=modes,
            predicted_frames=sum(s.predicted is not None for s in run.samples),
            undo=len(undo_history(run.meta)),  # steps Undo can go back (run.json excluded_undo)
            histogram=steering_histogram(steer),
            steering_mean=round(sum(steer) / len(steer), 4) if kept else None,
            throttle_mean=round(sum(throttle) / len(throttle), 4) if kept else None,
        )
    return info


def unreadable_details(p: Path, info: dict, error: str) -> dict:
    """The details of a run whose log cannot be read: its summary `info`, and why."""
    info.update(meta=_read_meta(p), histogram=steering_histogram([]), error=error)
    return info


def recover_interrupted(data_dir: Path) -> list[str]:
    """Runs cut off by a crash or power loss: count what survived, and mark them interrupted."""
    recovered: list[str] = []
    root = runs_dir(data_dir)
    if not root.is_dir():
        return recovered
    for p in sorted(root.iterdir()):
        if not (p.is_dir() and valid_run_id(p.name) and (p / "driving_log.csv").is_file()):
            continue
        meta = _read_meta(p)
        if "ended" in meta:
            continue
        try:
            with open_run(p, check_images=False) as run:
                kept = [s for s in run.samples if run.has_image(s)]
                duration = kept[-1].timestamp - kept[0].timestamp if len(kept) > 1 else 0.0
        except RunError:
            kept, duration = [], 0.0
        meta.setdefault("id", p.name)
        meta.update(frames=len(kept), duration_s=round(duration, 3), interrupted=True, ended=None)
        try:
            write_json_atomic(p / "run.json", meta)
        except OSError:
            continue
        recovered.append(p.name)
    return recovered


def delete(data_dir: Path, run_id: str) -> None:
    shutil.rmtree(run_path(data_dir, run_id))


class _Sink:
    """A write-only, unseekable file for zipfile that hands out what was written."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._size = 0
        self._pos = 0

    def write(self, b) -> int:
        b = bytes(b)
        self._parts.append(b)
        self._size += len(b)
        self._pos += len(b)
        return len(b)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def pending(self) -> int:
        return self._size

    def drain(self) -> bytes:
        data = b"".join(self._parts)
        self._parts.clear()
        self._size = 0
        return data


def zip_members(p: Path) -> list[tuple[Path, str]]:
    members = []
    for name in ("run.json", "driving_log.csv"):
        if (p / name).is_file():
            members.append((p / name, f"{p.name}/{name}"))
    images = p / "images"
    if images.is_dir():
        for f in sorted(images.iterdir()):
            if f.is_file():
                members.append((f, f"{p.name}/images/{f.name}"))
    return members


def iter_zip(p: Path, chunk: int = CHUNK) -> Iterator[bytes]:
    """The run folder as a zip, in chunks, in constant memory. Stored (JPEGs do not shrink), zip64-ready."""
    sink = _Sink()
    with zipfile.ZipFile(sink, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:  # type: ignore[call-overload]  # _Sink writes and tells, as zipfile needs
        for path, arcname in zip_members(p):
            try:
                info = zipfile.ZipInfo.from_file(path, arcname)
                src = open(path, "rb")
            except FileNotFoundError:
                continue  # deleted under us; the rest is still a valid zip
            with src, zf.open(info, "w", force_zip64=info.file_size > 0x7FFFFFFF) as dst:
                while block := src.read(chunk):
                    dst.write(block)
                    if sink.pending() >= chunk:
                        yield sink.drain()
            if sink.pending() >= chunk:
                yield sink.drain()
    yield sink.drain()
