"""The Runs panel while the car drives itself, in real Chromium against the simulator
daemon: run details wait for manual mode (503 `busy`, docs/interfaces.md), and the page
neither shows that as an error nor forgets to fill the run in afterwards."""

from __future__ import annotations

from browser_helpers import (
    BROWSER_TESTS,
    SIZES,
    driving_forward,
    eventually,
    expect,
    opened,
)

pytestmark = BROWSER_TESTS

# Chromium logs each 503 of the run's details while the car is autonomous.
BUSY = ["503 (Service Unavailable) [http"]


async def error_toasts(page) -> list[str]:
    return await page.locator("#toasts .toast-error").all_inner_texts()


async def status_is(d, key: str, value) -> bool:
    return (await d.status())[key] == value


@SIZES
async def test_a_run_recorded_autonomously_shows_no_error_and_fills_in_back_in_manual(
    start_daemon, browser, device
):
    lenient = {"failsafe": {"command_timeout_s": 5.0}}
    async with opened(start_daemon, browser, device=device, allow=BUSY, **lenient) as (
        d,
        _c,
        page,
        _l,
    ):
        await page.get_by_role("button", name="Autonomous").click()
        await eventually(lambda: status_is(d, "mode", "autonomous"), what="autonomous")
        await eventually(lambda: driving_forward(d), timeout=10, what="the model drives")
        record = page.get_by_role("button", name="Record")
        await record.click()
        await eventually(lambda: status_is(d, "recording", True), what="recording")
        await page.wait_for_timeout(1200)
        await record.click()  # the run ends: the panel lists it and asks for its details
        item = page.locator("#runs li").first
        await expect(item).to_be_visible(timeout=10_000)
        await page.wait_for_timeout(1500)  # the details' answer (503 busy) has come back
        assert await error_toasts(page) == []
        assert await item.get_attribute("data-filled") is None
        assert await status_is(d, "mode", "autonomous")
        await page.click("#mode-manual")
        await eventually(lambda: status_is(d, "mode", "manual"), what="manual")
        await expect(item).to_have_attribute("data-filled", "1", timeout=15_000)
        assert await error_toasts(page) == []
