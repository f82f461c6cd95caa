"""`rolle train --device`: a GPU when torch sees one, the CPU otherwise, and it says which.

This machine has no GPU; the choice is tested with torch's CUDA probe replaced, and the
CPU path end to end. What `rolle train` tells a newcomer (the CPU install command, a
warning for too little data) is tested here too.
"""

from __future__ import annotations

import json
import sys

import pytest

torch = pytest.importorskip("torch")

from rolle.cli import main  # noqa: E402
from rolle.errors import UserError  # noqa: E402
from rolle.train import cli as train_cli  # noqa: E402
from rolle.train import device as devices  # noqa: E402
from rolle.train.synthetic import write_road_run  # noqa: E402


@pytest.fixture
def cuda(monkeypatch):
    """Makes torch report a GPU, or none."""

    def set_available(available: bool) -> None:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: available)

    return set_available


def test_auto_takes_the_gpu_when_torch_sees_one(cuda):
    cuda(True)
    assert devices.pick("auto") == torch.device("cuda")


def test_auto_takes_the_cpu_without_a_gpu(cuda):
    cuda(False)
    assert devices.pick("auto") == torch.device("cpu")


def test_cpu_is_the_cpu_even_with_a_gpu(cuda):
    cuda(True)
    assert devices.pick("cpu") == torch.device("cpu")


def test_cuda_without_a_gpu_is_one_line_naming_the_fix(cuda):
    cuda(False)
    with pytest.raises(UserError) as err:
        devices.pick("cuda")
    text = str(err.value)
    assert "--device cuda" in text and torch.__version__ in text
    assert "CUDA build" in text and "\n" not in text


def test_the_cpu_line_names_the_cpu_and_its_threads():
    line = devices.describe(torch.device("cpu"))
    assert line.startswith("training on the CPU") and f"{torch.get_num_threads()} threads" in line


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    return write_road_run(tmp_path_factory.mktemp("data"), 150, seed=1, run_id="road").path


def test_training_says_the_device_and_records_it_in_the_report(small_run, tmp_path, capsys):
    out = tmp_path / "m.onnx"
    argv = ["train", str(small_run), "--out", str(out), "--epochs", "1"]
    argv += ["--samples-per-epoch", "64", "--batch", "32", "--device", "cpu"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "training on the CPU" in err
    assert json.loads(out.with_name("m.report.json").read_text())["device"] == "cpu"


@pytest.mark.skipif(
    not torch.cuda.is_available(),
    reason="no CUDA GPU here (this torch sees none): the GPU path runs where one is",
)
@pytest.mark.parametrize("outputs", ["steering", "steering,throttle"])
def test_on_a_gpu_machine_training_runs_on_cuda_and_the_model_drives_on_the_cpu(
    small_run, tmp_path, capsys, outputs
):
    out = tmp_path / "m.onnx"
    argv = ["train", str(small_run), "--out", str(out), "--epochs", "1", "--outputs", outputs]
    argv += ["--samples-per-epoch", "64", "--batch", "32", "--device", "cuda"]
    assert main(argv) == 0
    assert "training on" in capsys.readouterr().err
    assert json.loads(out.with_name("m.report.json").read_text())["device"].startswith("cuda")
    from rolle.pipeline.model import validate_model

    model = validate_model(out)  # exported from the GPU, run by onnxruntime on the CPU
    assert model.predicts_throttle == (outputs == "steering,throttle")


def test_too_little_data_is_a_warning_that_says_how_much_drives(small_run, tmp_path, capsys):
    out = tmp_path / "m.onnx"
    argv = ["train", str(small_run), "--out", str(out), "--epochs", "1"]
    argv += ["--samples-per-epoch", "64", "--batch", "32"]
    assert main(argv) == 0  # a warning, not a refusal: it still trains
    err = capsys.readouterr().err
    warning = [line for line in err.splitlines() if line.startswith("warning:")]
    assert len(warning) == 1 and "150 frames" in warning[0]
    assert f"{train_cli.FEW_FRAMES:,} frames" in warning[0]


def test_enough_data_is_no_warning(small_run, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(train_cli, "FEW_FRAMES", 150)
    argv = ["train", str(small_run), "--out", str(tmp_path / "m.onnx"), "--epochs", "1"]
    assert main([*argv, "--samples-per-epoch", "64", "--batch", "32"]) == 0
    assert "warning:" not in capsys.readouterr().err


def test_cuda_on_this_cpu_machine_stops_before_reading_the_data(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    code = main(
        ["train", str(tmp_path / "no-such-run"), "--out", str(tmp_path / "m.onnx")]
        + ["--device", "cuda"]
    )
    assert code == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith("rolle train: error: --device cuda") and "\n" not in line


def test_without_torch_the_hint_installs_the_cpu_build_first(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)
    code = main(["train", str(tmp_path), "--out", str(tmp_path / "m.onnx")])
    assert code == 2
    line = capsys.readouterr().err.strip()
    assert "\n" not in line
    cpu = line.index("install torch --index-url https://download.pytorch.org/whl/cpu")
    assert cpu < line.index("install 'rolle[train]'")  # torch first, or pip takes CUDA's
