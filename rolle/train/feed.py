"""`rolle train --progress FILE`: the training's progress as JSON lines, for a reader elsewhere.

The daemon's training job runs `rolle train` as a child process and tails this file
(`read_new`); a line is written whole and flushed, so a reader sees complete lines or
none. Batch lines come at most every BATCH_INTERVAL_S; every epoch's end and the end of
the training always come.

Each line: `{"stage": "loading" | "training" | "epoch" | "done", ...}` with, as they are
known, `epoch`, `epochs`, `batch`, `batches`, `samples`, `total`, `loss` (the running
training MSE), `val_loss` (the last epoch's), `samples_per_s`, `eta_s`, `device`,
`progress` (0..1) and at the end `model` and `card` (file names).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

BATCH_INTERVAL_S = 0.25


class ProgressFeed:
    def __init__(self, path: str | os.PathLike | None, settings, device: str) -> None:
        self._f = open(path, "a", encoding="utf-8") if path else None  # noqa: SIM115
        self.epochs = settings.epochs
        self.per_epoch = settings.samples_per_epoch
        self.batch_size = settings.batch
        self.device = device
        self.started: float | None = None
        self._last = 0.0
        self.val_loss: float | None = None
        self.rate: float | None = None

    def _write(self, line: dict) -> None:
        if self._f is None:
            return
        clean = {k: None if _nan(v) else v for k, v in line.items()}  # a diverged loss
        self._f.write(json.dumps(clean) + "\n")
        self._f.flush()

    def loading(self, done: int, total: int) -> None:
        now = time.monotonic()
        if done < total and now - self._last < BATCH_INTERVAL_S:
            return
        self._last = now
        self._write({"stage": "loading", "frames": done, "of": total, "device": self.device})

    def _line(self, stage: str, epoch: int, seen: int, loss: float) -> dict:
        now = time.monotonic()
        if self.started is None:
            self.started = now
        total = self.epochs * self.per_epoch
        samples = (epoch - 1) * self.per_epoch + seen
        elapsed = now - self.started
        rate = samples / elapsed if elapsed > 0 else None
        eta = (total - samples) / rate if rate else None
        return {
            "stage": stage,
            "epoch": epoch,
            "epochs": self.epochs,
            "batch": math.ceil(seen / self.batch_size),
            "batches": math.ceil(self.per_epoch / self.batch_size),
            "samples": samples,
            "total": total,
            "progress": round(samples / total, 4) if total else 1.0,
            "loss": loss,
            "val_loss": self.val_loss,
            "samples_per_s": round(rate, 1) if rate else self.rate,
            "eta_s": round(eta, 1) if eta is not None else None,
            "device": self.device,
        }

    def batch(self, epoch: int, seen: int, loss: float) -> None:
        if self.started is None:
            self.started = time.monotonic()
        now = time.monotonic()
        if now - self._last < BATCH_INTERVAL_S:
            return
        self._last = now
        self._write(self._line("training", epoch, seen, loss))

    def epoch(self, epoch: int, train_loss: float, val_loss: float, rate: float) -> None:
        self.val_loss = val_loss if math.isfinite(val_loss) else None
        self.rate = round(rate, 1)
        line = self._line("epoch", epoch, self.per_epoch, train_loss)
        line["train_loss"] = line["loss"]
        self._write(line)

    def done(self, model: Path, card: Path) -> None:
        self._write({"stage": "done", "model": Path(model).name, "card": Path(card).name})
        if self._f is not None:
            self._f.close()
            self._f = None


def _nan(value) -> bool:
    return isinstance(value, float) and not math.isfinite(value)


def read_new(path: str | os.PathLike, offset: int) -> tuple[list[dict], int]:
    """The whole lines added to `path` since `offset`, and the offset after them."""
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            data = f.read()
    except FileNotFoundError:
        return [], offset
    end = data.rfind(b"\n") + 1
    lines = []
    for raw in data[:end].splitlines():
        try:
            line = json.loads(raw)
        except ValueError:
            continue
        if isinstance(line, dict):
            lines.append(line)
    return lines, offset + end
