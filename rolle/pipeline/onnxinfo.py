"""What an ONNX file says about itself, read without loading it: its outputs and metadata.

The Models panel lists each model's outputs (today one `[N, 1]` output, the steering;
a model may name more) and when it was trained. Loading a model runs it in onnxruntime,
which belongs in the validator's separate process; this only walks the file's protobuf
fields, skipping the weights by their length, so an upload that is not ONNX at all costs
nothing more than a wrong answer (`OnnxInfoError`).

Field numbers are onnx.proto's: ModelProto graph 7, metadata_props 14; GraphProto
output 12; ValueInfoProto name 1, type 2; TypeProto tensor_type 1; Tensor elem_type 1,
shape 2; TensorShapeProto dim 1; Dimension dim_value 1, dim_param 2;
StringStringEntryProto key 1, value 2.
"""

from __future__ import annotations

import mmap
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

MAX_OUTPUTS = 16  # the listing shows a few; a file that claims thousands is cut short
MAX_METADATA = 64
MAX_TEXT = 256  # characters of a name or a metadata value kept

# onnx.TensorProto.DataType, the ones a model's output may have
ELEM_TYPES = {
    1: "float32",
    2: "uint8",
    3: "int8",
    5: "int16",
    6: "int32",
    7: "int64",
    9: "bool",
    10: "float16",
    11: "float64",
    16: "bfloat16",
}


class OnnxInfoError(ValueError):
    """Not an ONNX model this reader understands; one line."""


def _varint(buf: memoryview, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise OnnxInfoError("truncated or malformed protobuf (varint)")
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def _fields(buf: memoryview) -> Iterator[tuple[int, int, Any]]:
    """(field number, wire type, value) for each field of one message; nested messages
    and strings come as memoryviews into `buf`, never copied."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        value: Any
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 1:
            value, i = 0, i + 8
        elif wire == 5:
            value, i = 0, i + 4
        elif wire == 2:
            size, i = _varint(buf, i)
            if i + size > len(buf):
                raise OnnxInfoError("truncated or malformed protobuf (length)")
            value, i = buf[i : i + size], i + size
        else:
            raise OnnxInfoError(f"malformed protobuf (wire type {wire})")
        if i > len(buf):
            raise OnnxInfoError("truncated protobuf")
        yield number, wire, value


def _text(value) -> str:
    return bytes(value[: MAX_TEXT * 4]).decode("utf-8", errors="replace")[:MAX_TEXT]


def _signed(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


def _dim(buf: memoryview) -> int | str | None:
    for number, wire, value in _fields(buf):
        if number == 1 and wire == 0:
            return _signed(value)
        if number == 2 and wire == 2:
            return _text(value) or None
    return None  # a dimension with neither: unknown


def _value_info(buf: memoryview) -> dict:
    out: dict = {"name": "", "type": None, "shape": None}
    for number, wire, value in _fields(buf):
        if number == 1 and wire == 2:
            out["name"] = _text(value)
        elif number == 2 and wire == 2:
            for n, w, tensor in _fields(value):
                if n != 1 or w != 2:  # a sequence, map or optional output: no tensor shape
                    continue
                for tn, tw, tv in _fields(tensor):
                    if tn == 1 and tw == 0:
                        out["type"] = ELEM_TYPES.get(tv, f"type {tv}")
                    elif tn == 2 and tw == 2:
                        out["shape"] = [_dim(d) for dn, dw, d in _fields(tv) if dn == 1 and dw == 2]
    return out


def read_info(data: bytes | memoryview) -> dict:
    """`{"outputs": [{"name", "type", "shape"}], "metadata": {key: value}}` of a model in memory."""
    buf = memoryview(data)
    outputs: list[dict] = []
    metadata: dict[str, str] = {}
    graph = False
    for number, wire, value in _fields(buf):
        if number == 7 and wire == 2:
            graph = True
            for gn, gw, gv in _fields(value):
                if gn == 12 and gw == 2 and len(outputs) < MAX_OUTPUTS:
                    outputs.append(_value_info(gv))
        elif number == 14 and wire == 2 and len(metadata) < MAX_METADATA:
            entry = {n: _text(v) for n, w, v in _fields(value) if w == 2 and n in (1, 2)}
            if entry.get(1):
                metadata[entry[1]] = entry.get(2, "")
    if not graph:
        raise OnnxInfoError("not an ONNX model (no graph)")
    return {"outputs": outputs, "metadata": metadata}


def file_info(path: str | os.PathLike) -> dict:
    """`read_info` of a file, mapped rather than read (the weights are skipped, not loaded)."""
    with open(Path(path), "rb") as f:
        if os.fstat(f.fileno()).st_size == 0:
            raise OnnxInfoError("not an ONNX model (the file is empty)")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            view = memoryview(mm)
            try:
                return read_info(view)
            finally:
                view.release()
