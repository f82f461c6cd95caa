"""What `rolle train --throttle-smooth-s` does to a person's throttle labels: a script,
not a test (issue 21 item 2).

A person at the page drives with keys: W steps the throttle up and ramps it on while
held, and letting go is neutral at once. To go at a speed below the limit they tap, so
the recorded throttle jumps between nothing and a ramp many times a second, and a model
cannot learn when the taps fall, only the speed they average to. This bench plays such a
person against the simulator's grip-aware expert (state observations, no camera): the
person wants the expert's throttle, reacts `--reaction-s` late, and holds W while the
throttle they have given so far lags what they wanted (each press or release at least
`--tap-s` long). It then scores the labels `rolle train` would learn from, raw and
averaged over each window, against the expert's own throttle at the same frames:
mean absolute error, correlation, and the error at the frames where the expert brakes
hardest (the 10% with the lowest throttle), so a window that blurs the braking points
shows up.

    python bench/throttle_smoothing.py [--tracks oval,paper,sbend] [--seconds 60]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import rolle.gym  # noqa: E402
from rolle.config import Config  # noqa: E402
from rolle.train.data import THROTTLE_SMOOTH_S, smooth_throttle  # noqa: E402

WINDOWS = (0.0, 0.25, 0.5, 1.0, 2.0)
STEP, RAMP_PER_S = 0.2, 1.2  # web/static/pilot.js KeyboardPilot: throttleStep, throttleRampPerS


def expert_drive(track: str, seconds: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps and the expert's throttle at full throttle allowed, one per camera frame."""
    cfg = Config().replace(autopilot={"throttle": 1.0}, throttle={"max_forward": 1.0})
    env = rolle.gym.TrackEnv(track, observation="state", max_seconds=seconds, config=cfg)
    expert = rolle.gym.expert_policy(env)
    obs, _ = env.reset(seed=seed)
    thr = []
    while True:
        action = expert(obs)
        thr.append(float(action[1]))
        obs, _r, terminated, truncated, _info = env.step(action)
        if terminated or truncated:
            break
    t = np.arange(len(thr)) * env.dt
    env.close()
    return t, np.asarray(thr)


def keyboard_person(
    t: np.ndarray, wanted: np.ndarray, key: float, reaction_s: float, tap_s: float
) -> np.ndarray:
    """The throttle a person on the page's keyboard records while wanting `wanted`.

    The page's KeyboardPilot (web/static/pilot.js): pressing W steps the throttle to 0.2
    of the limit `key`, holding it ramps on at 1.2 a second up to the limit, letting go
    is neutral at once. The person holds W while what they have given lags what they
    wanted, `reaction_s` late, each press or release at least `tap_s` long."""
    dt = float(t[1] - t[0])
    lag = max(0, round(reaction_s / dt))
    late = np.concatenate([np.full(lag, wanted[0]), wanted[: len(wanted) - lag]])
    out = np.zeros_like(wanted)
    owed, held, since, level = 0.0, False, 1e9, 0.0
    for i, w in enumerate(late):
        since += dt
        if since >= tap_s and held != (owed > 0):
            held, since = owed > 0, 0.0
            level = STEP if held else 0.0
        elif held:
            level = min(1.0, level + RAMP_PER_S * dt)
        out[i] = key * level
        owed += min(w, key) - out[i]
    return out


def score(label: np.ndarray, truth: np.ndarray) -> dict:
    hard = truth <= np.quantile(truth, 0.10)
    corr = float(np.corrcoef(label, truth)[0, 1]) if label.std() > 0 else 0.0
    return {
        "mae": float(np.mean(np.abs(label - truth))),
        "corr": corr,
        "mae_braking": float(np.mean(np.abs(label[hard] - truth[hard]))),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--tracks", default="oval,paper,sbend")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--key", type=float, default=1.0, help="the throttle W gives (the slider)")
    ap.add_argument("--reaction-s", type=float, default=0.2)
    ap.add_argument("--tap-s", type=float, default=0.1, help="shortest press or release")
    args = ap.parse_args()

    print(
        f"a keyboard person (W = {args.key:g}, reaction {args.reaction_s:g} s, taps of at least "
        f"{args.tap_s:g} s) against the expert's throttle, {args.seconds:g} s per track"
    )
    print(f"{'track':8s} {'window s':>8s} {'MAE':>7s} {'corr':>6s} {'MAE braking':>12s}")
    totals: dict[float, list[dict]] = {w: [] for w in WINDOWS}
    for track in args.tracks.split(","):
        t, truth = expert_drive(track, args.seconds, args.seed)
        person = keyboard_person(t, truth, args.key, args.reaction_s, args.tap_s)
        for w in WINDOWS:
            s = score(smooth_throttle(t, person, w).astype(np.float64), truth)
            totals[w].append(s)
            print(f"{track:8s} {w:8.2f} {s['mae']:7.3f} {s['corr']:6.2f} {s['mae_braking']:12.3f}")
    print("mean over the tracks:")
    for w in WINDOWS:
        rows = totals[w]
        mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        tag = "  <- rolle train's default" if w == THROTTLE_SMOOTH_S else ""
        print(
            f"{'':8s} {w:8.2f} {mean['mae']:7.3f} {mean['corr']:6.2f} {mean['mae_braking']:12.3f}{tag}"
        )


if __name__ == "__main__":
    main()
