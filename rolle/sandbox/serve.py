"""The sandbox process's work once `rolle.sandbox.worker` has hardened it: validate the
model, then answer requests (see `rolle.sandbox.protocol`) until the daemon closes the pipe.

Importing this module imports numpy, onnxruntime and OpenCV.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time

import numpy as np

from rolle.config import PreprocessConfig
from rolle.pipeline.model import failure, limit_address_space, validation_report
from rolle.pipeline.preprocess import INPUT_SHAPE, preprocess
from rolle.sandbox import protocol


def _read_exact(fd: int, n: int) -> bytes | None:
    data = b""
    while len(data) < n:
        chunk = os.read(fd, n - len(data))
        if not chunk:
            return None
        data += chunk
    return data


class Worker:
    def __init__(self, spec: dict) -> None:
        self.requests, self.replies = spec["request_fd"], spec["reply_fd"]
        self.buffer = protocol.SharedBuffer.attach(spec["buffer_fd"])
        self.cpu_s = float(spec["cpu_s"])
        self.crop = PreprocessConfig(crop_top=spec["crop_top"], crop_bottom=spec["crop_bottom"])
        self.model = None

    def send(
        self,
        kind: int,
        seq: int,
        value: float = 0.0,
        throttle: float = math.nan,
        ms: float = 0.0,
        body=None,
    ) -> None:
        raw = b"" if body is None else json.dumps(body).encode()[: protocol.MAX_BODY]
        header = protocol.REPLY.pack(kind, seq, value, throttle, ms, len(raw))
        protocol.write_all(self.replies, header + raw)

    def start(self, spec: dict) -> bool:
        base_mb = limit_address_space(int(spec["memory_mb"]))
        report, self.model = validation_report(
            spec["path"], base_mb, float(spec["timeout_s"]), int(spec["threads"])
        )
        if self.model is not None and self.model.trained_preprocess is not None:
            self.crop = self.model.trained_preprocess
        self.send(protocol.REPORT, 0, body=report)
        return self.model is not None

    def run(self, kind: int, a: int, b: int, c: int) -> tuple[float, float]:
        """(value, throttle): throttle NaN when the model predicts none."""
        if kind not in (protocol.FRAME, protocol.BATCH, protocol.ECHO):
            raise ValueError(f"unknown request {kind}")
        if not self.buffer.follow(protocol.frame_bytes(a, b, c, kind)):
            raise ValueError("the request is larger than the shared buffer")
        if kind == protocol.FRAME:
            frame = preprocess(self.buffer.array(np.uint8, (a, b, c)), self.crop)
            steer, thr = self.model.predict_both(frame)
            return steer, (math.nan if thr is None else thr)
        if kind == protocol.BATCH:
            steer, thr = self.model.predict_both_batch(
                self.buffer.array(np.float32, (a, *INPUT_SHAPE))
            )
            columns = 1 if thr is None else 2
            out = self.buffer.array(np.float32, (columns * a,))
            out[:a] = steer
            if thr is not None:
                out[a:] = thr
            return float(a), math.nan
        return 0.0, math.nan

    def serve(self) -> int:
        while True:
            header = _read_exact(self.requests, protocol.REQUEST.size)
            if header is None:  # the daemon is done with us
                return 0
            kind, seq, a, b, c = protocol.REQUEST.unpack(header)
            frames = a if kind == protocol.BATCH else 1
            started = time.perf_counter()
            signal.setitimer(signal.ITIMER_PROF, self.cpu_s * max(1, frames))
            try:
                value, throttle = self.run(kind, a, b, c)
            except Exception as exc:  # ModelError, onnxruntime's own, a bad request
                signal.setitimer(signal.ITIMER_PROF, 0)
                info = failure(exc)
                info["fatal"] = info["memory"]
                self.send(protocol.ERROR, seq, body=info)
                if info["fatal"]:
                    return 1
                continue
            signal.setitimer(signal.ITIMER_PROF, 0)
            ms = (time.perf_counter() - started) * 1000.0
            self.send(protocol.ANSWER, seq, value, throttle, ms)
