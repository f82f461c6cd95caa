"""Which `rolle.toml` `rolle serve` and `rolle doctor` read, and where Save writes.

The search order, first match wins:

1. `--config FILE` (it must exist);
2. `$ROLLE_CONFIG` (it must exist);
3. the per-user config, `$XDG_CONFIG_HOME/rolle/rolle.toml`, else
   `~/.config/rolle/rolle.toml`, if it exists;
4. none: the built-in defaults, which run the simulator.

The page's Save writes to the file that was read; with none, it creates the per-user
config, so the next plain `rolle serve` reads what was saved. The current directory is
not searched: a daemon must not change car because it was started from another folder
(systemd starts it in /, a shell anywhere), and a forgotten ./rolle.toml from a tutorial
would take over silently. An explicit name that does not exist is an error, never a
fall-through: a typo must not start the car on defaults.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from rolle.config import ConfigError

ENV = "ROLLE_CONFIG"
NAME = "rolle.toml"


def user_config(environ: Mapping[str, str] = os.environ) -> Path:
    """The per-user config file (it may not exist)."""
    base = environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return Path(base) / "rolle" / NAME


@dataclass(frozen=True)
class Found:
    path: Path | None  # the file to read; None: the built-in defaults
    origin: str  # "--config", "$ROLLE_CONFIG", "the per-user config" or "" (none)
    save_to: Path  # where Save writes: the file read, else the per-user config

    def describe(self) -> str:
        """The line `rolle serve` prints at start."""
        if self.path is None:
            return f"no config file: built-in defaults (Save writes {self.save_to})"
        return f"config: {self.path} ({self.origin})"


def find(explicit: str | os.PathLike | None, environ: Mapping[str, str] = os.environ) -> Found:
    """The config file a command runs with, by the search order above."""
    if explicit:
        path = Path(explicit).expanduser().absolute()
        if not path.is_file():
            raise ConfigError(f"config file {path} does not exist")
        return Found(path, "--config", path)
    named = environ.get(ENV, "").strip()
    if named:
        path = Path(named).expanduser().absolute()
        if not path.is_file():
            raise ConfigError(
                f"config file {path} (from ${ENV}) does not exist: create it, or unset {ENV}"
            )
        return Found(path, f"${ENV}", path)
    user = user_config(environ).absolute()
    if user.is_file():
        return Found(user, "the per-user config", user)
    return Found(None, "", user)


def older_save(found: Found, data_dir: Path) -> str | None:
    """A note about the file an older RollE's Save wrote into the data directory, which
    nothing reads: where to move it. None when there is nothing to say."""
    old = data_dir / NAME
    if found.path is not None or not old.is_file():
        return None
    return f"{old} (saved by an older RollE) is not read: move it to {found.save_to} to use it"
