"""`rolle train` end to end: runs in, a loadable model and its report out; bad input, one line."""

from __future__ import annotations

import json
import sys
import zipfile

import cv2
import numpy as np
import pytest

pytest.importorskip("torch")

from rolle.cli import main  # noqa: E402
from rolle.config import PreprocessConfig  # noqa: E402
from rolle.pipeline.model import validate_model  # noqa: E402
from rolle.train.data import load_dataset  # noqa: E402
from rolle.train.synthetic import write_road_run  # noqa: E402
from rolle.train.trainer import Settings, train  # noqa: E402


@pytest.fixture(scope="module")
def road_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    return [write_road_run(root, 150, seed=i, run_id=f"road-{i}").path for i in range(2)]


@pytest.fixture(scope="module")
def trained(road_runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "tiny.onnx"
    argv = ["train", *map(str, road_runs), "--out", str(out), "--epochs", "1"]
    argv += ["--samples-per-epoch", "256", "--batch", "32", "--seed", "3", "--balance"]
    assert main(argv) == 0
    return out


def test_tiny_training_writes_a_model_the_car_can_load(trained):
    model = validate_model(trained)
    assert -1.0 <= model.predict(np.full((3, 66, 200), 100.0, np.float32)) <= 1.0


def test_tiny_training_writes_the_report_of_the_contract(trained):
    report = json.loads(trained.with_name("tiny.report.json").read_text())
    assert report["epochs"] == 1 and report["seed"] == 3
    assert len(report["train_mse"]) == len(report["val_mse"]) == 1
    assert report["parameters"] == 252_219
    samples = report["samples"]
    assert samples["frames"] == 300 and samples["augmented_total"] == 256
    assert samples["train_frames"] > 0 and samples["val_frames"] > 0
    assert samples["train_frames"] + samples["val_frames"] <= 300
    hist = report["steering_histogram"]
    assert len(hist["edges"]) == len(hist["before"]) + 1 == len(hist["after"]) + 1
    assert sum(hist["before"]) == samples["train_frames"] and sum(hist["after"]) == 256
    assert [s["id"] for s in report["sources"]] == ["road-0", "road-1"]
    assert report["hyperparameters"]["balance"] is True


def test_tiny_training_draws_both_plots(trained):
    for name in ("tiny.loss.png", "tiny.hist.png"):
        img = cv2.imread(str(trained.with_name(name)))
        assert img is not None and img.shape[0] > 100 and img.std() > 5


def test_the_same_seed_trains_the_same_model(road_runs):
    data = load_dataset(road_runs, PreprocessConfig())
    settings = Settings(epochs=2, samples_per_epoch=64, batch=32, seed=11)
    a, b = train(data, settings), train(data, settings)
    assert a.train_mse == b.train_mse and a.val_mse == b.val_mse
    c = train(data, Settings(epochs=2, samples_per_epoch=64, batch=32, seed=12))
    assert c.train_mse != a.train_mse


def _error_line(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0]
    return err[0]


def test_an_empty_run_is_one_clear_line(tmp_path, capsys):
    run = tmp_path / "empty"
    run.mkdir()
    (run / "driving_log.csv").write_text("frame,timestamp,image,steering,throttle,mode\n")
    line = _error_line(capsys, ["train", str(run), "--out", str(tmp_path / "m.onnx")])
    assert "the run has no frames" in line


def test_missing_images_are_one_clear_line(tmp_path, capsys):
    w = write_road_run(tmp_path, 12, run_id="r")
    (w.path / "images" / "000003.jpg").unlink()
    line = _error_line(capsys, ["train", str(w.path), "--out", str(tmp_path / "m.onnx")])
    assert "frame 3: image images/000003.jpg is missing" in line


def test_a_wrong_csv_header_is_one_clear_line(tmp_path, capsys):
    w = write_road_run(tmp_path, 12, run_id="r")
    log = w.path / "driving_log.csv"
    log.write_text(log.read_text().replace("frame,timestamp,", "index,time,", 1))
    line = _error_line(capsys, ["train", str(w.path), "--out", str(tmp_path / "m.onnx")])
    assert (
        "header is 'index,time,image,steering,throttle,mode,predicted,predicted_throttle'" in line
    )


def test_nan_steering_is_one_clear_line(tmp_path, capsys):
    w = write_road_run(tmp_path, 12, run_id="r")
    log = w.path / "driving_log.csv"
    lines = log.read_text().splitlines()
    parts = lines[5].split(",")
    parts[3] = "nan"
    lines[5] = ",".join(parts)
    log.write_text("\n".join(lines) + "\n")
    line = _error_line(capsys, ["train", str(w.path), "--out", str(tmp_path / "m.onnx")])
    assert "line 6: steering is nan, not a finite number" in line


def test_a_corrupt_zip_is_one_clear_line(tmp_path, capsys):
    bad = tmp_path / "run.zip"
    bad.write_bytes(b"PK\x03\x04 this download was cut short")
    line = _error_line(capsys, ["train", str(bad), "--out", str(tmp_path / "m.onnx")])
    assert "not a readable zip" in line


def test_a_zip_with_a_damaged_image_is_one_clear_line(tmp_path, capsys):
    w = write_road_run(tmp_path, 12, run_id="r")
    zpath = tmp_path / "r.zip"
    with zipfile.ZipFile(zpath, "w") as zf:
        for f in sorted(p for p in w.path.rglob("*") if p.is_file()):
            data = f.read_bytes()
            if f.name == "000002.jpg":
                data = b"not a jpeg"
            zf.writestr(f.relative_to(w.path.parent).as_posix(), data)
    line = _error_line(capsys, ["train", str(zpath), "--out", str(tmp_path / "m.onnx")])
    assert "frame 2: images/000002.jpg is not a readable JPEG" in line


def test_an_out_path_that_is_not_onnx_is_refused(tmp_path, capsys, road_runs):
    line = _error_line(capsys, ["train", str(road_runs[0]), "--out", str(tmp_path / "m.pt")])
    assert "must end in .onnx" in line


def test_without_torch_the_error_says_how_to_install_it(tmp_path, capsys, monkeypatch, road_runs):
    monkeypatch.setitem(sys.modules, "torch", None)
    line = _error_line(capsys, ["train", str(road_runs[0]), "--out", str(tmp_path / "m.onnx")])
    assert "pip install 'rolle[train]'" in line
