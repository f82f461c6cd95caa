"""Every model in /api/models carries a card: a trained one's from its file, others' from what is known."""

from __future__ import annotations

import json
from pathlib import Path

from browser_helpers import tiny_model
from test_autopilot import upload

from rolle.train.card import card_path

ROOT = Path(__file__).resolve().parent.parent


async def _listed(d) -> dict:
    async with d.session.get(f"{d.url}/api/models", headers=d.headers) as r:
        return {m["name"]: m for m in await r.json()}


async def test_an_upload_without_a_card_gets_one_of_what_is_known(daemon, tmp_path):
    status, _body = await upload(daemon, tiny_model(tmp_path / "plain.onnx", steering=0.2))
    assert status == 201
    models = await _listed(daemon)
    card = models["plain.onnx"]["card"]
    assert card["source"] == "uploaded" and card["bytes"] == models["plain.onnx"]["bytes"]
    assert card["outputs"] == models["plain.onnx"]["outputs"]
    shipped = [m for m in models.values() if m["builtin"]]
    assert shipped and all(m["card"]["source"] == "shipped" for m in shipped)
    # The shipped model's own card (its training in models/make_default.sh) is kept, as shipped.
    own = json.loads((ROOT / "models" / "pilotnet.card.json").read_text())
    listed = models["pilotnet.onnx"]["card"]
    assert listed["val_loss"] == own["val_loss"] and listed["runs"] == own["runs"]
    assert listed["outputs"] == ["steering", "throttle"]


async def test_a_card_survives_a_restart_and_a_new_upload_without_one_drops_it(
    start_daemon, tmp_path
):
    async with start_daemon() as d:
        await upload(d, tiny_model(tmp_path / "kept.onnx", steering=0.2))
        models_dir = d.daemon.data_dir / "models"
        trained = {"card": 1, "source": "trained", "val_loss": 0.01, "runs": [{"id": "r"}]}
        card_path(models_dir / "kept.onnx").write_text(json.dumps(trained))
    async with start_daemon() as d:
        card = (await _listed(d))["kept.onnx"]["card"]
        assert card["source"] == "trained" and card["val_loss"] == 0.01
        assert card["bytes"] == (await _listed(d))["kept.onnx"]["bytes"]
        await upload(d, tiny_model(tmp_path / "other.onnx", steering=-0.2), name="kept.onnx")
        assert (await _listed(d))["kept.onnx"]["card"]["source"] == "uploaded"
        assert not card_path(models_dir / "kept.onnx").exists()


async def test_deleting_a_model_deletes_its_card(daemon, tmp_path):
    await upload(daemon, tiny_model(tmp_path / "gone.onnx", steering=0.2))
    card = card_path(daemon.daemon.data_dir / "models" / "gone.onnx")
    card.write_text(json.dumps({"card": 1, "source": "trained"}))
    async with daemon.session.delete(
        f"{daemon.url}/api/models/gone.onnx", headers=daemon.headers
    ) as r:
        assert r.status == 200
    assert not card.exists()
