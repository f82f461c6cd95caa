"""The Train panel in real Chromium against the simulator daemon: choose a run, train one
tiny epoch, watch progress reach 100% and the loss curve drawn, activate the new model in
one click, and drive autonomously with it."""

from __future__ import annotations

import json

import pytest
from browser_helpers import BROWSER_TESTS, driving_forward, eventually, expect, opened, screenshot

from rolle.train.synthetic import write_road_run

pytest.importorskip("torch")

pytestmark = BROWSER_TESTS


async def _status(d, key):
    return (await d.status())[key]


async def test_a_run_trained_from_the_page_becomes_the_model_that_drives(start_daemon, browser):
    def runs(d):
        write_road_run(d.daemon.data_dir, 300, seed=1, run_id="road-page")
        write_road_run(d.daemon.data_dir, 150, seed=2, run_id="road-other")

    async with opened(start_daemon, browser, before=runs) as (d, _ctx, page, _log):
        await page.get_by_role("checkbox", name="Train on run road-page").check()
        await page.fill("#train-epochs", "1")
        await page.fill("#train-samples", "256")
        await page.select_option("#train-holdout", "road-other")
        await page.get_by_role("button", name="Start training").click()
        await expect(page.locator("#train-pct")).to_have_text("100%", timeout=120_000)
        await screenshot(page, "60-train-progress")
        await expect(page.locator("#train-stats")).to_contain_text("epoch 1/1")
        await expect(page.locator("#train-stats")).to_contain_text("samples/s")
        await expect(page.locator("#train-stats")).to_contain_text("on cpu")
        assert int(await page.get_attribute("#train-curves", "data-points")) >= 1
        activate = page.locator("#train-result").get_by_role("button", name="Activate trained-")
        await expect(activate).to_be_visible(timeout=180_000)  # validation, then evaluation
        name = (await activate.inner_text()).removeprefix("Activate ")
        evaluation = page.locator("#train-result .train-eval")
        await expect(evaluation.locator(".train-eval-model")).to_contain_text("sim: paper")
        await expect(evaluation.locator(".train-eval-model")).to_contain_text(
            "held-out road-other MSE"
        )
        await expect(evaluation.locator(".train-eval-active")).to_contain_text(
            "active pilotnet.onnx"
        )
        item = page.locator(f'#models li[data-model="{name}"]')
        await expect(item).to_contain_text("learned from 300 frames of run road-page")
        await expect(item).to_contain_text("val MSE")
        await expect(item).to_contain_text("vs pilotnet.onnx: sim: paper")
        await screenshot(page, "61-train-done")
        await activate.click()
        await eventually(lambda: _status(d, "model"), what="a model", timeout=30)
        await eventually(
            lambda: _status_equals(d, "model", name), what="the trained model active", timeout=30
        )
        await expect(item).to_contain_text("active")
        await page.get_by_role("button", name="Autonomous").click()
        await eventually(lambda: _status_equals(d, "mode", "autonomous"), what="autonomous")
        await eventually(lambda: driving_forward(d), what="the trained model drives")
        assert (await d.status())["model"] == name


async def _status_equals(d, key, value) -> bool:
    return (await d.status())[key] == value


async def test_the_cars_page_trains_on_its_trainer_and_drives_with_the_model(
    start_daemon, browser, trainer, monkeypatch
):
    from rolle import training_jobs

    monkeypatch.setattr(training_jobs, "trainer_available", lambda: False)  # a Pi: no PyTorch
    url, token = trainer.started()

    def runs(d):
        write_road_run(d.daemon.data_dir, 300, seed=1, run_id="road-car")

    async with opened(start_daemon, browser, before=runs, trainer={"url": url, "token": token}) as (
        d,
        _ctx,
        page,
        _log,
    ):
        await expect(page.locator("#train-panel")).to_contain_text(f"Trains on {url}")

        async def without_evaluation(route):
            # The evaluation after training (tested above) takes minutes on a loaded machine,
            # and on a trainer it is the trainer's own: skipped here, the rest as the page sends it.
            request = route.request
            if request.method != "POST":
                return await route.continue_()
            body = {**json.loads(request.post_data), "evaluate": False}
            await route.continue_(post_data=json.dumps(body))

        await page.route("**/api/train", without_evaluation)
        await page.get_by_role("checkbox", name="Train on run road-car").check()
        await page.fill("#train-epochs", "1")
        await page.fill("#train-samples", "256")
        await page.get_by_role("button", name="Start training").click()
        await expect(page.locator("#train-stats")).to_contain_text(f"at {url}", timeout=60_000)
        await expect(page.locator("#train-pct")).to_have_text("100%", timeout=180_000)
        await expect(page.locator("#train-stats")).to_contain_text("epoch 1/1")
        await expect(page.locator("#train-stats")).to_contain_text("on cpu")
        assert int(await page.get_attribute("#train-curves", "data-points")) >= 1
        activate = page.locator("#train-result").get_by_role("button", name="Activate trained-")
        await expect(activate).to_be_visible(timeout=180_000)
        name = (await activate.inner_text()).removeprefix("Activate ")
        item = page.locator(f'#models li[data-model="{name}"]')
        await expect(item).to_contain_text("learned from 300 frames of run road-car")
        await screenshot(page, "62-train-on-trainer")
        await activate.click()
        await eventually(
            lambda: _status_equals(d, "model", name), what="the trained model active", timeout=30
        )
        await page.get_by_role("button", name="Autonomous").click()
        await eventually(lambda: _status_equals(d, "mode", "autonomous"), what="autonomous")
        await eventually(lambda: driving_forward(d), what="the trained model drives")
