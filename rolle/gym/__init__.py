"""The RollE simulator as Gymnasium environments, and policies to drive them.

    import gymnasium, rolle.gym
    env = gymnasium.make("RollE/Track-v0", track="oval", observation="state")

Importing rolle.gym registers `RollE/Track-v0` (TrackEnv); without the import,
`gymnasium.make("rolle.gym:RollE/Track-v0")` imports it first. Gymnasium 1.x loads no
plugins by itself, so there is no entry point to declare. Needs `pip install rolle[gym]`
(Gymnasium); `rolle[rl]` adds Stable-Baselines3 for examples/ppo_oval.py. docs/gym.md has
the spaces, the reward, the options and the speed figures.
"""

from __future__ import annotations

try:
    import gymnasium
except ImportError as exc:  # pragma: no cover - the extra is missing
    raise ImportError(
        "rolle.gym needs Gymnasium: pip install 'rolle[gym]' (or 'rolle[rl]' with Stable-Baselines3)"
    ) from exc

from rolle.gym.env import OBSERVATIONS, STATE_FIELDS, TrackEnv, check_action
from rolle.gym.policies import ExpertPolicy, OnnxPolicy, expert_policy, onnx_policy
from rolle.gym.score import score, scoring_env

ENV_ID = "RollE/Track-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="rolle.gym.env:TrackEnv")

__all__ = [
    "ENV_ID",
    "OBSERVATIONS",
    "STATE_FIELDS",
    "ExpertPolicy",
    "OnnxPolicy",
    "TrackEnv",
    "check_action",
    "expert_policy",
    "onnx_policy",
    "score",
    "scoring_env",
]
