"""examples/ppo_oval.py, a few hundred steps: it trains, scores and exports a policy."""

from __future__ import annotations

import json
import runpy
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip(
    "stable_baselines3", reason="Stable-Baselines3 is not installed: pip install 'rolle[rl]'"
)

import rolle.gym  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "ppo_oval.py"


def load_example():
    return SimpleNamespace(**runpy.run_path(str(EXAMPLE), run_name="example"))


def test_the_ppo_example_trains_scores_and_exports_an_onnx_policy_that_drives_the_same(
    tmp_path, capsys
):
    from stable_baselines3 import PPO

    example = load_example()
    onnx_path, zip_path = tmp_path / "ppo.onnx", tmp_path / "ppo.zip"
    argv = ["--envs", "1", "--max-steps", "256", "--chunk", "128", "--score-seconds", "5"]
    code = example.main([*argv, "--onnx", str(onnx_path), "--save", str(zip_path)])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 256 and summary["envs"] == 1
    assert code == (0 if summary["lapped"] else 1)
    for key in ("autonomy", "laps", "interventions", "best_lap_s", "lap_ratio", "wall_s"):
        assert key in summary

    # The exported policy answers what SB3's own predict answers (a model never reverses
    # the car: the wrapper clips throttle at 0, as the car does).
    model = PPO.load(zip_path, device="cpu")
    env = rolle.gym.TrackEnv("oval", observation="state", random_start=True)
    policy = rolle.gym.onnx_policy(onnx_path, env, throttle=1.0)
    assert policy.outputs == ("steering", "throttle")
    obs, _ = env.reset(seed=4)
    for _ in range(30):
        want, _ = model.predict(obs, deterministic=True)
        got = policy(obs)
        assert got[0] == pytest.approx(want[0], abs=1e-5)
        assert got[1] == pytest.approx(max(0.0, float(want[1])), abs=1e-5)
        obs, *_ = env.step(np.clip(want, -1, 1))
    env.close()
