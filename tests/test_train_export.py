"""ONNX export: checked against torch, dynamic batch, loads in the car's runtime."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from rolle.pipeline.model import validate_model  # noqa: E402
from rolle.train import export  # noqa: E402
from rolle.train.model import PilotNet  # noqa: E402


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    model = PilotNet().eval()
    path = tmp_path_factory.mktemp("export") / "pilotnet.onnx"
    diff = export.export_onnx(model, path, {"rolle.seed": "0"})
    return model, path, diff


def test_export_matches_torch_within_1e_4(exported):
    model, path, diff = exported
    assert diff <= 1e-4
    steering = validate_model(path)
    x = np.random.default_rng(5).uniform(0, 255, (4, 3, 66, 200)).astype(np.float32)
    with torch.no_grad():
        want = model(torch.from_numpy(x)).numpy()[:, 0]
    np.testing.assert_allclose(steering.predict_batch(x), want, atol=1e-4)


def test_export_has_a_dynamic_batch_and_opset_17_or_later(exported):
    _, path, _ = exported
    proto = onnx.load(str(path))
    assert max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")) >= 17
    inp, out = proto.graph.input[0], proto.graph.output[0]
    dims = [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim]
    assert isinstance(dims[0], str) and dims[1:] == [3, 66, 200]
    assert [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim][1] == 1
    assert validate_model(path).dynamic_batch


def test_export_records_metadata_the_car_can_read(exported):
    _, path, _ = exported
    assert validate_model(path).metadata["rolle.seed"] == "0"


def test_export_writes_nothing_when_onnx_disagrees_with_torch(tmp_path, monkeypatch):
    monkeypatch.setattr(export, "max_difference", lambda model, data: 0.5)
    path = tmp_path / "bad.onnx"
    with pytest.raises(export.ExportError, match="disagree"):
        export.export_onnx(PilotNet(), path)
    assert not path.exists()


def test_max_exp_elu_is_elu():
    from rolle.train.model import MaxExpELU

    x = torch.cat([torch.linspace(-30, 30, 100_001), torch.tensor([0.0, -1e-8, 1e-8, -1e4, 1e4])])
    np.testing.assert_allclose(MaxExpELU()(x).numpy(), torch.nn.ELU()(x).numpy(), atol=1e-6)


def test_wide_elus_are_exported_as_vectorisable_ops(exported):
    """After the first two convolutions the graph has Clip, Exp, Sub and Max instead of
    onnxruntime's slow Elu kernel; the narrow layers keep Elu."""
    _, path, _ = exported
    nodes = onnx.load(str(path)).graph.node
    ops = [n.op_type for n in nodes]
    convs = [i for i, op in enumerate(ops) if op == "Conv"]
    for a, b in zip(convs[:2], convs[1:3], strict=True):
        between = [op for op in ops[a + 1 : b] if op != "Constant"]
        assert between == ["Clip", "Exp", "Sub", "Max"]
    assert ops.count("Elu") == 6  # three convolutions and three dense layers


def test_exported_weights_read_back_as_the_state_dict(exported):
    model, path, _ = exported
    weights = export.read_weights(path)
    assert weights is not None and set(weights) == set(model.state_dict())
    for name, value in model.state_dict().items():
        assert torch.equal(weights[name], value)


def test_reexport_turns_an_old_graph_into_the_fast_one(tmp_path, monkeypatch):
    torch.manual_seed(3)
    model = PilotNet().eval()
    old = tmp_path / "old.onnx"
    with monkeypatch.context() as m:
        m.setattr(export, "for_export", lambda net: net.eval())  # the exporter before for_export
        export.export_onnx(model, old, {"rolle.seed": "7", "rolle.created": "2026-01-01"})
    assert "Max" not in [n.op_type for n in onnx.load(str(old)).graph.node]
    new = tmp_path / "new.onnx"
    assert export.reexport(old, new) <= 1e-6
    proto = onnx.load(str(new))
    assert "Max" in [n.op_type for n in proto.graph.node]
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["rolle.seed"] == "7" and meta["rolle.created"] == "2026-01-01"
    x = np.random.default_rng(1).uniform(0, 255, (3, 3, 66, 200)).astype(np.float32)
    np.testing.assert_allclose(
        validate_model(new).predict_batch(x), validate_model(old).predict_batch(x), atol=1e-6
    )


def test_reexport_refuses_a_model_rolle_did_not_write(tmp_path):
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("yuv", TensorProto.FLOAT, ["N", 3, 66, 200])
    y = helper.make_tensor_value_info("steering", TensorProto.FLOAT, ["N", 1])
    graph = helper.make_graph([helper.make_node("Identity", ["yuv"], ["steering"])], "g", [x], [y])
    other = tmp_path / "other.onnx"
    onnx.save(helper.make_model(graph), str(other))
    with pytest.raises(ValueError, match="not a PilotNet"):
        export.reexport(other, tmp_path / "out.onnx")
    assert not (tmp_path / "out.onnx").exists()


def test_reexport_script_writes_a_model_and_refuses_bad_input_in_one_line(
    exported, tmp_path, capsys
):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "models" / "reexport.py"
    spec = importlib.util.spec_from_file_location("reexport_script", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    _, model_path, _ = exported
    out = tmp_path / "again.onnx"
    assert script.main([str(model_path), str(out)]) == 0 and out.is_file()
    assert script.main([str(tmp_path / "missing.onnx"), str(out)]) == 2
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    assert script.main([str(tmp_path / "junk.onnx"), str(tmp_path / "x.onnx")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 2 and all(line.startswith("error: ") for line in errors)
    assert not (tmp_path / "x.onnx").exists()
