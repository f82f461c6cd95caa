"""A model's best laps against the expert's under the same settings, track by track.

    python models/lap_ratios.py MODEL.onnx TRACK [TRACK ...] [--cap 1.0] [--max-forward 1.0]
        [--randomize] [--seconds 60] [--seed 9000] [--jobs 2] [--json OUT]

For every TRACK (a shipped track's name or a track file) the model and the expert each
drive `rolle eval` with one config: `[autopilot] throttle` = the cap (the highest
throttle a two-output model may choose, the constant one for a steering-only model or
the expert), `[throttle] max_forward`, and `[sim] randomize`. Prints a Markdown table
(autonomy, best laps, `lap_ratio` = the model's best lap over the expert's, mean and
top speeds) and writes every result as JSON. Exits 0 when every track keeps 98%
autonomy and a lap ratio within --limit.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import sys
import tempfile
from pathlib import Path

from eval_tracks import evaluate

PASS_AUTONOMY = 98.0


def config_text(cap: float, max_forward: float, randomize: bool) -> str:
    return (
        f"[autopilot]\nthrottle = {cap!r}\n[throttle]\nmax_forward = {max_forward!r}\n"
        f"[sim]\nrandomize = {'true' if randomize else 'false'}\n"
    )


def ratio(model: dict, expert: dict) -> float | None:
    a, b = model.get("best_lap_s"), expert.get("best_lap_s")
    return round(a / b, 3) if a and b else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("tracks", nargs="+")
    ap.add_argument("--cap", type=float, default=1.0, help="[autopilot] throttle (default 1.0)")
    ap.add_argument("--max-forward", type=float, default=1.0, help="[throttle] max_forward")
    ap.add_argument("--randomize", action="store_true", help="[sim] randomize = true")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=9000, help="the worlds' seed (default 9000)")
    ap.add_argument("--jobs", type=int, default=2, help="parallel rolle eval processes")
    ap.add_argument("--limit", type=float, default=1.10, help="the lap ratio that passes")
    ap.add_argument("--json", help="write all results here")
    args = ap.parse_args(argv)
    folder = Path(tempfile.mkdtemp(prefix="rolle-laps-"))
    config = folder / "settings.toml"
    config.write_text(config_text(args.cap, args.max_forward, args.randomize), encoding="utf-8")
    with concurrent.futures.ThreadPoolExecutor(max(1, args.jobs)) as pool:
        jobs = {
            (track, who): pool.submit(evaluate, who, track, args.seconds, args.seed, str(config))
            for track in args.tracks
            for who in (args.model, "expert")
        }
        results = {key: job.result() for key, job in jobs.items()}
    print(
        f"cap {args.cap:g}, max_forward {args.max_forward:g}, "
        f"{'randomised' if args.randomize else 'plain'} worlds, seed {args.seed}, "
        f"{args.seconds:g} s a track"
    )
    print(
        "| track | autonomy % | interventions | best lap, model (s) | best lap, expert (s) "
        "| lap ratio | mean speed, model / expert (m/s) | top speed, model / expert (m/s) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    rows, passed = [], True
    for track in args.tracks:
        m, e = results[(track, args.model)], results[(track, "expert")]
        r = ratio(m, e)
        passed &= m["autonomy"] >= PASS_AUTONOMY and r is not None and r <= args.limit

        def lap(x: dict) -> str:
            return "-" if x.get("best_lap_s") is None else f"{x['best_lap_s']:.2f}"

        print(
            f"| {m['track']} | {m['autonomy']:.1f} | {m['interventions']} | {lap(m)} | {lap(e)} "
            f"| {'-' if r is None else f'{r:.3f}'} "
            f"| {m['mean_speed_m_s']:.2f} / {e['mean_speed_m_s']:.2f} "
            f"| {m['max_speed_m_s']:.2f} / {e['max_speed_m_s']:.2f} |",
            flush=True,
        )
        rows.append({"track": m["track"], "model": m, "expert": e, "lap_ratio": r})
    if args.json:
        out = {
            "model": args.model,
            "cap": args.cap,
            "max_forward": args.max_forward,
            "randomize": args.randomize,
            "seed": args.seed,
            "seconds": args.seconds,
            "tracks": rows,
            "passed": passed,
        }
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
