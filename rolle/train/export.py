"""PilotNet to ONNX, proven equal to the torch model before the file is written.

Opset 17, batch dimension dynamic: input float32 [N, 3, 66, 200] named `yuv`,
output float32 [N, 1] named `steering`. The exported bytes are loaded in
onnxruntime (the same runtime the car uses) and compared with torch on random
frames; only if every output agrees within 1e-4 is the file written, atomically.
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

from rolle import __version__
from rolle.config import PreprocessConfig
from rolle.pipeline.preprocess import INPUT_SHAPE

OPSET = 17
TOLERANCE = 1e-4
INPUT_NAME, OUTPUT_NAME = "yuv", "steering"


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
    model = model.eval()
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
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "N"}, OUTPUT_NAME: {0: "N"}},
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
    model = model.eval()
    for x in (
        np.zeros((1, *INPUT_SHAPE), np.float32),
        rng.uniform(0, 255, (1, *INPUT_SHAPE)).astype(np.float32),
        rng.uniform(0, 255, (7, *INPUT_SHAPE)).astype(np.float32),
    ):
        with torch.no_grad():
            want = model(torch.from_numpy(x)).numpy()
        (got,) = sess.run([OUTPUT_NAME], {INPUT_NAME: x})
        if got.shape != (len(x), 1):
            raise ExportError(f"ONNX output shape {list(got.shape)}, expected [{len(x)}, 1]")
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
