"""Collect the default model's training runs, each in conditions drawn from its seed.

    python models/collect_runs.py --work DIR --seconds S TRACK:SEED [TRACK:SEED ...]

For every TRACK:SEED (a shipped track's name or a track file, and the run's seed) it
writes DIR/configs/NAME.toml and runs

    rolle collect --track TRACK --seconds S --seed SEED --config DIR/configs/NAME.toml \
        --data-dir DIR/data/NAME

unless DIR/data/NAME exists already. The seed picks the world (most runs randomised:
`[sim] randomize = true`; some in the plain garden), and, through the config, what a
real car meets from day to day: the light (down to dusk), shadows moving in the wind,
long exposures, the camera's pitch and height a little off, some extra latency, and
the expert's top throttle. Evaluation worlds use seeds this never does (9000 and up).
Prints one line per run with its conditions.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

import numpy as np


def conditions(seed: int, top_throttle: float | None = None) -> dict[str, dict]:
    """The config sections of one run, drawn from its seed (same seed, same run).

    With `top_throttle`, every run's expert may reach that throttle (and `[throttle]
    max_forward` is 1.0), so the recorded throttle is the grip-aware speed profile's
    everywhere: the labels of a model that learns its speed (issue 21), and the extra
    latency is a third of the draw. The draws are the same either way, so the worlds
    are too."""
    rng = np.random.default_rng([seed, 0x706C616E])  # "plan"
    sim: dict[str, object] = {
        "randomize": bool(rng.random() < 0.8),
        "light": round(float(math.exp(rng.uniform(math.log(0.02), math.log(1.3)))), 3)
        if rng.random() < 0.35
        else 1.0,
        "moving_shadows": round(float(rng.uniform(0.3, 0.8)), 2) if rng.random() < 0.25 else 0.0,
        "min_exposure_s": round(float(rng.uniform(0.008, 0.025)), 4)
        if rng.random() < 0.15
        else 0.0,
        "camera_pitch_deg": round(20.0 + float(rng.uniform(-4.0, 4.0)), 2),
        "camera_height_m": round(0.12 + float(rng.uniform(-0.015, 0.015)), 4),
        "latency_s": round(float(rng.uniform(0.0, 0.12)), 3),
    }
    throttle = float(rng.choice([0.3, 0.3, 0.3, 0.4, 0.5]))
    if top_throttle is None:
        return {"sim": sim, "autopilot": {"throttle": throttle}}
    # At the grip limit the expert, who plans for the car's own latency only, leaves the
    # path every 5 s with 70 ms or more on top: a third of the draw (0 to 0.04 s) keeps it on.
    sim["latency_s"] = round(float(sim["latency_s"]) / 3, 3)
    return {"sim": sim, "autopilot": {"throttle": top_throttle}, "throttle": {"max_forward": 1.0}}


def toml(sections: dict[str, dict]) -> str:
    def value(v) -> str:
        return ("true" if v else "false") if isinstance(v, bool) else repr(v)

    lines = []
    for name, values in sections.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {value(v)}" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True, help="scratch folder (configs/ and data/)")
    ap.add_argument("--seconds", type=float, required=True, help="simulated seconds per run")
    ap.add_argument("--rolle", default="rolle", help="the rolle command (default: rolle)")
    ap.add_argument(
        "--top-throttle",
        type=float,
        default=None,
        help="every run's expert may reach this throttle, with [throttle] max_forward = 1.0 "
        "(default: drawn from the seed, 0.3 to 0.5)",
    )
    ap.add_argument(
        "--noise",
        type=float,
        default=None,
        help="rolle collect's steering noise (default: its own, 0.2; at a top throttle of "
        "1.0 that weave leaves the path about every 4 s, 0.1 does not)",
    )
    ap.add_argument("runs", nargs="+", metavar="TRACK:SEED")
    args = ap.parse_args(argv)
    work = Path(args.work)
    (work / "configs").mkdir(parents=True, exist_ok=True)
    for spec in args.runs:
        track, _, seed_text = spec.rpartition(":")
        seed = int(seed_text)
        name = f"{Path(track).stem}-{seed}"
        sections = conditions(seed, args.top_throttle)
        cfg = work / "configs" / f"{name}.toml"
        cfg.write_text(toml(sections), encoding="utf-8")
        s = sections["sim"]
        print(
            f"{name}: {'randomised' if s['randomize'] else 'plain'} world, light {s['light']:g}, "
            f"moving shadows {s['moving_shadows']:g}, min exposure {s['min_exposure_s']:g} s, "
            f"pitch {s['camera_pitch_deg']:g} deg, height {s['camera_height_m']:g} m, "
            f"extra latency {s['latency_s']:g} s, throttle {sections['autopilot']['throttle']:g}",
            flush=True,
        )
        out = work / "data" / name
        if out.exists():
            continue
        cmd = [args.rolle, "collect", "--track", track, "--seconds", f"{args.seconds:g}"]
        cmd += ["--seed", str(seed), "--config", str(cfg), "--data-dir", str(out)]
        if args.noise is not None:
            cmd += ["--noise", f"{args.noise:g}"]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return 0


if __name__ == "__main__":
    sys.exit(main())
