"""The Models panel in real Chromium against the simulator daemon: each model's date, size,
outputs and validation; deleting an upload (never the active or a shipped model); and
uploading the active model again, which must not tell the user to activate it."""

from __future__ import annotations

import pytest
from browser_helpers import (
    BROWSER_TESTS,
    SIZES,
    WIDE,
    eventually,
    expect,
    opened,
    screenshot,
    tiny_model,
)

pytestmark = BROWSER_TESTS


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Made before any daemon starts: importing onnx stalls the event loop for a moment."""
    root = tmp_path_factory.mktemp("models")
    (root / "v2").mkdir()
    return {
        "mine": tiny_model(root / "mine.onnx", steering=0.1),
        "mine-v2": tiny_model(root / "v2" / "mine.onnx", steering=0.6),
        "speedy": tiny_model(root / "speedy.onnx", steering=0.1, throttle=0.5),
        "shipped outputs": shipped_outputs(),
    }


def shipped_outputs() -> str:
    """The shipped model's outputs as the panel words them, from its file."""
    import onnx

    from rolle.resources import default_model

    graph = onnx.load(str(default_model())).graph
    width = graph.output[0].type.tensor_type.shape.dim[1].dim_value
    return "steering, throttle [N,2]" if width == 2 else "steering [N,1]"


async def upload(page, path) -> None:
    """Choose the file; the car validates it in a separate process (seconds on a busy machine)."""
    await page.set_input_files("#model-file", str(path))
    await expect(page.locator("#model-msg")).not_to_contain_text("Checking", timeout=30_000)


def item(page, name: str):
    return page.locator(f'#models li[data-model="{name}"]')


@SIZES
async def test_each_model_shows_its_date_size_outputs_and_validation(
    start_daemon, browser, models, device
):
    async with opened(start_daemon, browser, device=device) as (_d, _c, page, _l):
        shipped = item(page, "pilotnet.onnx")
        await expect(shipped).to_contain_text("1.0 MB · shipped · trained")
        await expect(shipped).to_contain_text(f"outputs: {models['shipped outputs']}")
        await expect(shipped).to_contain_text("validated (")
        await expect(
            shipped.get_by_role("button", name="Delete model pilotnet.onnx")
        ).to_have_count(0)
        await upload(page, models["mine"])
        mine = item(page, "mine.onnx")
        await expect(mine).to_contain_text("outputs: steering [N,1]")
        await expect(mine).to_contain_text("validated (")
        await expect(mine).to_contain_text("file of")  # no training date: the file's
        await upload(page, models["speedy"])  # a model that chooses its speed says so
        await expect(item(page, "speedy.onnx")).to_contain_text("outputs: steering, throttle [N,2]")
        # Nothing in the panel is wider than the screen.
        wide = await page.evaluate(
            "[...document.querySelectorAll('#models-panel *')].filter((n) =>"
            " n.getBoundingClientRect().right > document.documentElement.clientWidth + 0.5).length"
        )
        assert wide == 0
        await page.locator("#models-panel").scroll_into_view_if_needed()
        await screenshot(page, f"42-models-{device['viewport']['width']}")


async def test_an_upload_can_be_deleted_after_a_confirmation(start_daemon, browser, models):
    async with opened(start_daemon, browser, device=WIDE) as (d, _c, page, _l):
        await upload(page, models["mine"])
        delete = page.get_by_role("button", name="Delete model mine.onnx")
        await delete.click()
        await page.get_by_role("button", name="Cancel").click()
        assert (d.daemon.data_dir / "models" / "mine.onnx").is_file()
        await delete.click()
        await page.locator("#confirm").get_by_role("button", name="Delete model").click()
        await expect(item(page, "mine.onnx")).to_have_count(0)
        await expect(page.locator("#model-msg")).to_have_text("Deleted mine.onnx.")
        assert not (d.daemon.data_dir / "models" / "mine.onnx").exists()
        # The run view's list of models to score follows.
        assert "mine.onnx" not in await page.evaluate(
            "[...document.querySelectorAll('.rv-model option')].map((o) => o.value)"
        )


async def test_the_active_model_cannot_be_deleted_from_the_page(start_daemon, browser, models):
    async with opened(start_daemon, browser, device=WIDE) as (d, _c, page, _l):
        await upload(page, models["mine"])
        await page.get_by_role("button", name="Activate mine.onnx").click()
        await expect(item(page, "mine.onnx").locator(".badge-active")).to_be_visible()
        delete = page.get_by_role("button", name="Delete model mine.onnx")
        await expect(delete).to_be_disabled()
        assert "activate another one first" in (await delete.get_attribute("title"))
        assert (await d.status())["model"] == "mine.onnx"


async def test_uploading_the_active_model_again_says_it_now_drives_not_to_activate_it(
    start_daemon, browser, models
):
    async with opened(start_daemon, browser, device=WIDE) as (d, _c, page, _l):
        await upload(page, models["mine"])
        await page.get_by_role("button", name="Activate mine.onnx").click()
        await eventually(lambda: _model_is(d, "mine.onnx"), what="mine.onnx active")
        await upload(page, models["mine-v2"])
        msg = page.locator("#model-msg")
        await expect(msg).to_contain_text("replaced the active model")
        assert "Activate it" not in await msg.inner_text()
        await expect(page.locator("#r-pred")).to_have_text("+0.60")  # the new version drives


async def _model_is(d, name: str) -> bool:
    return (await d.status())["model"] == name


async def test_a_model_that_predicts_throttle_shows_its_throttle_and_the_slider_as_a_cap(
    start_daemon, browser, tmp_path
):
    both = tiny_model(tmp_path / "both.onnx", steering=0.0, throttle=0.2)
    steer = tiny_model(tmp_path / "steer.onnx", steering=0.0)
    async with opened(start_daemon, browser) as (_d, _c, page, _l):
        label = page.locator("#auto-throttle-name")
        # the shipped model chooses its speed: the slider is its cap
        await expect(label).to_have_text("Autonomous throttle cap")
        await upload(page, steer)
        await page.get_by_role("button", name="Activate steer.onnx").click()
        await expect(label).to_have_text("Autonomous throttle", timeout=15_000)
        await expect(page.locator("#gauge-label")).to_have_text("throttle")
        await upload(page, both)
        await page.get_by_role("button", name="Activate both.onnx").click()
        await expect(label).to_have_text("Autonomous throttle cap", timeout=15_000)
        await expect(page.locator("#gauge-label")).to_have_text(
            "throttle · model +0.20", timeout=10_000
        )
