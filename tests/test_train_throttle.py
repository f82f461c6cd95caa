"""Issue 21, item 2: `rolle train --outputs steering,throttle` learns the recorded throttle."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from rolle.cli import main  # noqa: E402
from rolle.config import PreprocessConfig  # noqa: E402
from rolle.pipeline.model import validate_model  # noqa: E402
from rolle.train.data import load_dataset, smooth_throttle  # noqa: E402
from rolle.train.export import read_weights, reexport  # noqa: E402
from rolle.train.synthetic import write_road_run  # noqa: E402


@pytest.fixture(scope="module")
def varying_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    return [
        write_road_run(root, 150, seed=i, run_id=f"fast-{i}", varying_throttle=True).path
        for i in range(2)
    ]


@pytest.fixture(scope="module")
def two_output_model(varying_runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "both.onnx"
    argv = ["train", *map(str, varying_runs), "--out", str(out), "--epochs", "1"]
    argv += ["--samples-per-epoch", "256", "--batch", "32", "--seed", "3"]
    argv += ["--outputs", "steering,throttle", "--throttle-smooth-s", "0"]
    assert main(argv) == 0
    return out


def test_training_on_varying_throttle_writes_a_model_the_car_takes_as_two_outputs(
    two_output_model,
):
    model = validate_model(two_output_model)
    assert model.outputs == ("steering", "throttle")
    assert model.metadata["rolle.outputs"] == "steering,throttle"
    steer, thr = model.predict_both(np.full((3, 66, 200), 100.0, np.float32))
    assert -1.0 <= steer <= 1.0 and -1.0 <= thr <= 1.0


def test_the_report_says_what_was_learned_and_the_throttle_error(two_output_model):
    report = json.loads(two_output_model.with_name("both.report.json").read_text())
    assert report["outputs"] == "steering,throttle"
    assert report["hyperparameters"]["throttle_weight"] == 0.5
    assert len(report["val_throttle_mse"]) == 1 and report["val_throttle_mse"][0] >= 0
    assert report["parameters"] == 252_230


def test_a_two_output_model_reexports_with_its_weights_and_outputs(two_output_model, tmp_path):
    assert read_weights(two_output_model)["head.7.bias"].shape == (2,)
    assert reexport(two_output_model, tmp_path / "again.onnx") <= 1e-4
    assert validate_model(tmp_path / "again.onnx").outputs == ("steering", "throttle")


def test_the_dataset_carries_the_recorded_throttle_of_each_frame(varying_runs):
    data = load_dataset(varying_runs, PreprocessConfig(), throttle_smooth_s=0.0)
    np.testing.assert_allclose(data.throttle, 0.8 - 0.6 * np.abs(data.steering), atol=1e-5)
    assert data.throttle.std() > 0.05  # it varies with the road


def test_a_steering_only_training_still_writes_a_steering_only_model(varying_runs, tmp_path):
    out = tmp_path / "steer.onnx"
    argv = ["train", *map(str, varying_runs), "--out", str(out), "--epochs", "1"]
    argv += ["--samples-per-epoch", "128", "--batch", "32"]
    assert main(argv) == 0
    model = validate_model(out)
    assert model.outputs == ("steering",) and "rolle.outputs" not in model.metadata


def test_a_persons_trigger_throttle_is_smoothed_towards_the_speed_it_averages_to():
    # A thumb on a trigger: full and nothing, flicked about every 0.15 s, averaging 0.5.
    t = np.arange(0, 20, 0.05)
    rng = np.random.default_rng(0)
    raw = np.where((np.floor(t / 0.15) + rng.integers(0, 2, len(t))) % 2 == 0, 1.0, 0.0)
    smooth = smooth_throttle(t, raw, 0.5)
    assert np.abs(raw - 0.5).mean() > 0.45
    assert np.abs(smooth - 0.5).mean() < 0.15  # the noise a model cannot learn is mostly gone
    # a real change of speed survives: a braking step stays where it was (centred window)
    step = np.where(t < 10, 0.8, 0.2)
    out = smooth_throttle(t, step, 0.5)
    assert out[t < 9.7].min() == pytest.approx(0.8) and out[t > 10.3].max() == pytest.approx(0.2)
    assert smooth_throttle(t, raw, 0.0) == pytest.approx(raw)
