"""The autopilot's model, which runs in a sandbox process of its own.

The daemon never runs a model itself: the active model lives in a worker process
(`rolle.sandbox`) with its own memory limit and a CPU limit per frame. Each frame is
copied into memory the two processes share, and the answer comes back on a pipe that
the event loop watches, so inference takes no thread of the daemon and a model never
starves the camera. An inference that does not finish in time has its process killed;
a process that dies (killed, crashed, out of memory) takes the model with it, and the
caller stops the car. Activating a model again starts a fresh process.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from rolle.sandbox.client import ModelStalled, SandboxedModel

log = logging.getLogger("rolle.car")

__all__ = ["Autopilot", "ModelReplaced", "ModelStalled"]


class ModelReplaced(Exception):
    """The frame's model was replaced while it answered: no answer, and no failure."""


class Autopilot:
    def __init__(self) -> None:
        self.model: SandboxedModel | None = None
        self.inference_ms: float | None = None

    @property
    def name(self) -> str | None:
        return getattr(self.model, "name", None) if self.model is not None else None

    def use(self, model: SandboxedModel) -> None:
        """The new model drives from the next frame; the old one's process is killed."""
        old, self.model = self.model, model
        self.inference_ms = None
        if old is not None and old is not model:
            old.close()

    async def predict(self, image: np.ndarray) -> tuple[float, float | None]:
        """(steering, throttle) for an upright frame: the throttle as the model answered it
        (rolle.car.throttle decides what drives), None for a steering-only model. Raises on
        a model failure, ModelStalled on a hang. A model whose process died is dropped
        (`model` becomes None)."""
        model = self.model
        if model is None:
            raise ModelReplaced  # dropped or replaced since the caller looked: no answer
        started = time.perf_counter()
        try:
            prediction, throttle = await model.predict(image)
        except Exception:
            if model.closed:  # another model took over while this one answered
                raise ModelReplaced from None
            if not model.alive:
                self.drop(model)
            raise
        if not math.isfinite(prediction):
            raise ValueError(f"model returned {prediction}")
        self.inference_ms = (time.perf_counter() - started) * 1000.0
        return max(-1.0, min(1.0, float(prediction))), throttle

    @property
    def predicts_throttle(self) -> bool:
        return bool(getattr(self.model, "predicts_throttle", False))

    def drop(self, model: SandboxedModel) -> None:
        """A model whose process is gone no longer drives; the next activation starts afresh."""
        if self.model is model:
            log.error("the process of model %s ended; the model is dropped", model.name)
            self.model = None

    def close(self) -> None:
        """The daemon stops: the model's process is killed and reaped before this returns."""
        if self.model is not None:
            self.model.close(wait=True)
