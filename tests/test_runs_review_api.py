"""The run review API against the whole daemon: log columns, frames, exclusions, scoring jobs.

Every route answers bad input with {"error", "code"} and changes nothing on disk.
"""

from __future__ import annotations

import asyncio
import csv
import io
import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from browser_helpers import tiny_model
from conftest import next_json
from helpers import wait_until
from test_autopilot import driving_autonomously

from rolle.cli import main
from rolle.config import Config
from rolle.pipeline.runwriter import RunWriter, run_meta
from rolle.train.synthetic import write_road_run

FRAMES = 120


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Made before any daemon starts: importing onnx stalls the event loop for a moment."""
    root = tmp_path_factory.mktemp("models")
    return {
        "quarter": tiny_model(root / "quarter.onnx", steering=0.25),
        "zero": tiny_model(root / "zero.onnx", steering=0.0),
    }


def add_model(d, path: Path) -> str:
    models = d.daemon.data_dir / "models"
    models.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, models / path.name)
    return path.name


def road_run(d, run_id="road", frames=FRAMES) -> Path:
    return write_road_run(d.daemon.data_dir, frames, seed=3, run_id=run_id).path


def corrections_run(d, run_id="corr") -> Path:
    """Manual, autonomous and takeover frames; the model's prediction on the autonomous ones."""
    w = RunWriter.create(d.daemon.data_dir, run_meta(Config(), "test"), fsync=False, run_id=run_id)
    img = np.full((48, 64, 3), 120, np.uint8)
    modes = ["manual"] * 4 + ["autonomous"] * 3 + ["takeover"] * 2 + ["autonomous"]
    for i, mode in enumerate(modes):
        predicted = None if mode == "manual" else 0.1 * i
        w.write(1000.0 + i / 20, img, -0.5 + 0.1 * i, 0.3, mode, predicted=predicted)
    w.close()
    return w.path


def csv_rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "driving_log.csv", newline="") as f:
        return list(csv.DictReader(f))


async def get(d, path, **kw):
    async with d.session.get(d.url + path, headers=kw.pop("headers", d.headers), **kw) as r:
        body = await r.read()
        return r.status, r.headers, body


async def put_excluded(d, run_id, body: bytes | dict | list):
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    async with d.session.put(
        f"{d.url}/api/runs/{run_id}/excluded",
        data=data,
        headers={**d.headers, "Content-Type": "application/json"},
    ) as r:
        return r.status, await r.json()


async def post_score(d, run_id, body):
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    async with d.session.post(
        f"{d.url}/api/runs/{run_id}/score",
        data=data,
        headers={**d.headers, "Content-Type": "application/json"},
    ) as r:
        return r.status, await r.json()


async def finished_job(d, job_id, timeout=20.0) -> dict:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        status, _h, body = await get(d, f"/api/jobs/{job_id}")
        assert status == 200
        job = json.loads(body)
        assert job["state"] in ("running", "done", "error")
        assert 0.0 <= job["progress"] <= 1.0
        if job["state"] != "running":
            return job
        assert loop.time() < deadline, "score job did not finish"
        await asyncio.sleep(0.05)


# -- GET /api/runs/{id}/log --


async def test_log_gives_the_csv_as_json_columns(daemon):
    run_dir = road_run(daemon)
    status, headers, body = await get(daemon, "/api/runs/road/log")
    assert status == 200 and headers["Content-Type"].startswith("application/json")
    cols = json.loads(body)
    rows = csv_rows(run_dir)
    assert cols["frame"] == [int(r["frame"]) for r in rows]
    assert cols["timestamp"] == [float(r["timestamp"]) for r in rows]
    assert cols["steering"] == [float(r["steering"]) for r in rows]
    assert cols["throttle"] == [float(r["throttle"]) for r in rows]
    assert cols["mode"] == ["manual"] * FRAMES
    assert "predicted" not in cols  # no model ran while this run was recorded


async def test_log_carries_modes_and_predictions_where_the_run_has_them(daemon):
    corrections_run(daemon)
    cols = json.loads((await get(daemon, "/api/runs/corr/log"))[2])
    assert cols["mode"][3:9] == [
        "manual",
        "autonomous",
        "autonomous",
        "autonomous",
        "takeover",
        "takeover",
    ]
    assert cols["predicted"][0] is None and cols["predicted"][4] == pytest.approx(0.4)


async def test_log_of_a_six_column_run_has_no_predicted_column(daemon):
    run_dir = corrections_run(daemon)
    rows = (run_dir / "driving_log.csv").read_text().splitlines()
    extra = len(rows[0].split(",")) - 6  # predicted, and predicted_throttle since 8 columns
    (run_dir / "driving_log.csv").write_text(
        "\n".join(r.rsplit(",", extra)[0] for r in rows) + "\n"
    )
    cols = json.loads((await get(daemon, "/api/runs/corr/log"))[2])
    assert len(cols["frame"]) == 10 and "predicted" not in cols
    assert "predicted_throttle" not in cols


async def test_log_follows_the_file_while_it_grows(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "record", "on": True})
    run_id = (await next_json(ws, "recording"))["run"]
    seen = []
    for _ in range(2):
        await asyncio.sleep(0.8)  # past a flush interval
        seen.append(len(json.loads((await get(daemon, f"/api/runs/{run_id}/log"))[2])["frame"]))
    await ws.send_json({"type": "record", "on": False})
    await ws.close()
    assert 0 < seen[0] < seen[1]


# -- GET /api/runs/{id}/frames/{n} --


async def test_frame_is_the_recorded_jpeg_and_cacheable(daemon):
    run_dir = road_run(daemon)
    status, headers, body = await get(daemon, "/api/runs/road/frames/7")
    assert status == 200 and headers["Content-Type"] == "image/jpeg"
    assert body == (run_dir / "images" / "000007.jpg").read_bytes()
    assert "max-age" in headers["Cache-Control"]
    again = await get(
        daemon,
        "/api/runs/road/frames/7",
        headers={**daemon.headers, "If-None-Match": headers["ETag"]},
    )
    assert again[0] == 304


async def test_frame_outside_the_run_or_not_a_number_is_404(daemon):
    road_run(daemon)
    for n in (str(FRAMES), "-1", "abc", "1e3", "0x1", "7.0", "99999999999", "٣"):
        status, _h, body = await get(daemon, f"/api/runs/road/frames/{n}")
        assert status == 404 and json.loads(body)["code"] == "not_found", n


async def test_frame_whose_image_is_gone_is_404(daemon):
    run_dir = road_run(daemon)
    (run_dir / "images" / "000003.jpg").unlink()
    status, _h, body = await get(daemon, "/api/runs/road/frames/3")
    assert status == 404 and json.loads(body)["code"] == "not_found"


# -- PUT /api/runs/{id}/excluded --


async def test_exclusions_are_stored_merged_in_run_json_and_details_count_kept_frames(daemon):
    run_dir = road_run(daemon)
    before = json.loads((run_dir / "run.json").read_text())
    status, body = await put_excluded(
        daemon, "road", {"ranges": [[50, 59], [0, 9], [10, 14], [55, 70]]}
    )
    assert status == 200
    assert body["excluded"] == [[0, 14], [50, 70]]
    assert body["kept_frames"] == FRAMES - 15 - 21 and body["excluded_frames"] == 36
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["excluded"] == [[0, 14], [50, 70]]
    # The exclusions and their undo history are all that changed in run.json.
    assert meta["excluded_undo"] == [[]]
    assert {k: v for k, v in meta.items() if k not in ("excluded", "excluded_undo")} == before
    info = json.loads((await get(daemon, "/api/runs/road"))[2])
    assert info["excluded"] == [[0, 14], [50, 70]]
    assert info["kept_frames"] == FRAMES - 36 and info["frames"] == FRAMES
    assert sum(info["histogram"]["counts"]) == FRAMES - 36
    listed = json.loads((await get(daemon, "/api/runs"))[2])
    assert listed[0]["kept_frames"] == FRAMES - 36 and listed[0]["excluded_frames"] == 36
    # nothing was deleted
    assert len(list((run_dir / "images").iterdir())) == FRAMES
    assert len(csv_rows(run_dir)) == FRAMES


async def test_empty_ranges_undo_every_exclusion(daemon):
    run_dir = road_run(daemon)
    await put_excluded(daemon, "road", {"ranges": [[3, 4]]})
    status, body = await put_excluded(daemon, "road", {"ranges": []})
    assert status == 200 and body["kept_frames"] == FRAMES
    assert "excluded" not in json.loads((run_dir / "run.json").read_text())


async def test_the_zip_keeps_every_file_and_says_what_is_excluded(daemon):
    run_dir = road_run(daemon)
    await put_excluded(daemon, "road", {"ranges": [[10, 19]]})
    status, _h, body = await get(daemon, "/api/runs/road/zip")
    assert status == 200
    with zipfile.ZipFile(io.BytesIO(body)) as zf:
        names = zf.namelist()
        meta = json.loads(zf.read("road/run.json"))
    assert sum(n.startswith("road/images/") for n in names) == FRAMES
    assert meta["excluded"] == [[10, 19]]
    assert len(list((run_dir / "images").iterdir())) == FRAMES


BAD_EXCLUSIONS = [
    ({"ranges": [["a", 5]]}, "whole numbers"),
    ({"ranges": [[1.5, 5]]}, "whole numbers"),
    ({"ranges": [[True, 5]]}, "whole numbers"),
    ({"ranges": [[1, None]]}, "whole numbers"),
    ({"ranges": [[9, 3]]}, "first frame 9 comes after last frame 3"),
    ({"ranges": [[0, FRAMES]]}, "outside the run"),
    ({"ranges": [[-1, 3]]}, "outside the run"),
    ({"ranges": [[0, 1], [1, 2, 3]]}, "range 2 is not a [first, last] pair"),
    ({"ranges": [5]}, "not a [first, last] pair"),
    ({"ranges": {"0": 5}}, "must be a list"),
    ({"ranges": [[0, 1]] * 10_001}, "too many ranges"),
    ({"range": [[0, 1]]}, "needs 'ranges'"),
    ([[0, 1]], "must be a JSON object"),
    (b"{not json", "not valid JSON"),
    (b'{"ranges": [[NaN, 1]]}', "not valid JSON"),
    (b"\xff\xfe", "not valid JSON"),
]


async def test_bad_exclusions_are_400_and_change_nothing(daemon):
    run_dir = road_run(daemon)
    await put_excluded(daemon, "road", {"ranges": [[1, 2]]})
    before = (run_dir / "run.json").read_bytes()
    for body, message in BAD_EXCLUSIONS:
        status, answer = await put_excluded(daemon, "road", body)
        assert status == 400 and answer["code"] == "bad_message", body
        assert message in answer["error"], (body, answer)
        assert (run_dir / "run.json").read_bytes() == before


async def test_a_body_over_the_limit_is_413(daemon):
    road_run(daemon)
    status, answer = await put_excluded(daemon, "road", b"[" + b" " * (1024 * 1024) + b"]")
    assert status == 413 and answer["code"] == "too_large"


async def test_exclusions_while_the_run_records_are_409(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "record", "on": True})
    run_id = (await next_json(ws, "recording"))["run"]
    await asyncio.sleep(0.6)
    status, body = await put_excluded(daemon, run_id, {"ranges": [[0, 1]]})
    assert status == 409 and body["code"] == "busy"
    await ws.send_json({"type": "record", "on": False})
    await wait_until(lambda: not daemon.daemon.recorder.busy(run_id), timeout=10)
    await ws.close()
    meta = json.loads((daemon.daemon.data_dir / "runs" / run_id / "run.json").read_text())
    assert "excluded" not in meta


@pytest.mark.parametrize("run_id", ["nope", "a.b", "x%2fy"])
async def test_review_routes_of_an_unknown_run_are_404(daemon, run_id):
    add_model(daemon, Path(__file__))  # any file: the run is checked first
    for method, suffix, body in (
        ("GET", "/log", None),
        ("GET", "/frames/0", None),
        ("PUT", "/excluded", {"ranges": []}),
        ("POST", "/score", {"model": "x.onnx"}),
    ):
        async with daemon.session.request(
            method, f"{daemon.url}/api/runs/{run_id}{suffix}", json=body, headers=daemon.headers
        ) as r:
            assert r.status == 404, (method, suffix)
            assert (await r.json())["code"] == "not_found"


async def test_review_routes_need_the_token(daemon):
    road_run(daemon)
    for method, path in (
        ("GET", "/api/runs/road/log"),
        ("GET", "/api/runs/road/frames/0"),
        ("PUT", "/api/runs/road/excluded"),
        ("POST", "/api/runs/road/score"),
        ("GET", "/api/jobs/anything"),
    ):
        async with daemon.session.request(method, daemon.url + path, json={"ranges": []}) as r:
            assert r.status == 401, path
    assert "excluded" not in json.loads((daemon.daemon.data_dir / "runs/road/run.json").read_text())


# -- POST /api/runs/{id}/score and GET /api/jobs/{job} --


async def test_a_score_job_reports_progress_and_agrees_with_rolle_score(daemon, models, capsys):
    run_dir = road_run(daemon)
    name = add_model(daemon, models["quarter"])
    await put_excluded(daemon, "road", {"ranges": [[0, 29]]})
    status, body = await post_score(daemon, "road", {"model": name})
    assert status == 202
    job = await finished_job(daemon, body["job"])
    assert job["state"] == "done" and job["progress"] == 1.0, job
    result = job["result"]
    assert result["frames"] == FRAMES - 30
    assert len(result["predicted"]) == FRAMES and result["frame"] == list(range(FRAMES))
    assert result["predicted"] == pytest.approx([0.25] * FRAMES, abs=1e-6)
    kept = [float(r["steering"]) for r in csv_rows(run_dir)][30:]
    assert result["mse"] == pytest.approx(np.mean((0.25 - np.array(kept)) ** 2), rel=1e-6)
    assert result["mae"] == pytest.approx(np.mean(np.abs(0.25 - np.array(kept))), rel=1e-6)
    assert all(m["frame"] >= 30 for m in result["disagreements"])

    assert main(["score", "--model", str(models["quarter"]), str(run_dir)]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert lines[0]["frames"] == result["frames"]
    assert lines[0]["mse"] == pytest.approx(result["mse"], rel=1e-9)
    assert lines[0]["mae"] == pytest.approx(result["mae"], rel=1e-9)


async def test_scoring_counts_only_the_frames_a_person_steered(daemon, models):
    corrections_run(daemon)
    name = add_model(daemon, models["zero"])
    job = await finished_job(daemon, (await post_score(daemon, "corr", {"model": name}))[1]["job"])
    assert job["result"]["frames"] == 6  # 4 manual + 2 takeover; the autopilot's 4 left out
    assert len(job["result"]["predicted"]) == 10


async def test_the_same_score_asked_twice_while_running_is_one_job(daemon, models):
    road_run(daemon, frames=400)
    name = add_model(daemon, models["zero"])
    first = await post_score(daemon, "road", {"model": name})
    second = await post_score(daemon, "road", {"model": name})
    assert first[0] == 202 and second[1]["job"] == first[1]["job"]
    await finished_job(daemon, first[1]["job"])


async def test_a_score_with_an_unknown_model_is_404_model_not_found(daemon):
    road_run(daemon)
    for name in ("missing.onnx", "../etc/passwd", "x"):
        status, body = await post_score(daemon, "road", {"model": name})
        assert status == 404 and body["code"] == "model_not_found", name


async def test_a_bad_score_request_is_400(daemon):
    road_run(daemon)
    for body, message in (
        ({}, "needs 'model'"),
        ({"model": 3}, "needs 'model'"),
        ({"model": ""}, "needs 'model'"),
        (["m.onnx"], "must be a JSON object"),
        (b"model=m.onnx", "not valid JSON"),
    ):
        status, answer = await post_score(daemon, "road", body)
        assert status == 400 and answer["code"] == "bad_message", body
        assert message in answer["error"], body


async def test_a_model_that_fails_to_load_ends_the_job_in_error(daemon):
    road_run(daemon)
    models = daemon.daemon.data_dir / "models"
    models.mkdir(parents=True, exist_ok=True)
    (models / "broken.onnx").write_bytes(b"not a model")
    status, body = await post_score(daemon, "road", {"model": "broken.onnx"})
    assert status == 202
    job = await finished_job(daemon, body["job"])
    assert job["state"] == "error" and "broken.onnx" in job["error"]


async def test_scoring_a_run_that_records_is_409(daemon, models):
    name = add_model(daemon, models["zero"])
    ws = await daemon.ws()
    await ws.send_json({"type": "record", "on": True})
    run_id = (await next_json(ws, "recording"))["run"]
    await asyncio.sleep(0.6)
    status, body = await post_score(daemon, run_id, {"model": name})
    await ws.send_json({"type": "record", "on": False})
    await ws.close()
    assert status == 409 and body["code"] == "busy"


async def test_scoring_while_the_car_drives_autonomously_is_409_busy(daemon, models, tmp_path):
    road_run(daemon)
    name = add_model(daemon, models["zero"])
    async with driving_autonomously(daemon, tmp_path, steering=0.1):
        status, body = await post_score(daemon, "road", {"model": name})
    assert status == 409 and body["code"] == "busy" and "autonomous" in body["error"]
    assert (await post_score(daemon, "road", {"model": name}))[0] == 202  # manual again


async def test_an_unknown_job_is_404(daemon):
    status, _h, body = await get(daemon, "/api/jobs/0123456789ab")
    assert status == 404 and json.loads(body)["code"] == "not_found"


async def test_exclusions_over_an_unreadable_run_json_are_refused_and_it_is_left_alone(daemon):
    run_dir = road_run(daemon)
    (run_dir / "run.json").write_text('{"id": "road", "frames": 12')  # cut off mid-rewrite
    status, body = await put_excluded(daemon, "road", {"ranges": [[0, 1]]})
    assert status == 507 and body["code"] == "storage" and "run.json" in body["error"]
    assert (run_dir / "run.json").read_text() == '{"id": "road", "frames": 12'


async def test_a_run_with_two_bad_stretches_is_found_curated_and_retrained_on_its_kept_frames(
    daemon, models, capsys
):
    """The issue's whole story: record, find the bad stretches, exclude them, train on the rest."""
    from test_recording import record_while_driving

    pytest.importorskip("torch")
    from rolle.config import PreprocessConfig
    from rolle.train.data import load_dataset

    good, bad = (0.1, 0.2), (-1.0, 0.2)
    # two half-second stretches at full left lock, 2.5 s apart
    commands = [good, bad, *[good] * 5, bad, good]
    run_id = await record_while_driving(daemon, commands, per_command_s=0.5)
    run_dir = daemon.daemon.data_dir / "runs" / run_id
    files_before = sorted(p.name for p in (run_dir / "images").iterdir())
    name = add_model(daemon, models["zero"])
    job = await finished_job(daemon, (await post_score(daemon, run_id, {"model": name}))[1]["job"])
    moments = [m["frame"] for m in job["result"]["disagreements"][:2]]

    # The curves show two stretches at full left lock; the model's worst moments lie in them.
    cols = json.loads((await get(daemon, f"/api/runs/{run_id}/log"))[2])
    stretches, start = [], None
    for f, s in zip(cols["frame"], cols["steering"], strict=True):
        if s == -1.0 and start is None:
            start = f
        elif s != -1.0 and start is not None:
            stretches.append([start, f - 1])
            start = None
    assert len(stretches) == 2
    assert all(any(a <= m <= b for a, b in stretches) for m in moments)

    status, body = await put_excluded(daemon, run_id, {"ranges": stretches})
    assert status == 200
    data = load_dataset([run_dir], PreprocessConfig())
    assert len(data) == body["kept_frames"] and not np.any(data.steering == -1.0)

    rescored = await finished_job(
        daemon, (await post_score(daemon, run_id, {"model": name}))[1]["job"]
    )
    assert main(["score", "--model", str(models["zero"]), str(run_dir)]) == 0
    cli = json.loads(capsys.readouterr().out.splitlines()[0])
    assert cli["frames"] == rescored["result"]["frames"] == body["kept_frames"]
    assert cli["mse"] == pytest.approx(rescored["result"]["mse"], rel=1e-9)
    assert sorted(p.name for p in (run_dir / "images").iterdir()) == files_before
    assert len(csv_rows(run_dir)) == len(files_before)


async def test_the_log_is_gzipped_for_clients_that_take_it_and_plain_for_others(daemon):
    road_run(daemon)
    plain = await get(
        daemon, "/api/runs/road/log", headers={**daemon.headers, "Accept-Encoding": "identity"}
    )
    packed = await get(
        daemon, "/api/runs/road/log", headers={**daemon.headers, "Accept-Encoding": "gzip"}
    )
    assert "Content-Encoding" not in plain[1] and packed[1]["Content-Encoding"] == "gzip"
    assert json.loads(packed[2]) == json.loads(plain[2])  # the client unpacked it
    assert int(packed[1]["Content-Length"]) < len(plain[2]) / 2


# -- undo, kept with the run --


async def post_undo(d, run_id):
    async with d.session.post(f"{d.url}/api/runs/{run_id}/excluded/undo", headers=d.headers) as r:
        return r.status, await r.json()


async def test_undo_steps_back_through_the_changes_kept_in_run_json(daemon):
    run_dir = road_run(daemon)
    assert (await put_excluded(daemon, "road", {"ranges": [[0, 9]]}))[1]["undo"] == 1
    assert (await put_excluded(daemon, "road", {"ranges": [[0, 9], [50, 59]]}))[1]["undo"] == 2
    # The history is the run's, not a page's: the details of the run say how far Undo goes.
    info = json.loads((await get(daemon, "/api/runs/road"))[2])
    assert info["undo"] == 2
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["excluded_undo"] == [[], [[0, 9]]]

    status, body = await post_undo(daemon, "road")
    assert status == 200 and body["excluded"] == [[0, 9]] and body["undo"] == 1
    assert body["kept_frames"] == FRAMES - 10
    status, body = await post_undo(daemon, "road")
    assert status == 200 and body["excluded"] == [] and body["undo"] == 0
    meta = json.loads((run_dir / "run.json").read_text())
    assert "excluded" not in meta and "excluded_undo" not in meta

    before = (run_dir / "run.json").read_bytes()
    status, body = await post_undo(daemon, "road")
    assert status == 409 and body["code"] == "nothing_to_undo"
    assert (run_dir / "run.json").read_bytes() == before


async def test_the_same_exclusions_again_are_no_step_to_undo(daemon):
    road_run(daemon)
    await put_excluded(daemon, "road", {"ranges": [[5, 9]]})
    status, body = await put_excluded(daemon, "road", {"ranges": [[5, 7], [8, 9]]})
    assert status == 200 and body["undo"] == 1


async def test_a_run_from_before_the_undo_history_keeps_working(daemon):
    run_dir = road_run(daemon)
    meta = json.loads((run_dir / "run.json").read_text())
    meta["excluded"] = [[3, 4]]  # curated by an older RollE: no excluded_undo
    (run_dir / "run.json").write_text(json.dumps(meta))
    info = json.loads((await get(daemon, "/api/runs/road"))[2])
    assert info["undo"] == 0 and info["excluded"] == [[3, 4]]
    assert (await post_undo(daemon, "road"))[0] == 409
    status, body = await put_excluded(daemon, "road", {"ranges": []})
    assert status == 200 and body["undo"] == 1
    assert (await post_undo(daemon, "road"))[1]["excluded"] == [[3, 4]]


async def test_a_damaged_undo_history_is_skipped_not_trusted(daemon):
    run_dir = road_run(daemon)
    meta = json.loads((run_dir / "run.json").read_text())
    meta["excluded_undo"] = [[[1, 2]], "junk", [[9, 3]], [[7, 8]]]
    (run_dir / "run.json").write_text(json.dumps(meta))
    info = json.loads((await get(daemon, "/api/runs/road"))[2])
    assert info["undo"] == 2
    assert (await post_undo(daemon, "road"))[1]["excluded"] == [[7, 8]]
    assert (await post_undo(daemon, "road"))[1]["excluded"] == [[1, 2]]


async def test_undo_while_the_run_records_is_409(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "record", "on": True})
    run_id = (await next_json(ws, "recording"))["run"]
    await asyncio.sleep(0.3)
    status, body = await post_undo(daemon, run_id)
    assert status == 409 and body["code"] == "busy"
    await ws.send_json({"type": "record", "on": False})
    await wait_until(lambda: not daemon.daemon.recorder.busy(run_id), timeout=10)
    await ws.close()


def test_the_undo_history_is_bounded(tmp_path):
    from rolle.pipeline import review

    write_road_run(tmp_path, FRAMES, seed=3, run_id="road")
    log = review.build_log(tmp_path / "runs" / "road")
    for i in range(review.MAX_UNDO + 20):
        answer = review.set_excluded(tmp_path, "road", log, [[i % FRAMES, i % FRAMES]])
    assert answer["undo"] == review.MAX_UNDO
    meta = json.loads((tmp_path / "runs" / "road" / "run.json").read_text())
    assert len(meta["excluded_undo"]) == review.MAX_UNDO
    assert meta["excluded_undo"][-1] == [[review.MAX_UNDO + 18] * 2]
