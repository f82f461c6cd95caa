"""On the car, a laptop trains: `[trainer] url` and `token` name another RollE daemon.

The car (in-process, without PyTorch: training_jobs.trainer_available is False) streams
its runs to the trainer (`rolle serve` in a subprocess, which has PyTorch), follows the
trainer's job in its own and keeps the model as an upload. The trainer's side alone
(receiving runs, handing out models) is tested against the in-process daemon.
"""

from __future__ import annotations

import asyncio
import io
import json
import signal
import subprocess
import sys
import zipfile

import pytest
from helpers import TICK, steer_us, throttle_us, wait_until

from rolle import training_jobs
from rolle.car import codes
from rolle.config import ConfigError, loads
from rolle.pipeline.runstore import iter_zip
from rolle.train.synthetic import write_road_run


async def _put_run(d, run_id: str, data: bytes, digest: str | None = None, headers=None):
    params = {"digest": digest} if digest else {}
    async with d.session.put(
        f"{d.url}/api/runs/{run_id}", data=data, params=params, headers=headers or d.headers
    ) as r:
        return r.status, await r.json()


async def _digest(d, run_id: str) -> tuple[int, dict]:
    async with d.session.get(f"{d.url}/api/runs/{run_id}/digest", headers=d.headers) as r:
        return r.status, await r.json()


def _runs_on_disk(d) -> list[str]:
    return sorted(p.name for p in (d.daemon.data_dir / "runs").iterdir())


# -- the trainer's side: runs received once, refused when unreadable, models handed out --


async def test_a_run_sent_twice_is_kept_once_and_a_changed_one_replaces_it(daemon, tmp_path):
    source = write_road_run(tmp_path / "car", 40, seed=1, run_id="road-a")
    data = b"".join(iter_zip(source.path))
    status, body = await _put_run(daemon, "road-a", data)
    assert (status, body) == (201, {"run": "road-a", "stored": True})
    status, first = await _digest(daemon, "road-a")
    assert status == 200 and len(first["digest"]) == 64
    status, body = await _put_run(daemon, "road-a", data, digest=first["digest"])
    assert (status, body["stored"]) == (200, False)
    assert _runs_on_disk(daemon) == ["road-a"]
    changed = write_road_run(tmp_path / "car2", 30, seed=2, run_id="road-a")
    data2 = b"".join(iter_zip(changed.path))
    status, body = await _put_run(daemon, "road-a", data2)
    assert (status, body["stored"]) == (201, True)
    runs = {r["id"]: r for r in await daemon.car.list_runs()}
    assert list(runs) == ["road-a"] and runs["road-a"]["frames"] == 30
    assert _runs_on_disk(daemon) == ["road-a"]  # no staging left beside it


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


@pytest.mark.parametrize(
    "data, says",
    [
        (b"not a zip at all", "not a readable zip"),
        (_zip({"road-b/../../evil.py": b"x"}), "not a file a run has"),
        (_zip({"other/driving_log.csv": b"x"}), "not in run road-b"),
        (_zip({"road-b/driving_log.csv": b"frame,steering\n"}), "cannot be read"),
    ],
)
async def test_a_run_the_trainer_cannot_read_is_refused_with_bad_run_and_nothing_kept(
    daemon, data, says
):
    status, body = await _put_run(daemon, "road-b", data)
    assert status == 422 and body["code"] == codes.BAD_RUN and says in body["error"]
    assert "\n" not in body["error"]
    assert not (daemon.daemon.data_dir / "runs").exists() or _runs_on_disk(daemon) == []


async def test_a_run_whose_content_is_not_its_digest_is_refused(daemon, tmp_path):
    source = write_road_run(tmp_path / "car", 20, seed=1, run_id="road-c")
    data = b"".join(iter_zip(source.path))
    status, body = await _put_run(daemon, "road-c", data, digest="0" * 64)
    assert status == 422 and body["code"] == codes.BAD_RUN and "digest" in body["error"]
    assert _runs_on_disk(daemon) == []


async def test_the_trainer_takes_runs_only_with_its_own_token(daemon, tmp_path):
    source = write_road_run(tmp_path / "car", 20, seed=1, run_id="road-d")
    data = b"".join(iter_zip(source.path))
    status, body = await _put_run(
        daemon, "road-d", data, headers={"Authorization": "Bearer not-the-token"}
    )
    assert status == 401 and body["code"] == codes.UNAUTHORIZED
    async with daemon.session.get(
        f"{daemon.url}/api/models/pilotnet.onnx/file",
        headers={"Authorization": "Bearer not-the-token"},
    ) as r:
        assert r.status == 401
    assert not (daemon.daemon.data_dir / "runs").exists() or _runs_on_disk(daemon) == []


async def test_a_models_file_is_handed_out_byte_for_byte(daemon):
    async with daemon.session.get(
        f"{daemon.url}/api/models/pilotnet.onnx/file", headers=daemon.headers
    ) as r:
        assert r.status == 200
        data = await r.read()
    assert data == daemon.car.model_path("pilotnet.onnx").read_bytes()
    async with daemon.session.get(
        f"{daemon.url}/api/models/nope.onnx/file", headers=daemon.headers
    ) as r:
        assert r.status == 404 and (await r.json())["code"] == codes.MODEL_NOT_FOUND


# -- config --


@pytest.mark.parametrize(
    "url", ["laptop:8080", "ftp://laptop", "http://", "http://laptop:99999", "http://u:p@laptop"]
)
def test_a_bad_trainer_url_is_a_one_line_config_error(url):
    with pytest.raises(ConfigError) as e:
        loads(f'[trainer]\nurl = "{url}"\ntoken = "0123456789"\n')
    assert "trainer.url" in str(e.value) and "\n" not in str(e.value)


def test_a_trainer_url_without_its_token_is_a_config_error():
    with pytest.raises(ConfigError, match="trainer.token"):
        loads('[trainer]\nurl = "http://laptop:8080"\n')
    cfg = loads('[trainer]\nurl = "http://laptop:8080/"\ntoken = "0123456789"\n')
    assert cfg.trainer.base() == "http://laptop:8080"


# -- two daemons: the car without PyTorch, the trainer with it --


async def _train(car, body) -> tuple[int, dict]:
    async with car.session.post(
        f"{car.url}/api/train", data=json.dumps(body), headers=car.headers
    ) as r:
        return r.status, await r.json()


async def _job(car, job: str) -> dict:
    async with car.session.get(f"{car.url}/api/jobs/{job}", headers=car.headers) as r:
        assert r.status == 200
        return await r.json()


async def _until(car, job: str, done, timeout: float = 180.0) -> dict:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not done(body := await _job(car, job)):
        assert loop.time() < deadline, body
        await asyncio.sleep(0.1)
    return body


TINY = {"epochs": 1, "samples_per_epoch": 256, "batch": 32, "evaluate": False}


async def test_a_car_without_pytorch_trains_on_its_trainer_and_keeps_the_model(
    start_daemon, trainer, monkeypatch
):
    monkeypatch.setattr(training_jobs, "trainer_available", lambda: False)
    url, token = trainer.started()
    async with start_daemon(trainer={"url": url, "token": token}) as car:
        run = write_road_run(car.daemon.data_dir, 300, seed=3, run_id="road-car")
        async with car.session.get(f"{car.url}/api/train", headers=car.headers) as r:
            info = await r.json()
        assert info["available"] is True and info["trainer"] == url
        status, body = await _train(car, {"runs": [run.id], **TINY})
        assert status == 202, body
        seen = []

        def finished(b):
            seen.append(b)
            return b["state"] != "running"

        done = await _until(car, body["job"], finished)
        assert done["state"] == "done", done
        # The car's job showed the trainer's progress while it ran.
        assert any(b.get("stage") == "sending" for b in seen)
        assert done["epoch"] == 1 and done["loss"] > 0 and done["val_loss"] > 0
        assert done["samples_per_s"] > 0 and done["device"] == "cpu" and done["history"]
        assert done["sent_runs"] == ["road-car"] and done["trainer"] == url
        name = done["result"]["model"]
        models = {m["name"]: m for m in await car.car.list_models()}
        assert models[name]["validation"]["ok"] is True
        card = models[name]["card"]
        assert card["trainer"] == url and card["runs"][0]["id"] == "road-car"
        assert card["runs"][0]["frames"] == 300 and card["recipe"]["epochs"] == 1
        async with car.session.post(
            f"{car.url}/api/models/{name}/activate", headers=car.headers
        ) as r:
            assert r.status == 200, await r.text()
        assert (await car.status())["model"] == name

        # The same run again: the trainer has it with this content, so nothing is sent.
        status, body = await _train(car, {"runs": [run.id], **TINY})
        assert status == 202, body
        again = await _until(car, body["job"], lambda b: b["state"] != "running")
        assert again["state"] == "done" and again["sent_runs"] == []


async def test_a_trainer_killed_mid_job_is_a_clear_error_and_the_car_drives_on(
    start_daemon, trainer, monkeypatch
):
    monkeypatch.setattr(training_jobs, "trainer_available", lambda: False)
    url, token = trainer.started()
    async with start_daemon(trainer={"url": url, "token": token}) as car:
        run = write_road_run(car.daemon.data_dir, 300, seed=3, run_id="road-kill")
        status, body = await _train(car, {"runs": [run.id], "epochs": 50, "batch": 32})
        assert status == 202, body
        await _until(
            car, body["job"], lambda b: b.get("stage") == "training" or b["state"] != "running"
        )
        trainer.proc.send_signal(signal.SIGKILL)
        trainer.proc.wait(10)
        done = await _until(car, body["job"], lambda b: b["state"] != "running", timeout=60)
        assert done["state"] == "error" and done["code"] == codes.TRAINER_LOST
        assert url in done["error"] and "\n" not in done["error"]
        assert [m for m in await car.car.list_models() if m["name"].startswith("trained-")] == []
        ws = await car.ws()
        await ws.send_json({"type": "drive", "steering": -1.0, "throttle": 1.0})
        await wait_until(lambda: abs(steer_us(car) - 1200) < TICK)
        assert throttle_us(car) == pytest.approx(1750, abs=TICK)
        await ws.close()


async def test_a_trainer_that_is_not_there_fails_the_job_with_trainer_lost(
    start_daemon, monkeypatch
):
    monkeypatch.setattr(training_jobs, "trainer_available", lambda: False)
    async with start_daemon(trainer={"url": "http://127.0.0.1:9", "token": "0123456789"}) as car:
        run = write_road_run(car.daemon.data_dir, 30, seed=3, run_id="road-x")
        status, body = await _train(car, {"runs": [run.id], **TINY})
        assert status == 202, body
        done = await _until(car, body["job"], lambda b: b["state"] != "running", timeout=30)
        assert done["state"] == "error" and done["code"] == codes.TRAINER_LOST
        assert "127.0.0.1:9" in done["error"]


async def test_a_trainer_that_refuses_the_cars_token_fails_the_job_with_its_code(
    start_daemon, daemon, monkeypatch, tmp_path
):
    monkeypatch.setattr(training_jobs, "trainer_available", lambda: False)
    async with start_daemon(
        record={"data_dir": str(tmp_path / "car")},
        trainer={"url": daemon.url, "token": "wrong-token-0000"},
    ) as car:
        run = write_road_run(car.daemon.data_dir, 30, seed=3, run_id="road-y")
        status, body = await _train(car, {"runs": [run.id], **TINY})
        assert status == 202, body
        done = await _until(car, body["job"], lambda b: b["state"] != "running", timeout=30)
        assert done["state"] == "error" and done["code"] == codes.TRAINER_FAILED
        assert codes.UNAUTHORIZED in done["error"]
    assert not (daemon.daemon.data_dir / "runs").exists()


def test_the_cars_side_of_a_remote_training_needs_no_pytorch():
    # A Pi has no PyTorch: checking a request and starting a remote job must not import it.
    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['onnx'] = None\n"
        "from rolle import remote_training, training_jobs\n"
        "assert not training_jobs.trainer_available()\n"
        "print(training_jobs.parse_recipe({'runs': ['a'], 'epochs': 1})[1].epochs)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "1", out.stderr


async def test_what_a_cut_off_transfer_left_is_removed_at_the_next_start(start_daemon, tmp_path):
    runs = tmp_path / "data" / "runs"
    (runs / ".incoming-abc").mkdir(parents=True)
    (runs / ".incoming-abc" / "x.jpg").write_bytes(b"half")
    (runs / ".incoming-def.zip").write_bytes(b"half a zip")
    write_road_run(tmp_path / "data", 10, seed=1, run_id="kept")
    async with start_daemon() as d:
        assert _runs_on_disk(d) == ["kept"]
