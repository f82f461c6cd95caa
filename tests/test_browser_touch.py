"""The page on a phone (390x844, touch) and on a laptop (1366x900), in real Chromium against
the simulator daemon: the view's tags never run into each other, toasts never cover the
joystick or Stop, keyboard help stays off touch screens, and the calibration fields change
only when a value is typed. Overlaps are measured with getBoundingClientRect.
"""

from __future__ import annotations

import pytest
from browser_helpers import (
    BROWSER_TESTS,
    PHONE,
    SIZES,
    WIDE,
    WIRE,
    driving_forward,
    eventually,
    expect,
    opened,
    screenshot,
)

pytestmark = BROWSER_TESTS

LANDSCAPE = {**PHONE, "viewport": {"width": 844, "height": 390}}

# Every visible element of `selector` with its box, and the pairs whose boxes overlap.
OVERLAPS = """(selector) => {
  const boxes = [...document.querySelectorAll(selector)]
    .filter((n) => n.getClientRects().length)
    .map((n) => ({ id: n.id || n.className, r: n.getBoundingClientRect() }));
  const hit = (a, b) => Math.min(a.right, b.right) - Math.max(a.left, b.left) > 0.5
    && Math.min(a.bottom, b.bottom) - Math.max(a.top, b.top) > 0.5;
  const pairs = [];
  for (let i = 0; i < boxes.length; i++)
    for (let j = i + 1; j < boxes.length; j++)
      if (hit(boxes[i].r, boxes[j].r)) pairs.push([boxes[i].id, boxes[j].id]);
  const box = (r) => ({ left: r.left, right: r.right, top: r.top, bottom: r.bottom });
  return { ids: boxes.map((b) => b.id), boxes: boxes.map((b) => box(b.r)), pairs };
}"""


async def rect(page, selector: str) -> dict:
    return await page.evaluate(
        "(s) => { const r = document.querySelector(s).getBoundingClientRect();"
        " return {left: r.left, right: r.right, top: r.top, bottom: r.bottom}; }",
        selector,
    )


def overlap(a: dict, b: dict) -> float:
    w = min(a["right"], b["right"]) - max(a["left"], b["left"])
    h = min(a["bottom"], b["bottom"]) - max(a["top"], b["top"])
    return max(0.0, w) * max(0.0, h)


async def status_is(d, key: str, value) -> bool:
    return (await d.status())[key] == value


# -- the view's tags --


@SIZES
async def test_you_steer_the_autonomy_and_the_fps_tags_never_overlap(start_daemon, browser, device):
    # Long watchdogs (command 5 s; frames: 4 / fps = 1 s): this is about the layout, and a
    # busy machine may hold the page's ticks or the camera back long enough for the usual
    # 0.5 s and 0.25 s to end the autonomous session before the tags are measured.
    lenient = {"failsafe": {"command_timeout_s": 5.0}, "camera": {"source": "sim", "fps": 4}}
    # Recording in autonomous mode: the run list's details of the new run are 503 busy
    # until the car is back in manual (docs/interfaces.md), which Chromium logs.
    busy = ["503 (Service Unavailable) [http"]
    async with opened(start_daemon, browser, device=device, script=WIRE, allow=busy, **lenient) as (
        d,
        _c,
        page,
        _l,
    ):
        await page.get_by_role("button", name="Autonomous").click()
        await eventually(lambda: status_is(d, "mode", "autonomous"), what="autonomous")
        await eventually(lambda: driving_forward(d), what="the model drives")
        await page.get_by_role("button", name="Record").click()
        await expect(page.locator("#hud-rec")).to_be_visible()
        await page.keyboard.down("ArrowLeft")  # the pilot takes over: every tag is up
        try:
            await eventually(lambda: status_is(d, "takeover", True), what="takeover")
            for tag in ("#hud-mode", "#hud-takeover", "#hud-rec", "#hud-autonomy", "#hud-fps"):
                await expect(page.locator(tag)).to_be_visible()
            await page.wait_for_timeout(600)  # the fps figure and the frame count are drawn
            found = await page.evaluate(OVERLAPS, "#view-wrap .tag, #view-wrap .legend .key")
            assert len(found["ids"]) >= 6, found["ids"]
            assert found["pairs"] == [], f"overlapping: {found['pairs']}"
            view = await rect(page, "#view-wrap")
            for box in found["boxes"]:  # all on the view, none cut off at its edge
                assert view["left"] <= box["left"] and box["right"] <= view["right"] + 0.5
                assert view["top"] <= box["top"] and box["bottom"] <= view["bottom"]
            clipped = await page.evaluate(
                "[...document.querySelectorAll('#view-wrap .tag')].filter((n) => n.getClientRects()"
                ".length && n.scrollWidth > n.clientWidth + 1).map((n) => n.id)"
            )
            assert clipped == []
            await screenshot(page, f"40-takeover-tags-{device['viewport']['width']}")
        finally:
            await page.keyboard.up("ArrowLeft")
        await page.keyboard.press("Space")


# -- toasts --


# Four messages at once, one of them long, as the car's notices make them; measured in the
# same task that shows them (a toast lasts 5 s, a loaded machine may take longer than that
# between two calls): the toasts' box and the controls' boxes.
TOASTS = """(first) => {
  for (let i = first; i < first + 3; i++) window.inject({type: 'lap', lap_s: 61.5 + i, count: i + 1});
  window.inject({type: 'session', autonomous_s: 94.2, interventions: 3, autonomy: 80.9});
  const box = (id) => { const r = document.getElementById(id).getBoundingClientRect();
    return {left: r.left, right: r.right, top: r.top, bottom: r.bottom}; };
  return {toasts: box('toasts'), joystick: box('joystick'), stop: box('stop'),
          shown: document.querySelectorAll('#toasts .toast').length};
}"""


async def toasts_clear_of_the_controls(page, first: int) -> None:
    got = await page.evaluate(TOASTS, first)
    toasts = got["toasts"]
    assert got["shown"] >= 4 and toasts["bottom"] - toasts["top"] > 10, got
    for control in ("joystick", "stop"):
        assert overlap(toasts, got[control]) == 0, f"a toast covers the {control}: {got}"
    size = page.viewport_size
    assert toasts["top"] >= 0 and toasts["bottom"] <= size["height"]  # on the screen


@pytest.mark.parametrize("device", [PHONE, LANDSCAPE, WIDE], ids=["390x844", "844x390", "1366x900"])
async def test_toasts_never_cover_the_joystick_or_stop(start_daemon, browser, device):
    async with opened(start_daemon, browser, device=device, script=WIRE) as (_d, _c, page, _l):
        await toasts_clear_of_the_controls(page, first=0)
        await screenshot(page, f"41-toasts-{device['viewport']['width']}")
        # Scrolled so the joystick sits at the bottom of the screen: they move out of its way.
        await page.evaluate(
            "(() => { const r = document.getElementById('joystick').getBoundingClientRect();"
            " window.scrollBy(0, r.bottom - innerHeight + 4); })()"
        )
        await toasts_clear_of_the_controls(page, first=3)


# -- keyboard help --


async def test_keyboard_help_is_hidden_on_a_phone_and_shown_on_a_laptop(start_daemon, browser):
    async with opened(start_daemon, browser, device=PHONE) as (_d, _c, page, _l):
        await expect(page.locator(".drive .keys-help")).to_be_hidden()
        await expect(page.locator(".drive .stop")).to_be_visible()
    async with opened(start_daemon, browser, device=WIDE) as (_d, _c, page, _l):
        await expect(page.locator(".drive .keys-help")).to_be_visible()


async def test_keyboard_help_goes_once_a_touch_screen_is_touched(start_daemon, browser):
    """A browser that reports a fine pointer and hover on a touch screen: the first touch
    tells the page, which then hides the keyboard help (the media queries cannot)."""
    async with opened(start_daemon, browser, device=WIDE) as (_d, _c, page, _l):
        help_text = page.locator(".drive .keys-help")
        await expect(help_text).to_be_visible()
        await page.evaluate(
            "document.getElementById('runs-refresh').dispatchEvent(new PointerEvent("
            "'pointerdown', {pointerType: 'touch', bubbles: true}))"
        )
        await expect(help_text).to_be_hidden()


# -- calibration fields --


async def test_arrow_keys_and_the_wheel_never_change_a_calibration_value(start_daemon, browser):
    async with opened(start_daemon, browser, device=WIDE, script=WIRE) as (d, _c, page, _l):
        await page.get_by_role("button", name="Unlock calibration").click()
        await page.get_by_role("button", name="Unlock steering", exact=True).click()
        right = page.get_by_label("Right (µs)")
        await expect(right).to_have_value("1800")
        await right.focus()
        mark = len(await page.evaluate("window.sent"))
        for key in ("ArrowUp", "ArrowUp", "ArrowDown", "PageUp", "ArrowUp"):
            await page.keyboard.press(key)
        box = await right.bounding_box()
        await page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        await page.mouse.wheel(0, -120)
        await page.wait_for_timeout(400)
        await expect(right).to_have_value("1800")
        sent = (await page.evaluate("window.sent"))[mark:]
        changed = [
            m for m in sent if m["type"] == "calibrate" and m["steering"]["right_us"] != 1800
        ]
        assert changed == []
        assert d.car.cfg.steering.right_us == 1800
        # Typing a value is how it changes.
        await right.fill("1805")
        await eventually(lambda: d.car.cfg.steering.right_us == 1805, what="a typed value applied")
