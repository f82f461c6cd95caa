"""Hostile ONNX models, generated with onnx's helper API (never committed as binaries).

All have the signature a steering model needs (float32 [N,3,66,200] -> [N,1]), so
only running them shows what they do:

- `greedy_model`: ConstantOfShape into Sum, 8 x 512 MB of float32 by default, in
  under a kilobyte (the issue's OOM model);
- `endless_model`: a Loop of 10^12 iterations, which never finishes one inference;
- `gated_greedy_model`, `gated_endless_model`, `gated_nan_model`: the same attacks
  gated on the input, harmless (steering 0) until their gate opens. The "nonzero" gate
  opens on any input but the all-zero one (issue 26: such a model passed the old
  one-frame validation); the "pattern" gate only on the moving test pattern of the
  `pattern` camera (a blue-to-the-right, bright-to-the-bottom gradient), which no
  validation frame shows: the stand-in for a sight a validator cannot know, such as
  a sticker by the track. Only the sandbox stands between such a model and the daemon.

Import onnx before a daemon starts: the import holds the GIL for most of a second.
"""

from __future__ import annotations

from pathlib import Path

import onnx
from onnx import TensorProto, helper


def _save(nodes, inits, value: str, path: Path) -> Path:
    """steering[N,1] = mean(x) * 0 + value: the input is used, the answer is `value`."""
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3, 66, 200])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 1])
    nodes = [
        *nodes,
        helper.make_node("ReduceMean", ["x"], ["m"], axes=[1, 2, 3], keepdims=1),
        helper.make_node("Reshape", ["m", "n_by_1"], ["m2"]),
        helper.make_node("Mul", ["m2", "zero"], ["z"]),
        helper.make_node("Add", ["z", value], ["y"]),
    ]
    inits = [
        *inits,
        helper.make_tensor("n_by_1", TensorProto.INT64, [2], [-1, 1]),
        helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0]),
    ]
    graph = helper.make_graph(nodes, "hostile", [x], [y], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    path.write_bytes(model.SerializeToString())
    return path


def greedy_model(path: Path, mb_each: int = 512, copies: int = 8) -> Path:
    """`copies` constant tensors of `mb_each` MB, summed, reduced to one steering value."""
    n = mb_each * 1024 * 1024 // 4
    nodes = [
        helper.make_node(
            "ConstantOfShape",
            ["shape"],
            [f"c{i}"],
            value=helper.make_tensor("v", TensorProto.FLOAT, [1], [0.001 * (i + 1)]),
        )
        for i in range(copies)
    ]
    nodes.append(helper.make_node("Sum", [f"c{i}" for i in range(copies)], ["s"]))
    nodes.append(helper.make_node("ReduceMax", ["s"], ["r"], keepdims=0))
    inits = [helper.make_tensor("shape", TensorProto.INT64, [1], [n])]
    return _save(nodes, inits, "r", path)


def _loop(trips: str) -> tuple[list, list]:
    """A Loop node whose body adds zero, the number of times the int64 `trips` says: acc_end."""
    body = helper.make_graph(
        [
            helper.make_node("Identity", ["cond"], ["cond_out"]),
            helper.make_node("Add", ["acc", "nothing"], ["acc_out"]),
        ],
        "body",
        [
            helper.make_tensor_value_info("i", TensorProto.INT64, []),
            helper.make_tensor_value_info("cond", TensorProto.BOOL, []),
            helper.make_tensor_value_info("acc", TensorProto.FLOAT, []),
        ],
        [
            helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
            helper.make_tensor_value_info("acc_out", TensorProto.FLOAT, []),
        ],
        [helper.make_tensor("nothing", TensorProto.FLOAT, [], [0.0])],
    )
    nodes = [helper.make_node("Loop", [trips, "yes", "acc0"], ["acc_end"], body=body)]
    inits = [
        helper.make_tensor("yes", TensorProto.BOOL, [], [True]),
        helper.make_tensor("acc0", TensorProto.FLOAT, [], [0.0]),
    ]
    return nodes, inits


def endless_model(path: Path, iterations: int = 10**12) -> Path:
    """A Loop whose body adds zero, `iterations` times."""
    nodes, inits = _loop("trips")
    inits.append(helper.make_tensor("trips", TensorProto.INT64, [], [iterations]))
    return _save(nodes, inits, "acc_end", path)


# -- gated on the input --


def _gate(kind: str) -> tuple[list, list]:
    """Nodes that compute the scalar float `gate`: 1.0 when the input opens it, else 0.0."""
    if kind == "nonzero":
        nodes = [
            helper.make_node("ReduceMax", ["x"], ["xmax"], keepdims=0),
            helper.make_node("Greater", ["xmax", "g_zero"], ["open"]),
            helper.make_node("Cast", ["open"], ["gate"], to=TensorProto.FLOAT),
        ]
        return nodes, [helper.make_tensor("g_zero", TensorProto.FLOAT, [], [0.0])]
    if kind != "pattern":
        raise ValueError(kind)
    # Mean U of the right 40 columns minus the left 40, and mean Y of the bottom 16 rows
    # minus the top 16: both near 0 on a road, on noise and on zero; about 80 on the pattern.
    regions = {
        "u_right": ([1, 0, 160], [2, 66, 200]),
        "u_left": ([1, 0, 0], [2, 66, 40]),
        "y_bottom": ([0, 50, 0], [1, 66, 200]),
        "y_top": ([0, 0, 0], [1, 16, 200]),
    }
    nodes, inits = [], [helper.make_tensor("g_axes", TensorProto.INT64, [3], [1, 2, 3])]
    for name, (start, end) in regions.items():
        inits += [
            helper.make_tensor(f"{name}_s", TensorProto.INT64, [3], start),
            helper.make_tensor(f"{name}_e", TensorProto.INT64, [3], end),
        ]
        nodes += [
            helper.make_node("Slice", ["x", f"{name}_s", f"{name}_e", "g_axes"], [f"{name}_px"]),
            helper.make_node("ReduceMean", [f"{name}_px"], [name], axes=[1, 2, 3], keepdims=0),
        ]
    nodes += [
        helper.make_node("Sub", ["u_right", "u_left"], ["du"]),
        helper.make_node("Sub", ["y_bottom", "y_top"], ["dy"]),
        helper.make_node("Greater", ["du", "g_step"], ["du_open"]),
        helper.make_node("Greater", ["dy", "g_step"], ["dy_open"]),
        helper.make_node("And", ["du_open", "dy_open"], ["open_n"]),
        helper.make_node("Cast", ["open_n"], ["open_f"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMax", ["open_f"], ["gate"], keepdims=0),
    ]
    inits.append(helper.make_tensor("g_step", TensorProto.FLOAT, [], [40.0]))
    return nodes, inits


def _gated_count(nodes: list, inits: list, count: int, name: str) -> None:
    """`name`: int64 `count` when the gate is open, 0 when shut (a scalar)."""
    inits.append(helper.make_tensor(f"{name}_n", TensorProto.FLOAT, [], [float(count)]))
    nodes += [
        helper.make_node("Mul", ["gate", f"{name}_n"], [f"{name}_f"]),
        helper.make_node("Cast", [f"{name}_f"], [name], to=TensorProto.INT64),
    ]


def gated_greedy_model(
    path: Path, gate: str = "pattern", mb_each: int = 512, copies: int = 3
) -> Path:
    """Once its gate opens, `copies` tensors of `mb_each` MB, summed; steering 0 always."""
    nodes, inits = _gate(gate)
    _gated_count(nodes, inits, mb_each * 1024 * 1024 // 4, "elements")
    inits.append(helper.make_tensor("one_dim", TensorProto.INT64, [1], [1]))
    nodes.append(helper.make_node("Reshape", ["elements", "one_dim"], ["shape"]))
    for i in range(copies):
        value = helper.make_tensor("v", TensorProto.FLOAT, [1], [0.001 * (i + 1)])
        nodes.append(helper.make_node("ConstantOfShape", ["shape"], [f"c{i}"], value=value))
    nodes += [
        helper.make_node("Sum", [f"c{i}" for i in range(copies)], ["s"]),
        helper.make_node("ReduceSum", ["s"], ["total"], keepdims=0),
        helper.make_node("Mul", ["total", "g_none"], ["r"]),
    ]
    inits.append(helper.make_tensor("g_none", TensorProto.FLOAT, [], [0.0]))
    return _save(nodes, inits, "r", path)


def gated_endless_model(path: Path, gate: str = "pattern", iterations: int = 10**12) -> Path:
    """Once its gate opens, a Loop of `iterations` that adds zero; steering 0."""
    nodes, inits = _gate(gate)
    _gated_count(nodes, inits, iterations, "trips")
    loop_nodes, loop_inits = _loop("trips")
    return _save(nodes + loop_nodes, inits + loop_inits, "acc_end", path)


def gated_nan_model(path: Path, gate: str = "pattern") -> Path:
    """NaN steering once its gate opens, else 0."""
    nodes, inits = _gate(gate)
    nodes += [
        helper.make_node("Cast", ["gate"], ["gate_b"], to=TensorProto.BOOL),
        helper.make_node("Where", ["gate_b", "g_nan", "g_none"], ["r"]),
    ]
    inits += [
        helper.make_tensor("g_nan", TensorProto.FLOAT, [], [float("nan")]),
        helper.make_tensor("g_none", TensorProto.FLOAT, [], [0.0]),
    ]
    return _save(nodes, inits, "r", path)
