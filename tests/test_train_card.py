"""`rolle train` writes a model card beside its ONNX and, with --progress, JSON progress lines."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("torch")

from rolle.cli import main  # noqa: E402
from rolle.train.feed import read_new  # noqa: E402
from rolle.train.synthetic import write_road_run  # noqa: E402


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    runs = [write_road_run(root, 120, seed=i, run_id=f"road-{i}").path for i in range(2)]
    out = tmp_path_factory.mktemp("model") / "carded.onnx"
    progress = out.with_name("progress.jsonl")
    argv = ["train", *map(str, runs), "--out", str(out), "--epochs", "2", "--no-augment"]
    argv += ["--samples-per-epoch", "96", "--batch", "32", "--progress", str(progress)]
    assert main(argv) == 0
    return out, progress


def test_rolle_train_writes_the_card_beside_the_model(trained):
    out, _progress = trained
    card = json.loads(out.with_name("carded.card.json").read_text())
    assert card["source"] == "trained" and card["created"]
    assert [r["id"] for r in card["runs"]] == ["road-0", "road-1"]
    assert [r["frames"] for r in card["runs"]] == [120, 120]
    assert card["frames"]["total"] == 240
    assert card["frames"]["train"] + card["frames"]["val"] <= 240
    recipe = card["recipe"]
    assert recipe["epochs"] == 2 and recipe["samples_per_epoch"] == 96
    assert recipe["augment"] is False and recipe["batch"] == 32
    assert card["val_loss"] == min(card["val_losses"]) and len(card["train_losses"]) == 2
    assert card["outputs"] == ["steering"] and card["bytes"] == out.stat().st_size
    assert card["trained_on"]["device"] == "cpu" and card["trained_on"]["host"]


def test_progress_lines_name_epochs_losses_rate_and_the_end(trained):
    out, progress = trained
    lines, offset = read_new(progress, 0)
    assert offset == progress.stat().st_size
    epochs = [ln for ln in lines if ln["stage"] == "epoch"]
    assert [ln["epoch"] for ln in epochs] == [1, 2]
    assert all(ln["val_loss"] > 0 and ln["samples_per_s"] > 0 for ln in epochs)
    assert epochs[-1]["progress"] == 1.0 and epochs[-1]["eta_s"] == 0
    assert epochs[0]["batches"] == 3 and epochs[0]["device"] == "cpu"
    assert lines[-1] == {"stage": "done", "model": out.name, "card": "carded.card.json"}


def test_a_half_written_progress_line_is_left_for_the_next_read(tmp_path):
    path = tmp_path / "p.jsonl"
    path.write_bytes(b'{"stage": "epoch", "epoch": 1}\n{"stage": "ep')
    lines, offset = read_new(path, 0)
    assert lines == [{"stage": "epoch", "epoch": 1}] and offset == 31
    with open(path, "ab") as f:
        f.write(b'och", "epoch": 2}\n')
    assert read_new(path, offset)[0] == [{"stage": "epoch", "epoch": 2}]
