"""How fast a car may go that knows only what its camera sees, against the expert, who
knows the whole track.

    python models/sight_limit.py [TRACK ...] [--model MODEL.onnx] [--speeds 3.1,3.4,4.0]
        [--randomize] [--seconds 60] [--seed 9000] [--jobs 2] [--config rolle.toml]

The model sees one frame: the road up to the top row of its crop, `sight_m` ahead of the
camera (from the camera's height, pitch and field of view and `[preprocess] crop_top`).
A bend beyond that is invisible to it. A driver who must be able to slow for any bend a
track may have, once that bend comes into view, can go no faster than

    v_sight = sqrt(v_bend(min_radius)^2 + 2 * a_brake * sight_m)

with the expert's own grip share in the bend and braking share (rolle.sim.expert's
SpeedProfile) and the tightest radius the random tracks allow. The expert is not so
limited: its speed profile reads the track's curvature from the map, however far ahead.

With TRACKs, the expert then drives each of them (`rolle eval --expert`, its
`[autopilot] throttle` chosen so that its top speed on flat ground is each of --speeds,
and once uncapped), beside the model if one is given: what a top speed costs in lap
time, and where the model's best lap falls among them. Prints Markdown.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import inspect
import math
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from eval_tracks import evaluate
from lap_ratios import config_text

from rolle.config import Config, load
from rolle.sim.camera import CameraModel
from rolle.sim.car import CarParams, G
from rolle.sim.expert import SpeedProfile
from rolle.sim.track import load_track, random_track_data

# the tightest radius a random track may have (models/make_tracks.py's default too)
MIN_RADIUS_M = inspect.signature(random_track_data).parameters["min_radius"].default


@dataclass(frozen=True)
class SightLimit:
    sight_m: float  # road seen ahead of the camera, at the top row of the model's crop
    bend_speed_m_s: float  # the expert's speed in the tightest bend a track may have
    brake_m_s2: float  # the expert's braking
    speed_m_s: float  # the highest speed from which it slows for that bend within sight


def sight_limit(cfg: Config, min_radius_m: float = MIN_RADIUS_M) -> SightLimit:
    cam = CameraModel.from_config(cfg)
    sight = cam.row_distance(cfg.preprocess.crop_top * cam.height)
    p = CarParams.from_config(cfg)
    shares = inspect.signature(SpeedProfile).parameters
    grip, brake = shares["grip_share"].default, shares["brake_share"].default
    mu_g = p.friction * p.front_grip * G if p.dynamic else 2 * G  # as SpeedProfile reads it
    bend = math.sqrt(grip * mu_g * min_radius_m)
    a = brake * mu_g
    return SightLimit(sight, bend, a, math.sqrt(bend**2 + 2 * a * sight))


def throttle_for_speed(cfg: Config, speed_m_s: float) -> float:
    """The throttle whose steady speed on flat ground is `speed_m_s`, at max_forward 1
    (the expert's own SpeedProfile.throttle_for; any track serves, the motor is the car's)."""
    profile = SpeedProfile(load_track("oval"), CarParams.from_config(cfg), 1.0, 1.0)
    return profile.throttle_for(speed_m_s)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tracks", nargs="*")
    ap.add_argument("--model", help="a model to place among the expert's laps (uncapped)")
    ap.add_argument("--speeds", default="", help="the expert's top speeds, m/s, comma-separated")
    ap.add_argument("--randomize", action="store_true", help="[sim] randomize = true")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=9000)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--config", help="a rolle.toml for the camera and the car (default: built in)")
    args = ap.parse_args(argv)
    try:
        speeds = [float(s) for s in args.speeds.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--speeds must be numbers in m/s, comma-separated, not {args.speeds!r}")
    if any(not 0 < s < 100 for s in speeds):
        ap.error("every --speeds value must be above 0 m/s")
    cfg = load(args.config) if args.config else Config()
    lim = sight_limit(cfg)
    if math.isinf(lim.sight_m):
        print(
            "the crop reaches the horizon: what the camera sees is limited by resolution, not geometry"
        )
        return 0
    print(
        f"sight {lim.sight_m:.2f} m ahead of the camera; tightest bend (radius "
        f"{MIN_RADIUS_M:g} m) at {lim.bend_speed_m_s:.2f} m/s; braking {lim.brake_m_s2:.2f} "
        f"m/s^2: sight-limited top speed **{lim.speed_m_s:.2f} m/s**"
    )
    if not args.tracks:
        return 0
    caps = [(f"expert, top {s:g} m/s", throttle_for_speed(cfg, s)) for s in speeds]
    caps.append(("expert, uncapped", 1.0))
    with tempfile.TemporaryDirectory() as tmp:

        def config_file(cap: float) -> str:
            path = Path(tmp) / f"cap-{cap:.4f}.toml"
            path.write_text(config_text(cap, 1.0, args.randomize), encoding="utf-8")
            return str(path)

        who = [(name, "expert", config_file(cap)) for name, cap in caps]
        if args.model:
            who.append((f"model {Path(args.model).name}", args.model, config_file(1.0)))
        with concurrent.futures.ThreadPoolExecutor(max(1, args.jobs)) as pool:
            jobs = {
                (track, name): pool.submit(evaluate, m, track, args.seconds, args.seed, c)
                for track in args.tracks
                for name, m, c in who
            }
            results = {key: job.result() for key, job in jobs.items()}
    print(
        f"\n{'randomised' if args.randomize else 'plain'} worlds, seed {args.seed}, {args.seconds:g} s"
    )
    print(
        "| track | driver | autonomy % | best lap (s) | against the uncapped expert | top speed (m/s) |"
    )
    print("|---|---|---|---|---|---|")
    for track in args.tracks:
        best = results[(track, "expert, uncapped")].get("best_lap_s")
        for name, *_ in who:
            r = results[(track, name)]
            lap = r.get("best_lap_s")
            ratio = f"{lap / best:.3f}" if lap and best else "-"
            print(
                f"| {r['track']} | {name} | {r['autonomy']:.1f} | "
                f"{'-' if lap is None else f'{lap:.2f}'} | {ratio} | {r['max_speed_m_s']:.2f} |"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
