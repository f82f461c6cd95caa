"""A run received from another daemon (a car sending its runs to its trainer), kept once.

The sender streams the run as the zip `GET /api/runs/{id}/zip` gives (runstore.iter_zip),
into a file beside the runs. Here it is checked (a zip of one run folder, only the
files a run has, a log whose rows all have their image), unpacked into a private folder
and renamed into place. The run's digest (`run_digest`, the same on both sides) makes a
second send of the same content a no-op, and a changed run (new exclusions) replaces the
old one whole. A cut transfer leaves nothing: the sender simply sends again.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
import zipfile
from pathlib import Path

from rolle.pipeline.runreader import RunError, open_run
from rolle.pipeline.runstore import CHUNK, runs_dir, zip_members
from rolle.pipeline.runwriter import valid_run_id

INCOMING_PREFIX = ".incoming-"
IMAGE_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}\.(?:jpg|jpeg|png)")


class BadRun(Exception):
    """What was sent is not a run this daemon can read; str() says why, in one line."""


def run_digest(p: Path) -> str:
    """SHA-256 over the run's files (names, sizes, bytes), in zip order; reads every file."""
    h = hashlib.sha256()
    for path, arcname in zip_members(p):
        rel = arcname.split("/", 1)[1]
        h.update(f"{rel}\0{path.stat().st_size}\0".encode())
        with open(path, "rb") as f:
            while block := f.read(CHUNK):
                h.update(block)
    return h.hexdigest()


def incoming(data_dir: Path) -> Path:
    """A private file for a run that is arriving, beside the runs (same disk: a rename)."""
    root = runs_dir(data_dir)
    root.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=INCOMING_PREFIX, suffix=".zip", dir=root)
    os.close(fd)
    return Path(name)


def sweep(data_dir: Path) -> int:
    """Remove what transfers cut off by a crash left beside the runs (at start: none is
    arriving then). Returns how many were removed."""
    root = runs_dir(data_dir)
    if not root.is_dir():
        return 0
    left = [p for p in root.iterdir() if p.name.startswith(INCOMING_PREFIX)]
    for p in left:
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    return len(left)


def _members(zf: zipfile.ZipFile, run_id: str) -> list[zipfile.ZipInfo]:
    files = []
    for info in zf.infolist():
        if info.is_dir():
            continue
        head, _, rel = info.filename.partition("/")
        if head != run_id:
            raise BadRun(f"the zip holds {info.filename!r}, which is not in run {run_id}")
        folder, _, name = rel.rpartition("/")
        if not (
            (folder == "" and name in ("run.json", "driving_log.csv"))
            or (folder == "images" and IMAGE_NAME.fullmatch(name))
        ):
            raise BadRun(f"the zip holds {info.filename!r}, which is not a file a run has")
        files.append(info)
    return files


def receive(data_dir: Path, run_id: str, zip_path: Path, digest: str | None = None) -> bool:
    """Keep the run in `zip_path` as run `run_id`. False if the same content is already
    kept (nothing changes), True if it was stored. BadRun if it cannot be read or its
    content is not `digest`. The zip file is the caller's to remove."""
    if not valid_run_id(run_id):
        raise BadRun(f"{run_id!r} is not a run id")
    try:
        with zipfile.ZipFile(zip_path) as zf:
            members = _members(zf, run_id)
            unpacked = Path(tempfile.mkdtemp(prefix=INCOMING_PREFIX, dir=runs_dir(data_dir)))
            try:
                target = unpacked / run_id
                for info in members:
                    dest = target / info.filename.partition("/")[2]
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    with zf.open(info) as src, open(dest, "wb") as out:
                        shutil.copyfileobj(src, out, CHUNK)
                return _keep(data_dir, run_id, target, digest)
            finally:
                shutil.rmtree(unpacked, ignore_errors=True)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError) as exc:
        raise BadRun(f"run {run_id} is not a readable zip: {exc}") from None
    except RunError as exc:
        raise BadRun(f"run {run_id} cannot be read: {exc}") from None


def _keep(data_dir: Path, run_id: str, target: Path, digest: str | None) -> bool:
    open_run(target).close()  # RunError: no log, no frames, a frame without its image
    got = run_digest(target)
    if digest is not None and got != digest:
        raise BadRun(f"run {run_id} arrived changed (its digest is not the one sent)")
    dest = runs_dir(data_dir) / run_id
    if dest.is_dir():
        try:
            if run_digest(dest) == got:
                return False
        except OSError:
            pass  # an unreadable old copy is replaced
        old = target.parent / "replaced"
        os.replace(dest, old)  # removed with the private folder
    os.replace(target, dest)
    return True
