"""The car's steering model wrapper: onnxruntime only, shapes checked, bad answers refused."""

from __future__ import annotations

import math
import sys

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from rolle.config import PreprocessConfig
from rolle.pipeline.model import ModelError, SteeringModel, autopilot_steering, validate_model
from rolle.pipeline.preprocess import preprocess


def _mean_model(path, in_shape=("N", 3, 66, 200), out_shape=("N", 1), add=0.0, scale=1.0 / 255):
    """A tiny ONNX model: steering = mean(x) * scale + add, shaped [N, 1]."""
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, list(in_shape))
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, list(out_shape))
    width = out_shape[1] if isinstance(out_shape[1], int) else 1
    nodes = [
        helper.make_node("ReduceMean", ["x"], ["m"], axes=[1, 2, 3], keepdims=0),
        helper.make_node("Mul", ["m", "scale"], ["s"]),
        helper.make_node("Add", ["s", "add"], ["a"]),
        helper.make_node("Unsqueeze", ["a", "one"], ["u"]),
        helper.make_node("Expand", ["u", "shape"], ["y"]),
    ]
    inits = [
        helper.make_tensor("scale", TensorProto.FLOAT, [], [scale]),
        helper.make_tensor("add", TensorProto.FLOAT, [], [add]),
        helper.make_tensor("one", TensorProto.INT64, [1], [1]),
        helper.make_tensor("shape", TensorProto.INT64, [2], [1, width]),
    ]
    graph = helper.make_graph(nodes, "mean", [x], [y], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def test_valid_model_loads_and_predicts_one_frame(tmp_path):
    model = validate_model(_mean_model(tmp_path / "good.onnx"))
    assert model.name == "good.onnx"
    frame = np.full((3, 66, 200), 127.5, np.float32)
    assert model.predict(frame) == pytest.approx(0.5, abs=1e-6)


def test_predict_batch_returns_one_steering_per_frame(tmp_path):
    model = SteeringModel(_mean_model(tmp_path / "m.onnx"))
    x = np.stack([np.full((3, 66, 200), v, np.float32) for v in (0.0, 51.0, 255.0)])
    np.testing.assert_allclose(model.predict_batch(x), [0.0, 0.2, 1.0], atol=1e-6)


def test_fixed_batch_one_model_still_predicts_batches(tmp_path):
    path = _mean_model(tmp_path / "b1.onnx", in_shape=(1, 3, 66, 200), out_shape=(1, 1))
    model = validate_model(path)
    x = np.stack([np.full((3, 66, 200), v, np.float32) for v in (0.0, 255.0)])
    np.testing.assert_allclose(model.predict_batch(x), [0.0, 1.0], atol=1e-6)


def test_steering_beyond_full_lock_is_clamped(tmp_path):
    model = SteeringModel(_mean_model(tmp_path / "m.onnx", add=3.0))
    assert model.predict(np.zeros((3, 66, 200), np.float32)) == 1.0


def test_nan_output_raises_model_error(tmp_path):
    model = SteeringModel(_mean_model(tmp_path / "nan.onnx", add=math.nan))
    with pytest.raises(ModelError, match="not a finite number"):
        model.predict(np.zeros((3, 66, 200), np.float32))


def test_infinite_output_raises_model_error(tmp_path):
    model = SteeringModel(_mean_model(tmp_path / "inf.onnx", scale=math.inf))
    with pytest.raises(ModelError, match="inf"):
        model.predict(np.ones((3, 66, 200), np.float32))


def test_validate_refuses_a_model_that_answers_nan_for_a_blank_frame(tmp_path):
    with pytest.raises(ModelError, match="blank frame|finite"):
        validate_model(_mean_model(tmp_path / "nan.onnx", add=math.nan))


def test_validate_refuses_a_file_that_is_not_onnx(tmp_path):
    bad = tmp_path / "model.onnx"
    bad.write_bytes(b"this is not a protobuf at all\x00\xff")
    with pytest.raises(ModelError, match=r"^model\.onnx is not a valid ONNX file$"):
        validate_model(bad)


def test_validate_refuses_a_missing_file(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        validate_model(tmp_path / "nowhere.onnx")


def test_validate_names_a_wrong_input_shape(tmp_path):
    path = _mean_model(tmp_path / "small.onnx", in_shape=(1, 3, 64, 64), out_shape=(1, 1))
    with pytest.raises(
        ModelError, match=r"model input shape is \[1,3,64,64\], expected \[N,3,66,200\]"
    ):
        validate_model(path)


def test_validate_names_a_wrong_output_shape(tmp_path):
    # [N,2] is a steering-and-throttle model now (tests/test_model_outputs.py): three is wrong.
    path = _mean_model(tmp_path / "three.onnx", out_shape=("N", 3))
    with pytest.raises(
        ModelError, match=r"model output shape is \[N,3\], expected \[N,1\] or \[N,2\]"
    ):
        validate_model(path)


def test_model_error_is_a_user_error_with_one_line(tmp_path):
    from rolle.errors import UserError

    bad = tmp_path / "x.onnx"
    bad.write_bytes(b"")
    with pytest.raises(UserError) as info:
        validate_model(bad)
    assert "\n" not in str(info.value)


def test_autopilot_steering_preprocesses_an_upright_frame(tmp_path):
    model = SteeringModel(_mean_model(tmp_path / "m.onnx"))
    frame = np.zeros((240, 320, 3), np.uint8)
    frame[:, :] = (40, 90, 200)
    cfg = PreprocessConfig(crop_top=0.4)
    want = float(preprocess(frame, cfg).mean() / 255)
    assert autopilot_steering(model, frame, cfg) == pytest.approx(want, abs=1e-5)


def test_loading_a_model_never_imports_torch(tmp_path):
    import subprocess

    path = _mean_model(tmp_path / "m.onnx")
    code = (
        "import sys, numpy as np\n"
        "from rolle.pipeline.model import validate_model\n"
        f"m = validate_model({str(path)!r})\n"
        "m.predict(np.zeros((3, 66, 200), np.float32))\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
