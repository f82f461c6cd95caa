"""Training from the page: `POST /api/train` runs `rolle train` in a child, watched, cancellable."""

from __future__ import annotations

import asyncio
import json
import os
import sys

import pytest
from test_autopilot import driving_autonomously

from rolle import training_jobs
from rolle.car import codes
from rolle.train.synthetic import write_road_run

pytest.importorskip("torch")

TINY = {"epochs": 1, "samples_per_epoch": 128, "batch": 32, "evaluate": False}


def _run(d, run_id: str, frames: int = 150, seed: int = 3) -> str:
    return write_road_run(d.daemon.data_dir, frames, seed=seed, run_id=run_id).id


async def _post(d, body) -> tuple[int, dict]:
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    async with d.session.post(f"{d.url}/api/train", data=data, headers=d.headers) as r:
        return r.status, await r.json()


async def _job(d, job: str) -> dict:
    async with d.session.get(f"{d.url}/api/jobs/{job}", headers=d.headers) as r:
        assert r.status == 200
        return await r.json()


async def _finished(d, job: str, timeout: float = 180.0) -> dict:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        body = await _job(d, job)
        if body["state"] != "running":
            return body
        assert loop.time() < deadline, f"training did not finish: {body}"
        await asyncio.sleep(0.2)


async def _models(d) -> list[dict]:
    async with d.session.get(f"{d.url}/api/models", headers=d.headers) as r:
        return await r.json()


def _staging(d) -> list:
    models = d.daemon.data_dir / "models"
    return sorted(p.name for p in models.glob(".upload-*")) if models.is_dir() else []


async def test_a_one_epoch_training_ends_with_a_validated_model_and_its_card(daemon):
    run_id = _run(daemon, "road-a")
    held = _run(daemon, "road-held", frames=60, seed=5)
    status, body = await _post(
        daemon, {"runs": [run_id], **TINY, "evaluate": True, "holdout": held}
    )
    assert status == 202, body
    done = await _finished(daemon, body["job"])
    assert done["state"] == "done", done
    assert done["kind"] == "train" and done["progress"] == 1.0
    assert done["epoch"] == 1 and done["epochs"] == 1
    assert done["loss"] > 0 and done["val_loss"] > 0 and done["samples_per_s"] > 0
    assert done["device"] == "cpu"
    assert done["history"][-1][0] == 1 and done["history"][-1][2] == done["val_loss"]
    name = done["result"]["model"]
    listed = {m["name"]: m for m in await _models(daemon)}
    model = listed[name]
    assert model["validation"]["ok"] is True and not model["active"]
    card = model["card"]
    assert card["source"] == "trained" and card["runs"] == [
        {"id": "road-a", "format": "rolle", "frames": 150}
    ]
    assert card["recipe"]["epochs"] == 1 and card["recipe"]["samples_per_epoch"] == 128
    assert card["val_loss"] == pytest.approx(done["val_loss"])
    assert card["outputs"] == ["steering"] and card["bytes"] == model["bytes"]
    assert card["trained_on"]["device"] == "cpu" and card["trained_on"]["host"]
    evaluation = done["result"]["evaluation"]
    assert evaluation["model"]["name"] == name and evaluation["active"]["name"] == "pilotnet.onnx"
    for row in evaluation.values():
        assert [t["track"] for t in row["sim"]["tracks"]] == ["paper", "sbend"]
        assert all(
            0 <= t["autonomy"] <= 100 and t["mean_abs_cte_m"] >= 0 for t in row["sim"]["tracks"]
        )
        assert row["holdout"]["run"] == held and row["holdout"]["frames"] == 60
        assert row["holdout"]["mse"] >= 0
    assert card["evaluation"] == evaluation
    assert _staging(daemon) == []
    models_dir = daemon.daemon.data_dir / "models"
    assert sorted(p.name for p in models_dir.iterdir()) == sorted(
        [name, name.removesuffix(".onnx") + ".card.json"]
    )


async def test_a_job_with_outputs_steering_and_throttle_makes_a_model_that_predicts_throttle(
    daemon,
):
    run_id = _run(daemon, "road-t")
    status, body = await _post(
        daemon, {"runs": [run_id], **TINY, "outputs": ["steering", "throttle"]}
    )
    assert status == 202, body
    done = await _finished(daemon, body["job"])
    assert done["state"] == "done", done
    listed = {m["name"]: m for m in await _models(daemon)}
    model = listed[done["result"]["model"]]
    assert model["validation"]["ok"] is True
    assert [o["shape"][-1] for o in model["outputs"]] == [2]  # one [N, 2] output
    assert (
        model["card"]["outputs"] == model["card"]["recipe"]["outputs"] == ["steering", "throttle"]
    )


async def test_cancel_stops_the_low_priority_child_and_leaves_nothing(daemon):
    run_id = _run(daemon, "road-b")
    status, body = await _post(daemon, {"runs": [run_id], "epochs": 50, "batch": 32})
    assert status == 202, body
    job = body["job"]
    loop = asyncio.get_running_loop()
    deadline = loop.time() + 60
    while "pid" not in (live := await _job(daemon, job)):
        assert live["state"] == "running" and loop.time() < deadline, live
        await asyncio.sleep(0.05)
    pid = live["pid"]
    if sys.platform.startswith("linux") and daemon.daemon.realtime:
        # beside a real-time control loop, nice 10: below the car, not starved by a busy machine
        assert os.getpriority(os.PRIO_PROCESS, pid) == 10
        assert os.sched_getscheduler(pid) == os.SCHED_OTHER
    elif sys.platform.startswith("linux"):
        assert os.getpriority(os.PRIO_PROCESS, pid) == 19
        # and, once started, the idle policy: it gives way to the car at once
        while os.sched_getscheduler(pid) != os.SCHED_IDLE:
            assert loop.time() < deadline, "the training never took SCHED_IDLE"
            await asyncio.sleep(0.05)
    assert pid != os.getpid()
    async with daemon.session.delete(f"{daemon.url}/api/jobs/{job}", headers=daemon.headers) as r:
        assert r.status == 202
    done = await _finished(daemon, job, timeout=30)
    assert done["state"] == "cancelled" and "result" not in done
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    assert _staging(daemon) == []
    assert not any(m["name"].startswith("trained-") for m in await _models(daemon))
    status, body = await _post(daemon, {"runs": [run_id], **TINY})
    assert status == 202, "a cancelled job no longer blocks the next"


@pytest.mark.parametrize(
    ("body", "status", "code"),
    [
        ({"runs": ["no-such-run"], "epochs": 1}, 404, codes.NOT_FOUND),
        ({"runs": [], "epochs": 1}, 400, codes.BAD_MESSAGE),
        ({"epochs": 1}, 400, codes.BAD_MESSAGE),
        ({"runs": ["road-c"], "epochs": 0}, 400, codes.BAD_MESSAGE),
        ({"runs": ["road-c"], "epochs": "3"}, 400, codes.BAD_MESSAGE),
        ({"runs": ["road-c"], "epochs": True}, 400, codes.BAD_MESSAGE),
        ({"runs": ["road-c"], "takeover_weight": -1}, 400, codes.BAD_MESSAGE),
        ({"runs": ["road-c"], "augment": "yes"}, 400, codes.BAD_MESSAGE),
        ({"runs": ["road-c"], "epoch": 1}, 400, codes.BAD_MESSAGE),
        ({"runs": ["road-c", "road-c"]}, 400, codes.BAD_MESSAGE),
        ({"runs": ["road-c"], "outputs": ["steering", "speed"]}, 400, codes.BAD_MESSAGE),
        ({"runs": ["road-c"], "outputs": ["throttle"]}, 400, codes.BAD_MESSAGE),
        ({"runs": ["road-c"], "holdout": "road-c"}, 400, codes.BAD_MESSAGE),
        ({"runs": ["road-c"], "holdout": "no-such-run"}, 404, codes.NOT_FOUND),
        ([1, 2], 400, codes.BAD_MESSAGE),
        (b"not json", 400, codes.BAD_MESSAGE),
    ],
)
async def test_bad_training_requests_are_refused_with_a_code_and_change_nothing(
    daemon, body, status, code
):
    _run(daemon, "road-c")
    got, answer = await _post(daemon, body)
    assert (got, answer["code"]) == (status, code), answer
    async with daemon.session.get(f"{daemon.url}/api/train", headers=daemon.headers) as r:
        assert (await r.json())["job"] is None
    assert _staging(daemon) == []
    assert not any(m["name"].startswith("trained-") for m in await _models(daemon))


async def test_a_second_training_while_one_runs_is_refused_as_busy(daemon):
    run_id = _run(daemon, "road-d")
    status, first = await _post(daemon, {"runs": [run_id], "epochs": 50})
    assert status == 202
    status, body = await _post(daemon, {"runs": [run_id], **TINY})
    assert (status, body["code"]) == (409, codes.BUSY)
    assert len(_staging(daemon)) == 1  # the first job's, and no second
    async with daemon.session.delete(
        f"{daemon.url}/api/jobs/{first['job']}", headers=daemon.headers
    ) as r:
        assert r.status == 202
    assert (await _finished(daemon, first["job"], timeout=30))["state"] == "cancelled"


async def test_training_is_refused_while_the_car_drives_autonomously(daemon, tmp_path):
    run_id = _run(daemon, "road-e")
    async with driving_autonomously(daemon, tmp_path, steering=0.1):
        status, body = await _post(daemon, {"runs": [run_id], **TINY})
    assert (status, body["code"]) == (409, codes.BUSY)
    assert "autonomous" in body["error"] and _staging(daemon) == []


async def test_a_daemon_without_pytorch_refuses_training_with_no_trainer(daemon, monkeypatch):
    run_id = _run(daemon, "road-f")
    monkeypatch.setattr(training_jobs, "trainer_available", lambda: False)
    status, body = await _post(daemon, {"runs": [run_id], **TINY})
    assert (status, body["code"]) == (501, codes.NO_TRAINER)
    async with daemon.session.get(f"{daemon.url}/api/train", headers=daemon.headers) as r:
        info = await r.json()
    assert info["available"] is False and info["defaults"]["epochs"] == 10


async def test_a_training_that_fails_reports_the_trainers_error_line(daemon):
    run_id = _run(daemon, "road-g", frames=6)  # too few frames: rolle train refuses them
    status, body = await _post(daemon, {"runs": [run_id], **TINY})
    assert status == 202
    done = await _finished(daemon, body["job"])
    assert done["state"] == "error" and done["error"].startswith("training failed: ")
    assert "frames" in done["error"] and "Traceback" not in done["error"]
    assert _staging(daemon) == []


def test_the_recipe_defaults_are_those_of_rolle_train():
    import argparse

    from rolle.train.cli import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["run", "--out", "m.onnx"])
    _runs, recipe = training_jobs.parse_recipe({"runs": ["r"]})
    assert recipe.epochs == args.epochs and recipe.samples_per_epoch == args.samples_per_epoch
    assert recipe.batch == args.batch and recipe.lr == args.lr and recipe.seed == args.seed
    assert recipe.val_split == args.val_split and recipe.balance == args.balance
    assert recipe.takeover_weight == args.takeover_weight
    assert recipe.augment == (not args.no_augment)
    assert recipe.include_autonomous == args.include_autonomous
