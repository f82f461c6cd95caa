"""examples/rllib_track.py on a local Ray instance: only where Ray's RLlib is installed.

Ray is no dependency of RollE (not even of the dev extra: it is large and pins its own
Gymnasium), so CI skips this test by name unless `pip install 'ray[rllib]'` was run.
"""

from __future__ import annotations

import math
import runpy
from pathlib import Path
from types import SimpleNamespace

import pytest

pytest.importorskip("ray.rllib", reason="Ray RLlib is not installed: pip install 'ray[rllib]'")

import ray  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "rllib_track.py"


def load_example():
    return SimpleNamespace(**runpy.run_path(str(EXAMPLE), run_name="example"))


@pytest.mark.slow
def test_rllib_trains_ppo_on_the_registered_environment_on_a_local_ray():
    example = load_example()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        config = {"track": "oval", "observation": "state", "random_start": True, "max_seconds": 2.0}
        (summary,) = list(example.train(1, env_runners=1, batch=256, env_config=config))
    finally:
        ray.shutdown()
    assert summary["env_steps"] >= 256
    assert summary["episode_return_mean"] is not None
    assert math.isfinite(summary["episode_return_mean"])
