"""Speed of the Gymnasium environment (rolle.gym); prints what it measures, asserts nothing.

    python bench/gym.py [--track oval] [--seconds 60] [--repeats 5] [--no-vector]

1. one environment on one core (OpenCV on one thread), in simulated seconds per CPU
   second: camera observations (320x240, every camera effect on; target >= 10x real
   time), PilotNet's input (66x200, the crop rendered), and state only, with no camera
   (target >= 200x). Interleaved with `rolle eval --expert` on the same track, the
   reference whose own figure docs/simulator.md gives (247-288x on the quiet machine),
   so a busy machine's figures can be read as a ratio to it. Medians of --repeats runs.
2. gymnasium.vector.AsyncVectorEnv with 1, 2 and the machine's core count of
   environments, one process each: simulated seconds per wall second, all environments
   together, for state and camera observations, and the speed-up over one.

The car drives at a constant [0, 0.3] and is put back when it leaves the path
(on_leave="intervene"), so no time goes to resets: what is timed is step() alone.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gymnasium  # noqa: E402

import rolle.gym  # noqa: E402
from rolle.config import Config  # noqa: E402
from rolle.sim import worldcache  # noqa: E402
from rolle.sim.scoring import evaluate  # noqa: E402

ACTION = np.array([0.0, 0.3], np.float32)


def make(track: str, observation: str, seconds: float) -> rolle.gym.TrackEnv:
    cv2.setNumThreads(1)  # one core per environment, as the suite's workers run
    return rolle.gym.TrackEnv(
        track, observation=observation, on_leave="intervene", max_seconds=seconds
    )


def single(track: str, observation: str, seconds: float) -> float:
    """Simulated seconds per CPU second of env.step() over one drive of `seconds`."""
    env = make(track, observation, seconds + 1)
    env.reset(seed=0)
    env.step(ACTION)  # the world is built (or read from the cache) on the first frame
    steps = round(seconds / env.dt)
    c0 = time.process_time()
    for _ in range(steps):
        env.step(ACTION)
    cpu = time.process_time() - c0
    env.close()
    return steps * env.dt / cpu


def expert_eval(track: str, seconds: float) -> float:
    cfg = Config().validate()
    c0 = time.process_time()
    evaluate(cfg, track, seconds, 0)
    return seconds / (time.process_time() - c0)


def bench_single(track: str, seconds: float, repeats: int) -> None:
    kinds = {
        "camera (320x240, every effect)": lambda: single(track, "camera", seconds),
        "pilotnet (66x200, the crop rendered)": lambda: single(track, "pilotnet", seconds),
        "state (no camera)": lambda: single(track, "state", seconds * 5),
        "reference: rolle eval --expert": lambda: expert_eval(track, seconds * 5),
    }
    runs: dict[str, list[float]] = {k: [] for k in kinds}
    for _ in range(repeats):  # interleaved: a busy phase slows every kind alike
        for name, fn in kinds.items():
            runs[name].append(fn())
    ref = statistics.median(runs["reference: rolle eval --expert"])
    print(f"one environment, one core: x real time per CPU second, median of {repeats}")
    for name, xs in runs.items():
        med = statistics.median(xs)
        print(
            f"  {name:40s} {med:7.1f}x  (range {min(xs):.1f}-{max(xs):.1f}; "
            f"{med / ref:.2f}x the reference)"
        )


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def vector_rate(track: str, observation: str, n: int, seconds: float) -> tuple[float, float]:
    """All environments' simulated seconds per wall second, and per CPU second of every
    process involved (the workers' CPU is counted once they have exited), n environments
    in n processes."""
    kids0 = _children_cpu()
    envs = gymnasium.vector.AsyncVectorEnv(
        [lambda: make(track, observation, 1e6) for _ in range(n)]
    )
    envs.reset(seed=list(range(n)))
    actions = np.tile(ACTION, (n, 1))
    envs.step(actions)
    dt = 1.0 / Config().camera.fps
    steps = round(seconds / dt)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        envs.step(actions)
    wall, parent = time.perf_counter() - t0, time.process_time() - c0
    envs.close()
    # The workers' CPU includes their start-up and first frame: a little pessimistic.
    cpu = parent + _children_cpu() - kids0
    simulated = n * steps * dt
    return simulated / wall, simulated / cpu


def bench_vector(track: str, seconds: float, repeats: int) -> None:
    cores = len(os.sched_getaffinity(0))
    counts = sorted({1, 2, cores})
    print(
        f"AsyncVectorEnv, {cores} cores: all environments' x real time per wall second, "
        f"and per CPU second of all its processes; median of {repeats}"
    )
    for observation, length in (("state", seconds * 5), ("camera", seconds)):
        base = None
        for n in counts:
            runs = [vector_rate(track, observation, n, length) for _ in range(repeats)]
            walls = [w for w, _ in runs]
            med = statistics.median(walls)
            base = base or med
            print(
                f"  {observation:6s} x{n}: {med:7.1f}x wall (range {min(walls):.1f}-{max(walls):.1f}), "
                f"{med / base:.2f}x the speed of one; "
                f"{statistics.median(c for _, c in runs):.1f}x per CPU second"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="oval", help="a shipped track or a file (default: oval)")
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=5, help="runs of each measurement")
    ap.add_argument("--no-vector", action="store_true", help="skip the AsyncVectorEnv part")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    os.environ[worldcache.ENV] = tempfile.mkdtemp(prefix="rolle-bench-worlds-")
    bench_single(args.track, args.seconds, max(1, args.repeats))
    if not args.no_vector:
        bench_vector(args.track, args.seconds, max(1, args.repeats))


if __name__ == "__main__":
    main()
