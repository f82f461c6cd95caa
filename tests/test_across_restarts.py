"""What `rolle serve` keeps across restarts: the config file it reads (--config,
$ROLLE_CONFIG, the per-user config, else the defaults; the line it prints about it),
the page's Save written where the next plain start reads it, and the access token kept
with mode 0600 in the data directory (--new-token rotates it; --token and $ROLLE_TOKEN
override it). And the tests' own guard: they never touch the user's config or data."""

from __future__ import annotations

import asyncio
import json
import os
import re
import stat
import subprocess
import sys
import threading
from pathlib import Path

import aiohttp
import pytest

from rolle import accesstoken, configsearch
from rolle.config import ConfigError, default_data_dir

ROOT = Path(__file__).resolve().parent.parent


def env_for(tmp_path: Path, **extra: str) -> dict:
    return {"XDG_CONFIG_HOME": str(tmp_path / "xdg"), "HOME": str(tmp_path / "home"), **extra}


def user_file(tmp_path: Path, text: str = "") -> Path:
    path = tmp_path / "xdg" / "rolle" / "rolle.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_with_no_file_anywhere_the_defaults_run_and_save_creates_the_per_user_config(tmp_path):
    found = configsearch.find(None, env_for(tmp_path))
    assert found.path is None
    assert found.save_to == tmp_path / "xdg" / "rolle" / "rolle.toml"
    assert found.describe() == f"no config file: built-in defaults (Save writes {found.save_to})"


def test_without_xdg_config_home_the_per_user_config_is_under_dot_config(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    assert configsearch.user_config({}) == tmp_path / ".config" / "rolle" / "rolle.toml"


def test_the_per_user_config_is_read_when_it_exists(tmp_path):
    path = user_file(tmp_path)
    found = configsearch.find(None, env_for(tmp_path))
    assert found.path == path and found.save_to == path
    assert found.describe() == f"config: {path} (the per-user config)"


def test_rolle_config_comes_before_the_per_user_config(tmp_path):
    user_file(tmp_path)
    named = tmp_path / "car.toml"
    named.write_text("")
    found = configsearch.find(None, env_for(tmp_path, ROLLE_CONFIG=str(named)))
    assert found.path == named and found.save_to == named
    assert found.describe() == f"config: {named} ($ROLLE_CONFIG)"


def test_the_command_line_comes_before_everything(tmp_path, monkeypatch):
    user_file(tmp_path)
    (tmp_path / "env.toml").write_text("")
    given = tmp_path / "given.toml"
    given.write_text("")
    monkeypatch.chdir(tmp_path)
    found = configsearch.find("given.toml", env_for(tmp_path, ROLLE_CONFIG="env.toml"))
    assert found.path == given and found.origin == "--config"  # absolute, as it is printed


def test_a_named_file_that_does_not_exist_is_an_error_not_the_defaults(tmp_path):
    with pytest.raises(ConfigError, match=r"nosuch.toml \(from \$ROLLE_CONFIG\) does not exist"):
        configsearch.find(None, env_for(tmp_path, ROLLE_CONFIG=str(tmp_path / "nosuch.toml")))
    with pytest.raises(ConfigError, match="nosuch.toml does not exist"):
        configsearch.find(str(tmp_path / "nosuch.toml"), env_for(tmp_path))


def test_the_current_directory_is_not_searched(tmp_path, monkeypatch):
    (tmp_path / "rolle.toml").write_text('[hw]\nbackend = "pi"\n')
    monkeypatch.chdir(tmp_path)
    assert configsearch.find(None, env_for(tmp_path)).path is None


def test_a_calibration_an_older_save_left_in_the_data_dir_is_named_with_where_to_move_it(tmp_path):
    found = configsearch.find(None, env_for(tmp_path))
    data = tmp_path / "data"
    data.mkdir()
    assert configsearch.older_save(found, data) is None
    (data / "rolle.toml").write_text("[steering]\nleft_us = 1250.0\n")
    note = configsearch.older_save(found, data)
    assert note == (
        f"{data / 'rolle.toml'} (saved by an older RollE) is not read: move it to {found.save_to} "
        "to use it"
    )


# -- the whole command: save, restart, read back --


class Serve:
    """`rolle serve` in a subprocess on a free port, its stdout lines collected."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        full = {**os.environ, **env_for(tmp_path), "PYTHONPATH": str(ROOT)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rolle", "serve", "--host", "127.0.0.1", "--port", "0"]
            + ["--data-dir", str(tmp_path / "data"), *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env=full,
            cwd=tmp_path,
        )
        self.lines: list[str] = []
        self._notes = "access token:"
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if self._notes in line:
                self._ready.set()
        self._ready.set()

    def started(self, notes: str = "access token:", timeout: float = 90.0) -> tuple[str, str]:
        """(base URL, token) once the ready line and the note with `notes` (the last one
        printed) are out."""
        self._notes = notes
        assert self._ready.wait(timeout), "rolle serve did not start"
        m = re.search(r"ready: (http://\S+)/\?token=(\S+)", "\n".join(self.lines))
        assert m, self.lines
        return m.group(1).replace("localhost", "127.0.0.1"), m.group(2)

    def stop(self) -> int:
        self.proc.terminate()
        try:
            return self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


async def _save_left(url: str, token: str, left_us: float) -> dict:
    headers = {"Authorization": f"Bearer {token}"}
    async with aiohttp.ClientSession() as s, s.ws_connect(f"{url}/ws", headers=headers) as ws:
        msg = {"type": "calibrate", "steering": {"left_us": left_us}, "save": True}
        await ws.send_json(msg)
        while True:
            got = json.loads((await ws.receive(timeout=10)).data)
            if got.get("type") in ("calibration", "error"):
                return got


async def _calibration(url: str, token: str) -> dict:
    headers = {"Authorization": f"Bearer {token}"}
    async with aiohttp.ClientSession() as s, s.get(f"{url}/api/calibration", headers=headers) as r:
        assert r.status == 200
        return await r.json()


def test_what_save_writes_is_what_the_next_plain_start_reads(tmp_path):
    user = tmp_path / "xdg" / "rolle" / "rolle.toml"
    first = Serve(tmp_path)
    try:
        url, token = first.started()
        assert f"  no config file: built-in defaults (Save writes {user})" in first.lines
        answer = asyncio.run(_save_left(url, token, 1250.0))
        assert answer["type"] == "calibration" and answer["saved_to"] == str(user), answer
    finally:
        assert first.stop() == 0
    second = Serve(tmp_path)
    try:
        url, token2 = second.started()
        assert f"  config: {user} (the per-user config)" in second.lines
        cal = asyncio.run(_calibration(url, token2))
        assert cal["steering"]["left_us"] == 1250.0 and cal["config_file"] == str(user)
        assert token2 == token  # and the token was kept (docs/page.md: bookmarks work)
    finally:
        assert second.stop() == 0


# -- the access token --


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_the_first_start_makes_a_token_that_only_its_owner_can_read(tmp_path):
    old = os.umask(0)  # even with a permissive umask
    try:
        token, made = accesstoken.kept(tmp_path / "data")
    finally:
        os.umask(old)
    path = tmp_path / "data" / "token"
    assert made and len(token) >= 16
    assert path.read_text() == token + "\n" and mode(path) == 0o600
    assert accesstoken.kept(tmp_path / "data") == (token, False)


def test_a_new_token_replaces_the_kept_one(tmp_path):
    first, _ = accesstoken.kept(tmp_path)
    second, made = accesstoken.kept(tmp_path, new=True)
    assert made and second != first
    assert accesstoken.kept(tmp_path) == (second, False) and mode(tmp_path / "token") == 0o600
    assert [p.name for p in tmp_path.iterdir()] == ["token"]  # no temporary file left


def test_a_kept_token_others_could_read_is_made_private_and_kept(tmp_path):
    path = tmp_path / "token"
    path.write_text("my-own-token-1234\n")
    path.chmod(0o644)
    assert accesstoken.kept(tmp_path) == ("my-own-token-1234", False)
    assert mode(path) == 0o600


@pytest.mark.parametrize("text", ["", "short\n", "two words here\n", "\xff\xfe\n"])
def test_a_kept_token_that_is_not_one_is_replaced(tmp_path, text):
    (tmp_path / "token").write_bytes(text.encode("latin-1"))
    token, made = accesstoken.kept(tmp_path)
    assert made and (tmp_path / "token").read_text() == token + "\n"


def test_the_tests_never_read_or_write_the_users_config_or_data_dir():
    session = Path(os.environ["XDG_DATA_HOME"]).parent  # conftest's temporary home
    assert session.name.startswith("rolle-test-home-")
    for path in (default_data_dir(), configsearch.user_config()):
        assert session in path.parents, path
    assert "ROLLE_TOKEN" not in os.environ and "ROLLE_CONFIG" not in os.environ


def test_the_token_survives_a_restart_and_new_token_rotates_it(tmp_path):
    tokens, notes = [], []
    for args in ((), (), ("--new-token",)):
        serve = Serve(tmp_path, *args)
        try:
            tokens.append(serve.started()[1])
            notes.append(serve.lines[-1])
        finally:
            assert serve.stop() == 0
    kept = tmp_path / "data" / "token"
    assert tokens[0] == tokens[1] != tokens[2]
    assert kept.read_text().strip() == tokens[2] and mode(kept) == 0o600
    assert notes == [
        f"  access token: a new one, kept in {kept} for the next starts",
        f"  access token: the one kept in {kept} (--new-token replaces it)",
        f"  access token: a new one, kept in {kept} for the next starts",
    ]


def test_a_fixed_token_wins_over_the_kept_one_and_leaves_it_alone(tmp_path):
    token, _ = accesstoken.kept(tmp_path / "data")
    serve = Serve(tmp_path, "--token", "fixed-token-123")
    try:
        assert serve.started(notes="config")[1] == "fixed-token-123"
        assert not any("access token" in line for line in serve.lines)
    finally:
        assert serve.stop() == 0
    assert (tmp_path / "data" / "token").read_text().strip() == token


def test_new_token_with_a_fixed_token_is_a_one_line_error(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "rolle", "serve", "--new-token", "--port", "0"]
        + ["--data-dir", str(tmp_path / "data")],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **env_for(tmp_path), "ROLLE_TOKEN": "fixed-token-123"},
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.strip().splitlines() == [
        "rolle serve: error: --new-token replaces the kept token, but this one is fixed "
        "($ROLLE_TOKEN or server.token): unset it, or change it there"
    ]
    assert not (tmp_path / "data" / "token").exists()
