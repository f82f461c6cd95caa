"""Shared fixtures: the whole daemon in-process against FakeBus and a simulated camera.

Also the rules for skips that a missing system package causes. A skip whose reason says
how to install what it lacks, `(apt-get install PKG ...)` (or `apt install`), is one: at
the end of the run one line lists those packages and how many tests each cost, and with
CI=true each such skip is a failure instead, naming the package, since CI installs them
all (scripts/test.sh) and must not go green on a machine that silently lacks one.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import aiohttp
import pytest
import pytest_asyncio

from rolle.car import Car
from rolle.config import Config
from rolle.daemon import Daemon
from rolle.hardware import build
from rolle.hw.fakebus import FakeBus

TOKEN = "test-token-0123456789"

_WORLDS: str | None = None
_HOMES: str | None = None


def pytest_configure(config):
    """Built worlds go to a folder of this session's (and its subprocesses'), never the
    user's ~/.cache; tests of the cache itself point it elsewhere.

    The per-user folders are this session's too (XDG_DATA_HOME, XDG_CONFIG_HOME): a test
    that reads a default (the data folder, its token, a config file found by search) never
    sees, or touches, those of a daemon the user left running (the README's first command).
    Tests that start `rolle serve` pass `--port 0` for the same reason, and the user's
    ROLLE_CONFIG and ROLLE_TOKEN do not reach the tests either."""
    global _WORLDS, _HOMES
    if "ROLLE_WORLD_CACHE" not in os.environ:
        _WORLDS = tempfile.mkdtemp(prefix="rolle-test-worlds-")
        os.environ["ROLLE_WORLD_CACHE"] = _WORLDS
    _HOMES = tempfile.mkdtemp(prefix="rolle-test-home-")
    for name in ("XDG_DATA_HOME", "XDG_CONFIG_HOME"):
        os.environ[name] = os.path.join(_HOMES, name.lower())
    for name in ("ROLLE_CONFIG", "ROLLE_TOKEN"):
        os.environ.pop(name, None)


def pytest_unconfigure(config):
    for folder in (_WORLDS, _HOMES):
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)


# -- skips for a missing system package: listed at the end, failures in CI --

APT_INSTALL = re.compile(r"\bapt(?:-get)? install ((?:[a-z0-9][a-z0-9+.-]+ ?)+)")
_MISSING: dict[str, int] = {}  # package -> tests it cost


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def missing_packages(reason: str) -> list[str]:
    """The Debian packages a skip's reason says to install (none: not a system dependency)."""
    m = APT_INSTALL.search(reason)
    return m.group(1).split() if m else []


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if not report.skipped or not isinstance(report.longrepr, tuple):
        return
    reason = str(report.longrepr[2]).removeprefix("Skipped: ")
    packages = missing_packages(reason)
    if not packages:
        return
    for package in packages:
        _MISSING[package] = _MISSING.get(package, 0) + 1
    if in_ci():
        report.outcome = "failed"
        report.longrepr = (
            f"CI=true: a missing system dependency is a failure, not a skip: {reason} "
            f"(scripts/test.sh installs {' '.join(packages)})"
        )


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if not _MISSING:
        return
    counts = ", ".join(f"{p} ({n} test{'s' if n > 1 else ''})" for p, n in sorted(_MISSING.items()))
    verb = "failed (CI=true)" if in_ci() else "skipped"
    terminalreporter.write_line(
        f"{verb} for missing system packages: {counts}; install them with "
        f"sudo apt-get install {' '.join(sorted(_MISSING))}, or run bash scripts/test.sh as a "
        "user who can (root or sudo)"
    )


def daemon_config(tmp_path: Path, **sections) -> Config:
    """A config for tests: loopback, a free port, a private data dir, fast failsafe defaults."""
    base = {
        "server": {"host": "127.0.0.1", "port": 0, "token": TOKEN},
        "record": {"data_dir": str(tmp_path / "data")},
        "camera": {"source": "sim"},
        "hw": {"bus_check_s": 0.0},  # tests that inject bus faults choose when the bus is read
    }
    for name, values in sections.items():
        base[name] = {**base.get(name, {}), **values}
    return Config().replace(**base)


@dataclass
class RunningDaemon:
    daemon: Daemon
    task: asyncio.Task
    session: aiohttp.ClientSession

    @property
    def cfg(self) -> Config:
        return self.daemon.cfg

    @property
    def bus(self) -> FakeBus:
        return self.daemon.hw.bus

    @property
    def car(self) -> Car:
        return self.daemon.car

    @property
    def token(self) -> str:
        return self.daemon.token

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.daemon.port}"

    @property
    def headers(self) -> dict:
        return {"Authorization": f"Bearer {self.token}"}

    async def status(self) -> dict:
        async with self.session.get(f"{self.url}/api/status", headers=self.headers) as r:
            assert r.status == 200
            return await r.json()

    async def ws(self, **kwargs) -> aiohttp.ClientWebSocketResponse:
        headers = kwargs.pop("headers", self.headers)
        return await self.session.ws_connect(f"{self.url}/ws", headers=headers, **kwargs)


async def next_json(ws, type_: str | None = None, timeout: float = 3.0) -> dict:
    """The next JSON text message (of one type, if given), skipping frames."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        msg = await ws.receive(timeout=max(0.01, deadline - loop.time()))
        if msg.type == aiohttp.WSMsgType.TEXT:
            data = json.loads(msg.data)
            if type_ is None or data.get("type") == type_:
                return data
        elif msg.type in (
            aiohttp.WSMsgType.CLOSE,
            aiohttp.WSMsgType.CLOSED,
            aiohttp.WSMsgType.ERROR,
        ):
            raise AssertionError(f"websocket closed while waiting for {type_}")


@contextlib.asynccontextmanager
async def running(cfg: Config, bus: FakeBus | None = None, **build_kwargs):
    hw = build(cfg, bus=bus, **build_kwargs)
    # The page's Save writes beside the test's runs, never a user's config.
    daemon = Daemon(cfg, hw, config_path=cfg.record.resolved_data_dir() / "rolle.toml")
    started = asyncio.get_running_loop().create_future()
    task = asyncio.create_task(daemon.run(started), name="daemon")
    done, _ = await asyncio.wait({started, task}, timeout=20, return_when=asyncio.FIRST_COMPLETED)
    if task in done:
        task.result()  # raises the start-up error
    assert started in done, "daemon did not start"
    async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as session:
        rd = RunningDaemon(daemon, task, session)
        try:
            yield rd
        finally:
            daemon.request_stop()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.shield(task), 15)
            hw.close()


@pytest.fixture
async def daemon(tmp_path):
    async with running(daemon_config(tmp_path)) as d:
        yield d


@pytest.fixture
def start_daemon(tmp_path):
    """An async context manager factory: `async with start_daemon(failsafe={...}) as d:`."""

    def factory(bus: FakeBus | None = None, **sections):
        return running(daemon_config(tmp_path, **sections), bus=bus)

    return factory


@pytest.fixture
def trainer(tmp_path):
    """A second daemon, `rolle serve` in a subprocess with PyTorch, to train for a car:
    `url, token = trainer.started()`; `trainer.proc` to kill it."""
    pytest.importorskip("torch")
    from test_across_restarts import Serve

    (tmp_path / "trainer").mkdir()
    serve = Serve(tmp_path / "trainer")
    try:
        yield serve
    finally:
        serve.stop()


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def browser():
    """One headless Chromium per browser test file (their marks: browser_helpers.BROWSER_TESTS)."""
    from browser_helpers import chromium_browser

    async with chromium_browser() as b:
        yield b
