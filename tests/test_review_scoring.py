"""Open-loop scoring and `rolle score`: the model against the human on the frames training reads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from browser_helpers import tiny_model

from rolle.cli import main
from rolle.config import Config, PreprocessConfig
from rolle.pipeline.importers import open_source
from rolle.pipeline.model import SteeringModel
from rolle.pipeline.runreader import open_run
from rolle.pipeline.runwriter import RunWriter, run_meta, write_json_atomic
from rolle.pipeline.scoring import crop_for, predict, score_run_dir
from rolle.train.synthetic import write_road_run


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    return {s: tiny_model(root / f"c{s}.onnx", steering=s) for s in (0.0, 0.25)}


def spiky_run(root: Path, run_id="spiky", modes=None) -> Path:
    """Straight ahead at 20 fps, except a hard right at frame 50 and a hard left at 120."""
    w = RunWriter.create(root, run_meta(Config(), "test"), fsync=False, run_id=run_id)
    img = np.full((48, 64, 3), 100, np.uint8)
    for i in range(200):
        steering = 0.9 if i == 50 else -0.8 if i == 120 else 0.01 * (i % 3)
        w.write(1000.0 + i / 20, img, steering, 0.3, (modes or {}).get(i, "manual"))
    w.close()
    return w.path


def exclude(run_dir: Path, ranges) -> None:
    meta = json.loads((run_dir / "run.json").read_text())
    write_json_atomic(run_dir / "run.json", {**meta, "excluded": ranges})


def steering(run_dir: Path) -> np.ndarray:
    with open_run(run_dir) as run:
        return np.array([s.steering for s in run.samples])


def cli_lines(capsys, argv) -> list[dict]:
    assert main(["score", *argv]) == 0
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


def test_rolle_score_prints_a_line_per_run_and_one_over_all(tmp_path, models, capsys):
    a = write_road_run(tmp_path, 60, seed=1, run_id="a").path
    b = write_road_run(tmp_path, 40, seed=2, run_id="b").path
    lines = cli_lines(capsys, ["--model", str(models[0.25]), str(a), str(b)])
    assert [line["run"] for line in lines] == ["a", "b", "all"]
    for line, run_dir in zip(lines, (a, b), strict=False):
        s = steering(run_dir)
        assert set(line) == {"run", "frames", "mse", "mae"}
        assert line["frames"] == len(s)
        assert line["mse"] == pytest.approx(np.mean((0.25 - s) ** 2), rel=1e-6)
        assert line["mae"] == pytest.approx(np.mean(np.abs(0.25 - s)), rel=1e-6)
    both = np.concatenate([steering(a), steering(b)])
    assert lines[2]["frames"] == 100 and lines[2]["runs"] == 2
    assert lines[2]["mse"] == pytest.approx(np.mean((0.25 - both) ** 2), rel=1e-6)


def test_rolle_score_leaves_out_excluded_and_autopilot_frames(tmp_path, models, capsys):
    run_dir = spiky_run(tmp_path, modes={i: "autonomous" for i in range(100, 130)})
    exclude(run_dir, [[40, 59]])
    s = steering(run_dir)
    counted = np.r_[0:40, 60:100, 130:200]
    line = cli_lines(capsys, ["--model", str(models[0.0]), str(run_dir)])[0]
    assert line["frames"] == len(counted)
    assert line["mse"] == pytest.approx(np.mean(s[counted] ** 2), rel=1e-6)
    with_auto = cli_lines(
        capsys, ["--model", str(models[0.0]), "--include-autonomous", str(run_dir)]
    )[0]
    assert with_auto["frames"] == len(counted) + 30


def test_rolle_score_reads_a_folder_of_runs_and_zips_alike(tmp_path, models, capsys):
    write_road_run(tmp_path, 30, seed=1, run_id="a")
    write_road_run(tmp_path, 30, seed=2, run_id="b")
    lines = cli_lines(capsys, ["--model", str(models[0.0]), str(tmp_path / "runs")])
    assert [line["run"] for line in lines] == ["a", "b", "all"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--model", "missing.onnx", "RUN"], "missing.onnx does not exist"),
        (["--model", "MODEL", "nowhere"], "nowhere: no such run folder or zip"),
    ],
)
def test_rolle_score_bad_input_is_one_line_and_exit_2(tmp_path, models, capsys, args, message):
    run_dir = write_road_run(tmp_path, 10, run_id="a").path
    args = [str(run_dir) if a == "RUN" else str(models[0.0]) if a == "MODEL" else a for a in args]
    assert main(["score", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_rolle_score_refuses_zero_threads_like_every_option(tmp_path, models, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["score", "--model", str(models[0.0]), str(tmp_path), "--threads", "0"])
    assert exit_.value.code == 2
    assert "--threads: '0' must be positive" in capsys.readouterr().err


def test_a_bad_model_file_is_one_line_and_exit_2(tmp_path, capsys):
    run_dir = write_road_run(tmp_path, 10, run_id="a").path
    (tmp_path / "bad.onnx").write_bytes(b"garbage")
    assert main(["score", "--model", str(tmp_path / "bad.onnx"), str(run_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.onnx is not a valid ONNX file" in err[0]


def test_the_page_score_predicts_every_frame_and_counts_the_kept_human_ones(tmp_path, models):
    run_dir = spiky_run(tmp_path, modes={i: "autonomous" for i in range(180, 200)})
    exclude(run_dir, [[0, 9]])
    result = score_run_dir(run_dir, models[0.0])
    assert result["frame"] == list(range(200)) and len(result["predicted"]) == 200
    assert result["frames"] == 200 - 10 - 20
    s = steering(run_dir)[10:180]
    assert result["mse"] == pytest.approx(np.mean(s**2), rel=1e-6)
    assert result["model"] == "c0.0.onnx" and result["excluded"] == [[0, 9]]


def test_the_moments_of_most_disagreement_come_first_and_lie_apart(tmp_path, models):
    result = score_run_dir(spiky_run(tmp_path), models[0.0])
    moments = result["disagreements"]
    assert [m["frame"] for m in moments[:2]] == [50, 120]
    assert moments[0] == {"frame": 50, "t": 2.5, "steering": 0.9, "predicted": 0.0, "error": 0.9}
    times = sorted(m["t"] for m in moments)
    assert all(b - a >= 2.0 for a, b in zip(times, times[1:], strict=False))
    assert 3 <= len(moments) <= 10  # a 10 s run holds at most 5 moments 2 s apart


def test_moment_times_count_from_the_runs_start_after_a_trimmed_start(tmp_path, models):
    run_dir = spiky_run(tmp_path, modes={i: "autonomous" for i in range(10, 20)})
    exclude(run_dir, [[0, 9]])  # the first kept frame that counts is frame 20, at 1.0 s
    moments = score_run_dir(run_dir, models[0.0])["disagreements"]
    assert moments[0]["frame"] == 50 and moments[0]["t"] == 2.5  # 50 / 20 fps
    assert moments[1]["frame"] == 120 and moments[1]["t"] == 6.0
    assert all(m["t"] == pytest.approx(m["frame"] / 20) for m in moments)


def test_an_excluded_moment_is_not_listed(tmp_path, models):
    run_dir = spiky_run(tmp_path)
    exclude(run_dir, [[45, 55]])
    frames = [m["frame"] for m in score_run_dir(run_dir, models[0.0])["disagreements"]]
    assert frames[0] == 120 and not any(45 <= f <= 55 for f in frames)


def test_more_workers_give_the_same_predictions(tmp_path):
    run_dir = write_road_run(tmp_path, 70, run_id="a").path
    model = SteeringModel(Path(__file__).resolve().parent.parent / "models" / "pilotnet.onnx")
    with open_source(run_dir) as run:
        one = predict(run, run.samples, model, PreprocessConfig(), workers=1)
        two = predict(run, run.samples, model, PreprocessConfig(), workers=2, batch=16)
    np.testing.assert_array_equal(one, two)


def test_the_crop_is_the_models_then_the_runs_then_the_default():
    class Trained:
        trained_preprocess = PreprocessConfig(crop_top=0.4)

    class Untrained:
        trained_preprocess = None

    recorded = {"preprocess": {"crop_top": 0.3, "crop_bottom": 0.1}}
    assert crop_for(Trained(), recorded) == PreprocessConfig(crop_top=0.4)
    assert crop_for(Untrained(), recorded) == PreprocessConfig(crop_top=0.3, crop_bottom=0.1)
    assert crop_for(Untrained(), {"preprocess": {"crop_top": "x"}}) == PreprocessConfig()
    assert crop_for(Untrained(), {}) == PreprocessConfig()
