"""The default model's recipe scripts (models/): the conditions each training run is
collected in, and the lap ratios the shipped model is measured by."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rolle.config import Config, loads

MODELS = Path(__file__).resolve().parent.parent / "models"
sys.path.insert(0, str(MODELS))

import collect_runs  # noqa: E402
import lap_ratios  # noqa: E402
import sight_limit  # noqa: E402


@pytest.mark.parametrize("seed", [1, 5, 102, 117])
def test_a_top_throttle_keeps_the_seeds_world_and_lets_the_expert_reach_it(seed):
    plain = collect_runs.conditions(seed)
    fast = collect_runs.conditions(seed, top_throttle=1.0)
    cfg = loads(collect_runs.toml(fast))
    assert cfg.autopilot.throttle == 1.0
    assert cfg.throttle.max_forward == 1.0
    # the same world, light, shadows and camera; a third of the extra latency
    same = {k: v for k, v in plain["sim"].items() if k != "latency_s"}
    assert {k: v for k, v in fast["sim"].items() if k != "latency_s"} == same
    assert fast["sim"]["latency_s"] == pytest.approx(plain["sim"]["latency_s"] / 3, abs=1e-3)
    assert fast["sim"]["latency_s"] <= 0.04 + 1e-9


def test_without_a_top_throttle_the_runs_are_those_of_the_steering_only_recipe():
    sections = collect_runs.conditions(3)
    assert set(sections) == {"sim", "autopilot"}
    assert sections["autopilot"]["throttle"] in (0.3, 0.4, 0.5)
    assert loads(collect_runs.toml(sections)).throttle.max_forward == 0.5


def test_the_lap_ratio_settings_are_one_config_for_model_and_expert():
    cfg = loads(lap_ratios.config_text(0.7, 1.0, True))
    assert (cfg.autopilot.throttle, cfg.throttle.max_forward, cfg.sim.randomize) == (
        0.7,
        1.0,
        True,
    )
    assert lap_ratios.ratio({"best_lap_s": 11.0}, {"best_lap_s": 10.0}) == 1.1
    assert lap_ratios.ratio({"best_lap_s": None}, {"best_lap_s": 10.0}) is None


def test_the_expert_against_itself_laps_at_a_ratio_of_one(tmp_path):
    out = tmp_path / "laps.json"
    cmd = [sys.executable, str(MODELS / "lap_ratios.py"), "expert", "oval"]
    cmd += ["--cap", "1.0", "--seconds", "16", "--jobs", "2", "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "| oval | 100.0 | 0 |" in proc.stdout
    result = json.loads(out.read_text())
    (row,) = result["tracks"]
    assert row["lap_ratio"] == 1.0
    assert row["model"]["best_lap_s"] == row["expert"]["best_lap_s"] > 0
    assert result["passed"] is True


def test_the_default_camera_sees_1_4_m_and_a_car_limited_by_it_tops_out_near_3_1_m_s():
    lim = sight_limit.sight_limit(Config())
    assert lim.sight_m == pytest.approx(1.40, abs=0.01)
    # sqrt(v_bend^2 + 2 a d): slowed from it within sight, it takes the tightest bend
    assert lim.speed_m_s**2 == pytest.approx(
        lim.bend_speed_m_s**2 + 2 * lim.brake_m_s2 * 1.396, 1e-3
    )
    assert lim.speed_m_s == pytest.approx(3.14, abs=0.01)


def test_a_camera_pitched_up_sees_further_and_a_wider_bend_allows_more_speed():
    base = sight_limit.sight_limit(Config())
    up = sight_limit.sight_limit(Config().replace(sim={"camera_pitch_deg": 12.0}))
    assert up.sight_m > base.sight_m and up.speed_m_s > base.speed_m_s
    wide = sight_limit.sight_limit(Config(), min_radius_m=2.0)
    assert wide.bend_speed_m_s > base.bend_speed_m_s and wide.speed_m_s > base.speed_m_s


@pytest.mark.parametrize("speed", [1.0, 3.14, 4.5])
def test_the_throttle_for_a_top_speed_is_the_one_whose_steady_speed_it_is(speed):
    from rolle.sim.car import CarParams
    from rolle.sim.expert import SpeedProfile
    from rolle.sim.track import load_track

    cfg = Config()
    throttle = sight_limit.throttle_for_speed(cfg, speed)
    profile = SpeedProfile(load_track("oval"), CarParams.from_config(cfg), 1.0, 1.0)
    assert profile.speed_at(throttle) == pytest.approx(speed, abs=1e-9)


def test_a_bad_speed_list_is_one_line_and_runs_nothing():
    cmd = [sys.executable, str(MODELS / "sight_limit.py"), "oval", "--speeds", "3,fast"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--speeds must be numbers" in proc.stderr.splitlines()[-1]
    assert "| oval |" not in proc.stdout
