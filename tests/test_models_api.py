"""The Models panel's routes: what GET /api/models says of each model (its date, size,
outputs and validation), DELETE of an upload (refused for the active and the shipped
models), and a re-upload of the active model, which then drives in its new version."""

from __future__ import annotations

import pytest
from browser_helpers import tiny_model
from conftest import next_json
from test_autopilot import activate, upload

from rolle.pipeline.onnxinfo import OnnxInfoError, file_info, read_info


def two_output_model(path, names=("steering", "throttle")):
    """A model with two [N, 1] outputs and metadata naming them: the shape a later RollE
    may ship. The listing must show both, whatever they are called."""
    import numpy as np
    from onnx import TensorProto, helper, numpy_helper

    x = helper.make_tensor_value_info("yuv", TensorProto.FLOAT, ["N", 3, 66, 200])
    outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", 1]) for n in names]
    w = numpy_helper.from_array(np.zeros((3, 1), np.float32), "w")
    nodes = [
        helper.make_node("ReduceMean", ["yuv"], ["m"], axes=[2, 3], keepdims=0),
        helper.make_node("MatMul", ["m", "w"], [names[0]]),
        helper.make_node("Identity", [names[0]], [names[1]]),
    ]
    graph = helper.make_graph(nodes, "two", [x], outs, initializer=[w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    entry = model.metadata_props.add()
    entry.key, entry.value = "rolle.outputs", ",".join(names)
    path.write_bytes(model.SerializeToString())
    return path


async def models(d) -> dict[str, dict]:
    async with d.session.get(f"{d.url}/api/models", headers=d.headers) as r:
        assert r.status == 200
        return {m["name"]: m for m in await r.json()}


async def delete(d, name):
    async with d.session.delete(f"{d.url}/api/models/{name}", headers=d.headers) as r:
        return r.status, await r.json()


# -- reading an ONNX file's outputs without onnxruntime --


def test_the_shipped_model_predicts_steering_and_throttle_and_says_when_it_was_trained():
    from rolle.resources import builtin_models_dir

    info = file_info(builtin_models_dir() / "pilotnet.onnx")
    assert info["outputs"] == [{"name": "steering_throttle", "type": "float32", "shape": ["N", 2]}]
    assert info["metadata"]["rolle.outputs"] == "steering,throttle"
    assert info["metadata"]["rolle.created"].startswith("20")


def test_every_output_of_a_model_is_read_with_its_name_and_shape(tmp_path):
    info = file_info(two_output_model(tmp_path / "two.onnx", ("steer", "speed")))
    assert [(o["name"], o["shape"]) for o in info["outputs"]] == [
        ("steer", ["N", 1]),
        ("speed", ["N", 1]),
    ]
    assert info["metadata"] == {"rolle.outputs": "steer,speed"}


@pytest.mark.parametrize(
    "data",
    [b"", b"this is not a neural network", b"\x3a\xff\xff\xff\xff\x0f", b"\x0b\x00"],
    ids=["empty", "text", "length-beyond-the-end", "group-wire-type"],
)
def test_a_file_that_is_not_onnx_is_one_clear_error(data):
    with pytest.raises(OnnxInfoError):
        read_info(data)


def test_a_truncated_model_is_an_error_not_a_crash(tmp_path):
    whole = tiny_model(tmp_path / "m.onnx").read_bytes()
    with pytest.raises(OnnxInfoError):
        read_info(whole[: len(whole) - 7])


# -- the listing --


async def test_the_listing_gives_each_model_its_date_size_outputs_and_validation(daemon, tmp_path):
    listed = await models(daemon)
    shipped = listed["pilotnet.onnx"]
    assert shipped["builtin"] and shipped["active"] and shipped["bytes"] > 100_000
    assert shipped["outputs"] == [
        {"name": "steering_throttle", "type": "float32", "shape": ["N", 2]}
    ]
    assert shipped["created"].startswith("20") and "T" in shipped["modified"]
    # The simulator validated it before it activated it at start.
    assert shipped["validation"]["ok"] is True and shipped["validation"]["seconds"] >= 0

    # A model that predicts throttle too: its one [N, 2] output is listed. (Two separate
    # outputs, once taken with the first one steering, are refused since issue 21.)
    status, body = await upload(daemon, two_output_model(tmp_path / "two.onnx"))
    assert status == 400 and body["code"] == "bad_model_outputs"
    status, _ = await upload(daemon, tiny_model(tmp_path / "both.onnx", 0.1, throttle=0.3))
    assert status == 201
    both = (await models(daemon))["both.onnx"]
    assert [(o["name"], o["shape"]) for o in both["outputs"]] == [("steering", ["N", 2])]

    await upload(daemon, tiny_model(tmp_path / "mine.onnx"))
    mine = (await models(daemon))["mine.onnx"]
    assert mine["validation"]["ok"] is True  # validated on upload
    assert mine["created"] is None  # not made by rolle train: no training date
    assert mine["outputs"][0]["shape"] == ["N", 1] and not mine["builtin"]


async def test_a_model_copied_in_by_hand_is_listed_as_not_validated_yet(daemon, tmp_path):
    folder = daemon.daemon.data_dir / "models"
    folder.mkdir(parents=True, exist_ok=True)
    tiny_model(folder / "copied.onnx")
    copied = (await models(daemon))["copied.onnx"]
    assert copied["validation"] is None
    assert (await activate(daemon, "copied.onnx"))[0] == 200
    assert (await models(daemon))["copied.onnx"]["validation"]["ok"] is True


# -- deleting --


async def test_an_uploaded_model_can_be_deleted(daemon, tmp_path):
    await upload(daemon, tiny_model(tmp_path / "old.onnx"))
    status, body = await delete(daemon, "old.onnx")
    assert status == 200 and body["deleted"] == "old.onnx"
    assert "old.onnx" not in {m["name"] for m in body["models"]}
    assert not (daemon.daemon.data_dir / "models" / "old.onnx").exists()
    assert (await activate(daemon, "old.onnx"))[0] == 404


async def test_deleting_the_active_model_is_refused_and_it_keeps_driving(daemon, tmp_path):
    await upload(daemon, tiny_model(tmp_path / "driver.onnx"))
    assert (await activate(daemon, "driver.onnx"))[0] == 200
    status, body = await delete(daemon, "driver.onnx")
    assert status == 409 and body["code"] == "model_active"
    assert (daemon.daemon.data_dir / "models" / "driver.onnx").is_file()
    assert (await daemon.status())["model"] == "driver.onnx"


async def test_deleting_a_shipped_model_is_refused(daemon, tmp_path):
    await upload(daemon, tiny_model(tmp_path / "other.onnx"))
    assert (await activate(daemon, "other.onnx"))[0] == 200  # the shipped one is not active now
    status, body = await delete(daemon, "pilotnet.onnx")
    assert status == 403 and body["code"] == "model_shipped"
    assert "pilotnet.onnx" in await models(daemon)


@pytest.mark.parametrize("name", ["nothing.onnx", "..%2fpilotnet.onnx", "notes.txt"])
async def test_deleting_an_unknown_model_is_404(daemon, name):
    status, body = await delete(daemon, name)
    assert status == 404 and body["code"] == "model_not_found"


async def test_a_delete_from_another_site_is_refused(daemon, tmp_path):
    await upload(daemon, tiny_model(tmp_path / "keep.onnx"))
    headers = {**daemon.headers, "Origin": "http://evil.example"}
    async with daemon.session.delete(f"{daemon.url}/api/models/keep.onnx", headers=headers) as r:
        assert r.status == 403
    assert "keep.onnx" in await models(daemon)


# -- uploading the active model again --


async def test_uploading_the_active_model_again_drives_with_the_new_version(daemon, tmp_path):
    await upload(daemon, tiny_model(_dir(tmp_path, "v1") / "mine.onnx", steering=0.1))
    assert (await activate(daemon, "mine.onnx"))[0] == 200
    status, body = await upload(
        daemon, tiny_model(_dir(tmp_path, "v2") / "mine.onnx", steering=0.6)
    )
    assert status == 201 and body["active"] is True
    ws = await daemon.ws()
    try:
        for _ in range(40):
            t = await next_json(ws, "telemetry")
            if t["predicted"] is not None and abs(t["predicted"] - 0.6) < 1e-5:
                break
        assert t["predicted"] == pytest.approx(0.6, abs=1e-5)
    finally:
        await ws.close()


async def test_uploading_a_model_that_is_not_active_leaves_the_active_one(daemon, tmp_path):
    status, body = await upload(daemon, tiny_model(tmp_path / "spare.onnx"))
    assert status == 201 and body["active"] is False
    assert (await daemon.status())["model"] == "pilotnet.onnx"


def _dir(root, name):
    (root / name).mkdir(exist_ok=True)
    return root / name
