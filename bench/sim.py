"""Benchmarks of the simulator; prints what it measures, asserts nothing.

    python bench/sim.py [--model FILE.onnx] [--track NAME_OR_FILE] [--seconds S] [--suite]

1. world build time, plain and randomised (target <= 2 s), for every shipped track
2. per-frame costs, CPU time on one core: the physics (dynamic and kinematic), the
   renderer (full frame and the model's cropped rows), the camera's effects one by
   one and all together, preprocessing and inference
3. `rolle eval` speed in simulated seconds per wall and per CPU second: the expert,
   and a model in the loop with every realism feature on and with all of them off
   (target >= 12x real time on one core), the first eval of a world (which builds it)
   and the next (which reads it from the world cache, in a temporary folder here),
   each the median of --repeats runs with their range;
   an untrained PilotNet is exported when no model is given and torch is installed
4. with --suite: the robustness suite's wall time on the available cores
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rolle.config import Config  # noqa: E402
from rolle.hardware import started_actuators  # noqa: E402
from rolle.pipeline.preprocess import crop_rows, preprocess  # noqa: E402
from rolle.sim import world as world_mod  # noqa: E402
from rolle.sim import worldcache  # noqa: E402
from rolle.sim.scoring import evaluate  # noqa: E402
from rolle.sim.simulator import Simulator  # noqa: E402
from rolle.sim.track import load_track, shipped_tracks  # noqa: E402
from rolle.sim.world import World  # noqa: E402

EFFECTS = ("motion_blur", "noise", "auto_exposure", "white_balance", "lens_distortion")
OFF = dict.fromkeys(EFFECTS, False) | {"vignetting": False}


def cpu_ms(fn, n: int) -> float:
    """Median CPU milliseconds of fn over 5 batches of n/5 calls (after a warm-up)."""
    fn()
    batches = []
    for _ in range(5):
        c0 = time.process_time()
        for _ in range(max(1, n // 5)):
            fn()
        batches.append((time.process_time() - c0) / max(1, n // 5) * 1000)
    return statistics.median(batches)


def bench_worlds() -> None:
    for name in shipped_tracks():
        track = load_track(name)
        for randomize in (False, True):
            times = []
            for seed in (1, 2, 3):
                t0 = time.process_time()
                world = World(track, seed, randomize=randomize)
                times.append(time.process_time() - t0)
            print(
                f"world build, {name}{' randomised' if randomize else ''}: median "
                f"{statistics.median(times):.2f} s CPU, max {max(times):.2f} s "
                f"({world.size[0]}x{world.size[1]} px)"
            )


def moving_sim(cfg: Config, track) -> Simulator:
    bus, steering, throttle = started_actuators(cfg)
    sim = Simulator(cfg, bus, track, realtime=False, reset_off_path=True)
    throttle.set(cfg.autopilot.throttle)
    sim.step(2.0)  # moving, the servo and the motor settled
    sim.prepare()
    return sim


def bench_frame_costs(track, model: str | None, n: int) -> None:
    cfg = Config()
    dt = 1 / cfg.camera.fps
    rows = crop_rows(cfg.camera.height, cfg.preprocess.crop_top, cfg.preprocess.crop_bottom)
    parts: dict[str, float] = {}
    for physics in ("dynamic", "kinematic"):
        sim = moving_sim(cfg.replace(sim={"physics": physics}), track)
        parts[f"physics, {physics}, one frame"] = cpu_ms(lambda s=sim: s.step(dt), n)
    sim = moving_sim(cfg, track)
    parts["render, full frame"] = cpu_ms(lambda: sim.render(), n)
    parts["render, cropped rows"] = cpu_ms(lambda: sim.render(rows), n)
    off = moving_sim(cfg.replace(sim=OFF), track)
    parts["camera, every effect off, cropped"] = cpu_ms(lambda: off.expose(rows), n)
    for effect in EFFECTS:
        one = moving_sim(cfg.replace(sim=OFF | {effect: True}), track)
        parts[f"camera, {effect} only, cropped"] = cpu_ms(lambda s=one: s.expose(rows), n)
    parts["camera, every effect on, cropped"] = cpu_ms(lambda: sim.expose(rows), n)
    parts["camera, every effect on, full frame"] = cpu_ms(lambda: sim.expose(), n)
    image = sim.expose()
    parts["preprocess"] = cpu_ms(lambda: preprocess(image, cfg.preprocess), n)
    if model:
        from rolle.pipeline.model import SteeringModel

        net = SteeringModel(model, threads=1)
        x = preprocess(image, cfg.preprocess)
        parts["inference, 1 thread"] = cpu_ms(lambda: net.predict(x), n)
    for k, v in parts.items():
        print(f"  {k}: {v:.3f} ms")
    if model:
        loop = (
            parts["physics, dynamic, one frame"]
            + parts["camera, every effect on, cropped"]
            + parts["preprocess"]
            + parts["inference, 1 thread"]
        )
        print(
            f"  model in the loop, every effect on: {loop:.2f} ms a frame = "
            f"{1000 / cfg.camera.fps / loop:.1f}x real time at {cfg.camera.fps:g} fps"
        )


def bench_eval(
    track, seconds: float, model: str | None, realism: bool, cached: bool, repeats: int
) -> None:
    """Evals as a new process would run them: the world built (`cached` False: the world
    cache emptied first) or read from the world cache. The median of `repeats` runs, and
    their range: the machine is shared and noisy."""
    cfg = Config() if realism else Config().replace(sim=OFF | {"latency": False})
    walls, cpus = [], []
    for _ in range(repeats):
        world_mod._CACHE.clear()
        if not cached:
            shutil.rmtree(worldcache.cache_dir(), ignore_errors=True)
        t0, c0 = time.perf_counter(), time.process_time()
        result = evaluate(cfg, track, seconds, seed=0, model=model)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    wall, cpu = statistics.median(walls), statistics.median(cpus)
    who = "expert" if model is None else f"model {Path(model).name}"
    how = "every realism feature on" if realism else "realism off"
    start = "world from the cache" if cached else "world build"
    spread = f"{seconds / max(walls):.1f}-{seconds / min(walls):.1f}x" if repeats > 1 else ""
    print(
        f"eval {who}, {how}: {seconds:g} simulated s in {wall:.2f} s wall ({cpu:.2f} s CPU, "
        f"{start} included) = {seconds / wall:.1f}x real time ({seconds / cpu:.1f}x per "
        f"CPU second); median of {repeats}{', range ' + spread if spread else ''}; "
        f"autonomy {result.autonomy}, {result.interventions} interventions"
    )


def bench_suite(model: str | None, seconds: float) -> None:
    from rolle.sim.suite import run_suite

    t0 = time.perf_counter()
    suite = run_suite(Config(), shipped_tracks(), seconds, model=model)
    print(
        f"suite, {len(suite['cells'])} cells of {seconds:g} s ({suite['driver']}): "
        f"{time.perf_counter() - t0:.1f} s wall on {suite['jobs']} processes; worst cell "
        f"{suite['worst']['track']} / {suite['worst']['condition']} {suite['worst']['autonomy']}%"
    )


def untrained_model(tmp: Path) -> str | None:
    try:
        import torch

        from rolle.train.export import export_onnx
        from rolle.train.model import PilotNet
    except ImportError:
        print("eval with a model: skipped (no torch to export an untrained PilotNet; pass --model)")
        return None
    torch.manual_seed(0)
    path = tmp / "untrained.onnx"
    export_onnx(PilotNet(), path)
    return str(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="an .onnx steering model (default: an untrained PilotNet)")
    ap.add_argument("--track", default="paper", help="track for the frame costs and evals")
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per eval")
    ap.add_argument("--frames", type=int, default=500, help="calls per per-frame measurement")
    ap.add_argument("--repeats", type=int, default=5, help="runs of each eval (the median)")
    ap.add_argument("--suite", action="store_true", help="also time the robustness suite")
    ap.add_argument("--suite-seconds", type=float, default=60.0, help="seconds per suite cell")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    caches = tempfile.mkdtemp(prefix="rolle-bench-worlds-")
    os.environ[worldcache.ENV] = caches  # never the user's own cache
    track = load_track(args.track)
    print(
        f"track {track.name}: {track.length:.1f} m, width {track.width:g} m, "
        f"min radius {track.min_radius:.2f} m; one core, CPU times"
    )
    bench_worlds()
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model or untrained_model(Path(tmp))
        print("per frame (median CPU time):")
        bench_frame_costs(track, model, args.frames)
        n = max(1, args.repeats)
        bench_eval(track, args.seconds * 5, None, realism=True, cached=False, repeats=n)
        if model:
            bench_eval(track, args.seconds, model, realism=True, cached=False, repeats=n)
            bench_eval(track, args.seconds, model, realism=True, cached=True, repeats=n)
            bench_eval(track, args.seconds, model, realism=False, cached=True, repeats=n)
        if args.suite:
            bench_suite(model, args.suite_seconds)
    shutil.rmtree(caches, ignore_errors=True)


if __name__ == "__main__":
    main()
