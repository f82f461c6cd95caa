"""`rolle eval`: one scored drive in the simulator (scoring.py), or with `--suite` the
robustness suite (suite.py). The last stdout line is JSON.
"""

from __future__ import annotations

import argparse
import json

from rolle import config
from rolle.cliargs import positive_float, positive_int
from rolle.errors import UserError
from rolle.sim.scoring import Result, autonomy, evaluate  # noqa: F401 - the module's API
from rolle.sim.track import DEFAULT_TRACK, load_track, shipped_tracks

DEFAULT_SECONDS = 60.0


def track_help() -> str:
    return f"a track JSON file, or a shipped track: {', '.join(shipped_tracks())}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--track",
        metavar="NAME_OR_FILE",
        default=None,
        help=f"{track_help()} (default: {DEFAULT_TRACK}; with --suite: every shipped track)",
    )
    who = p.add_mutually_exclusive_group()
    who.add_argument(
        "--model", metavar="FILE.onnx", help="drive with this ONNX steering model (default: none)"
    )
    who.add_argument(
        "--expert",
        action="store_true",
        help="drive with the simulator's expert (the default with --suite)",
    )
    p.add_argument(
        "--seconds",
        type=positive_float,
        default=None,
        help=f"simulated seconds to drive, per cell with --suite (default: {DEFAULT_SECONDS:g})",
    )
    p.add_argument(
        "--seed", type=int, default=None, help="the world's seed (default: 0; --suite: 9000)"
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="rolle.toml: autonomous throttle, camera, crop, [sim] (default: built-in defaults)",
    )
    p.add_argument(
        "--suite",
        action="store_true",
        help="run the robustness suite: every track x condition, a table and a JSON line (default: off)",
    )
    p.add_argument(
        "--tracks",
        metavar="DIR",
        help="with --suite: the track files in DIR instead of the shipped tracks (default: shipped)",
    )
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=None,
        help="with --suite: parallel processes (default: one per available core)",
    )
    p.add_argument(
        "--json",
        metavar="FILE",
        help="with --suite: also write the suite's results to FILE (default: stdout only)",
    )


def eval_command(args) -> int:
    cfg = config.load(args.config)
    seconds = DEFAULT_SECONDS if args.seconds is None else args.seconds
    if args.suite:
        from rolle.sim.suite import DEFAULT_SEED, run_suite_command

        seed = DEFAULT_SEED if args.seed is None else args.seed
        return run_suite_command(cfg, args, seconds, seed)
    for option in ("tracks", "jobs", "json"):
        if getattr(args, option) is not None:
            raise UserError(f"--{option} goes with --suite")
    if not args.expert and args.model is None:
        raise UserError("say who drives: --model FILE.onnx or --expert")
    track = load_track(args.track or DEFAULT_TRACK)
    seed = 0 if args.seed is None else args.seed
    import cv2

    # One core, as the suite's cells: a second OpenCV thread on frames this small bought 2%
    # of wall time for 25% more CPU (/usr/bin/time on `rolle eval --track paper --seconds 60`).
    cv2.setNumThreads(1)
    result = evaluate(cfg, track, seconds, seed, None if args.expert else args.model)
    print(json.dumps(result.to_dict()), flush=True)
    return 0
