"""The daemon's side of a sandbox process: start it, hand it frames, kill it.

`SandboxedModel` is the autopilot's: one frame at a time from the event loop, with no
thread of the daemon involved (the reply pipe is watched by the loop itself).
`rolle.sandbox.scoring.ScoringModel` is a scoring job's: batches, from the job's own
thread, blocking. Both stand on `ModelProcess`, here.

Whatever the model does, it does in the other process. The daemon holds only the
shared buffer (the size of a frame, or of a batch) and a few bytes of replies:

- an answer that does not come within `timeout_s` (wall clock): the process is
  killed (SIGKILL) and reaped by the loop, and the call raises `ModelStalled`;
- a process that ends by itself (the kernel's CPU timer for one frame, a crash, the
  OOM killer): `ModelStalled` for the CPU timer, else `ModelCrashed`;
- a model error (NaN, onnxruntime's own): `ModelError`, and the process lives on;
- memory running out (an allocation over the limit): `ModelError`, and the process
  ends, as onnxruntime's state after it is not to be trusted.

A dead process stays dead: the next model (or the same one, activated again) gets a
fresh process.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rolle.config import AutopilotConfig, PreprocessConfig
from rolle.pipeline.model import (
    STARTUP_S,
    STEERING,
    STEERING_THROTTLE,
    ModelError,
    check_file,
    child_environment,
    trained_preprocess,
    validation_verdict,
)
from rolle.sandbox import protocol

log = logging.getLogger("rolle.sandbox")

REAP_POLL_S = 0.01
EXIT_GRACE_S = 1.0  # a process that closed its pipe gets this long to end by itself
REAP_GIVE_UP_S = 10.0
_CPU_SIGNALS = (signal.SIGPROF, signal.SIGXCPU)


class ModelStalled(ModelError):
    """An inference over its time or CPU limit; its process was ended."""


class ModelCrashed(ModelError):
    """The model's process died (a crash, the OOM killer) or was ended."""


@dataclass(frozen=True)
class Limits:
    """What a sandbox process may use. `memory_mb` beyond its own imports; `timeout_s` by
    the clock and `cpu_s` of CPU per frame; `validate_timeout_s` to load and validate."""

    memory_mb: int = AutopilotConfig.validate_memory_mb
    validate_timeout_s: float = AutopilotConfig.validate_timeout_s
    cpu_s: float = AutopilotConfig.inference_cpu_s
    timeout_s: float = AutopilotConfig.inference_timeout_s
    threads: int = 1
    nice: int = 0

    @classmethod
    def from_config(cls, a: AutopilotConfig, **changes) -> Limits:
        return cls(
            memory_mb=a.sandbox_limit_mb,
            validate_timeout_s=a.validate_timeout_s,
            cpu_s=a.inference_cpu_s,
            timeout_s=a.inference_timeout_s,
            threads=a.threads,
            **changes,
        )


class ModelProcess:
    """One sandbox process: its pipes, its shared buffer, and how it ended."""

    def __init__(
        self, path: Path, limits: Limits, buffer_bytes: int, crop: PreprocessConfig
    ) -> None:
        check_file(path)
        self.path = path
        self.limits = limits
        self.buffer = protocol.SharedBuffer.create(buffer_bytes)
        self.replies = protocol.ReplyReader()
        self.seq = 0
        self.killed_for: str | None = None  # why the daemon killed it, if it did
        req_r, self.request_fd = os.pipe()
        self.reply_fd, rep_w = os.pipe()
        spec = {
            "path": str(path),
            "parent": os.getpid(),
            "request_fd": req_r,
            "reply_fd": rep_w,
            "buffer_fd": self.buffer.fd,
            "memory_mb": limits.memory_mb,
            "timeout_s": limits.validate_timeout_s,
            "cpu_s": limits.cpu_s,
            "threads": limits.threads,
            "nice": limits.nice,
            "crop_top": crop.crop_top,
            "crop_bottom": crop.crop_bottom,
        }
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "rolle.sandbox.worker", json.dumps(spec)],
                pass_fds=(req_r, rep_w, self.buffer.fd),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                env=child_environment(limits.threads),
            )
        except BaseException:
            for fd in (self.request_fd, self.reply_fd):
                os.close(fd)
            self.buffer.close()
            raise
        finally:
            os.close(req_r)
            os.close(rep_w)
        os.set_blocking(self.request_fd, False)  # a request is 17 bytes: it never fills the pipe
        os.set_blocking(self.reply_fd, False)  # read only what is there, from the event loop too

    @property
    def pid(self) -> int:
        return self.proc.pid

    def request(self, kind: int, a: int = 0, b: int = 0, c: int = 0) -> int:
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        os.write(self.request_fd, protocol.REQUEST.pack(kind, self.seq, a, b, c))
        return self.seq

    def read(self) -> list | None:
        """The replies the pipe holds now; None once the process closed it (it ended)."""
        try:
            data = os.read(self.reply_fd, 65536)
        except BlockingIOError:
            return []
        if not data:
            return None
        try:
            return self.replies.feed(data)
        except ValueError:
            self.kill("it sent a malformed reply")
            return None

    def kill(self, why: str) -> None:
        if self.killed_for is None and self.proc.poll() is None:
            self.killed_for = why
            try:
                self.proc.kill()
            except ProcessLookupError:
                pass

    def close_pipes(self) -> None:
        for name in ("request_fd", "reply_fd"):
            fd = getattr(self, name)
            if fd >= 0:
                os.close(fd)
                setattr(self, name, -1)
        self.buffer.close()

    def verdict(self, returncode: int | None, report: dict | None) -> ModelError:
        """Why validation in this process failed, as the validator says it."""
        out = json.dumps(report) if report else ""
        try:
            validation_verdict(
                self.path,
                None if self.killed_for else returncode,
                out,
                "",
                memory_mb=self.limits.memory_mb,
                timeout_s=self.limits.validate_timeout_s,
            )
        except ModelError as exc:
            return exc
        return ModelError(f"{self.path.name} failed validation")

    def wait(self, timeout: float) -> int | None:
        """Block until the process ends by itself, at most `timeout`; its exit status."""
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def end(self, why: str) -> int | None:
        """Blocking: let a process that is ending finish, else kill it; its exit status."""
        code = self.wait(EXIT_GRACE_S)
        if code is None:
            self.kill(why)
            code = self.wait(REAP_GIVE_UP_S)
        return code

    def death(self, returncode: int | None) -> ModelError:
        """What a process that ended while answering becomes for the caller."""
        name = self.path.name
        if self.killed_for is not None:
            return ModelCrashed(f"{name}'s process was ended: {self.killed_for}")
        if returncode is not None and -returncode in _CPU_SIGNALS:
            return ModelStalled(
                f"{name} used more than {self.limits.cpu_s:g} s of CPU for one frame "
                "(the limit is autopilot.inference_cpu_s)"
            )
        if returncode == -signal.SIGKILL:
            return ModelCrashed(f"{name}'s process was killed (by the kernel, out of memory?)")
        if returncode is not None and returncode < 0:
            sig = signal.Signals(-returncode).name if -returncode in signal.valid_signals() else ""
            return ModelCrashed(f"{name} crashed its process ({sig or -returncode})")
        return ModelCrashed(f"{name}'s process ended (exit status {returncode})")


def parse_report(body: bytes) -> dict:
    try:
        report = json.loads(body.decode("utf-8", "replace"))
    except ValueError:
        return {}
    return report if isinstance(report, dict) else {}


def error_of(name: str, body: bytes, limits: Limits) -> tuple[ModelError, bool]:
    info = parse_report(body)
    if info.get("memory"):
        text = (
            f"{name} asked for more than the {limits.memory_mb} MB its process may use "
            "(the limit is autopilot.sandbox_memory_mb)"
        )
    else:
        text = str(info.get("error") or "the model failed")[:300]
        text = text if name in text else f"{name} failed: {text}"
    return ModelError(text), bool(info.get("fatal"))


class ModelInfo:
    """What both kinds share: the model's name and metadata, from its report."""

    def _adopt(self, report: dict) -> None:
        self.report = report
        self.metadata: dict[str, str] = dict(report.get("metadata") or {})
        self.trained_preprocess = trained_preprocess(self.metadata)
        self.dynamic_batch = bool(report.get("dynamic_batch"))
        self.outputs = tuple(report.get("outputs") or STEERING)

    @property
    def predicts_throttle(self) -> bool:
        """A model whose one output is [N, 2], steering and throttle (its metadata says so)."""
        return self.outputs == STEERING_THROTTLE


# -- the autopilot's: asynchronous, one frame at a time --


_DIED = object()


class SandboxedModel(ModelInfo):
    """A model in its own process, answering frames for the event loop."""

    def __init__(self, process: ModelProcess, loop: asyncio.AbstractEventLoop) -> None:
        self.process = process
        self.path = process.path
        self.name = process.path.name
        self.limits = process.limits
        self.last_ms: float | None = None  # the worker's own time for the last frame
        self._loop = loop
        self._waiting: asyncio.Future | None = None
        self._waiting_seq = 0
        self._ended = False
        self.closed = False  # by the daemon, on purpose (not a failure)
        self._reaped = loop.create_future()
        loop.add_reader(process.reply_fd, self._readable)

    @classmethod
    async def start(
        cls,
        path: str | os.PathLike,
        limits: Limits,
        crop: PreprocessConfig | None = None,
        buffer_bytes: int = 320 * 240 * 3,
    ) -> SandboxedModel:
        """A new process for the model, once it has loaded and passed validation there;
        ModelError with the validator's one line otherwise."""
        loop = asyncio.get_running_loop()
        process = ModelProcess(Path(path), limits, buffer_bytes, crop or PreprocessConfig())
        self = cls(process, loop)
        self._waiting = loop.create_future()
        self._waiting_seq = 0
        try:
            # asyncio.timeout, not wait_for: on Python 3.11 wait_for can swallow a cancel.
            async with asyncio.timeout(limits.validate_timeout_s + STARTUP_S):
                reply = await self._waiting
        except TimeoutError:
            self._end(kill=f"it did not load within {limits.validate_timeout_s:g} s")
            reply = _DIED
        except BaseException:
            self.close()
            raise
        self._waiting = None
        if reply is not _DIED and reply[0] == protocol.REPORT:
            report = parse_report(reply[-1])
            if report.get("ok"):
                self._adopt(report)
                return self
        else:
            report = None
        returncode = await self._exit_status()
        error = process.verdict(returncode, report)
        self.close()
        raise error

    @property
    def alive(self) -> bool:
        return not self._ended

    @property
    def pid(self) -> int:
        return self.process.pid

    async def steer(self, image: np.ndarray) -> float:
        """Steering for an upright BGR frame (the model's own crop, else the config's)."""
        return (await self.predict(image))[0]

    async def predict(self, image: np.ndarray) -> tuple[float, float | None]:
        """(steering, throttle) for an upright BGR frame; throttle None for a model that
        predicts none. NaN or infinity in either is the worker's ModelError."""
        deadline = self._loop.time() + self.limits.timeout_s
        if self._waiting is not None:  # an answer still owed to a call that was cancelled
            await self._answer(deadline)
        if self._ended:
            raise self.process.death(await self._exit_status())
        if image.dtype != np.uint8 or image.ndim != 3:
            raise ValueError(f"expected an H x W x 3 uint8 frame, got {image.dtype} {image.shape}")
        self.process.buffer.put(image)
        steer, thr = await self._ask(protocol.FRAME, deadline, *image.shape)
        return steer, (thr if self.predicts_throttle else None)

    async def echo(self) -> float:
        """A round trip with nothing to run (bench/sandbox.py measures the handshake)."""
        return (await self._ask(protocol.ECHO, self._loop.time() + self.limits.timeout_s))[0]

    async def _ask(
        self, kind: int, deadline: float, a: int = 0, b: int = 0, c: int = 0
    ) -> tuple[float, float]:
        self._waiting = self._loop.create_future()
        self._waiting_seq = self.process.request(kind, a, b, c)
        return await self._answer(deadline)

    async def _answer(self, deadline: float) -> tuple[float, float]:
        waiting = self._waiting
        # asyncio.wait neither cancels the future nor swallows our own cancellation.
        done, _ = await asyncio.wait({waiting}, timeout=max(0.0, deadline - self._loop.time()))
        if not done:  # killed now, reaped by the loop soon: nothing more to wait for here
            self._end(kill=f"one frame took over {self.limits.timeout_s:g} s")
            self._waiting = None
            raise ModelStalled(
                f"{self.name} did not answer one frame within {self.limits.timeout_s:g} s "
                "(the limit is autopilot.inference_timeout_s)"
            )
        self._waiting = None
        reply = waiting.result()
        if reply is _DIED:
            raise self.process.death(await self._exit_status())
        kind, _seq, value, throttle, ms, body = reply
        if kind == protocol.ERROR:
            error, fatal = error_of(self.name, body, self.limits)
            if fatal:
                self._end()
            raise error
        self.last_ms = ms
        return value, throttle

    def _readable(self) -> None:
        replies = self.process.read()
        if replies is None:
            self._end()
            return
        for reply in replies:
            waiting = self._waiting
            if waiting is not None and not waiting.done() and reply[1] == self._waiting_seq:
                waiting.set_result(reply)

    def _end(self, kill: str | None = None) -> None:
        """The process is gone or going: stop listening, reap it in the background (after
        killing it, with `kill` the reason, or if it does not end by itself in a moment)."""
        if kill is not None:
            self.process.kill(kill)
        if self._ended:
            return
        self._ended = True
        self._loop.remove_reader(self.process.reply_fd)
        if self._waiting is not None and not self._waiting.done():
            self._waiting.set_result(_DIED)
        self.process.close_pipes()
        self._reap(time.monotonic())

    def _reap(self, since: float) -> None:
        code = self.process.proc.poll()
        waited = time.monotonic() - since
        if code is None and waited >= EXIT_GRACE_S:
            self.process.kill("it closed its pipe but did not end")
        if code is None and waited < REAP_GIVE_UP_S:
            self._loop.call_later(REAP_POLL_S, self._reap, since)
            return
        if code is None:
            log.warning("the model process %d did not end after SIGKILL", self.process.pid)
        if not self._reaped.done():
            self._reaped.set_result(code)

    async def _exit_status(self) -> int | None:
        """The process's exit status, once it has ended and been reaped."""
        self._end()
        return await asyncio.shield(self._reaped)

    def close(self, wait: bool = False) -> None:
        """Kill the process (another model takes over, the daemon stops); the loop reaps
        it in the background, or, with `wait`, this call does before it returns."""
        self.closed = True
        self._end(kill="the daemon is done with it")
        if wait and not self._reaped.done():
            self._reaped.set_result(self.process.wait(REAP_GIVE_UP_S))
