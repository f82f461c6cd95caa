"""Built worlds kept on disk, so that the next `rolle eval`, `rolle serve` or suite worker
on the same track and seed starts in milliseconds instead of building the garden again.

A world's ground map is a pure function of the track, the seed, the world's switches
and the code that draws it. The key hashes all of those: the track's points and width,
seed, shadows, randomize, unseen textures, the source of the modules that draw the map
(rolle/sim/world.py and props.py, so an edit to either never reads an old map), and
the numpy and OpenCV versions. The map is stored as a plain .npy file and opened
memory-mapped and read-only: processes that share a world share the pages. The
renderer's coarser copies of the map (World.pyramid) are kept beside it, under the
map's name with a suffix.

Where: $ROLLE_WORLD_CACHE if set (a folder; "off" turns the cache off), else
$XDG_CACHE_HOME/rolle/worlds, else ~/.cache/rolle/worlds. At most MAX_BYTES are
kept; the least recently used maps go first. Every failure (a read-only home, a full
disk, a truncated or foreign file) falls back to building the world: the cache can
make a start faster, never wrong and never fail. A file that does not read as the map
it should be is deleted.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger(__name__)

ENV = "ROLLE_WORLD_CACHE"
MAX_BYTES = 1 << 30  # 1 GiB: about 25 of the largest shipped maps (38 MB each)
FORMAT = 1  # bump when the stored layout changes
_SOURCES = ("world.py", "props.py")


def cache_dir() -> Path | None:
    """The cache folder, or None when the cache is off."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() in ("off", "0", "false", "no"):
        return None
    if value:
        return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rolle" / "worlds"


def _code_hash() -> str:
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for name in _SOURCES:
        h.update((here / name).read_bytes())
    h.update(f"numpy {np.__version__} opencv {cv2.__version__} format {FORMAT}".encode())
    return h.hexdigest()


_CODE: str | None = None


def key(xy: np.ndarray, width: float, seed: int, **switches: bool) -> str:
    """The file name (without folder) of one world's map."""
    global _CODE
    if _CODE is None:
        _CODE = _code_hash()
    h = hashlib.sha256(_CODE.encode())
    h.update(np.ascontiguousarray(xy, np.float64).tobytes())
    h.update(repr((float(width), int(seed), sorted(switches.items()))).encode())
    return h.hexdigest()[:32] + ".npy"


def load(name: str, shape: tuple[int, int, int]) -> np.ndarray | None:
    """The stored map, memory-mapped read-only, or None (no cache, no file, or a bad one)."""
    folder = cache_dir()
    if folder is None:
        return None
    path = folder / name
    try:
        image = np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        return None
    except (OSError, ValueError, EOFError) as exc:
        log.warning("world cache: %s unreadable (%s); building the world instead", path, exc)
        _remove(path)
        return None
    if image.shape != shape or image.dtype != np.uint8:
        log.warning(
            "world cache: %s holds %s %s, not a %s uint8 map; building the world instead",
            path,
            image.shape,
            image.dtype,
            shape,
        )
        del image
        _remove(path)
        return None
    try:
        os.utime(path)  # recently used: the last to be pruned
    except OSError:
        pass
    return image.view(np.ndarray)  # a plain array on the mapped pages


def store(name: str, image: np.ndarray) -> bool:
    """Keep a map for the next start (atomically: a reader sees all of it or nothing).
    Returns whether it was stored; never raises for a disk or permission problem."""
    folder = cache_dir()
    if folder is None:
        return False
    tmp = None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".npy")
        with os.fdopen(fd, "wb") as f:
            np.save(f, np.ascontiguousarray(image), allow_pickle=False)
        os.replace(tmp, folder / name)
        tmp = None
    except OSError as exc:
        log.info("world cache: not stored in %s (%s)", folder, exc)
        return False
    finally:
        if tmp is not None:
            _remove(Path(tmp))
    prune(folder, MAX_BYTES)
    return True


def prune(folder: Path, max_bytes: int) -> None:
    """Delete the least recently used maps until the folder holds at most max_bytes."""
    try:
        entries = []
        for p in folder.glob("*.npy"):
            st = p.stat()
            entries.append((st.st_mtime, st.st_size, p))
    except OSError:
        return
    total = sum(size for _, size, _ in entries)
    for _, size, p in sorted(entries, key=lambda e: e[0]):
        if total <= max_bytes:
            break
        _remove(p)
        total -= size


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass
