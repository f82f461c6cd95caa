"""Replacing a small file whole: a temporary file beside it, fsync, rename, fsync the folder.

A crash or a full disk leaves either the old file or the new one, never a mix. The
new file is created 0600 (mkstemp's mode, whatever the umask) unless it takes over the
old file's mode.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


def replace_text(
    path: Path, text: str, *, encoding: str = "utf-8", keep_mode: bool = False
) -> None:
    """Write `text` as the whole of `path`; `keep_mode`: with the mode the old file had."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding=encoding) as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        if keep_mode and path.exists():
            shutil.copymode(path, tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
