"""Real headless Chromium (Debian's package) under Playwright, for the page's tests and bench.

Playwright's own browser downloads are never used: `executable_path` points at the
system Chromium, with flags that keep it off the network and quiet.
"""

from __future__ import annotations

import contextlib
import importlib.util
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from helpers import wait_until

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
SCREENSHOTS = Path(__file__).resolve().parent.parent / "test-artifacts" / "screenshots"
SIM = importlib.util.find_spec("rolle.sim.simulator") is not None
CAMERA = {"source": "sim"} if SIM else {"source": "pattern"}
DESKTOP = {"width": 1280, "height": 800}
# The two screens layout tests are measured on: a phone (touch, portrait) and a laptop.
PHONE = {
    "viewport": {"width": 390, "height": 844},
    "device_scale_factor": 2,
    "is_mobile": True,
    "has_touch": True,
}
WIDE = {"viewport": {"width": 1366, "height": 900}}
SIZES = pytest.mark.parametrize("device", [PHONE, WIDE], ids=["390x844", "1366x900"])


def chromium_available() -> str | None:
    """None when the browser tests can run, else the reason they cannot."""
    try:
        import playwright.async_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install playwright)"
    if not Path(CHROMIUM).exists():
        return f"{CHROMIUM} is missing (apt-get install chromium)"
    return None


@dataclass
class ConsoleLog:
    """Everything the page reported as an error: console.error, uncaught exceptions, failed loads."""

    errors: list[str] = field(default_factory=list)
    allowed: list[str] = field(
        default_factory=list
    )  # substrings of errors a test provokes on purpose

    def watch(self, page) -> None:
        page.on("console", self._console)
        page.on("pageerror", lambda exc: self.errors.append(f"pageerror: {exc}"))

    def _console(self, msg) -> None:
        if msg.type == "error":
            loc = msg.location.get("url", "") if msg.location else ""
            self.errors.append(f"{msg.text} [{loc}]")

    def unexpected(self) -> list[str]:
        return [e for e in self.errors if not any(a in e for a in self.allowed)]


@contextlib.asynccontextmanager
async def chromium_browser():
    """One browser for many tests; each test opens its own context (cookies, storage).
    Playwright starts it on a fresh temporary profile, removed when it closes."""
    from playwright.async_api import async_playwright

    async with async_playwright() as pw:
        browser = await pw.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
        )
        try:
            yield browser
        finally:
            await browser.close()


@contextlib.asynccontextmanager
async def chromium(**context_options):
    """A persistent context on a fresh profile: yields (context, first page)."""
    from playwright.async_api import async_playwright

    profile = tempfile.mkdtemp(prefix="rolle-chromium-")
    try:
        async with async_playwright() as pw:
            ctx = await pw.chromium.launch_persistent_context(
                profile,
                executable_path=CHROMIUM,
                headless=True,
                args=CHROMIUM_ARGS,
                accept_downloads=True,
                **context_options,
            )
            try:
                page = ctx.pages[0] if ctx.pages else await ctx.new_page()
                yield ctx, page
            finally:
                await ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


async def screenshot(page, name: str, full_page: bool = False) -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    if full_page:  # from the top, so the sticky header sits where the user sees it
        await page.evaluate("window.scrollTo(0, 0)")
    await page.screenshot(path=str(path), full_page=full_page)
    return path


async def eventually(check, timeout: float = 5.0, interval: float = 0.05, what: str = "condition"):
    """helpers.wait_until at a browser's pace: what `check` answered once it was true."""
    return await wait_until(check, timeout, interval, what)


def tiny_model(
    path: Path,
    steering: float = 0.25,
    throttle: float | None = None,
    outputs: str | None = None,
    width: int | None = None,
) -> Path:
    """A valid steering model that always answers `steering`: float32 [N,3,66,200] -> [N,1].
    With `throttle`, a two-output model answering [N,2] (steering, throttle) whose metadata
    rolle.outputs is "steering,throttle" (`outputs` puts other metadata, `width` another
    number of columns, to make the layouts the car refuses).
    Call it before starting a daemon: importing onnx holds the GIL for most of a second,
    even in a thread, which stalls the daemon's loop long enough for its watchdog."""
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    values = [steering] if throttle is None else [steering, throttle]
    k = width or len(values)
    values = (values + [0.0] * k)[:k]
    if throttle is not None and outputs is None:
        outputs = "steering,throttle"
    x = helper.make_tensor_value_info("yuv", TensorProto.FLOAT, ["N", 3, 66, 200])
    y = helper.make_tensor_value_info("steering", TensorProto.FLOAT, ["N", k])
    weights = numpy_helper.from_array(np.zeros((3, k), np.float32), "w")
    bias = numpy_helper.from_array(np.array(values, np.float32), "b")
    nodes = [
        helper.make_node("ReduceMean", ["yuv"], ["m"], axes=[2, 3], keepdims=0),
        helper.make_node("MatMul", ["m", "w"], ["mw"]),
        helper.make_node("Add", ["mw", "b"], ["steering"]),
    ]
    graph = helper.make_graph(nodes, "tiny", [x], [y], initializer=[weights, bias])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    if outputs is not None:
        entry = model.metadata_props.add()
        entry.key, entry.value = "rolle.outputs", outputs
    onnx.checker.check_model(model)
    path.write_bytes(model.SerializeToString())
    return path


# -- the page against a daemon (tests/test_browser*.py) --


@contextlib.asynccontextmanager
async def context(browser, **options):
    """A fresh browser context: its own cookies and storage, like a fresh profile."""
    ctx = await browser.new_context(**(options or {"viewport": DESKTOP}), accept_downloads=True)
    try:
        yield ctx, await ctx.new_page()
    finally:
        await ctx.close()


@contextlib.asynccontextmanager
async def opened(
    start_daemon, browser, *, allow=(), device=None, script=None, before=None, **sections
):
    """The daemon, a browser context, and the page opened from the printed URL, connected.
    `script` runs in the page before its own code; `before(d)` runs before the page opens."""
    sections.setdefault("camera", CAMERA)
    async with start_daemon(**sections) as d, context(browser, **(device or {})) as (ctx, page):
        log = ConsoleLog(allowed=list(allow))
        log.watch(page)
        if script:
            await page.add_init_script(script)
        if before is not None:
            before(d)
        await page.goto(f"{d.url}/?token={d.token}")
        await connected(page)
        yield d, ctx, page, log
        assert not log.unexpected(), f"console errors on the page: {log.unexpected()}"


async def connected(page, timeout: float = 10.0) -> None:
    await page.wait_for_function(
        "document.getElementById('link').classList.contains('pill-up')", timeout=timeout * 1000
    )


async def drawn(page) -> int:
    return int(await page.evaluate("Number(document.getElementById('view').dataset.drawn || 0)"))


def throttle_us(d) -> float:
    from rolle.hw.fakebus import pulse_us

    return pulse_us(d.bus, d.cfg.throttle.channel)


def steering_us(d) -> float:
    from rolle.hw.fakebus import pulse_us

    return pulse_us(d.bus, d.cfg.steering.channel)


async def neutral(d) -> bool:
    st = await d.status()
    return st["throttle"] == 0 and abs(throttle_us(d) - d.cfg.throttle.neutral_us) < 5


async def driving_forward(d) -> bool:
    st = await d.status()
    return st["throttle"] > 0.1 and throttle_us(d) > d.cfg.throttle.neutral_us + 20


async def toast_text(page) -> str:
    return await page.inner_text("#toasts")


# Records what the page sends and the car's messages other than telemetry (window.sent,
# window.got), and lets a test hand the page a message as if the car had sent it
# (window.inject): to show that the page acts on a code whatever the words beside it.
WIRE = """
window.sent = [];
window.got = [];
const send = WebSocket.prototype.send;
WebSocket.prototype.send = function (data) {
  if (typeof data === 'string') window.sent.push(JSON.parse(data));
  return send.call(this, data);
};
const onmessage = Object.getOwnPropertyDescriptor(WebSocket.prototype, 'onmessage');
Object.defineProperty(WebSocket.prototype, 'onmessage', {
  configurable: true,
  get() { return onmessage.get.call(this); },
  set(fn) {
    window.socket = this;
    this.pageHandler = fn;
    onmessage.set.call(this, fn && ((ev) => {
      if (typeof ev.data === 'string') {
        const msg = JSON.parse(ev.data);
        if (msg.type !== 'telemetry') window.got.push(msg);
      }
      return fn.call(this, ev);
    }));
  },
});
window.inject = (msg) => window.socket.pageHandler(new MessageEvent('message', {data: JSON.stringify(msg)}));
"""


try:
    from playwright.async_api import expect  # noqa: F401  (re-exported for the test files)
except ImportError:  # the browser tests skip
    expect = None

# The marks of every browser test file: real Chromium, skipped (with the reason) where it is
# missing, and one browser per file, so every test of a file runs in the module's event loop.
BROWSER_TESTS = [
    pytest.mark.browser,
    pytest.mark.skipif(chromium_available() is not None, reason=str(chromium_available())),
    pytest.mark.asyncio(loop_scope="module"),
]
