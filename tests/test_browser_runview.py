"""The run view in real headless Chromium, against the whole daemon in-process.

Each test opens the page from the printed address, opens a run from the Runs panel and
checks the car's side of what the page did: the run.json on disk, the score job, the
car's own controls left alone. Screenshots go to test-artifacts/screenshots/. No test
may leave a console error behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import shutil

import numpy as np
import pytest
from browser_helpers import (
    BROWSER_TESTS,
    SIZES,
    WIDE,
    ConsoleLog,
    eventually,
    expect,
    screenshot,
    tiny_model,
)

from rolle.cli import main
from rolle.config import Config
from rolle.pipeline.runwriter import RunWriter, run_meta
from rolle.train.synthetic import write_road_run

pytestmark = BROWSER_TESTS

FRAMES = 400  # 20 s at 20 fps
DESKTOP = {"width": 1280, "height": 900}


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    return tiny_model(tmp_path_factory.mktemp("models") / "quarter.onnx", steering=0.25)


@pytest.fixture(scope="module")
def throttle_model(tmp_path_factory):
    """A two-output model: steering 0.25 and throttle 0.4 for every frame."""
    return tiny_model(
        tmp_path_factory.mktemp("models") / "speedy.onnx", steering=0.25, throttle=0.4
    )


@contextlib.asynccontextmanager
async def run_view(start_daemon, browser, make_run=None, models=(), device=None):
    """The daemon with one run ('road'), the page opened, the run opened in the run view."""
    async with start_daemon(camera={"source": "pattern"}) as d:
        data = d.daemon.data_dir
        (make_run or (lambda root: write_road_run(root, FRAMES, seed=5, run_id="road")))(data)
        for m in models:
            (data / "models").mkdir(parents=True, exist_ok=True)
            shutil.copy(m, data / "models" / m.name)
        ctx = await browser.new_context(**(device or {"viewport": DESKTOP}))
        try:
            page = await ctx.new_page()
            log = ConsoleLog()
            log.watch(page)
            await page.goto(f"{d.url}/?token={d.token}")
            await page.wait_for_function(
                "document.getElementById('link').classList.contains('pill-up')", timeout=10_000
            )
            await open_run(page)
            yield d, page
            assert log.unexpected() == [], "console errors on the page"
        finally:
            await ctx.close()


async def open_run(page, run_id: str = "road") -> None:
    await page.get_by_role("button", name=f"Open run {run_id}").click()
    await page.wait_for_function(
        "document.getElementById('runview').dataset.state === 'ready'"
        " && document.getElementById('runview').dataset.details === '1'",
        timeout=10_000,
    )
    # The page may draw a neighbour that arrived first while frame 0 is on its way
    # (it shows the nearest cached frame rather than nothing): wait for the exact one.
    await eventually(lambda: _frame_is(page, 0), what="the first frame drawn")


async def state(page) -> dict:
    return await page.evaluate(
        """() => ({...document.getElementById('runview').dataset,
                  frame: document.querySelector('.rv-frame').dataset.frame,
                  shown: Number(document.querySelector('.rv-frame').dataset.shown || 0)})"""
    )


async def shown(page) -> int:
    return (await state(page))["shown"]


async def cursor(page) -> int:
    return int((await state(page))["cursor"])


def meta(d) -> dict:
    return json.loads((d.daemon.data_dir / "runs" / "road" / "run.json").read_text())


async def drag_on_curves(page, start: float, end: float) -> None:
    await page.locator(".rv-curves").scroll_into_view_if_needed()  # the mouse acts on the screen
    box = await page.locator(".rv-curves").bounding_box()
    y = box["y"] + box["height"] / 2
    await page.mouse.move(box["x"] + box["width"] * start, y)
    await page.mouse.down()
    for k in range(1, 11):
        await page.mouse.move(box["x"] + box["width"] * (start + (end - start) * k / 10), y)
    await page.mouse.up()


async def exclude_after_scoring(page) -> None:
    """Excludes a stretch of a scored run; the page recomputes its score over the kept frames."""
    await drag_on_curves(page, 0.1, 0.3)
    await page.get_by_role("button", name="Exclude selection").click()
    await expect(page.locator(".rv-score")).to_contain_text("recomputed", timeout=5000)


def rolle_score(capsys, model, run_dir) -> dict:
    """What `rolle score --model MODEL RUN` prints, as the user would run it."""
    assert main(["score", "--model", str(model), str(run_dir)]) == 0
    return json.loads(capsys.readouterr().out.splitlines()[0])


async def test_opening_a_run_shows_its_first_frame_the_time_and_its_curves(start_daemon, browser):
    async with run_view(start_daemon, browser) as (_d, page):
        st = await state(page)
        assert st["frame"] == "0" and st["frames"] == str(FRAMES)
        await expect(page.locator(".rv-where")).to_have_text("frame 0 · 0.00 s / 20.0 s")
        await expect(page.locator(".rv-summary")).to_contain_text("400 frames · 20.0 s · 400 kept")
        # The steering curve is drawn: the curves hold the steering colour.
        assert await colour_pixels(page, (56, 189, 248)) > 200
        await screenshot(page, "20-runview", full_page=True)


async def test_dragging_the_scrubber_shows_frames_as_it_goes_and_lands_on_the_frame(
    start_daemon, browser
):
    async with run_view(start_daemon, browser) as (_d, page):
        before = await shown(page)
        box = await page.locator(".rv-scrub").bounding_box()
        y = box["y"] + box["height"] / 2
        await page.mouse.move(box["x"] + 4, y)
        await page.mouse.down()
        for k in range(1, 41):
            await page.mouse.move(box["x"] + 4 + (box["width"] - 8) * 0.75 * k / 40, y)
            await page.wait_for_timeout(15)
        await page.mouse.up()
        at = await cursor(page)
        assert 0.6 * FRAMES < at < 0.9 * FRAMES
        await eventually(
            lambda: _frame_is(page, at), what="the frame under the cursor drawn", timeout=10
        )
        assert (
            await shown(page) - before >= 5
        )  # frames appeared while dragging, not only at the end


async def _frame_is(page, n: int) -> bool:
    return (await state(page))["frame"] == str(n)


async def test_arrows_step_frames_and_space_plays_only_in_the_run_view_never_driving_the_car(
    start_daemon, browser
):
    async with run_view(start_daemon, browser) as (d, page):
        await page.locator("#runview").focus()
        await page.keyboard.press("ArrowRight")
        await page.keyboard.press("ArrowRight")
        assert await cursor(page) == 2
        await page.keyboard.press("Shift+ArrowRight")
        assert await cursor(page) == 12
        await page.keyboard.press("ArrowLeft")
        assert await cursor(page) == 11
        await eventually(lambda: _frame_is(page, 11), what="frame 11 drawn")
        await page.keyboard.press("Space")
        await eventually(lambda: _cursor_beyond(page, 20), what="playing", timeout=10)
        await page.keyboard.press("Space")
        paused_at = await cursor(page)
        await page.wait_for_timeout(400)
        assert await cursor(page) == paused_at
        # The car heard none of it: no pilot took control, nothing steered.
        status = await d.status()
        assert status["pilot"] is False and status["steering"] == 0
        assert await page.inner_text("#control") == "Take control"
        assert "Stopped" not in await page.inner_text("#toasts")  # Space was not the car's Stop


async def _cursor_beyond(page, n: int) -> bool:
    return await cursor(page) > n


async def test_play_runs_at_the_recorded_rate_and_4x_runs_faster(start_daemon, browser):
    async with run_view(start_daemon, browser) as (_d, page):
        assert 14 <= await play_rate(page) <= 26  # recorded at 20 fps
        await page.get_by_role("button", name="Play at 4× speed").click()
        await page.locator("#runview").focus()
        await page.keyboard.press("Home")
        assert 60 <= await play_rate(page) <= 100


async def play_rate(page) -> float:
    """Frames per second the cursor advanced while playing, by the page's own clock."""
    start = await page.evaluate(
        "() => { document.querySelector('.rv-play').click(); return performance.now(); }"
    )
    first = await cursor(page)
    await page.wait_for_timeout(1500)
    now, at = await page.evaluate(
        """() => { const t = performance.now();
                   const c = Number(document.getElementById('runview').dataset.cursor);
                   document.querySelector('.rv-play').click(); return [t, c]; }"""
    )
    assert await page.locator(".rv-play").inner_text() == "Play"
    return (at - first) / ((now - start) / 1000)


async def test_dragging_on_the_curves_excludes_a_range_and_undo_brings_it_back(
    start_daemon, browser
):
    async with run_view(start_daemon, browser) as (d, page):
        await drag_on_curves(page, 0.25, 0.5)
        selection = (await state(page))["selection"]
        a, b = (int(v) for v in selection.split("-"))
        assert abs(a - 0.25 * (FRAMES - 1)) <= 4 and abs(b - 0.5 * (FRAMES - 1)) <= 4
        await page.get_by_role("button", name="Exclude selection").click()
        await eventually(lambda: "excluded" in meta(d), what="run.json excluded")
        assert meta(d)["excluded"] == [[a, b]]
        kept = FRAMES - (b - a + 1)
        await expect(page.locator(".rv-summary")).to_contain_text(
            f"{kept} kept, {b - a + 1} excluded"
        )
        run_item = page.locator("#runs li.run").first
        await expect(run_item.locator(".run-meta")).to_contain_text(
            f"{kept} of {FRAMES} frames kept"
        )
        await screenshot(page, "21-runview-excluded", full_page=True)
        # nothing was deleted
        assert len(list((d.daemon.data_dir / "runs" / "road" / "images").iterdir())) == FRAMES

        await page.get_by_role("button", name="Undo").click()
        await eventually(lambda: "excluded" not in meta(d), what="exclusion undone")
        await expect(page.locator(".rv-summary")).to_contain_text(f"{FRAMES} kept, 0 excluded")


async def test_trim_start_and_end_exclude_up_to_the_cursor_in_one_click(start_daemon, browser):
    async with run_view(start_daemon, browser) as (d, page):
        await page.locator("#runview").focus()
        for _ in range(3):
            await page.keyboard.press("Shift+ArrowRight")
        await page.get_by_role("button", name="Trim start").click()
        await eventually(lambda: meta(d).get("excluded") == [[0, 29]], what="start trimmed")
        await page.keyboard.press("End")
        for _ in range(5):
            await page.keyboard.press("ArrowLeft")
        await page.get_by_role("button", name="Trim end").click()
        await eventually(
            lambda: meta(d).get("excluded") == [[0, 29], [FRAMES - 5, FRAMES - 1]],
            what="end trimmed",
        )
        await page.get_by_role("button", name="Undo").click()
        await eventually(lambda: meta(d).get("excluded") == [[0, 29]], what="one undo")


async def test_two_quick_edits_on_a_slow_link_both_land(start_daemon, browser):
    """Trim start, then Trim end before the first answer is back: the second builds on the first."""
    async with run_view(start_daemon, browser) as (d, page):

        async def slow(route):
            await asyncio.sleep(0.4)
            await route.continue_()

        await page.route("**/excluded", slow)
        await page.locator("#runview").focus()
        for _ in range(3):
            await page.keyboard.press("Shift+ArrowRight")
        await page.get_by_role("button", name="Trim start").click()
        await page.keyboard.press("End")
        await page.keyboard.press("ArrowLeft")
        await page.get_by_role("button", name="Trim end").click()
        await eventually(
            lambda: meta(d).get("excluded") == [[0, 29], [FRAMES - 1, FRAMES - 1]],
            what="both trims",
        )
        await expect(page.locator(".rv-summary")).to_contain_text(
            f"{FRAMES - 31} kept, 31 excluded"
        )


async def test_scoring_with_a_model_draws_its_curve_and_agrees_with_rolle_score(
    start_daemon, browser, model_file, capsys
):
    async with run_view(start_daemon, browser, models=[model_file]) as (d, page):
        assert await colour_pixels(page, (232, 121, 249)) == 0
        await page.locator(".rv-model").select_option("quarter.onnx")
        await page.get_by_role("button", name="Score the model against this run").click()
        # The job's thread runs at nice 19 (rolle/jobs.py: a person driving keeps the CPU),
        # so against other busy processes it gets a sliver of a core: a second on a quiet
        # machine, about 40 s beside two CPU hogs. The flow is what is tested, not the speed.
        await expect(page.locator(".rv-mse")).to_be_visible(timeout=120_000)
        assert await colour_pixels(page, (232, 121, 249)) > 200  # the second curve
        await expect(page.locator("#rv-scored")).to_have_text("+0.250")
        # A steering-only model: not a word about throttle, no throttle key or readout.
        assert "throttle" not in (await page.locator(".rv-score").inner_text()).lower()
        await expect(page.locator(".rv-throttle-mae")).to_have_count(0)
        await expect(page.locator(".k-scored-throttle")).to_be_hidden()
        await expect(page.locator("#rv-scored-throttle")).to_be_hidden()
        page_mse = float(await page.locator(".rv-mse").inner_text())
        await screenshot(page, "22-runview-scored", full_page=True)
        # the moments of most disagreement link to their frames
        first = page.locator(".rv-moments button").first
        frame = int((await first.inner_text()).split()[1])
        await first.click()
        assert (await state(page))["cursor"] == str(frame)

        run_dir = d.daemon.data_dir / "runs" / "road"
        cli = rolle_score(capsys, model_file, run_dir)
        assert f"{cli['mse']:.4f}" == f"{page_mse:.4f}"

        # excluding a stretch after scoring: the page recomputes over the kept frames
        await exclude_after_scoring(page)
        cli = rolle_score(capsys, model_file, run_dir)
        await expect(page.locator(".rv-mse")).to_have_text(f"{cli['mse']:.4f}")


async def test_after_a_trimmed_start_a_scored_moment_opens_at_the_time_it_names(
    start_daemon, browser, model_file
):
    def trimmed(root):
        run = write_road_run(root, FRAMES, seed=5, run_id="road")
        data = json.loads((run.path / "run.json").read_text())
        (run.path / "run.json").write_text(json.dumps({**data, "excluded": [[0, 99]]}))

    async with run_view(start_daemon, browser, make_run=trimmed, models=[model_file]) as (
        _d,
        page,
    ):
        await page.locator(".rv-model").select_option("quarter.onnx")
        await page.get_by_role("button", name="Score the model against this run").click()
        moments = page.locator(".rv-moments button")
        await expect(moments.first).to_be_visible(timeout=120_000)  # see the test above
        for k in range(min(3, await moments.count())):
            words = (await moments.nth(k).inner_text()).split()  # frame N · 12.3 s · ...
            frame, said = int(words[1]), float(words[3])
            await moments.nth(k).click()
            assert (await state(page))["cursor"] == str(frame)
            # The view's own readout: frame N · 12.34 s / 20.0 s
            where = (await page.locator(".rv-where").inner_text()).split()
            assert int(where[1]) == frame
            assert float(where[3]) == pytest.approx(said, abs=0.051), (where, words)
            assert float(where[3]) >= 5.0  # after the trimmed 100 frames (5 s at 20 fps)


async def test_modes_show_as_bands_and_the_runs_panel_shows_the_takeover_share(
    start_daemon, browser
):
    def corrections(root):
        w = RunWriter.create(root, run_meta(Config(), "test"), fsync=False, run_id="road")
        img = np.full((120, 160, 3), 90, np.uint8)
        for i in range(200):
            mode = "takeover" if 50 <= i < 100 else "autonomous" if i >= 150 else "manual"
            w.write(
                1000.0 + i / 20, img, 0.0, 0.3, mode, predicted=0.1 if mode != "manual" else None
            )
        w.close()

    async with run_view(start_daemon, browser, make_run=corrections) as (_d, page):
        await expect(page.locator(".rv-summary")).to_contain_text("takeover 25% · autonomous 25%")
        caption = page.locator("#runs li.run").first.locator(".balance .modes")
        await expect(caption).to_have_text("takeover 25% · autonomous 25% of the kept frames")
        await page.locator("#runview").focus()
        for _ in range(6):
            await page.keyboard.press("Shift+ArrowRight")
        await expect(page.locator(".rv-mode")).to_have_text("takeover")
        await expect(page.locator("#rv-recorded")).to_have_text("+0.100")
        # the takeover band is drawn in its colour, blended over the background
        assert await colour_pixels(page, (72, 30, 35), tolerance=30) > 200


# -- the model's throttle --

RECORDED_THROTTLE = (190, 242, 100)  # COLORS.recordedThrottle in runview.js
SCORED_THROTTLE = (45, 212, 191)  # COLORS.scoredThrottle


def driven_by_a_throttle_model(root):
    """100 frames the driver drove, then 100 a two-output model drove (steering 0.1, throttle
    0.35), with both its answers in the CSV's predicted and predicted_throttle columns."""
    w = RunWriter.create(root, run_meta(Config(), "test"), fsync=False, run_id="road")
    img = np.full((120, 160, 3), 90, np.uint8)
    for i in range(200):
        if i < 100:
            w.write(1000.0 + i / 20, img, 0.0, 0.3, "manual")
        else:
            w.write(1000.0 + i / 20, img, 0.1, 0.35, "autonomous", 0.1, 0.35)
    w.close()


async def legend(page) -> list[str]:
    return await page.locator(".rv-legend .k:visible").all_inner_texts()


async def inside_the_run_view(page, selector: str) -> bool:
    view = await page.locator("#runview").bounding_box()
    box = await page.locator(selector).bounding_box()
    return view["x"] <= box["x"] and box["x"] + box["width"] <= view["x"] + view["width"] + 0.5


@SIZES
async def test_a_run_driven_by_a_throttle_model_shows_the_models_throttle_in_the_key_and_readout(
    start_daemon, browser, device
):
    async with run_view(
        start_daemon, browser, make_run=driven_by_a_throttle_model, device=device
    ) as (_d, page):
        key = page.locator(".k-recorded-throttle")
        await expect(key).to_be_visible()
        await expect(key).to_have_text("predicted throttle (recorded)")
        value = page.locator("#rv-recorded-throttle")
        await expect(value).to_have_text("–")  # frame 0: the driver drove, no model
        await page.locator("#runview").focus()
        await page.keyboard.press("End")
        await expect(value).to_have_text("+0.350")
        await expect(page.locator("#rv-recorded")).to_have_text("+0.100")
        await expect(page.locator("#rv-throttle")).to_have_text("+0.350")
        # No score yet: no scored throttle anywhere.
        await expect(page.locator(".k-scored-throttle")).to_be_hidden()
        await expect(page.locator("#rv-scored-throttle")).to_be_hidden()
        # Its dashed curve is drawn in its own colour, and nothing spills out of the view.
        assert await colour_pixels(page, RECORDED_THROTTLE, tolerance=30) > 40
        for selector in (".k-recorded-throttle", "#rv-recorded-throttle"):
            assert await inside_the_run_view(page, selector), selector
        await screenshot(page, f"24-runview-throttle-{device['viewport']['width']}", full_page=True)


async def test_a_run_without_a_recorded_throttle_shows_no_model_throttle(start_daemon, browser):
    async with run_view(start_daemon, browser, device=WIDE) as (_d, page):
        assert await legend(page) == [
            "steering",
            "throttle",
            "predicted (recorded)",
            "model (scored)",
            "takeover",
            "autonomous",
            "excluded",
        ]
        await expect(page.locator("#rv-recorded-throttle")).to_be_hidden()
        await expect(page.locator("#rv-scored-throttle")).to_be_hidden()
        assert "throttle (recorded)" not in await page.locator(".rv-readouts").inner_text()
        assert await colour_pixels(page, RECORDED_THROTTLE, tolerance=30) == 0


@SIZES
async def test_scoring_a_throttle_model_reports_its_throttle_error_as_the_job_and_rolle_score_do(
    start_daemon, browser, throttle_model, capsys, device
):
    def varying(root):
        write_road_run(root, FRAMES, seed=5, run_id="road", varying_throttle=True)

    async with run_view(
        start_daemon, browser, make_run=varying, models=[throttle_model], device=device
    ) as (d, page):
        before = await colour_pixels(page, SCORED_THROTTLE, tolerance=30)  # a stray edge pixel
        assert before < 10
        await page.locator(".rv-model").select_option("speedy.onnx")
        async with page.expect_response(lambda r: r.url.endswith("/score")) as posted:
            await page.get_by_role("button", name="Score the model against this run").click()
        job = (await (await posted.value).json())["job"]
        # slow beside other busy processes: see the steering score's test
        await expect(page.locator(".rv-throttle-mae")).to_be_visible(timeout=120_000)
        async with d.session.get(f"{d.url}/api/jobs/{job}", headers=d.headers) as r:
            result = (await r.json())["result"]
        assert result["throttle_mae"] > 0.01  # the driver's throttle varies, the model's not
        await expect(page.locator(".rv-throttle-mae")).to_have_text(f"{result['throttle_mae']:.4f}")
        await expect(page.locator(".rv-throttle-mse")).to_have_text(f"{result['throttle_mse']:.4f}")
        await expect(page.locator(".rv-mae")).to_have_text(f"{result['mae']:.4f}")
        await expect(page.locator(".rv-score")).to_contain_text("Throttle: MSE")
        await expect(page.locator(".k-scored-throttle")).to_be_visible()
        await expect(page.locator("#rv-scored-throttle")).to_have_text("+0.400")
        assert await colour_pixels(page, SCORED_THROTTLE, tolerance=30) > before + 200
        assert await inside_the_run_view(page, ".rv-score")
        await screenshot(
            page, f"25-runview-throttle-scored-{device['viewport']['width']}", full_page=True
        )

        run_dir = d.daemon.data_dir / "runs" / "road"
        cli = rolle_score(capsys, throttle_model, run_dir)
        assert f"{cli['throttle_mae']:.4f}" == f"{result['throttle_mae']:.4f}"

        # excluded after scoring: the throttle error is recomputed over the kept frames too
        await exclude_after_scoring(page)
        cli = rolle_score(capsys, throttle_model, run_dir)
        assert f"{cli['throttle_mae']:.4f}" != f"{result['throttle_mae']:.4f}"
        await expect(page.locator(".rv-throttle-mae")).to_have_text(f"{cli['throttle_mae']:.4f}")
        await expect(page.locator(".rv-throttle-mse")).to_have_text(f"{cli['throttle_mse']:.4f}")


async def colour_pixels(page, rgb, tolerance: int = 40) -> int:
    """Pixels of the curves canvas within `tolerance` of a colour."""
    return await page.evaluate(
        """([r, g, b, tol]) => {
          const c = document.querySelector('.rv-curves');
          const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
          let n = 0;
          for (let i = 0; i < d.length; i += 4)
            if (Math.abs(d[i] - r) + Math.abs(d[i+1] - g) + Math.abs(d[i+2] - b) < tol) n++;
          return n;
        }""",
        [*rgb, tolerance],
    )


# -- curation that is hard to get wrong --

LONG = 2958  # the newcomer's run: 92 s at 32 fps


def long_run(root):
    """A run of LONG frames, written fast (tiny frames): the steering a slow sine."""
    w = RunWriter.create(root, run_meta(Config(), "test"), fsync=False, run_id="road")
    img = np.full((48, 64, 3), 90, np.uint8)
    for i in range(LONG):
        w.write(1000.0 + i / 32, img, float(np.sin(i / 60)), 0.3, "manual")
    w.close()


async def answer_dialog(page, title: str, button: str) -> None:
    dialog = page.locator("#confirm")
    await expect(dialog).to_be_visible()
    await expect(page.locator("#confirm-title")).to_have_text(title)
    await dialog.get_by_role("button", name=button).click()
    await expect(dialog).to_be_hidden()


async def step_to(page, frame: int) -> None:
    await page.locator("#runview").focus()
    await page.keyboard.press("Home")
    for _ in range(frame // 10):
        await page.keyboard.press("Shift+ArrowRight")
    for _ in range(frame % 10):
        await page.keyboard.press("ArrowRight")
    assert await cursor(page) == frame


async def test_a_trim_end_before_the_trim_start_is_offered_swapped_never_done_silently(
    start_daemon, browser
):
    async with run_view(start_daemon, browser) as (d, page):
        await step_to(page, 200)
        await page.get_by_role("button", name="Trim start").click()
        await eventually(lambda: meta(d).get("excluded") == [[0, 199]], what="start trimmed")
        await step_to(page, 50)  # before the start: a trim end here would leave out every frame
        await page.get_by_role("button", name="Trim end").click()
        await answer_dialog(page, "Trim end before the trim start?", "Cancel")
        await expect(page.locator(".rv-msg")).to_contain_text("Not changed")
        assert meta(d)["excluded"] == [[0, 199]]
        await page.get_by_role("button", name="Trim end").click()
        await answer_dialog(page, "Trim end before the trim start?", "Swap: keep 50–200")
        await eventually(
            lambda: meta(d).get("excluded") == [[0, 49], [201, FRAMES - 1]], what="trims swapped"
        )
        await expect(page.locator(".rv-summary")).to_contain_text("151 kept")


async def test_a_trim_start_after_the_trim_end_is_offered_swapped(start_daemon, browser):
    async with run_view(start_daemon, browser) as (d, page):
        await step_to(page, 250)
        await page.get_by_role("button", name="Trim end").click()
        await eventually(lambda: meta(d).get("excluded") == [[251, FRAMES - 1]], what="end")
        await step_to(page, 300)
        await page.get_by_role("button", name="Trim start").click()
        await answer_dialog(page, "Trim start after the trim end?", "Swap: keep 250–300")
        await eventually(
            lambda: meta(d).get("excluded") == [[0, 249], [301, FRAMES - 1]], what="swapped"
        )


async def test_leaving_out_more_than_half_the_run_is_asked_first(start_daemon, browser):
    async with run_view(start_daemon, browser) as (d, page):
        await drag_on_curves(page, 0.05, 0.9)
        await page.get_by_role("button", name="Exclude selection").click()
        await answer_dialog(page, "Leave out most of this run?", "Cancel")
        await page.wait_for_timeout(300)
        assert "excluded" not in meta(d)
        await page.get_by_role("button", name="Exclude selection").click()
        dialog_ok = page.locator("#confirm-ok")
        await expect(dialog_ok).to_contain_text("Leave out")
        await dialog_ok.click()
        await eventually(lambda: "excluded" in meta(d), what="excluded after the answer")
        ((a, b),) = meta(d)["excluded"]
        assert b - a + 1 > FRAMES / 2
        # Trimming a few more frames off a run already mostly excluded adds little: no question.
        await step_to(page, 5)
        await page.get_by_role("button", name="Trim start").click()
        await eventually(lambda: meta(d)["excluded"][0] == [0, 4], what="trim")


@SIZES
async def test_an_edge_to_edge_drag_selects_exactly_every_frame(start_daemon, browser, device):
    async with run_view(start_daemon, browser, make_run=long_run, device=device) as (d, page):
        curves = page.locator(".rv-curves")
        await curves.scroll_into_view_if_needed()
        box = await curves.bounding_box()
        y = box["y"] + box["height"] / 2
        # From the first pixel inside the border to the last one, and on past the edge.
        await page.mouse.move(box["x"] + 1.2, y)
        await page.mouse.down()
        for k in range(1, 21):
            await page.mouse.move(box["x"] + 1.2 + (box["width"] - 2.4) * k / 20, y)
        await page.mouse.move(box["x"] + box["width"] + 30, y)
        await page.mouse.up()
        assert (await state(page))["selection"] == f"0-{LONG - 1}"
        await page.get_by_role("button", name="Exclude selection").click()
        await answer_dialog(page, "Leave out most of this run?", f"Leave out {LONG} frames")
        await eventually(lambda: meta(d).get("excluded") == [[0, LONG - 1]], what="all excluded")

        # And back: the same drag the other way, Include: nothing stays excluded.
        await curves.scroll_into_view_if_needed()
        box = await curves.bounding_box()
        y = box["y"] + box["height"] / 2
        await page.mouse.move(box["x"] + box["width"] - 1.2, y)
        await page.mouse.down()
        for k in range(1, 21):
            await page.mouse.move(box["x"] + box["width"] - 1.2 - (box["width"] - 2.4) * k / 20, y)
        await page.mouse.up()
        assert (await state(page))["selection"] == f"0-{LONG - 1}"
        await page.get_by_role("button", name="Include selection").click()
        await eventually(lambda: "excluded" not in meta(d), what="every frame kept again")


async def test_undo_is_kept_with_the_run_through_reopening_and_a_reload(start_daemon, browser):
    async with run_view(start_daemon, browser) as (d, page):
        undo = page.get_by_role("button", name="Undo")
        await expect(undo).to_be_disabled()
        await drag_on_curves(page, 0.25, 0.3)
        await page.get_by_role("button", name="Exclude selection").click()
        await eventually(lambda: "excluded" in meta(d), what="first change")
        first = meta(d)["excluded"]
        await step_to(page, 390)
        await page.get_by_role("button", name="Trim end").click()
        await eventually(lambda: len(meta(d)["excluded"]) == 2, what="second change")

        await page.get_by_role("button", name="Close the run view").click()
        await open_run(page)
        await expect(undo).to_be_enabled()
        await undo.click()
        await eventually(lambda: meta(d).get("excluded") == first, what="undone after reopening")

        await page.reload()
        await open_run(page)
        await undo.click()
        await eventually(lambda: "excluded" not in meta(d), what="undone after a reload")
        await expect(undo).to_be_disabled()
        await expect(page.locator(".rv-summary")).to_contain_text(f"{FRAMES} kept, 0 excluded")


@SIZES
async def test_the_scrubber_spans_the_run_view_and_fine_mode_is_one_frame_a_pixel(
    start_daemon, browser, device
):
    async with run_view(start_daemon, browser, make_run=long_run, device=device) as (_d, page):
        scrub = page.locator(".rv-scrub")
        width = (await scrub.bounding_box())["width"]
        inner = await page.evaluate(
            "(() => { const r = document.getElementById('runview'); const s = getComputedStyle(r);"
            " return r.clientWidth - parseFloat(s.paddingLeft) - parseFloat(s.paddingRight); })()"
        )
        assert width >= inner - 2, f"the scrubber is {width:.0f} px of the view's {inner:.0f}"
        assert (await state(page))["scrub"] == f"0-{LONG - 1}"

        await step_to(page, 1500)
        await page.get_by_role("button", name="Fine").click()
        lo, hi = (int(v) for v in (await state(page))["scrub"].split("-"))
        assert lo <= 1500 <= hi and hi - lo + 1 <= width + 1  # at most one frame a pixel
        await expect(page.locator(".rv-scrub-span")).to_have_text(f"frames {lo}–{hi}")
        # Dragging the thumb by 10 px moves about 10 frames, not 2958 / width * 10.
        box = await scrub.bounding_box()
        y = box["y"] + box["height"] / 2
        x0 = box["x"] + box["width"] / 2
        await page.mouse.move(x0, y)
        await page.mouse.down()
        await page.mouse.move(x0 + 10, y)
        await page.mouse.up()
        moved = await cursor(page) - 1500
        assert 0 < moved <= 14, moved
        await page.get_by_role("button", name="Next frame").click()
        assert await cursor(page) == 1500 + moved + 1
        await page.get_by_role("button", name="Previous frame").click()
        assert await cursor(page) == 1500 + moved
        await screenshot(page, f"23-runview-fine-{device['viewport']['width']}", full_page=True)
