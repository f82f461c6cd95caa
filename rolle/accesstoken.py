"""The page's access token, kept across restarts so a bookmark or a phone's saved address
keeps working.

`rolle serve` takes the first of: `--token`, `$ROLLE_TOKEN`, `server.token` in the config,
the token kept in `<data dir>/token`. With none kept (the first start), or with
`--new-token`, it makes one and keeps it. The file holds the token alone, mode 0600
(only its owner reads it: it is the key to the car), written atomically so a crash
leaves the old token or the new one, never half of one.
"""

from __future__ import annotations

import logging
import os
import secrets
import stat
from pathlib import Path

from rolle import atomicfile

log = logging.getLogger("rolle.token")
FILE = "token"
MIN_LENGTH = 8  # as server.token


def token_file(data_dir: Path) -> Path:
    return Path(data_dir) / FILE


def kept(data_dir: Path, *, new: bool = False) -> tuple[str, bool]:
    """The kept token, made and kept first when there is none (or `new`): (token, made).

    A kept token readable by others is made private again; a file that holds no token
    (empty, too short, not text) is replaced. Raises OSError when the data directory
    cannot hold the token.
    """
    path = token_file(data_dir)
    if not new:
        token = peek(data_dir)
        if token is not None:
            if path.stat().st_mode & 0o077:
                log.warning("%s could be read by other users: made it private (0600)", path)
                os.chmod(path, 0o600)
            return token, False
        if path.is_symlink() or path.exists():
            log.warning("%s holds no token: keeping a new one in its place", path)
    token = secrets.token_urlsafe(16)
    _write(path, token)
    return token, True


def peek(data_dir: Path) -> str | None:
    """The kept token, or None; changes nothing (`rolle doctor` uses it)."""
    path = token_file(data_dir)
    try:
        if not stat.S_ISREG(path.lstat().st_mode):
            return None
        token = path.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError):
        return None
    if len(token) < MIN_LENGTH or any(c.isspace() or not c.isprintable() for c in token):
        return None
    return token


def _write(path: Path, token: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomicfile.replace_text(path, token + "\n", encoding="ascii")  # created 0600
