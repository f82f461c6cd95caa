"""Issue 21, item 1: a model may predict throttle as well as steering.

Its one output is [N, 2] and its metadata `rolle.outputs` says "steering,throttle"; a
steering-only model ([N, 1]) drives as before, at the constant throttle. Any other
output layout is refused at upload with code `bad_model_outputs`.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import onnx
import pytest
from browser_helpers import tiny_model
from conftest import next_json
from helpers import TICK, steer_us, throttle_us, wait_until
from onnx import TensorProto, helper
from test_autopilot import activate, keep_alive, upload

from rolle.car import codes
from rolle.pipeline.model import (
    ModelError,
    SteeringModel,
    output_layout,
    validate_isolated,
    validate_model,
)
from rolle.pipeline.runreader import open_run
from rolle.sandbox.client import Limits, SandboxedModel
from rolle.sandbox.scoring import ScoringModel

BLANK = np.zeros((3, 66, 200), np.float32)


def two_outputs_model(path):
    """Two [N,1] outputs (steering, throttle): a layout the car does not take."""
    x = helper.make_tensor_value_info("yuv", TensorProto.FLOAT, ["N", 3, 66, 200])
    outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", 1]) for n in ("s", "t")]
    nodes = [
        helper.make_node("ReduceMean", ["yuv"], ["m"], axes=[1, 2, 3], keepdims=1),
        helper.make_node("Reshape", ["m", "shape"], ["s"]),
        helper.make_node("Identity", ["s"], ["t"]),
    ]
    shape = helper.make_tensor("shape", TensorProto.INT64, [2], [-1, 1])
    graph = helper.make_graph(nodes, "two", [x], outs, initializer=[shape])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    entry = model.metadata_props.add()
    entry.key, entry.value = "rolle.outputs", "steering,throttle"
    onnx.save(model, str(path))
    return path


def test_a_two_output_model_predicts_steering_and_throttle(tmp_path):
    model = validate_model(tiny_model(tmp_path / "both.onnx", -0.25, throttle=0.6))
    assert model.outputs == ("steering", "throttle") and model.predicts_throttle
    assert model.predict_both(BLANK) == pytest.approx((-0.25, 0.6))
    assert model.predict(BLANK) == pytest.approx(-0.25)
    steer, thr = model.predict_both_batch(np.stack([BLANK, BLANK]))
    np.testing.assert_allclose(steer, [-0.25, -0.25], atol=1e-6)
    np.testing.assert_allclose(thr, [0.6, 0.6], atol=1e-6)


def test_a_steering_only_model_predicts_no_throttle(tmp_path):
    model = validate_model(tiny_model(tmp_path / "steer.onnx", 0.3))
    assert model.outputs == ("steering",) and not model.predicts_throttle
    assert model.predict_both(BLANK) == (pytest.approx(0.3), None)
    # named, as rolle train names a steering-only model, it is the same
    named = validate_model(tiny_model(tmp_path / "named.onnx", 0.3, outputs="steering"))
    assert named.outputs == ("steering",)


@pytest.mark.parametrize(
    ("width", "outputs"),
    [
        (2, None),  # two columns nobody named
        (2, "steer,speed"),  # named otherwise
        (2, "throttle,steering"),  # the other order
        (1, "steering,throttle"),  # one column that claims two
        (3, "steering,throttle,brake"),
    ],
)
def test_any_other_output_layout_is_refused_with_its_code(tmp_path, width, outputs):
    path = tiny_model(tmp_path / "odd.onnx", 0.1, throttle=0.2, outputs=outputs, width=width)
    if outputs is None:  # tiny_model names a throttle model unless told what to say
        proto = onnx.load(str(path))
        del proto.metadata_props[:]
        onnx.save(proto, str(path))
    with pytest.raises(ModelError) as info:
        validate_model(path)
    assert info.value.code == codes.BAD_MODEL_OUTPUTS == "bad_model_outputs"
    with pytest.raises(ModelError) as isolated:  # the code crosses the validator's process
        validate_isolated(path)
    assert isolated.value.code == codes.BAD_MODEL_OUTPUTS


def test_two_separate_outputs_are_refused_with_the_outputs_code(tmp_path):
    with pytest.raises(ModelError, match="2 outputs") as info:
        validate_model(two_outputs_model(tmp_path / "two.onnx"))
    assert info.value.code == codes.BAD_MODEL_OUTPUTS


def test_output_layout_reads_the_json_form_of_the_names_too():
    assert output_layout(2, {"rolle.outputs": '["steering", "throttle"]'}) == (
        "steering",
        "throttle",
    )


def test_a_nan_throttle_is_a_model_error_and_fails_validation(tmp_path):
    path = tiny_model(tmp_path / "nan.onnx", 0.1, throttle=math.nan)
    with pytest.raises(ModelError, match="nan throttle"):
        SteeringModel(path).predict_both(BLANK)
    with pytest.raises(ModelError, match="throttle"):
        validate_model(path)


async def test_the_sandbox_answers_the_throttle_and_none_without_one(tmp_path):
    both = tiny_model(tmp_path / "both.onnx", 0.2, throttle=0.7)
    steer = tiny_model(tmp_path / "steer.onnx", 0.2)
    frame = np.full((240, 320, 3), 90, np.uint8)
    for path, want in ((both, (0.2, 0.7)), (steer, (0.2, None))):
        model = await SandboxedModel.start(path, Limits())
        try:
            got = await model.predict(frame)
            assert got[0] == pytest.approx(want[0], abs=1e-6)
            assert got[1] == (None if want[1] is None else pytest.approx(want[1], abs=1e-6))
            assert model.predicts_throttle is (want[1] is not None)
        finally:
            model.close(wait=True)


def test_a_scoring_process_answers_the_throttle_of_each_frame(tmp_path):
    x = np.zeros((5, 3, 66, 200), np.float32)
    with ScoringModel(tiny_model(tmp_path / "both.onnx", -0.1, throttle=0.4), Limits()) as m:
        steer, thr = m.predict_both_batch(x)
    np.testing.assert_allclose(steer, [-0.1] * 5, atol=1e-6)
    np.testing.assert_allclose(thr, [0.4] * 5, atol=1e-6)


# -- on the car --


async def test_an_upload_with_another_output_layout_is_refused_with_the_code(daemon, tmp_path):
    odd = tiny_model(tmp_path / "odd.onnx", 0.1, throttle=0.2, outputs="steer,speed")
    status, body = await upload(daemon, odd)
    assert status == 400 and body["code"] == "bad_model_outputs", body
    assert "rolle.outputs" in body["error"]
    status, body = await upload(daemon, tiny_model(tmp_path / "both.onnx", 0.1, throttle=0.2))
    assert status == 201, body


async def drive(d, ws):
    await ws.send_json({"type": "mode", "mode": "autonomous"})
    stop = asyncio.Event()
    return stop, asyncio.create_task(keep_alive(ws, stop))


def throttle_of(d, us):
    """The throttle value a pulse stands for, within [throttle] max_forward."""
    return (us - 1500) / 500 / d.cfg.throttle.max_forward


async def test_a_two_output_model_drives_with_its_throttle_under_the_cap(start_daemon, tmp_path):
    path = tiny_model(tmp_path / "both.onnx", 0.5, throttle=0.2)
    async with start_daemon(autopilot={"throttle": 0.5, "throttle_rise_per_s": 1000.0}) as d:
        assert (await upload(d, path))[0] == 201
        assert (await activate(d, "both.onnx"))[0] == 200
        ws = await d.ws()
        stop, alive = await drive(d, ws)
        await wait_until(lambda: abs(steer_us(d) - 1650) < TICK)
        # the model's 0.2, not the 0.5 cap (which a steering-only model would drive at)
        await wait_until(lambda: abs(throttle_of(d, throttle_us(d)) - 0.2) < 0.01)
        for _ in range(20):
            t = await next_json(ws, "telemetry")
            if t["predicted_throttle"] is not None:
                break
        assert t["predicted_throttle"] == pytest.approx(0.2, abs=1e-6)
        assert t["model_predicts_throttle"] is True
        status = await d.status()
        assert status["predicted_throttle"] == pytest.approx(0.2, abs=1e-6)
        # the cap lowered under the model's throttle: the cap drives
        await ws.send_json({"type": "record", "on": True})
        run_id = (await next_json(ws, "recording"))["run"]
        await ws.send_json({"type": "autopilot", "throttle": 0.1})
        await wait_until(lambda: abs(throttle_of(d, throttle_us(d)) - 0.1) < 0.01)
        await asyncio.sleep(0.3)
        await ws.send_json({"type": "record", "on": False})
        await next_json(ws, "recording")
        await wait_until(lambda: not d.daemon.recorder.busy(run_id), timeout=10)
        stop.set()
        await alive
        await ws.close()
    # the recording carries what the model asked for, beside what drove (the cap)
    with open_run(d.daemon.data_dir / "runs" / run_id) as run:
        rows = [s for s in run.samples if s.mode == "autonomous"]
    assert rows and all(s.predicted_throttle == pytest.approx(0.2) for s in rows)
    assert rows[-1].throttle == pytest.approx(0.1)


async def test_a_model_throttle_over_the_cap_drives_at_the_cap_and_never_reverses(
    start_daemon, tmp_path
):
    fast = tiny_model(tmp_path / "fast.onnx", 0.0, throttle=0.9)
    back = tiny_model(tmp_path / "back.onnx", 0.0, throttle=-0.8)
    async with start_daemon(autopilot={"throttle": 0.3, "throttle_rise_per_s": 1000.0}) as d:
        for p in (fast, back):
            assert (await upload(d, p))[0] == 201
        assert (await activate(d, "fast.onnx"))[0] == 200
        ws = await d.ws()
        stop, alive = await drive(d, ws)
        await wait_until(lambda: abs(throttle_of(d, throttle_us(d)) - 0.3) < 0.01)
        assert (await activate(d, "back.onnx"))[0] == 200
        await wait_until(lambda: abs(throttle_us(d) - 1500) < TICK)
        for _ in range(30):  # it keeps driving (steering), at neutral, never below
            await next_json(ws, "telemetry")
            assert throttle_us(d) >= 1500 - TICK
        assert (await d.status())["mode"] == "autonomous"
        stop.set()
        await alive
        await ws.close()


async def test_a_model_throttle_rises_no_faster_than_the_configured_rate(start_daemon, tmp_path):
    path = tiny_model(tmp_path / "both.onnx", 0.0, throttle=1.0)
    rise = 0.5  # per second: 0 to the cap of 1 takes 2 s
    async with start_daemon(
        autopilot={"throttle": 1.0, "throttle_rise_per_s": rise}, throttle={"max_forward": 1.0}
    ) as d:
        assert (await upload(d, path))[0] == 201
        assert (await activate(d, "both.onnx"))[0] == 200
        ws = await d.ws()
        loop = asyncio.get_running_loop()
        stop, alive = await drive(d, ws)
        started = loop.time()
        seen = []
        while loop.time() - started < 1.0:
            seen.append((loop.time() - started, throttle_of(d, throttle_us(d))))
            await asyncio.sleep(0.02)
        # never above what the rate allows since autonomous mode began (one pulse's rounding)
        assert all(v <= rise * t + 0.01 for t, v in seen), seen
        assert seen[-1][1] > 0.1  # and it does rise
        stop.set()
        await alive
        await ws.close()


async def test_a_nan_model_throttle_stops_the_car(start_daemon, tmp_path):
    path = tiny_model(tmp_path / "both.onnx", 0.0, throttle=0.3)
    async with start_daemon(autopilot={"throttle": 0.5, "throttle_rise_per_s": 1000.0}) as d:
        assert (await upload(d, path))[0] == 201
        assert (await activate(d, "both.onnx"))[0] == 200
        ws = await d.ws()
        stop, alive = await drive(d, ws)
        await wait_until(lambda: throttle_us(d) > 1550)
        model = d.car.autopilot.model  # the daemon's side of its sandbox process

        async def nan_throttle(image):
            return 0.0, float("nan")

        model.predict = nan_throttle
        notice = await next_json(ws, "failsafe", timeout=5)
        assert notice["code"] == "model_failed" and "throttle" in notice["reason"]
        assert throttle_us(d) == pytest.approx(1500, abs=TICK)
        assert (await d.status())["mode"] == "manual"
        stop.set()
        await alive
        await ws.close()


async def test_a_steering_only_model_still_drives_at_the_constant_throttle(daemon, tmp_path):
    assert (await upload(daemon, tiny_model(tmp_path / "s.onnx", 0.5)))[0] == 201
    assert (await activate(daemon, "s.onnx"))[0] == 200
    ws = await daemon.ws()
    stop, alive = await drive(daemon, ws)
    await wait_until(lambda: abs(throttle_us(daemon) - (1500 + 0.3 * 0.5 * 500)) < TICK)
    t = await next_json(ws, "telemetry")
    assert t["predicted_throttle"] is None and t["model_predicts_throttle"] is False
    stop.set()
    await alive
    await ws.close()


# -- scoring --


def test_scoring_reports_the_throttle_error_of_a_model_that_predicts_throttle(tmp_path, capsys):
    import json

    from rolle.cli import main
    from rolle.pipeline.scoring import score_run_dir
    from rolle.train.synthetic import write_road_run

    run = write_road_run(tmp_path / "data", 60, seed=1, varying_throttle=True).path
    both = tiny_model(tmp_path / "both.onnx", 0.0, throttle=0.5)
    with open_run(run) as r:
        recorded = np.array([s.throttle for s in r.samples])
    want = float(np.mean((0.5 - recorded) ** 2))
    page = score_run_dir(run, both)
    assert page["throttle_mse"] == pytest.approx(want, rel=1e-4)
    assert page["predicted_throttle"] == pytest.approx([0.5] * 60)
    assert main(["score", "--model", str(both), str(run)]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert lines[0]["throttle_mse"] == pytest.approx(want, rel=1e-4)
    assert lines[-1]["run"] == "all" and lines[-1]["throttle_mse"] == pytest.approx(want, rel=1e-4)
    # a steering-only model: no throttle error at all
    steer = score_run_dir(run, tiny_model(tmp_path / "steer.onnx", 0.0))
    assert "throttle_mse" not in steer and "predicted_throttle" not in steer
