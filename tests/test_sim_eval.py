"""`rolle eval`: closed-loop scores, determinism, and the model in the loop."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rolle.cli import main
from rolle.config import Config
from rolle.pipeline import model as model_module
from rolle.sim.car import G
from rolle.sim.evaluate import autonomy, evaluate
from rolle.sim.track import load_track, random_track_data, shipped_tracks

KEYS = [
    "track",
    "driver",
    "seconds",
    "distance_m",
    "laps",
    "interventions",
    "autonomy",
    "mean_abs_cte_m",
    "max_lateral_accel_m_s2",
    "lap_times_s",
    "best_lap_s",
    "wrong_way_s",
    "mean_speed_m_s",  # issue 21 appended these two
    "max_speed_m_s",
]


def eval_json(capsys, *args) -> dict:
    assert main(["eval", *args]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    result = json.loads(last)
    assert list(result) == KEYS
    return result


@pytest.mark.parametrize("track", shipped_tracks())
def test_the_expert_scores_100_on_every_shipped_track(capsys, track):
    result = eval_json(capsys, "--track", track, "--expert", "--seconds", "90")
    assert result["interventions"] == 0 and result["autonomy"] == 100.0
    assert result["laps"] >= 1
    assert result["distance_m"] == pytest.approx(0.86 * 90, rel=0.03)
    assert result["mean_abs_cte_m"] < 0.05
    assert result["driver"] == "expert" and result["seconds"] == 90.0


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_the_expert_scores_100_on_a_random_track_it_has_never_seen(tmp_path, capsys, seed):
    data = random_track_data(np.random.default_rng(seed), min_radius=0.8, width=0.8)
    path = tmp_path / "unseen.json"
    path.write_text(json.dumps(data))
    result = eval_json(capsys, "--track", str(path), "--expert", "--seconds", "60")
    assert result["interventions"] == 0 and result["autonomy"] == 100.0
    assert result["track"] == "random"


def test_the_same_seed_gives_the_same_line(capsys, tmp_path):
    a = eval_json(capsys, "--track", "sbend", "--expert", "--seconds", "20", "--seed", "4")
    b = eval_json(capsys, "--track", "sbend", "--expert", "--seconds", "20", "--seed", "4")
    assert a == b


def test_autonomy_follows_the_pilotnet_definition():
    assert autonomy(0, 60) == 100.0
    assert autonomy(1, 60) == pytest.approx(90.0)
    assert autonomy(5, 60) == pytest.approx(50.0)
    assert autonomy(20, 60) == 0.0  # floored


def test_throttle_comes_from_the_config(tmp_path, capsys):
    cfg = tmp_path / "rolle.toml"
    cfg.write_text("[autopilot]\nthrottle = 0.2\n")
    result = eval_json(
        capsys, "--track", "oval", "--expert", "--seconds", "30", "--config", str(cfg)
    )
    assert result["distance_m"] == pytest.approx(0.56 * 30, rel=0.05)  # 0.1 of 6 m/s, less rolling


class FakeModels:
    """A stand-in for rolle.pipeline.model's SteeringModel, recording what it is given."""

    def __init__(self, monkeypatch, steering: float):
        self.inputs = []
        owner = self

        class SteeringModel:
            def __init__(self, path, threads=1):
                self.path, self.threads = path, threads

            def predict(self, chw):
                owner.inputs.append(chw)
                return steering

        monkeypatch.setattr(model_module, "SteeringModel", SteeringModel)


@pytest.fixture
def model_file(tmp_path):
    p = tmp_path / "pilot.onnx"
    p.write_bytes(b"not inspected by the fake")
    return p


def test_a_model_sees_preprocessed_frames_and_its_steering_reaches_the_car(monkeypatch, model_file):
    fake = FakeModels(monkeypatch, steering=1.0)  # always full right: it must leave the path
    result = evaluate(Config(), "oval", 6, seed=0, model=str(model_file))
    assert result.driver == "pilot.onnx"
    assert len(fake.inputs) == 6 * 32
    assert fake.inputs[0].shape == (3, 66, 200) and fake.inputs[0].dtype == np.float32
    assert result.interventions > 0 and result.autonomy < 100


def test_a_model_that_drives_straight_on_the_oval_goes_off_at_the_first_bend(
    monkeypatch, model_file
):
    FakeModels(monkeypatch, steering=0.0)
    result = evaluate(Config(), "oval", 10, seed=0, model=str(model_file))
    assert result.interventions >= 1


def test_a_missing_model_file_is_a_one_line_error(tmp_path, capsys):
    assert main(["eval", "--track", "oval", "--model", str(tmp_path / "none.onnx")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_eval_drives_a_real_onnx_model_through_onnxruntime(tmp_path, capsys):
    from browser_helpers import tiny_model

    path = tiny_model(tmp_path / "straight.onnx", steering=0.0)
    args = ["--track", "oval", "--model", str(path), "--seconds", "10", "--seed", "3"]
    first = eval_json(capsys, *args)
    assert first["driver"] == "straight.onnx"
    assert first["interventions"] >= 1  # straight ahead leaves the oval at its first bend
    assert eval_json(capsys, *args) == first  # rendering and inference are deterministic too


def test_at_full_throttle_the_car_slides_off_the_tight_track_unless_it_slows_for_the_bends():
    cfg = Config().replace(autopilot={"throttle": 1.0})  # 3 m/s; sbend's hairpin: 0.88 m
    flat_out = evaluate(cfg, "sbend", 30, speed_profile=False)
    assert flat_out.interventions >= 1
    careful = evaluate(cfg, "sbend", 30)  # the expert's grip-aware speed profile
    assert careful.interventions == 0
    slow = evaluate(Config(), "sbend", 60)
    assert careful.best_lap_s < 0.75 * slow.best_lap_s


def test_lateral_acceleration_stays_within_the_grip():
    cfg = Config().replace(autopilot={"throttle": 1.0})
    mu_g = cfg.sim.friction * G
    result = evaluate(cfg, "sbend", 20, speed_profile=False)
    assert 0.7 * mu_g < result.max_lateral_accel_m_s2 <= 1.05 * mu_g
    gentle = evaluate(Config(), "sbend", 20)
    assert gentle.max_lateral_accel_m_s2 < 0.3 * mu_g


def test_the_experts_cross_track_error_grows_with_latency():
    ctes = [
        evaluate(Config().replace(sim={"latency_s": s}), "oval", 20).mean_abs_cte_m
        for s in (0.0, 0.1, 0.2, 0.3)
    ]
    assert ctes == sorted(ctes) and ctes[-1] > 2 * ctes[0]


def test_laps_are_timed_from_the_start_line():
    result = evaluate(Config(), "oval", 60)
    length = load_track("oval").length
    assert len(result.lap_times_s) == result.laps == 2
    first, second = result.lap_times_s
    assert first > second  # the first lap starts from rest
    assert second == pytest.approx(length / 0.86, rel=0.03)
    assert result.best_lap_s == second


def test_an_unknown_track_is_one_line_naming_the_shipped_ones(capsys):
    assert main(["eval", "--track", "nowhere", "--expert"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nowhere" in err
    assert all(name in err for name in shipped_tracks())


def test_the_track_defaults_to_the_papers(capsys):
    result = eval_json(capsys, "--expert", "--seconds", "2")
    assert result["track"] == "paper"


@pytest.mark.parametrize("command", ["eval", "collect"])
def test_help_lists_the_shipped_tracks_and_every_options_default(capsys, command):
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert all(name in text for name in shipped_tracks())
    from rolle.cli import build_parser

    sub = build_parser(command)._subparsers._group_actions[0].choices[command]
    for action in sub._actions:
        if action.dest != "help":
            assert "default" in (action.help or ""), action.dest


def test_a_throttle_model_capped_at_0_3_is_never_faster_than_a_constant_0_3(tmp_path):
    from browser_helpers import tiny_model

    cfg = Config().replace(autopilot={"throttle": 0.3}, throttle={"max_forward": 1.0})
    eager = tiny_model(tmp_path / "eager.onnx", 0.0, throttle=1.0)  # asks for full throttle
    constant = tiny_model(tmp_path / "constant.onnx", 0.0)
    capped = evaluate(cfg, "oval", 8.0, model=str(eager)).to_dict()
    steady = evaluate(cfg, "oval", 8.0, model=str(constant)).to_dict()
    assert capped["max_speed_m_s"] > 0.5
    assert capped["max_speed_m_s"] <= steady["max_speed_m_s"] * 1.05
    # uncapped, the same model is faster: its own throttle drives
    fast = evaluate(cfg.replace(autopilot={"throttle": 1.0}), "oval", 8.0, model=str(eager))
    assert fast.max_speed_m_s > 1.5 * capped["max_speed_m_s"]
