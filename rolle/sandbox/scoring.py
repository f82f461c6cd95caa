"""A scoring job's model in its sandbox process: batches, blocking, from the job's thread.

The job's thread decodes and preprocesses the run's frames (at a background priority) and
hands them over a batch at a time through the shared buffer; the model answers in its
own process (`rolle.sandbox.client.ModelProcess`), niced too, with the sandbox's memory
limit and its CPU limit per frame. A model that fails, runs out of memory or loops
ends the job with a ModelError; the process always ends with the job.
"""

from __future__ import annotations

import os
import select
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from rolle.config import PreprocessConfig
from rolle.pipeline.model import STARTUP_S
from rolle.pipeline.preprocess import INPUT_SHAPE
from rolle.sandbox import protocol
from rolle.sandbox.client import (
    REAP_GIVE_UP_S,
    Limits,
    ModelInfo,
    ModelProcess,
    error_of,
    parse_report,
)


class ScoringModel(ModelInfo):
    """A model in its own process, answering batches for one scoring job (a thread).

    `stopping()` is asked while waiting: when it says yes, the process is killed and the
    call raises ModelCrashed. Use it as a context manager, so the process always ends.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        limits: Limits,
        batch: int = 32,
        stopping: Callable[[], bool] = lambda: False,
    ) -> None:
        self.path = Path(path)
        self.name = self.path.name
        self.limits = limits
        self._stopping = stopping
        self.process = ModelProcess(
            self.path, limits, batch * int(np.prod(INPUT_SHAPE)) * 4, PreprocessConfig()
        )
        try:
            reply = self._wait(0, limits.validate_timeout_s + STARTUP_S, loading=True)
            report = parse_report(reply[-1]) if reply is not None else None
            if report is None or not report.get("ok"):
                raise self.process.verdict(self._exit_status(), report)
            self._adopt(report)
        except BaseException:
            self.close()
            raise

    def predict_batch(self, x: np.ndarray) -> np.ndarray:
        """float32 [N, 3, 66, 200] -> steering [N] in [-1, 1], as SteeringModel's."""
        return self.predict_both_batch(x)[0]

    def predict_both_batch(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(steering [N], throttle [N] or None), as SteeringModel's."""
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 4 or x.shape[1:] != INPUT_SHAPE:
            raise ValueError(f"expected a [N, 3, 66, 200] batch, got shape {list(x.shape)}")
        n = len(x)
        if n == 0:
            empty = np.zeros(0, np.float32)
            return empty, (empty.copy() if self.predicts_throttle else None)
        self.process.buffer.put(x)
        seq = self.process.request(protocol.BATCH, n)
        # The CPU limit is per frame; by the clock, a niced process beside a busy car may
        # wait a long time for a core, so the clock only catches a process that is stuck.
        reply = self._wait(seq, 60.0 + self.limits.timeout_s * n)
        if reply is None:
            raise self.process.death(self._exit_status())
        if reply[0] == protocol.ERROR:
            error, _fatal = error_of(self.name, reply[-1], self.limits)
            raise error
        columns = 2 if self.predicts_throttle else 1
        y = np.clip(self.process.buffer.array(np.float32, (columns * n,)).copy(), -1.0, 1.0)
        return y[:n], (y[n:] if self.predicts_throttle else None)

    def _wait(self, seq: int, timeout: float, loading: bool = False):
        """The reply to `seq`, or None if the process ended (or was killed: too slow, stopped)."""
        deadline = time.monotonic() + timeout
        while True:
            if self._stopping():
                self.process.kill("the job was stopped")
                return None
            left = deadline - time.monotonic()
            if left <= 0:
                limit = self.limits.validate_timeout_s if loading else timeout
                self.process.kill(f"no answer within {limit:g} s")
                return None
            ready, _, _ = select.select([self.process.reply_fd], [], [], min(0.1, left))
            if not ready:
                continue
            replies = self.process.read()
            if replies is None:
                return None
            for reply in replies:
                if reply[1] == seq:
                    return reply

    def _exit_status(self) -> int | None:
        return self.process.end("it closed its pipe but did not end")

    def close(self) -> None:
        self.process.kill("the job is done with it")
        self.process.wait(REAP_GIVE_UP_S)
        self.process.close_pipes()

    def __enter__(self) -> ScoringModel:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
