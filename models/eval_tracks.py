"""Score a model (or the expert) with `rolle eval` on several tracks; prints a Markdown
table and writes JSON.

    python models/eval_tracks.py MODEL.onnx|expert TRACK [TRACK ...] [--seconds 120]
        [--seed 0] [--throttle T] [--json OUT]

A TRACK is a shipped track's name or a track file. Every run is the project's own
`rolle eval --model MODEL --track TRACK --seconds S --seed N [--config C]` command
(C sets `[autopilot] throttle` when --throttle is given); its last stdout line is the
result.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def evaluate(model: str, track: str, seconds: float, seed: int, config: str | None = None) -> dict:
    who = ["--expert"] if model == "expert" else ["--model", model]
    cmd = [
        "rolle",
        "eval",
        *who,
        "--track",
        track,
        "--seconds",
        f"{seconds:g}",
        "--seed",
        str(seed),
    ]
    if config:
        cmd += ["--config", config]
    t = time.perf_counter()
    # this Python's rolle, found with or without its environment's bin/ on PATH
    proc = subprocess.run([sys.executable, "-m", *cmd], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {proc.stderr.strip()}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["wall_s"] = round(time.perf_counter() - t, 1)
    result["command"] = " ".join(cmd)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("tracks", nargs="+")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--throttle", type=float, help="[autopilot] throttle for every run")
    ap.add_argument("--json", help="write all results here")
    args = ap.parse_args(argv)
    config = None
    if args.throttle is not None:
        folder = Path(tempfile.mkdtemp(prefix="rolle-eval-"))
        config = str(folder / f"throttle-{args.throttle:g}.toml")
        Path(config).write_text(f"[autopilot]\nthrottle = {args.throttle!r}\n", encoding="utf-8")
    results = []
    print(
        "| track | autonomy % | interventions | mean abs CTE (m) | distance (m) | laps | best lap (s) |"
    )
    print("|---|---|---|---|---|---|---|")
    for track in args.tracks:
        r = evaluate(args.model, track, args.seconds, args.seed, config)
        if args.throttle is not None:
            r["throttle"] = args.throttle
        results.append(r)
        lap = "-" if r.get("best_lap_s") is None else f"{r['best_lap_s']:.2f}"
        print(
            f"| {r['track']} | {r['autonomy']:.1f} | {r['interventions']} | {r['mean_abs_cte_m']:.3f} "
            f"| {r['distance_m']:.1f} | {r['laps']} | {lap} |",
            flush=True,
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    return 0 if all(r["autonomy"] >= 98.0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
