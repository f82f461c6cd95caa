"""The per-frame budget on the car: run it on your Pi and it prints the same table as the docs.

    python bench/pi_budget.py                  # measure here, estimate the Pis
    python bench/pi_budget.py --threads 1,2,4  # onnxruntime thread counts to try
    python bench/pi_budget.py --camera ~/rolle.toml   # also time the configured camera

It measures, on this machine, each thing the daemon does per camera frame:
the 180 degree rotation at capture, `rolle.pipeline.preprocess.preprocess`,
PilotNet with onnxruntime at 1..4 threads, and JPEG encoding at 320x240 for the
live view (quality 80) and the recorder (quality 90). It prints medians, and the
sum against the frame period (31.25 ms at 32 fps).

The "estimated" columns scale what was measured here to the Pi 3B+, 4 and 5 by
published single-core performance ratios (see PI_RELATIVE below). On a Pi the
ratio is known; elsewhere it is an assumption you can change with --host-vs-pi4.
They are estimates, within a factor of about two: run this on the car for the
real numbers.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rolle.config import PreprocessConfig  # noqa: E402
from rolle.pipeline.preprocess import INPUT_SHAPE, preprocess  # noqa: E402

FPS = 32.0
BUDGET_MS = 1000.0 / FPS

# Single-core speed relative to a Pi 4 (Cortex-A72, 1.5 GHz): sysbench 1.0.20,
# `sysbench cpu --threads=1 run`, events/s as published by leoncode.co.uk
# ("Raspberry Pi CPU Benchmarks"): Pi 3B+ 687.45, Pi 4 1477.83, Pi 5 2737.49.
# Geekbench 5 single-core figures give about the same ratios (1 : 1.8 : 3.8).
PI_RELATIVE = {"Pi 3B+": 687.45 / 1477.83, "Pi 4": 1.0, "Pi 5": 2737.49 / 1477.83}

# How much faster one core of this machine is than a Pi 4 core, when this machine
# is not a Pi: a range, not a measurement. A current x86 core scores roughly 4 to 5
# times a Pi 4 core in general single-core benchmarks (Geekbench 5: 1100 to 1500
# against about 250); on wide SIMD float work (AVX2/AVX-512 against the A72's
# 128-bit NEON) the gap is wider, up to about 8 times.
DEFAULT_HOST_VS_PI4 = (4.0, 8.0)

PILOTNET_LAYERS = [  # out channels, kernel, stride: NVIDIA's PilotNet
    (24, 5, 2),
    (36, 5, 2),
    (48, 5, 2),
    (64, 3, 1),
    (64, 3, 1),
]
PILOTNET_DENSE = [1152, 100, 50, 10, 1]
PILOTNET_PARAMETERS = 252_219


def pi_model() -> str | None:
    """'Pi 3B+', 'Pi 4' or 'Pi 5' when running on one, else None."""
    try:
        text = Path("/proc/device-tree/model").read_text(errors="replace")
    except OSError:
        return None
    for name, key in (("Pi 3B+", "3 Model B Plus"), ("Pi 4", "Pi 4"), ("Pi 5", "Pi 5")):
        if key in text:
            return name
    return None


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# -- PilotNet with random weights, layer for layer --


def build_pilotnet(path: Path, seed: int = 0) -> Path:
    """PilotNet as ONNX with random weights: the same shapes, so the same work."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    inits, nodes = [], []

    def const(name, array):
        inits.append(numpy_helper.from_array(np.asarray(array, np.float32), name))
        return name

    x = "x"
    nodes.append(helper.make_node("Div", [x, const("scale", [127.5])], ["x_s"]))
    nodes.append(helper.make_node("Sub", ["x_s", const("one", [1.0])], ["h0"]))
    h, channels = "h0", 3
    for i, (out, k, stride) in enumerate(PILOTNET_LAYERS):
        w = rng.normal(0, np.sqrt(2.0 / (channels * k * k)), (out, channels, k, k))
        nodes.append(
            helper.make_node(
                "Conv",
                [h, const(f"conv{i}.w", w), const(f"conv{i}.b", np.zeros(out))],
                [f"c{i}"],
                kernel_shape=[k, k],
                strides=[stride, stride],
            )
        )
        if i < 2:  # the wide layers' ELU as rolle train exports it (rolle/train/model.py)
            nodes += [
                helper.make_node("Clip", [f"c{i}", "", const(f"zero{i}", 0.0)], [f"m{i}"]),
                helper.make_node("Exp", [f"m{i}"], [f"x{i}"]),
                helper.make_node("Sub", [f"x{i}", "one"], [f"s{i}"]),
                helper.make_node("Max", [f"c{i}", f"s{i}"], [f"e{i}"]),
            ]
        else:
            nodes.append(helper.make_node("Elu", [f"c{i}"], [f"e{i}"]))
        h, channels = f"e{i}", out
    nodes.append(helper.make_node("Flatten", [h], ["flat"], axis=1))
    h = "flat"
    for i, (n_in, n_out) in enumerate(zip(PILOTNET_DENSE, PILOTNET_DENSE[1:], strict=False)):
        w = rng.normal(0, np.sqrt(2.0 / n_in), (n_in, n_out))
        nodes.append(
            helper.make_node(
                "Gemm",
                [h, const(f"fc{i}.w", w), const(f"fc{i}.b", np.zeros(n_out))],
                [f"g{i}"],
            )
        )
        if n_out != 1:
            nodes.append(helper.make_node("Elu", [f"g{i}"], [f"f{i}"]))
            h = f"f{i}"
        else:
            h = f"g{i}"
    nodes.append(helper.make_node("Clip", [h, const("lo", -1.0), const("hi", 1.0)], ["y"]))
    graph = helper.make_graph(
        nodes,
        "pilotnet_random",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", *INPUT_SHAPE])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 1])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    params = sum(int(np.prod(t.dims)) for t in inits if t.name.endswith((".w", ".b")))
    assert params == PILOTNET_PARAMETERS, params
    onnx.save(model, path)
    return path


def pilotnet_macs() -> int:
    h, w, c, macs = INPUT_SHAPE[1], INPUT_SHAPE[2], INPUT_SHAPE[0], 0
    for out, k, stride in PILOTNET_LAYERS:
        h, w = (h - k) // stride + 1, (w - k) // stride + 1
        macs += h * w * out * c * k * k
        c = out
    macs += sum(a * b for a, b in zip(PILOTNET_DENSE, PILOTNET_DENSE[1:], strict=False))
    return macs


# -- measuring --


def median_ms(fn, n: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(times)


def road_frame(width=320, height=240, seed=0) -> np.ndarray:
    """A camera-like frame (texture, a road, edges), so JPEG sizes are realistic."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(0, 1, (height // 4, width // 4, 3)).astype(np.float32)
    grass = cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
    img = np.clip(90 + 25 * grass + rng.normal(0, 6, (height, width, 3)), 0, 255)
    img[..., 1] += 30
    road = np.array([[width * 0.1, height], [width * 0.45, height * 0.4], [width * 0.55, height * 0.4], [width * 0.9, height]], np.int32)  # fmt: skip
    img = np.clip(img, 0, 255).astype(np.uint8)
    cv2.fillPoly(img, [road], (120, 120, 125))
    cv2.line(img, (width // 2, height), (width // 2, int(height * 0.4)), (230, 230, 230), 2)
    return img


def load_session(path: Path, threads: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    return session, name


def measure(args) -> dict:
    frame = road_frame()
    rows: dict[str, float] = {}
    n = args.frames
    rows["rotate 180 at capture"] = median_ms(lambda: cv2.rotate(frame, cv2.ROTATE_180), n)
    cfg = PreprocessConfig()
    rows["preprocess (crop, resize, YUV)"] = median_ms(lambda: preprocess(frame, cfg), n)
    x = preprocess(frame, cfg)[None]
    model_path = args.model
    with tempfile.TemporaryDirectory() as tmp:
        if model_path is None:
            shipped = ROOT / "models" / "pilotnet.onnx"
            model_path = shipped if shipped.is_file() else build_pilotnet(Path(tmp) / "p.onnx")
        args.model_used = model_path
        for t in args.threads:
            session, name = load_session(model_path, t)
            rows[f"PilotNet, {t} thread{'s' if t > 1 else ''}"] = median_ms(
                lambda s=session, nm=name: s.run(None, {nm: x}), n
            )
    for label, q in (("live view", 80), ("recorder", 90)):
        params = [cv2.IMWRITE_JPEG_QUALITY, q]
        ok, buf = cv2.imencode(".jpg", frame, params)
        args.jpeg_kb = getattr(args, "jpeg_kb", {}) | {label: len(buf) / 1024}
        rows[f"JPEG 320x240 q{q} ({label})"] = median_ms(
            lambda p=params: cv2.imencode(".jpg", frame, p), n
        )
    return rows


def measure_camera(config_path: str, seconds: float = 3.0) -> tuple[float, float]:
    """Frames per second and median read time of the configured camera."""
    from rolle import config as config_mod
    from rolle.hardware import open_camera

    cfg = config_mod.load(config_path)
    camera, _ = open_camera(cfg)
    camera.open()
    try:
        reads, stamps = [], []
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            t0 = time.perf_counter()
            camera.read()
            reads.append((time.perf_counter() - t0) * 1000.0)
            stamps.append(time.perf_counter())
    finally:
        camera.close()
    fps = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0
    return fps, statistics.median(reads)


# -- the table --


def _ms(v: float) -> str:
    return "<0.1" if v < 0.05 else f"{v:.1f}"


def _threads(name: str) -> int | None:
    return int(name.split(",")[1].split()[0]) if name.startswith("PilotNet") else None


def table(rows: dict, args) -> str:
    here = pi_model()
    cores = os.cpu_count() or 1
    pis = list(PI_RELATIVE)
    if here:
        factors = (PI_RELATIVE[here],)
        basis = (
            f"measured on this {here}; the other Pis scaled by the published ratios in PI_RELATIVE"
        )
    else:
        factors = tuple(sorted(args.host_vs_pi4))
        shown = " to ".join(f"{f:g}" for f in factors)
        basis = (
            f"estimated = measured here x (this core's speed / the Pi's), one core here taken as "
            f"{shown} times a Pi 4 core (an assumption; --host-vs-pi4), the Pis relative to each "
            "other by sysbench (PI_RELATIVE)"
        )

    def est(ms: float, pi: str) -> str:
        values = dict.fromkeys(_ms(ms * f / PI_RELATIVE[pi]) for f in factors)
        return "–".join(values)

    head = f"| step | here: {cpu_name()}, {cores} cores | " + " | ".join(
        f"{p} (estimated)" for p in pis
    )
    lines = [head + " |", "|---|---:|" + "---:|" * len(pis)]
    for name, ms in rows.items():
        t = _threads(name)
        if t is not None and t > cores:
            lines.append(
                f"| {name} | {ms:.2f} (more threads than cores) | "
                + " | ".join("–" for _ in pis)
                + " |"
            )
            continue
        lines.append(f"| {name} | {ms:.2f} | " + " | ".join(est(ms, p) for p in pis) + " |")
    fixed = sum(v for n, v in rows.items() if _threads(n) is None)
    usable = {n: v for n, v in rows.items() if _threads(n) is not None and _threads(n) <= cores}
    fastest = min(usable, key=usable.get)
    totals = [("1 thread", "PilotNet, 1 thread")] if "PilotNet, 1 thread" in rows else []
    if fastest != "PilotNet, 1 thread":
        totals.append(("fastest", fastest))
    for label, key in totals:
        total = fixed + rows[key]
        cells = []
        for p in pis:
            worst = max(total * f / PI_RELATIVE[p] for f in factors)
            cells.append(f"**{est(total, p)}** ({100 * worst / BUDGET_MS:.0f}%)")
        name = f"per frame, {label}" + (f" ({key.split(', ')[1]})" if label == "fastest" else "")
        lines.append(f"| **{name}** | **{total:.2f}** | " + " | ".join(cells) + " |")
    model = args.model_used
    model_text = (
        model
        if args.model or Path(model).parent == ROOT / "models"
        else "random-weight PilotNet (models/pilotnet.onnx not found)"
    )
    notes = [
        f"Frame budget at {FPS:g} fps: {BUDGET_MS:.2f} ms. Times are medians in ms over {args.frames} runs.",
        "Per frame = rotate + preprocess + PilotNet + both JPEGs: driving autonomously while the page "
        "watches and the recorder records. The percentage is the worst estimate's share of one "
        "frame on one core; the daemon spreads these steps over threads, so a Pi with 4 cores has "
        "more room than that.",
        f"PilotNet: {pilotnet_macs() / 1e6:.1f} M multiply-adds per frame; model: {model_text}.",
        basis + ".",
    ]
    return "\n".join(lines) + "\n\n" + "\n".join(f"- {n}" for n in notes)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--threads", default="1,2,3,4", help="onnxruntime thread counts (default 1,2,3,4)"
    )
    p.add_argument("--frames", type=int, default=200, help="timed repetitions per step")
    p.add_argument(
        "--model",
        type=Path,
        help="an .onnx model (default: models/pilotnet.onnx, else random PilotNet)",
    )
    p.add_argument(
        "--host-vs-pi4",
        type=float,
        default=DEFAULT_HOST_VS_PI4,
        help="one core here vs a Pi 4 core",
    )
    p.add_argument(
        "--camera", metavar="CONFIG", help="also open the camera this rolle.toml names and time it"
    )
    args = p.parse_args(argv)
    args.threads = [int(t) for t in args.threads.split(",") if t.strip()]
    import onnxruntime

    print(
        f"RollE per-frame budget: python {platform.python_version()}, opencv {cv2.__version__}, "
        f"onnxruntime {onnxruntime.__version__}, {platform.machine()}\n"
    )
    rows = measure(args)
    print(table(rows, args))
    kb = ", ".join(f"{k} {v:.1f} KB" for k, v in args.jpeg_kb.items())
    print(f"- JPEG size of the test frame: {kb}.")
    if args.camera:
        fps, read_ms = measure_camera(args.camera)
        print(f"- camera: {fps:.1f} fps delivered, median read {read_ms:.2f} ms (waiting included)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
