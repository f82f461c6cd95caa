"""A bookmark of the page keeps working across a restart of the daemon (docs/page.md), in
real Chromium against `rolle serve` in a subprocess: the token is kept, so the cookie the
first visit left still opens the page. (--new-token's rotation: test_across_restarts.)"""

from __future__ import annotations

import asyncio

from browser_helpers import BROWSER_TESTS, connected, context, expect
from test_across_restarts import Serve

pytestmark = BROWSER_TESTS


async def started(tmp_path, *args: str) -> tuple[Serve, str, str]:
    serve = Serve(tmp_path, *args)
    url, token = await asyncio.to_thread(serve.started)
    return serve, url, token


async def stopped(serve: Serve) -> None:
    assert await asyncio.to_thread(serve.stop) == 0


async def test_the_bookmarked_page_opens_after_a_restart(tmp_path, browser):
    async with context(browser) as (_ctx, page):
        serve, url, token = await started(tmp_path)
        try:
            await page.goto(f"{url}/?token={token}")  # the printed address, once
            await connected(page)
            assert "token" not in page.url  # out of the address bar: bookmark this
        finally:
            await stopped(serve)
        serve, url, again = await started(tmp_path)  # a restart (on another port: same host)
        try:
            await page.goto(f"{url}/")  # the bookmark, no token in it
            await expect(page.locator("h1")).not_to_have_text("RollE: access token needed")
            await connected(page)
            assert again == token
        finally:
            await stopped(serve)
