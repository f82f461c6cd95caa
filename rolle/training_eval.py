"""The evaluation a training job runs once its model is kept, beside the active model's.

Two short checks, each at the job's low priority and never in the daemon's process:
- closed loop: `rolle eval` in the simulator on a few shipped tracks for a few seconds
  each (autonomy, mean |CTE|); `rolle eval` runs its model unsandboxed, so it is run only
  for models this daemon trained or shipped (an upload runs only in the sandbox, and its
  row says so);
- open loop: the job's held-out run (one not trained on), scored as `POST
  /api/runs/{id}/score` does, with the model in its sandbox process (mse, mae).

A step that fails is reported in its place (`error`); the model stays kept either way.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from rolle.pipeline import scoring
from rolle.train import card as cards

TRACKS = ("paper", "sbend")
SECONDS = 10.0
EVAL_TIMEOUT_S = 120.0


def sim_eval(model: Path, tracks=TRACKS, seconds: float = SECONDS) -> dict:
    """Closed loop on each track: `{"tracks": [{"track", "autonomy", "mean_abs_cte_m"}]}`."""
    rows = []
    for track in tracks:
        argv = [sys.executable, "-m", "rolle", "eval", "--track", track, "--model", str(model)]
        argv += ["--seconds", f"{seconds:g}"]
        try:
            done = subprocess.run(
                argv, capture_output=True, text=True, timeout=EVAL_TIMEOUT_S, check=False
            )
            line = json.loads(done.stdout.strip().splitlines()[-1])
            rows.append({k: line.get(k) for k in ("track", "autonomy", "mean_abs_cte_m", "laps")})
        except (subprocess.TimeoutExpired, ValueError, IndexError) as exc:
            rows.append({"track": track, "error": f"evaluation failed: {exc}"})
    return {"tracks": rows, "seconds": seconds}


def holdout_score(run_dir: Path, scorer) -> dict:
    """Open loop on a held-out run, the model in its sandbox (`scorer` a context manager)."""
    with scorer as model:
        result = scoring.score_run_dir(run_dir, model)
    return {k: result.get(k) for k in ("run", "frames", "mse", "mae")}


def may_run_unsandboxed(source: str | None) -> bool:
    """`rolle eval` loads its model in its own process: only for models of our own making."""
    return source in ("trained", "shipped")


def evaluate(job, subjects: list[tuple[str, Path, str]], holdout: Path | None, scorer_of) -> dict:
    """`{role: {"name", "sim", "holdout"?}}` for each (role, model path, card source) of
    `subjects` (the new model, then the active one); stops early, keeping what is done,
    when the job is cancelled."""
    out: dict = {}
    for role, path, source in subjects:
        if job.stopping():
            break
        row: dict = {"name": path.name}
        job.detail["stage"] = f"evaluating {path.name}"
        if may_run_unsandboxed(source):
            row["sim"] = sim_eval(path)
        else:
            row["sim"] = {"error": "not evaluated in the simulator: an upload runs only sandboxed"}
        if holdout is not None and not job.stopping():
            try:
                row["holdout"] = holdout_score(holdout, scorer_of(path))
            except Exception as exc:  # a model that fails in its sandbox: said in its place
                row["holdout"] = {"error": f"scoring failed: {exc}"}
        out[role] = row
    return out


def add_to_card(model: Path, evaluation: dict) -> None:
    """The evaluation goes into the kept model's card (written atomically)."""
    path = cards.card_path(model)
    card = cards.read(path) or {}
    cards.write(path, card | {"evaluation": evaluation})
