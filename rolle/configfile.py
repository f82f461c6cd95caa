"""The one config writer: changes keys in `rolle.toml` and keeps everything else the user wrote.

Comments, order and layout survive (tomlkit edits the document in place). The new
text is validated as a whole before it replaces the file; the old file is kept as
`rolle.toml.bak`; the replacement is atomic (a temporary file beside it, fsync,
rename), so a crash or a full disk leaves either the old file or the new one.
`rolle calibrate` and the page's Save both write through `update`.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import tomlkit
import tomlkit.exceptions

from rolle import atomicfile
from rolle import config as config_mod
from rolle.config import ConfigError


def updated_text(text: str, sections: dict[str, dict]) -> str:
    """`text` with the given keys set (sections and keys added where missing)."""
    try:
        doc = tomlkit.parse(text)
    except tomlkit.exceptions.ParseError as exc:
        raise ConfigError(f"not valid TOML: {exc}") from None
    for name, values in sections.items():
        table = doc.get(name)
        if table is None:
            table = tomlkit.table()
            doc[name] = table
        elif not isinstance(table, dict):
            raise ConfigError(f"[{name}] must be a table of keys")
        for key, value in values.items():
            table[key] = value
    return tomlkit.dumps(doc)


def update(path: str | os.PathLike, sections: dict[str, dict]) -> Path:
    """Set keys of some sections in the config file (created if missing). Returns the path."""
    path = Path(path)
    original = path.read_text(encoding="utf-8") if path.exists() else ""
    text = updated_text(original, sections)
    config_mod.loads(text, str(path))  # never write a file the daemon could not start with
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        shutil.copy2(path, path.with_name(path.name + ".bak"))
    atomicfile.replace_text(path, text, keep_mode=True)
    return path


def dumps(cfg: config_mod.Config) -> str:
    """A whole config as TOML text, every key written out (for new files and tests)."""
    return tomlkit.dumps({name: config_mod.as_dict(section) for name, section in _sections(cfg)})


def _sections(cfg: config_mod.Config):
    import dataclasses

    for f in dataclasses.fields(cfg):
        yield f.name, getattr(cfg, f.name)
