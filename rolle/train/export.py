"""PilotNet to ONNX, proven equal to the torch model before the file is written.

Opset 17, batch dimension dynamic: input float32 [N, 3, 66, 200] named `yuv`,
output float32 [N, 1] named `steering`, or for a PilotNet(outputs=2) [N, 2] named
`steering_throttle` with metadata `rolle.outputs` = "steering,throttle" (the layout the
car takes, rolle.pipeline.model.output_layout). The exported bytes are loaded in
onnxruntime (the same runtime the car uses) and compared with torch on random
frames; only if every output agrees within 1e-4 is the file written, atomically.
A PilotNet is exported in its faster graph form (rolle.train.model.for_export), and
compared with the model as trained.
"""

from __future__ import annotations

import io
import os
import warnings
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import numpy_helper

from rolle import __version__
from rolle.config import PreprocessConfig
from rolle.pipeline.preprocess import INPUT_SHAPE
from rolle.train.model import PilotNet, for_export

OPSET = 17
TOLERANCE = 1e-4
INPUT_NAME, OUTPUT_NAME = "yuv", "steering"
OUTPUT_NAME_2 = "steering_throttle"
OUTPUTS_META = {"rolle.outputs": "steering,throttle"}


def _outputs(model: torch.nn.Module) -> int:
    return int(getattr(model, "outputs", 1))


def _output_name(model: torch.nn.Module) -> str:
    return OUTPUT_NAME if _outputs(model) == 1 else OUTPUT_NAME_2


class ExportError(RuntimeError):
    """The ONNX file would not drive like the trained model: a bug, never the user's."""


def model_metadata(
    crop: PreprocessConfig, seed: int, created: str | None = None, **extra: str
) -> dict[str, str]:
    """What an exported model carries: the crop it was trained with (the autopilot drives it
    with that crop: rolle.pipeline.model reads it), the seed, when, and which RollE made it."""
    created = created or datetime.now(UTC).astimezone().isoformat(timespec="seconds")
    return {
        "rolle.version": __version__,
        "rolle.preprocess.crop_top": str(crop.crop_top),
        "rolle.preprocess.crop_bottom": str(crop.crop_bottom),
        "rolle.seed": str(seed),
        "rolle.created": created,
        **extra,
    }


def to_onnx_bytes(model: torch.nn.Module, metadata: dict[str, str] | None = None) -> bytes:
    name = _output_name(model)
    if _outputs(model) == 2:
        metadata = {**(metadata or {}), **OUTPUTS_META}
    model = for_export(model) if isinstance(model, PilotNet) else model.eval()
    example = torch.zeros(1, *INPUT_SHAPE)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # torch 2.9+ prefers its torch.export-based exporter, which needs onnxscript;
        # the TorchScript one is exact for this plain feed-forward network.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (example,),
            buf,
            dynamo=False,
            opset_version=OPSET,
            input_names=[INPUT_NAME],
            output_names=[name],
            dynamic_axes={INPUT_NAME: {0: "N"}, name: {0: "N"}},
        )
    proto = onnx.load_from_string(buf.getvalue())
    for key, value in (metadata or {}).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, str(value)
    proto.producer_name = "rolle"
    onnx.checker.check_model(proto)
    return proto.SerializeToString()


def max_difference(model: torch.nn.Module, onnx_bytes: bytes, seed: int = 0) -> float:
    """Largest |torch - onnxruntime| over random frames at batch 1 and 7, and a blank frame."""
    sess = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    worst = 0.0
    k, name = _outputs(model), _output_name(model)
    model = model.eval()
    for x in (
        np.zeros((1, *INPUT_SHAPE), np.float32),
        rng.uniform(0, 255, (1, *INPUT_SHAPE)).astype(np.float32),
        rng.uniform(0, 255, (7, *INPUT_SHAPE)).astype(np.float32),
    ):
        with torch.no_grad():
            want = model(torch.from_numpy(x)).numpy()
        (got,) = sess.run([name], {INPUT_NAME: x})
        if got.shape != (len(x), k):
            raise ExportError(f"ONNX output shape {list(got.shape)}, expected [{len(x)}, {k}]")
        worst = max(worst, float(np.max(np.abs(got - want))))
    return worst


def export_onnx(
    model: torch.nn.Module, path: str | os.PathLike, metadata: dict[str, str] | None = None
) -> float:
    """Write the model as ONNX after checking it against torch; returns the max difference."""
    data = to_onnx_bytes(model, metadata)
    diff = max_difference(model, data)
    if not diff <= TOLERANCE:
        raise ExportError(f"ONNX and torch disagree by {diff:.2e} (> {TOLERANCE:g}); not written")
    out = Path(path)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, out)
    return diff


def read_weights(path: str | os.PathLike) -> dict[str, torch.Tensor] | None:
    """A PilotNet state dict from an ONNX file `rolle train` wrote (the exporter keeps the
    parameters' names), or None for any other model or an unreadable file."""
    try:
        proto = onnx.load(str(path))
    except Exception:  # noqa: BLE001 - any unreadable file simply has no weights to reuse
        return None
    return _weights(proto)


def _weights(proto: onnx.ModelProto) -> dict[str, torch.Tensor] | None:
    found = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    last = found.get("head.7.bias")
    outputs = 2 if last is not None and last.shape == (2,) else 1
    want = PilotNet(outputs).state_dict()
    if set(want) - set(found) or any(found[k].shape != tuple(v.shape) for k, v in want.items()):
        return None
    return {k: torch.from_numpy(found[k].copy()) for k in want}


def reexport(src: str | os.PathLike, dst: str | os.PathLike) -> float:
    """Export a PilotNet file again with this exporter: the same weights and metadata, the
    current graph form (an older RollE's model then runs as fast as a new one). Returns
    the largest difference from the old file's outputs; ValueError if `src` is not a
    model `rolle train` wrote."""
    data = Path(src).read_bytes()
    try:
        proto = onnx.load_from_string(data)
    except Exception:  # noqa: BLE001 - whatever the file is, it is not a model rolle wrote
        proto = None
    weights = None if proto is None else _weights(proto)
    if weights is None:
        raise ValueError(f"{src} is not a PilotNet that rolle train wrote")
    model = PilotNet(len(weights["head.7.bias"]))
    model.load_state_dict(weights)
    export_onnx(model, dst, {p.key: p.value for p in proto.metadata_props})
    return max_difference(model, data)
