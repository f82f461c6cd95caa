"""A policy scored with `rolle eval`'s numbers: autonomy, interventions, laps, lap times,
and the best lap against the expert's under the same settings (the lap ratio).

    env = scoring_env("paper", seconds=60, seed=0, observation="pilotnet")
    result = score(env, onnx_policy("models/pilotnet.onnx", env))

A scoring environment drives as `rolle eval` does: from rest on the start line, for a
fixed time, and a car whose centre leaves the path is put back on it and counted as an
intervention (6 s each in the autonomy score) instead of ending the drive.
"""

from __future__ import annotations

from collections.abc import Callable

from rolle.gym.env import TrackEnv
from rolle.sim.scoring import Result, evaluate
from rolle.sim.track import DEFAULT_TRACK


def scoring_env(
    track=DEFAULT_TRACK,
    *,
    seconds: float = 60.0,
    seed: int = 0,
    observation: str = "pilotnet",
    **kwargs,
) -> TrackEnv:
    """A TrackEnv set up as `rolle eval --track T --seconds S --seed N` drives."""
    return TrackEnv(
        track,
        observation=observation,
        world_seed=seed,
        max_seconds=seconds,
        on_leave="intervene",
        random_start=False,
        **kwargs,
    )


def score(
    env,
    policy: Callable,
    name: str | None = None,
    expert_lap: bool = True,
    expert_throttle: float | None = None,
) -> dict:
    """Drive one episode of a scoring environment with `policy` (obs -> action) and return
    what `rolle eval` prints for it (speeds included), and, with `expert_lap`, the
    expert's best lap under the same settings (`expert_best_lap_s`, from `rolle eval`'s own
    expert drive) and `lap_ratio` (the policy's best lap over it; null without laps).

    The expert's top throttle is `[autopilot] throttle`, as in `rolle eval --suite`; a
    policy that chooses its own throttle is fairly compared with `expert_throttle=1.0`
    (the expert then drives at the grip its speed profile allows)."""
    env: TrackEnv = env.unwrapped
    if env.on_leave != "intervene" or env.random_start:
        raise ValueError("score() needs an environment made by scoring_env() (eval's rules)")
    # The camera's noise seeded by the world's seed, as in `rolle eval`.
    obs, info = env.reset(options={"start_index": 0, "sensor_seed": env.world_seed})
    done = False
    while not done:
        obs, _reward, terminated, truncated, info = env.step(policy(obs))
        done = terminated or truncated
    driver = name or getattr(policy, "name", type(policy).__name__)
    # mean_speed_m_s and max_speed_m_s as `rolle eval` samples them, at every frame
    result = Result.of(env.sim, env.stats, driver, env.max_seconds).to_dict()
    if expert_lap:
        cfg = env.config
        if expert_throttle is not None:
            cfg = cfg.replace(autopilot={"throttle": expert_throttle})
        expert = evaluate(cfg, env.track, env.max_seconds, env.world_seed)
        result["expert_best_lap_s"] = expert.best_lap_s
        ratio = None
        if result["best_lap_s"] and expert.best_lap_s:
            ratio = round(result["best_lap_s"] / expert.best_lap_s, 3)
        result["lap_ratio"] = ratio
    return result
