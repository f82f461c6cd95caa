"""rolle.gym's policies: the expert and ONNX models, scored with `rolle eval`'s numbers."""

from __future__ import annotations

import math

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

import rolle.gym
from rolle.config import Config
from rolle.pipeline.model import ModelError
from rolle.resources import default_model
from rolle.sim.scoring import evaluate

PILOTNET = default_model()  # models/pilotnet.onnx


def linear_model(
    path, inputs: tuple[int, ...], bias, *, metadata=None, outputs=("y",), split=False
) -> str:
    """An ONNX model answering `bias` for every input: Flatten, then Gemm with zero weights
    (two [N, 1] outputs with `split`)."""
    n_in = int(np.prod(inputs))
    bias = np.asarray(bias, np.float32)
    w = helper.make_tensor("w", TensorProto.FLOAT, [n_in, len(bias)], np.zeros(n_in * len(bias)))
    b = helper.make_tensor("b", TensorProto.FLOAT, [len(bias)], bias)
    nodes = [
        helper.make_node("Flatten", ["x"], ["flat"], axis=1),
        helper.make_node("Gemm", ["flat", "w", "b"], ["y" if not split else "both"]),
    ]
    if split:
        nodes.append(helper.make_node("Split", ["both", "sizes"], list(outputs), axis=1))
        sizes = helper.make_tensor("sizes", TensorProto.INT64, [2], [1, 1])
        inits = [w, b, sizes]
    else:
        inits = [w, b]
        outputs = ("y",)
    width = 1 if split else len(bias)
    graph = helper.make_graph(
        nodes,
        "linear",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", *inputs])],
        [helper.make_tensor_value_info(o, TensorProto.FLOAT, ["N", width]) for o in outputs],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return str(path)


def drive_with(env, policy, steps: int):
    obs, _ = env.reset(seed=0)
    actions = []
    for _ in range(steps):
        a = policy(obs)
        actions.append(a)
        obs, *_ = env.step(a)
    return actions


# -- scored as rolle eval scores --


def test_the_expert_policy_scores_exactly_what_rolle_eval_expert_reports():
    env = rolle.gym.scoring_env("oval", seconds=30, seed=0, observation="state")
    got = rolle.gym.score(env, rolle.gym.expert_policy(env), "expert")
    want = evaluate(Config().validate(), "oval", 30, 0).to_dict()
    assert {k: got[k] for k in want} == want
    assert got["laps"] == 1 and got["autonomy"] == 100.0
    assert got["expert_best_lap_s"] == want["best_lap_s"] and got["lap_ratio"] == 1.0
    assert math.isclose(got["mean_speed_m_s"], want["distance_m"] / 30, abs_tol=1e-3)


def test_pilotnet_scores_exactly_what_rolle_eval_model_reports():
    env = rolle.gym.scoring_env("oval", seconds=6, seed=3, observation="pilotnet")
    policy = rolle.gym.onnx_policy(PILOTNET, env)
    got = rolle.gym.score(env, policy, expert_lap=False)
    want = evaluate(Config().validate(), "oval", 6, 3, str(PILOTNET)).to_dict()
    assert {k: got[k] for k in want} == want
    assert got["interventions"] == 0 and got["distance_m"] > 3


def test_pilotnet_drives_on_camera_observations_preprocessed_as_on_the_car():
    env = rolle.gym.TrackEnv("oval", observation="camera", max_seconds=4)
    policy = rolle.gym.onnx_policy(PILOTNET, env)
    assert policy.outputs == ("steering", "throttle")  # the shipped model chooses its speed
    actions = drive_with(env, policy, 100)
    steering = [float(a[0]) for a in actions]
    assert all(-1 <= s <= 1 for s in steering) and len(set(steering)) > 10
    throttle = [float(a[1]) for a in actions]
    assert all(0.0 <= t <= np.float32(0.3) for t in throttle)  # under [autopilot] throttle
    assert max(throttle) == pytest.approx(0.3)
    assert env.sim.on_path and env.sim.interventions == 0


# -- ONNX models: one output, two outputs, and bad ones --


def test_a_steering_only_model_drives_at_the_constant_throttle(tmp_path):
    path = linear_model(tmp_path / "one.onnx", (3, 66, 200), [0.25])
    env = rolle.gym.TrackEnv("oval", observation="pilotnet")
    obs, _ = env.reset(seed=0)
    assert rolle.gym.onnx_policy(path, env)(obs).tolist() == [0.25, pytest.approx(0.3)]
    assert rolle.gym.onnx_policy(path, env, throttle=0.6)(obs)[1] == pytest.approx(0.6)
    env.close()


@pytest.mark.parametrize("split", [False, True], ids=["one [N,2] output", "two [N,1] outputs"])
def test_a_model_that_names_steering_and_throttle_drives_both(tmp_path, split):
    meta = {"rolle.outputs": "steering,throttle"}
    names = ("steering", "throttle")
    path = linear_model(
        tmp_path / "two.onnx", (3, 66, 200), [-0.5, 0.2], metadata=meta, outputs=names, split=split
    )
    env = rolle.gym.TrackEnv("oval", observation="pilotnet")
    obs, _ = env.reset(seed=0)
    policy = rolle.gym.onnx_policy(path, env, throttle=1.0)
    assert policy.outputs == ("steering", "throttle")
    # The throttle rises as the car lets it (2.0 a second, 1/32 s a frame), then holds.
    got = [policy(obs).tolist() for _ in range(5)]
    assert [s for s, _ in got] == pytest.approx([-0.5] * 5)
    assert [t for _, t in got] == pytest.approx([0.0625, 0.125, 0.1875, 0.2, 0.2])
    env.close()


def test_a_models_throttle_rises_from_zero_again_after_each_reset(tmp_path):
    meta = {"rolle.outputs": "steering,throttle"}
    path = linear_model(tmp_path / "two.onnx", (3, 66, 200), [0.0, 0.9], metadata=meta)
    env = rolle.gym.TrackEnv("oval", observation="pilotnet")
    obs, _ = env.reset(seed=0)
    policy = rolle.gym.onnx_policy(path, env, throttle=1.0)
    first = [float(policy(obs)[1]) for _ in range(3)]
    obs, _ = env.reset(seed=0)
    again = [float(policy(obs)[1]) for _ in range(3)]
    assert first == again == pytest.approx([0.0625, 0.125, 0.1875])
    env.close()


def test_a_models_throttle_is_clipped_to_zero_and_the_cap_as_on_the_car(tmp_path):
    meta = {"rolle.outputs": '["steering", "throttle"]'}
    fast = linear_model(tmp_path / "fast.onnx", (3, 66, 200), [0.0, 0.9], metadata=meta)
    back = linear_model(tmp_path / "back.onnx", (3, 66, 200), [0.0, -0.4], metadata=meta)
    env = rolle.gym.TrackEnv("oval", observation="pilotnet")
    obs, _ = env.reset(seed=0)
    capped = rolle.gym.onnx_policy(fast, env)
    assert [float(capped(obs)[1]) for _ in range(6)][-1] == pytest.approx(0.3)  # the default cap
    reverse = rolle.gym.onnx_policy(back, env, throttle=1.0)
    assert {float(reverse(obs)[1]) for _ in range(6)} == {0.0}  # never reverses
    env.close()


def test_two_outputs_without_names_are_refused(tmp_path):
    path = linear_model(tmp_path / "anon.onnx", (3, 66, 200), [0.0, 0.5])
    env = rolle.gym.TrackEnv("oval", observation="pilotnet")
    with pytest.raises(ModelError, match='two named \\["steering", "throttle"\\]'):
        rolle.gym.onnx_policy(path, env)


def test_a_model_answering_nan_raises_instead_of_being_clipped(tmp_path):
    path = linear_model(tmp_path / "nan.onnx", (3, 66, 200), [float("nan")])
    env = rolle.gym.TrackEnv("oval", observation="pilotnet")
    obs, _ = env.reset(seed=0)
    with pytest.raises(ModelError, match="answered nan steering, not a finite number"):
        rolle.gym.onnx_policy(path, env)(obs)
    env.close()


def test_a_pilotnet_on_state_observations_is_a_clear_error():
    env = rolle.gym.TrackEnv("oval", observation="state")
    with pytest.raises(ValueError, match='needs observation="camera" or "pilotnet"'):
        rolle.gym.onnx_policy(PILOTNET, env)


def test_a_model_whose_input_is_the_state_vector_drives_on_state_observations(tmp_path):
    meta = {"rolle.outputs": "steering,throttle"}
    n = len(rolle.gym.STATE_FIELDS)
    path = linear_model(tmp_path / "state.onnx", (n,), [0.1, 0.4], metadata=meta)
    env = rolle.gym.TrackEnv("oval", observation="state")
    actions = drive_with(env, rolle.gym.onnx_policy(path, env, throttle=1.0), 20)
    assert actions[-1].tolist() == pytest.approx([0.1, 0.4])
    assert env.sim.distance_m > 0.1


def test_a_model_with_another_input_shape_is_refused(tmp_path):
    path = linear_model(tmp_path / "odd.onnx", (5,), [0.0])
    env = rolle.gym.TrackEnv("oval", observation="state")
    with pytest.raises(ModelError, match=r"takes input \[None, 5\]: expected \[N,3,66,200\]"):
        rolle.gym.onnx_policy(path, env)


def test_a_missing_model_file_is_a_clear_error(tmp_path):
    env = rolle.gym.TrackEnv("oval", observation="pilotnet")
    with pytest.raises(ModelError, match="does not exist"):
        rolle.gym.onnx_policy(tmp_path / "none.onnx", env)


# -- the expert for imitation libraries --


def test_the_expert_answers_a_batch_as_stable_baselines3_policies_do():
    env = rolle.gym.TrackEnv("oval", observation="state")
    obs, _ = env.reset(seed=0)
    expert = rolle.gym.expert_policy(env)
    one, state = expert.predict(obs)
    assert one.shape == (2,) and one.dtype == np.float32 and state is None
    batch, _ = expert.predict(np.stack([obs, obs]))
    assert batch.shape == (2, 2)


def test_the_expert_starts_afresh_after_each_reset():
    env = rolle.gym.TrackEnv("oval", observation="state", random_start=True)
    expert = rolle.gym.expert_policy(env)
    first = drive_with(env, expert, 200)
    drive_with(env, expert, 50)
    again = drive_with(env, expert, 200)  # reset(seed=0) again: the same drive
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))


def test_asking_the_expert_before_reset_is_an_error():
    env = rolle.gym.TrackEnv("oval", observation="state")
    with pytest.raises(RuntimeError, match="reset"):
        rolle.gym.expert_policy(env)(None)
