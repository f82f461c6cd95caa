"""A model's card: what it learned from, how, how well, and where, in FILE.card.json.

`rolle train` writes the card beside its ONNX; the model store keeps it beside the model
(an upload without one gets a card of what the file itself says, `model_card`). The card
is small JSON that a person can read and the page shows as it is.
"""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

CARD_VERSION = 1


def card_path(onnx_path: str | os.PathLike) -> Path:
    p = Path(onnx_path)
    return p.with_name(p.stem + ".card.json")


def from_report(report: dict, onnx_path: str | os.PathLike, outputs: list[str]) -> dict:
    """The card of a model `rolle train` just wrote, from its training report."""
    hp = report["hyperparameters"]
    samples = report["samples"]
    return {
        "card": CARD_VERSION,
        "created": report["created"],
        "source": "trained",
        "runs": [
            {"id": src["id"], "format": src["format"], "frames": src["frames"]}
            for src in report["sources"]
        ],
        "frames": {
            "total": samples["frames"],
            "train": samples["train_frames"],
            "val": samples["val_frames"],
            "manual": samples["manual"],
            "takeover": samples["takeover"],
            "excluded": samples["excluded"],
        },
        "recipe": {
            "epochs": report["epochs"],
            "samples_per_epoch": hp["samples_per_epoch"],
            "batch": hp["batch"],
            "lr": hp["lr"],
            "val_split": hp["val_split"],
            "seed": report["seed"],
            "balance": hp["balance"],
            "augment": hp["augment_on"],
            "takeover_weight": hp["takeover_weight"],
            "include_autonomous": hp["include_autonomous"],
            "outputs": outputs,
            "throttle_weight": hp.get("throttle_weight"),
        },
        "val_loss": report["best_val_mse"],
        "best_epoch": report["best_epoch"],
        "val_losses": report["val_mse"],
        "train_losses": report["train_mse"],
        "outputs": outputs,
        "bytes": Path(onnx_path).stat().st_size,
        "trained_on": {
            "host": platform.node(),
            "device": report["device"],
            "seconds": report["seconds"]["total"],
            "torch": report["software"]["torch"],
            "rolle": report["software"]["rolle"],
        },
    }


def known(info: dict, size: int, builtin: bool) -> dict:
    """The card of a model that came without one: what its file says about it."""
    return {
        "card": CARD_VERSION,
        "created": info.get("metadata", {}).get("rolle.created"),
        "source": "shipped" if builtin else "uploaded",
        "outputs": info.get("outputs"),
        "bytes": size,
    }


def write(path: str | os.PathLike, card: dict) -> Path:
    """Write the card to `path` atomically (a temporary name, then a rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(card, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def read(path: str | os.PathLike) -> dict | None:
    """The card at `path`; None when there is none or it is not a JSON object."""
    try:
        card = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return card if isinstance(card, dict) else None
