"""The simulator's laps and its wrong-way warning on the page, in real Chromium against
the whole daemon: the clock waits for the car to cross the start line moving forward,
and a car driven the wrong way round is told so, over the view and in the Laps card,
on a phone and on a laptop.
"""

from __future__ import annotations

import math
import re

import pytest
from browser_helpers import (
    BROWSER_TESTS,
    driving_forward,
    eventually,
    expect,
    neutral,
    opened,
    screenshot,
)

pytestmark = BROWSER_TESTS

PHONE = {"viewport": {"width": 390, "height": 844}, "has_touch": True, "is_mobile": True}
LAPTOP = {"viewport": {"width": 1366, "height": 900}}
SIZES = pytest.mark.parametrize("device", [PHONE, LAPTOP], ids=["390x844", "1366x900"])
RUNNING = re.compile(r"^\d+\.\d\d s$")


def sim_lap(d) -> dict:
    return d.daemon.sim.state()["lap"]


def turned_round(d) -> None:
    """The car on the start line facing the wrong way, as after a spin."""
    sim = d.daemon.sim
    with sim._lock:  # the physics runs in the camera thread
        x, y, yaw = sim.track.pose(sim.start_index)
        sim.car.place(x, y, yaw + math.pi)


def inside(box: dict, outer: dict) -> bool:
    return (
        outer["x"] <= box["x"]
        and box["x"] + box["width"] <= outer["x"] + outer["width"]
        and outer["y"] <= box["y"]
        and box["y"] + box["height"] <= outer["y"] + outer["height"]
    )


async def drive_forward(page, d, seconds: float) -> None:
    await page.keyboard.down("ArrowUp")
    await eventually(lambda: driving_forward(d), what="driving")
    await page.wait_for_timeout(int(seconds * 1000))
    await page.keyboard.up("ArrowUp")
    await eventually(lambda: neutral(d), what="neutral after release")


async def test_the_lap_clock_waits_for_the_car_to_cross_the_start_line_even_after_reset(
    start_daemon, browser
):
    async with opened(start_daemon, browser) as (d, _ctx, page, _log):
        current = page.locator("#lap-current")
        await expect(page.locator("#lap-card")).to_be_visible()
        # The simulator runs from the start; the car stands on the line: no lap yet.
        await eventually(lambda: d.daemon.sim.t > 1.5, what="1.5 s of idle simulation")
        await expect(current).to_have_text("not started")
        await expect(page.locator("#lap-times")).to_have_text(
            "The clock starts when the car crosses the start line."
        )
        assert sim_lap(d)["current_s"] is None
        await drive_forward(page, d, 0.6)
        await expect(current).to_have_text(RUNNING)  # it started as the car drove off the line
        started = sim_lap(d)["current_s"]
        assert started is not None and started < d.daemon.sim.t - 1.5
        await page.get_by_role("button", name="Reset car").click()
        await eventually(lambda: sim_lap(d)["current_s"] is None, what="the lap reset")
        await page.wait_for_timeout(1000)  # standing on the line after Reset car
        await expect(current).to_have_text("not started")
        assert sim_lap(d)["current_s"] is None


@SIZES
async def test_driving_the_wrong_way_round_is_shown_over_the_view_and_in_the_laps_card(
    start_daemon, browser, device
):
    size = f"{device['viewport']['width']}x{device['viewport']['height']}"
    async with opened(start_daemon, browser, device=device, before=turned_round) as (
        d,
        _ctx,
        page,
        _log,
    ):
        banner, note = page.locator("#banner"), page.locator("#lap-wrong-way")
        await expect(banner).to_be_hidden()
        await expect(note).to_be_hidden()
        await page.keyboard.down("ArrowUp")
        await eventually(lambda: driving_forward(d), what="driving")
        await eventually(lambda: sim_lap(d)["wrong_way"], timeout=10, what="the wrong way")
        await page.keyboard.up("ArrowUp")
        await eventually(lambda: neutral(d), what="neutral after release")
        await expect(banner).to_be_visible()
        await expect(banner).to_contain_text("Wrong way")
        await expect(note).to_be_visible()
        await expect(note).to_have_text("Wrong way: laps driven backwards do not count")
        await expect(page.locator("#lap-current")).to_have_text("not started")
        assert sim_lap(d)["count"] == 0
        # The banner lies inside the view, the page does not scroll sideways.
        view = await page.locator("#view-wrap").bounding_box()
        shown = await banner.bounding_box()
        assert inside(shown, view), (shown, view)
        width = await page.evaluate("document.documentElement.scrollWidth")
        assert width <= device["viewport"]["width"]
        await note.scroll_into_view_if_needed()
        await screenshot(page, f"36-wrong-way-{size}")
        # Reset car puts it back on the line facing the right way: the warning goes.
        await page.get_by_role("button", name="Reset car").click()
        await eventually(lambda: not sim_lap(d)["wrong_way"], timeout=10, what="the car reset")
        await expect(banner).to_be_hidden(timeout=10_000)
        await expect(note).to_be_hidden()
