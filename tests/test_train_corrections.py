"""Training on corrections: manual and takeover frames, takeovers weighted in the loss, counted."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

import torch  # noqa: E402

from rolle.cli import main  # noqa: E402
from rolle.config import Config, PreprocessConfig  # noqa: E402
from rolle.pipeline.runreader import open_run  # noqa: E402
from rolle.pipeline.runwriter import RunWriter, run_meta, write_json_atomic  # noqa: E402
from rolle.train.augment import NONE  # noqa: E402
from rolle.train.data import TAKEOVER_WEIGHT, Dataset, batches, load_dataset  # noqa: E402
from rolle.train.synthetic import road_frame  # noqa: E402
from rolle.train.trainer import Settings, train, weighted_mse  # noqa: E402


def corrections_run(root, run_id="c", pattern=("manual", "takeover", "autonomous"), n=60):
    """A run cycling through `pattern`: each kind's steering is recognisable (-0.5, 0.5, 0.0)."""
    label = {"manual": -0.5, "takeover": 0.5, "autonomous": 0.0}
    rng = np.random.default_rng(0)
    w = RunWriter.create(root, run_meta(Config(), "test"), fsync=False, run_id=run_id)
    for i in range(n):
        mode = pattern[(i // 5) % len(pattern)]
        s = label[mode]
        w.write(1000.0 + i / 20, road_frame(s, rng), s, 0.3, mode, predicted=0.1)
    w.close()
    return w.path


def exclude(run_dir, ranges):
    meta = json.loads((run_dir / "run.json").read_text())
    write_json_atomic(run_dir / "run.json", {**meta, "excluded": ranges})


def test_manual_and_takeover_frames_are_read_and_autonomous_ones_left_out(tmp_path):
    data = load_dataset([corrections_run(tmp_path)], PreprocessConfig())
    assert len(data) == 40
    assert set(np.round(data.steering, 3)) == {-0.5, 0.5}
    src = data.sources[0]
    assert (src["manual"], src["takeover"]) == (20, 20)
    assert (src["autonomous_used"], src["autonomous_left_out"], src["excluded"]) == (0, 20, 0)


def test_takeover_frames_carry_the_takeover_weight_and_manual_frames_one(tmp_path):
    run = corrections_run(tmp_path)
    data = load_dataset([run], PreprocessConfig())
    assert np.all(data.weights[data.steering > 0] == TAKEOVER_WEIGHT)
    assert np.all(data.weights[data.steering < 0] == 1.0)
    heavier = load_dataset([run], PreprocessConfig(), takeover_weight=5.0)
    assert set(heavier.weights.tolist()) == {1.0, 5.0}
    assert TAKEOVER_WEIGHT == 2.0


def test_include_autonomous_reads_the_autopilot_frames_at_weight_one(tmp_path):
    data = load_dataset([corrections_run(tmp_path)], PreprocessConfig(), include_autonomous=True)
    assert len(data) == 60
    assert np.all(data.weights[data.steering == 0.0] == 1.0)
    assert data.sources[0]["autonomous_used"] == 20 and data.sources[0]["autonomous_left_out"] == 0


def test_training_reads_exactly_the_kept_frames(tmp_path):
    run_dir = corrections_run(tmp_path, pattern=("manual",))
    exclude(run_dir, [[0, 9], [30, 34]])
    data = load_dataset([run_dir], PreprocessConfig())
    with open_run(run_dir) as run:
        kept = [s.timestamp for s in run.samples if not (s.frame <= 9 or 30 <= s.frame <= 34)]
    np.testing.assert_array_equal(data.timestamps, kept)
    assert data.sources[0]["excluded"] == 15 and data.sources[0]["manual"] == 45


def test_nothing_left_to_learn_says_why(tmp_path):
    auto = corrections_run(tmp_path, run_id="a", pattern=("autonomous",), n=10)
    manual = corrections_run(tmp_path, run_id="m", pattern=("manual",), n=10)
    exclude(manual, [[0, 9]])
    with pytest.raises(Exception, match="10 autopilot frames left out .*; 10 frames excluded"):
        load_dataset([auto, manual], PreprocessConfig())


def test_batches_carry_each_drawn_frames_loss_weight(tmp_path):
    data = load_dataset([corrections_run(tmp_path)], PreprocessConfig())
    drawn = list(
        batches(
            data, np.arange(len(data)), 16, 64, np.random.default_rng(0), NONE, loss_weights=True
        )
    )
    for _x, y, w in drawn:
        np.testing.assert_array_equal(w, np.where(y > 0, TAKEOVER_WEIGHT, 1.0))


def test_the_weighted_loss_weighs_each_sample_and_is_the_plain_mse_at_weight_one():
    pred = torch.tensor([0.0, 0.0, 1.0])
    y = torch.tensor([1.0, 0.5, 1.0])
    w = torch.tensor([3.0, 1.0, 2.0])
    assert float(weighted_mse(pred, y, w)) == pytest.approx((3 * 1.0 + 1 * 0.25 + 0) / 6)
    ones = torch.ones(3)
    assert float(weighted_mse(pred, y, ones)) == pytest.approx(float(torch.mean((pred - y) ** 2)))


def test_the_weights_really_move_what_the_model_learns():
    # The same picture labelled -0.2 by manual frames and +0.6 by takeover frames: a model
    # can only learn one answer, the weighted mean of the labels.
    rng = np.random.default_rng(0)
    n = 200
    picture = rng.integers(0, 255, (3, 66, 200), dtype=np.uint8)
    images = np.broadcast_to(picture, (n, 3, 66, 200)).copy()
    steering = np.where(np.arange(n) % 2 == 0, 0.6, -0.2).astype(np.float32)
    x = torch.from_numpy(picture[None].astype(np.float32))
    settings = Settings(epochs=1, samples_per_epoch=640, batch=32, lr=2e-3, augment=NONE)
    learnt = {}
    for weight in (1.0, 3.0):
        weights = np.where(steering > 0, weight, 1.0).astype(np.float32)
        data = Dataset(images, steering, np.zeros(n, np.int32), np.arange(n) / 20.0, [{}], weights)
        model = train(data, settings).model
        with torch.no_grad():
            learnt[weight] = float(model(x)[0, 0])
    assert learnt[1.0] == pytest.approx(0.2, abs=0.08)  # (0.6 - 0.2) / 2
    assert learnt[3.0] == pytest.approx(0.4, abs=0.08)  # (3 * 0.6 - 0.2) / 4


def test_a_warm_start_begins_from_the_given_weights():
    # With a learning rate of 0 nothing moves: the result is exactly where training began.
    from rolle.train.model import PilotNet

    rng = np.random.default_rng(1)
    n = 64
    images = rng.integers(0, 255, (n, 3, 66, 200), dtype=np.uint8)
    steering = rng.uniform(-0.5, 0.5, n).astype(np.float32)
    data = Dataset(images, steering, np.zeros(n, np.int32), np.arange(n) / 20.0, [{}])
    torch.manual_seed(123)
    init = PilotNet().state_dict()
    settings = Settings(epochs=1, samples_per_epoch=64, batch=32, lr=0.0, augment=NONE)
    warm = train(data, settings, init=init).model.state_dict()
    fresh = train(data, settings).model.state_dict()
    assert all(torch.equal(warm[k], init[k]) for k in init)
    assert not all(torch.equal(fresh[k], init[k]) for k in init)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    run_dir = corrections_run(root, n=150)
    exclude(run_dir, [[0, 14]])
    out = tmp_path_factory.mktemp("model") / "c.onnx"
    argv = ["train", str(run_dir), "--out", str(out), "--epochs", "1", "--samples-per-epoch", "64"]
    argv += ["--batch", "32", "--takeover-weight", "3"]
    return out, argv


def test_rolle_train_reports_every_kind_of_frame(trained, capsys):
    out, argv = trained
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "45 manual, 45 takeover (weighted 3); left out 45 autonomous, 15 excluded" in err
    report = json.loads(out.with_name("c.report.json").read_text())
    samples = report["samples"]
    assert samples["frames"] == 90
    assert (samples["manual"], samples["takeover"]) == (45, 45)
    assert (samples["autonomous_used"], samples["autonomous_left_out"]) == (0, 45)
    assert samples["excluded"] == 15
    assert report["hyperparameters"]["takeover_weight"] == 3.0
    assert report["hyperparameters"]["loss"] == "weighted MSE"
    assert report["sources"][0]["takeover"] == 45


def test_rolle_train_include_autonomous_counts_them_as_used(trained, capsys):
    out, argv = trained
    assert main([*argv, "--include-autonomous"]) == 0
    assert "45 autonomous" in capsys.readouterr().err.split(";")[0]
    samples = json.loads(out.with_name("c.report.json").read_text())["samples"]
    assert samples["frames"] == 135 and samples["autonomous_used"] == 45


@pytest.mark.parametrize("weight", ["0", "-1", "nan", "x"])
def test_a_takeover_weight_that_is_not_positive_is_refused(trained, capsys, weight):
    _out, argv = trained
    with pytest.raises(SystemExit) as exit_:
        main([*argv[:-2], "--takeover-weight", weight])
    assert exit_.value.code == 2
    assert "--takeover-weight" in capsys.readouterr().err
