"""RollE environments on a Ray cluster: RLlib's PPO with the environment registered by name.

    pip install 'rolle[gym]' 'ray[rllib]'
    python examples/rllib_track.py [--address auto] [--env-runners 2] [--iterations 10]

Each RLlib env runner (a Ray actor, on any machine of the cluster that has RollE
installed) builds its own TrackEnv from the name and `env_config`, so a cluster of N
cores drives N worlds at once. With no --address a local Ray instance is started on this
machine's cores. Prints one JSON line per training iteration.
"""

from __future__ import annotations

import argparse
import json

ENV_NAME = "RollE/Track-v0"
ENV_CONFIG = {"track": "oval", "observation": "state", "random_start": True, "max_seconds": 30.0}


def make_env(env_config: dict):
    """What each env runner calls: the import happens on the runner's own machine."""
    import rolle.gym

    return rolle.gym.TrackEnv(**dict(env_config))


def register() -> None:
    from ray.tune.registry import register_env

    register_env(ENV_NAME, make_env)


def ppo_config(env_runners: int = 1, batch: int = 4000, env_config: dict | None = None):
    from ray.rllib.algorithms.ppo import PPOConfig

    return (
        PPOConfig()
        .environment(ENV_NAME, env_config=env_config or ENV_CONFIG)
        .env_runners(num_env_runners=env_runners, rollout_fragment_length="auto")
        .training(train_batch_size=batch, minibatch_size=min(batch, 256), num_epochs=5)
    )


def train(iterations: int, env_runners: int, batch: int, env_config: dict | None = None):
    """Yields each iteration's summary: steps sampled and the mean episode return."""
    register()
    algo = ppo_config(env_runners, batch, env_config).build_algo()
    try:
        for i in range(iterations):
            result = algo.train()
            runners = result.get("env_runners", {})
            yield {
                "iteration": i + 1,
                "env_steps": runners.get("num_env_steps_sampled_lifetime"),
                "episode_return_mean": runners.get("episode_return_mean"),
            }
    finally:
        algo.stop()


def main(argv: list[str] | None = None) -> int:
    import ray

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--address", help="a running Ray cluster, e.g. auto (default: start one here)")
    p.add_argument("--env-runners", type=int, default=2, help="RLlib env runners (default: 2)")
    p.add_argument("--iterations", type=int, default=10, help="training iterations (default: 10)")
    p.add_argument("--batch", type=int, default=4000, help="steps per iteration (default: 4000)")
    args = p.parse_args(argv)
    ray.init(address=args.address, include_dashboard=False)
    try:
        for summary in train(args.iterations, args.env_runners, args.batch):
            print(json.dumps(summary), flush=True)
    finally:
        ray.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
