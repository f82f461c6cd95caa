"""PPO (Stable-Baselines3) learns to lap the oval from state observations.

    pip install 'rolle[rl]'
    python examples/ppo_oval.py [--envs 2] [--max-steps 1000000] [--onnx ppo_oval.onnx]

Training environments start at random points of the oval and end when the car's centre
leaves the path (TrackEnv's default reward: metres of progress along the centreline, 1
off for leaving). After every `--chunk` steps the deterministic policy is scored as
`rolle eval` scores a driver (60 s from the start line, put back and counted when it
leaves the path); training stops once it laps with no intervention. The last stdout line
is JSON: steps, wall time and that score. `--onnx FILE` exports the policy as an ONNX
model ([N, 8] state in, [N, 2] steering and throttle out) that rolle.gym.onnx_policy
drives; docs/gym.md says how to take a policy to the real car.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import rolle.gym
import rolle.pipeline.model

TRACK = "oval"


def train_env(seconds: float = 30.0):
    return rolle.gym.TrackEnv(TRACK, observation="state", random_start=True, max_seconds=seconds)


def lap_score(model: PPO, seconds: float = 60.0, expert: bool = False) -> dict:
    """The policy driving as `rolle eval` scores a driver; with `expert`, its best lap
    against the expert's at full throttle (it chooses its own throttle too)."""
    env = rolle.gym.scoring_env(TRACK, seconds=seconds, observation="state")
    try:
        return rolle.gym.score(
            env,
            lambda obs: model.predict(obs, deterministic=True)[0],
            "ppo",
            expert_lap=expert,
            expert_throttle=1.0,
        )
    finally:
        env.close()


def export_onnx(model: PPO, path: str) -> None:
    """The deterministic policy as ONNX, its actions clipped to [-1, 1] as SB3 clips them."""
    import onnx

    class Actor(torch.nn.Module):
        def __init__(self, policy) -> None:
            super().__init__()
            self.policy = policy

        def forward(self, obs):
            actions, _values, _log_prob = self.policy(obs, deterministic=True)
            return torch.clamp(actions, -1.0, 1.0)

    n = len(rolle.gym.STATE_FIELDS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch prefers its dynamo exporter (needs onnxscript)
        torch.onnx.export(
            Actor(model.policy.to("cpu")).eval(),
            (torch.zeros(1, n),),
            path,
            dynamo=False,
            input_names=["state"],
            output_names=["action"],
            dynamic_axes={"state": {0: "N"}, "action": {0: "N"}},
        )
    proto = onnx.load(path)
    entry = proto.metadata_props.add()
    entry.key, entry.value = rolle.pipeline.model.OUTPUTS_KEY, "steering,throttle"
    onnx.save(proto, path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--envs", type=int, default=2, help="environments, one process each (default: 2)"
    )
    p.add_argument("--max-steps", type=int, default=1_000_000, help="give up after (default: 1e6)")
    p.add_argument(
        "--chunk", type=int, default=50_000, help="steps between scores (default: 50000)"
    )
    p.add_argument(
        "--score-seconds",
        type=float,
        default=60.0,
        help="simulated seconds per score (default: 60)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="PPO's and the environments' seed (default: 0)"
    )
    p.add_argument("--save", metavar="FILE.zip", help="save the SB3 model (default: not saved)")
    p.add_argument("--onnx", metavar="FILE.onnx", help="export the policy as ONNX (default: no)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # a small MLP: a second thread only fights the environments
    vec = SubprocVecEnv if args.envs > 1 else DummyVecEnv
    envs = make_vec_env(train_env, n_envs=args.envs, seed=args.seed, vec_env_cls=vec)
    n_steps = max(64, min(1024, args.chunk // args.envs))
    model = PPO(
        "MlpPolicy",
        envs,
        n_steps=n_steps,
        batch_size=min(256, n_steps * args.envs),
        learning_rate=3e-4,
        gamma=0.99,
        # A narrower start than SB3's std 1: a car weaving at random leaves the path
        # before it learns that driving pays.
        policy_kwargs={"log_std_init": -1.0},
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    started = time.perf_counter()
    result: dict = {}
    while model.num_timesteps < args.max_steps:
        steps = min(args.chunk, args.max_steps - model.num_timesteps)
        model.learn(steps, reset_num_timesteps=False)
        result = lap_score(model, args.score_seconds)
        wall = time.perf_counter() - started
        print(
            f"{model.num_timesteps} steps, {wall:.0f} s: {result['laps']} laps, "
            f"{result['interventions']} interventions, autonomy {result['autonomy']}%, "
            f"best lap {result['best_lap_s']} s",
            file=sys.stderr,
            flush=True,
        )
        if result["laps"] >= 1 and result["interventions"] == 0:
            break
    envs.close()
    wall = round(time.perf_counter() - started, 1)
    if result:
        result = lap_score(model, args.score_seconds, expert=True)
    if args.save:
        model.save(args.save)
    if args.onnx:
        export_onnx(model, args.onnx)
    lapped = bool(result) and result["laps"] >= 1 and result["interventions"] == 0
    summary = {
        "steps": model.num_timesteps,
        "wall_s": wall,
        "envs": args.envs,
        "lapped": lapped,
        **{
            k: result.get(k)
            for k in (
                "autonomy",
                "laps",
                "interventions",
                "best_lap_s",
                "mean_speed_m_s",
                "expert_best_lap_s",
                "lap_ratio",
            )
        },
    }
    print(json.dumps(summary), flush=True)
    return 0 if lapped else 1


if __name__ == "__main__":
    sys.exit(main())
