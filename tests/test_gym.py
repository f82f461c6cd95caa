"""rolle.gym: the simulator as a Gymnasium environment, driven through the emulated chip."""

from __future__ import annotations

import math
import subprocess
import sys

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rolle.gym
from rolle.config import ConfigError
from rolle.gym import STATE_FIELDS, TrackEnv
from rolle.hw.fakebus import pulse_us
from rolle.pipeline.preprocess import INPUT_SHAPE
from rolle.sim.track import TrackError

STEERING, THROTTLE = 0, 8  # the default channels


def state_env(**kwargs) -> TrackEnv:
    return TrackEnv("oval", observation="state", **kwargs)


def pulses(env) -> tuple[float, float]:
    """The two channels' pulses, to the chip's nearest tick (4.07 us at 60 Hz)."""
    bus = env.unwrapped.sim.inputs.bus
    tick = 1e6 / 60 / 4096
    return tuple(round(pulse_us(bus, ch) / tick) * tick for ch in (STEERING, THROTTLE))


def us(value: float) -> float:
    """A pulse width as the chip can put it out at 60 Hz."""
    tick = 1e6 / 60 / 4096
    return round(value / tick) * tick


def drive(env, actions, seed=None):
    """(observations, rewards, infos, how the drive ended) for a list of actions."""
    obs, info = env.reset(seed=seed)
    seen, rewards, infos = [obs], [], [info]
    end = None
    for a in actions:
        obs, r, terminated, truncated, info = env.step(a)
        seen.append(obs)
        rewards.append(r)
        infos.append(info)
        if terminated or truncated:
            end = "terminated" if terminated else "truncated"
            break
    return seen, rewards, infos, end


# -- registration and the API checker --


def test_gymnasium_make_builds_the_registered_environment_with_its_options():
    env = gymnasium.make("RollE/Track-v0", track="oval", observation="state")
    assert isinstance(env.unwrapped, TrackEnv)
    assert env.unwrapped.track.name == "oval"
    assert env.observation_space.shape == (len(STATE_FIELDS),)
    assert env.action_space.shape == (2,)
    assert env.action_space.low.tolist() == [-1, -1] and env.action_space.high.tolist() == [1, 1]
    env.close()


def test_gymnasium_make_imports_rolle_gym_itself_with_the_module_prefix():
    code = (
        "import gymnasium; "
        "env = gymnasium.make('rolle.gym:RollE/Track-v0', track='oval', observation='state'); "
        "print(type(env.unwrapped).__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "TrackEnv"


@pytest.mark.parametrize("observation", ["state", "camera", "pilotnet"])
def test_check_env_passes(observation):
    env = gymnasium.make(
        "RollE/Track-v0",
        track="oval",
        observation=observation,
        random_start=True,
        render_mode="rgb_array",
    ).unwrapped
    check_env(env, skip_render_check=False)
    env.close()


def test_the_observation_spaces_are_the_camera_frame_pilotnets_input_and_the_state():
    cam = TrackEnv("oval")
    assert cam.observation_space.shape == (240, 320, 3) and cam.observation_space.dtype == np.uint8
    net = TrackEnv("oval", observation="pilotnet")
    assert net.observation_space.shape == INPUT_SHAPE
    assert net.observation_space.dtype == np.float32
    obs, _ = net.reset(seed=0)
    assert obs.shape == INPUT_SHAPE and obs.min() >= 0 and obs.max() <= 255
    net.close()


# -- determinism --


def test_the_same_seed_and_actions_give_identical_observations_and_rewards():
    rng = np.random.default_rng(3)
    actions = rng.uniform([-0.4, 0.2], [0.4, 0.8], size=(40, 2)).astype(np.float32)
    env = TrackEnv("oval", random_start=True)
    first = drive(env, actions, seed=7)
    drive(env, actions[::-1], seed=1)  # another drive in between changes nothing
    again = drive(env, actions, seed=7)
    assert all(np.array_equal(a, b) for a, b in zip(first[0], again[0], strict=True))
    assert first[1] == again[1]
    other = drive(env, actions, seed=8)
    assert not np.array_equal(first[0][0], other[0][0])  # another start, other noise
    env.close()


def test_a_fresh_environment_with_the_same_seed_drives_the_same():
    actions = [[0.1, 0.5]] * 30
    a = drive(state_env(random_start=True), actions, seed=11)
    b = drive(state_env(random_start=True), actions, seed=11)
    assert all(np.array_equal(x, y) for x, y in zip(a[0], b[0], strict=True))
    assert a[1] == b[1]


# -- actions go through the actuators and the PCA9685 --


def test_an_action_reaches_the_car_as_pulses_on_the_chips_pins():
    env = state_env()
    env.reset(seed=0)
    assert pulses(env) == (us(1500), us(1500))  # centre and neutral at the start
    env.step([1.0, 1.0])
    # Full right: steering.right_us; full forward: 1500 + max_forward 0.5 of 500 us.
    assert pulses(env) == (us(1800), us(1750))
    env.step([-0.5, -1.0])
    assert pulses(env) == (
        us(1350),
        us(1250),
    )  # half left; full reverse is capped at max_reverse 0.5
    env.close()


def test_latency_s_delays_the_command_on_its_way_to_the_pins():
    # The first frame reaches the software 17.5 ms after its exposure (sensing delay), the
    # Pi 4's inference and the I2C write add 9 ms: 26.5 ms, within the first step. With
    # latency_s = 0.1 it is written at 126.5 ms, in the fifth step.
    quick = state_env()
    quick.reset(seed=0)
    quick.step([1.0, 0.5])
    assert pulses(quick)[0] == us(1800)
    env = state_env(latency_s=0.1)
    env.reset(seed=0)
    for _ in range(4):
        env.step([1.0, 0.5])
    assert pulses(env) == (us(1500), us(1500))  # 125 ms in: still on its way
    env.step([1.0, 0.5])
    assert pulses(env) == (us(1800), us(1625))
    env.close()


def test_the_car_moves_only_from_the_pulses_it_is_given():
    env = state_env()
    _, _, infos, _ = drive(env, [[0.0, 0.0]] * 32, seed=0)
    assert infos[-1]["speed"] == 0.0 and infos[-1]["distance_m"] == 0.0  # neutral: at rest
    _, _, infos, _ = drive(env, [[0.0, 0.5]] * 64, seed=0)
    assert infos[-1]["speed"] > 1.0
    env.close()


# -- bad options and bad actions --


def test_an_unknown_track_is_a_clear_error_that_names_the_shipped_ones():
    with pytest.raises(TrackError, match="no such track file, nor a shipped track .*oval"):
        TrackEnv("nowhere")


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"observation": "lidar"}, ValueError, "observation 'lidar' is not one of camera"),
        ({"on_leave": "stop"}, ValueError, "on_leave 'stop' is not one of terminate"),
        ({"render_mode": "human"}, ValueError, "render_mode 'human' is not supported"),
        ({"friction": -1.0}, ConfigError, r"sim.friction = -1 is outside"),
        ({"latency_s": float("nan")}, ConfigError, "sim.latency_s must be a finite number"),
        ({"max_seconds": 0}, ValueError, "max_seconds must be at least"),
        ({"off_path_m": 3.0}, ValueError, "off_path_m must be at most 2"),
        ({"world_seed": 1.5}, ValueError, "world_seed must be a whole number"),
        ({"sim": {"frction": 0.5}}, ConfigError, "did you mean 'friction'"),
    ],
)
def test_a_bad_option_is_a_one_line_error(kwargs, error, match):
    with pytest.raises(error, match=match):
        TrackEnv("oval", **kwargs)


@pytest.mark.parametrize(
    ("action", "match"),
    [
        ([float("nan"), 0.3], "steering is nan"),
        ([0.0, float("nan")], "throttle is nan"),
        ([0.0, float("inf")], "throttle is inf"),
        ([0.0, 1.5], r"throttle 1.5 is outside \[-1, 1\]"),
        ([-1.01, 0.0], r"steering -1.01 is outside \[-1, 1\]"),
        ([0.2], r"action must be \[steering, throttle\]"),
    ],
)
def test_a_bad_action_is_refused_and_never_reaches_the_pins(action, match):
    env = state_env()
    env.reset(seed=0)
    env.step([0.25, 0.4])
    env.step([0.25, 0.4])
    before, t = pulses(env), env.sim.t
    with pytest.raises(ValueError, match=match):
        env.step(action)
    assert pulses(env) == before and env.sim.t == t  # nothing written, no time passed
    env.close()


def test_step_before_reset_is_an_error():
    with pytest.raises(RuntimeError, match="reset"):
        state_env().step([0.0, 0.0])


# -- reward, termination, truncation, info --


def test_the_reward_is_the_progress_along_the_path():
    env = state_env()
    _, rewards, infos, end = drive(env, [[0.0, 0.4]] * 40, seed=0)
    assert end is None
    assert infos[-1]["progress_m"] > 0.5
    assert math.isclose(sum(rewards), infos[-1]["progress_m"], rel_tol=1e-9)
    env.close()


def test_leaving_the_path_terminates_the_episode_with_the_penalty():
    env = state_env(leave_penalty=7.0)
    _, rewards, infos, end = drive(env, [[1.0, 0.6]] * 400, seed=0)
    assert end == "terminated"
    assert abs(infos[-1]["cte"]) > env.track.width / 2
    progress = infos[-1]["progress_m"] - infos[-2]["progress_m"]
    assert math.isclose(rewards[-1], progress - 7.0)
    assert infos[-1]["interventions"] == 0
    env.close()


def test_off_path_m_lets_the_car_go_further_before_the_episode_ends():
    near = drive(state_env(), [[0.4, 0.6]] * 400, seed=0)
    far = drive(state_env(off_path_m=0.5), [[0.4, 0.6]] * 400, seed=0)
    assert far[3] == "terminated" and len(far[1]) > len(near[1])
    assert abs(far[2][-1]["cte"]) > env_half_width() + 0.5


def env_half_width() -> float:
    return TrackEnv("oval", observation="state").track.width / 2


def test_with_on_leave_intervene_the_car_is_put_back_and_counted_as_rolle_eval_does():
    env = state_env(on_leave="intervene", leave_penalty=5.0)
    _, rewards, infos, end = drive(env, [[1.0, 0.6]] * 200, seed=0)
    assert end is None
    assert infos[-1]["interventions"] >= 1
    assert min(rewards) < -4.0  # each put-back costs the penalty
    env.close()


def test_the_episode_is_truncated_at_the_time_limit():
    env = state_env(max_seconds=0.5)
    _, rewards, infos, end = drive(env, [[0.0, 0.3]] * 100, seed=0)
    assert end == "truncated" and len(rewards) == 16  # 0.5 s at 32 frames a second
    assert math.isclose(infos[-1]["t"], 0.5)
    env.close()


def test_info_carries_cte_speed_laps_lap_times_and_interventions():
    env = state_env()
    _, info = env.reset(seed=0)
    for key in ("cte", "speed", "laps", "lap_times_s", "interventions", "t", "progress_m"):
        assert key in info
    assert info["laps"] == 0 and info["lap_times_s"] == [] and info["interventions"] == 0
    env.close()


def test_info_says_when_the_car_goes_the_wrong_way_and_for_how_long():
    env = state_env()
    _, info = env.reset(seed=0)
    assert info["wrong_way"] is False and info["wrong_way_s"] == 0.0
    for _ in range(32 * 4):  # reversing along the path for 4 s: well over a metre back
        _, _, terminated, _, info = env.step(np.array([0.0, -0.6], np.float32))
        if terminated:
            break
    assert info["wrong_way"] is True and info["wrong_way_s"] > 0.0
    assert info["lap_times_s"] == []
    env.close()


def test_the_expert_laps_and_info_times_the_lap():
    env = state_env(max_seconds=25)
    expert = rolle.gym.expert_policy(env)
    obs, info = env.reset(seed=0)
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(expert(obs))
        done = terminated or truncated
    assert not terminated
    assert info["laps"] == 1 and len(info["lap_times_s"]) == 1
    assert 15 < info["lap_times_s"][0] < 25
    env.close()


def test_the_state_vector_names_its_fields_and_follows_the_car():
    env = state_env()
    obs, _ = env.reset(seed=0)
    fields = dict(zip(STATE_FIELDS, obs.tolist(), strict=True))
    assert fields["speed_m_s"] == 0 and abs(fields["cte_m"]) < 1e-3
    assert abs(fields["heading_error_rad"]) < 0.05
    assert min(fields["lap_fraction"], 1 - fields["lap_fraction"]) < 0.01  # on the start line
    assert 0 <= fields["lap_fraction"] < 1
    for _ in range(20):
        obs, *_ = env.step([1.0, 0.4])
    fields = dict(zip(STATE_FIELDS, obs.tolist(), strict=True))
    assert fields["speed_m_s"] > 0.3 and fields["steering"] > 0.5  # turning right
    assert fields["yaw_rate_rad_s"] < 0 and fields["heading_error_rad"] < 0
    env.close()


# -- rendering --


def test_render_draws_the_car_and_its_trace_on_the_top_view():
    env = state_env(render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(60):
        env.step([0.0, 0.5])
    img = env.render()
    assert img.shape == first.shape and img.dtype == np.uint8 and img.shape[2] == 3
    red = (img[..., 0] > 180) & (img[..., 1] < 90) & (img[..., 2] < 90)  # the car's body, RGB
    orange = (img[..., 0] > 200) & (img[..., 1] > 100) & (img[..., 1] < 180) & (img[..., 2] < 60)
    assert red.sum() > 50 and orange.sum() > 50
    assert not np.array_equal(first, img)
    env.close()


def test_render_without_a_render_mode_returns_none():
    env = state_env()
    env.reset(seed=0)
    assert env.render() is None


# -- vectorised --


def test_async_vector_env_steps_two_environments_in_their_own_processes():
    envs = gymnasium.vector.AsyncVectorEnv(
        [lambda: TrackEnv("oval", observation="state", random_start=True)] * 2
    )
    obs, _ = envs.reset(seed=[1, 2])
    assert obs.shape == (2, len(STATE_FIELDS)) and not np.array_equal(obs[0], obs[1])
    for _ in range(10):
        obs, rewards, *_ = envs.step(np.tile([0.0, 0.5], (2, 1)).astype(np.float32))
    assert rewards.shape == (2,)
    envs.close()
