"""The sandbox's wire format, shared by the daemon and the worker process.

One request at a time. The daemon writes the input into a shared buffer (a memfd,
mapped by both processes), then a small request header on the request pipe; the
worker answers on the reply pipe with a header and, for reports and errors, a JSON
body. Nothing but these headers crosses the pipes, so a frame costs one copy into the
buffer and two pipe writes.
"""

from __future__ import annotations

import mmap
import os
import struct
import tempfile

import numpy as np

REQUEST = struct.Struct("<BIIII")  # kind, seq, a, b, c
# kind, seq, value, throttle (NaN for a steering-only model), the worker's own ms, body bytes
REPLY = struct.Struct("<BIddfI")

# Requests: what lies in the buffer at offset 0, and what the worker answers.
FRAME = 1  # an upright BGR uint8 frame, a x b x c: its steering (and throttle)
# a preprocessed float32 [a, 3, 66, 200]: a steering values, float32 at offset 0, and for a
# model that predicts throttle a throttle values after them
BATCH = 2
ECHO = 3  # nothing to run: the cost of the round trip itself (bench/sandbox.py)

# Replies.
REPORT = 1  # once, after loading: the validation report (JSON body)
ANSWER = 2  # value: the steering (FRAME), or how many frames were answered (BATCH)
ERROR = 3  # JSON body {"error", "memory", "fatal"}; after a fatal one the worker exits

MAX_BODY = 64 * 1024
MAX_BUFFER_BYTES = 64 * 1024 * 1024  # a 4K frame, or a batch of 400 model inputs


def frame_bytes(a: int, b: int, c: int, kind: int) -> int:
    """How many bytes of the buffer a request's input takes."""
    if kind == FRAME:
        return a * b * c
    if kind == BATCH:
        return a * 3 * 66 * 200 * 4
    return 0


class SharedBuffer:
    """A block of memory two processes map: created by the daemon, attached by the worker."""

    def __init__(self, fd: int, size: int) -> None:
        self.fd = fd
        self.size = size
        self._map = mmap.mmap(fd, size) if size else None

    @classmethod
    def create(cls, size: int) -> SharedBuffer:
        """A new buffer of `size` bytes: a memfd on Linux, else an unlinked temporary file."""
        if hasattr(os, "memfd_create"):
            fd = os.memfd_create("rolle-sandbox", os.MFD_CLOEXEC)
        else:  # pragma: no cover - macOS and the BSDs
            with tempfile.TemporaryFile() as f:
                fd = os.dup(f.fileno())
        os.ftruncate(fd, size)
        return cls(fd, size)

    @classmethod
    def attach(cls, fd: int) -> SharedBuffer:
        return cls(fd, os.fstat(fd).st_size)

    def grow(self, size: int) -> None:
        """The daemon's side: at least `size` bytes, for it and, at its next request, the worker."""
        if size <= self.size:
            return
        if size > MAX_BUFFER_BYTES:
            raise ValueError(f"an input of {size} bytes is over the sandbox's {MAX_BUFFER_BYTES}")
        os.ftruncate(self.fd, size)
        self._remap(size)

    def follow(self, size: int) -> bool:
        """The worker's side: map what the daemon grew the buffer to; whether `size` fits."""
        if size > self.size:
            self._remap(os.fstat(self.fd).st_size)
        return size <= self.size

    def _remap(self, size: int) -> None:
        if self._map is not None:
            self._map.close()  # BufferError if a view of it is still alive: a bug here
        self._map = mmap.mmap(self.fd, size)
        self.size = size

    def put(self, data: np.ndarray) -> None:
        """Copy an array to the buffer's start (growing it if need be)."""
        self.grow(data.nbytes)
        if data.flags.c_contiguous:
            self._map[: data.nbytes] = memoryview(data).cast("B")
        else:  # a rotated camera frame, say: numpy walks its strides
            self.array(data.dtype, data.shape)[...] = data

    def array(self, dtype, shape: tuple[int, ...]) -> np.ndarray:
        """A view of the buffer's start; let it go before the buffer grows or closes."""
        count = int(np.prod(shape))
        return np.frombuffer(self._map, dtype=dtype, count=count).reshape(shape)

    def close(self) -> None:
        if self._map is not None:
            self._map.close()
            self._map = None
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


class ReplyReader:
    """Bytes from the reply pipe in, whole replies out: (kind, seq, value, throttle, ms, body)."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, int, float, float, float, bytes]]:
        """ValueError for a reply no worker of ours sends (the caller kills the process)."""
        self._buf += data
        out = []
        while len(self._buf) >= REPLY.size:
            kind, seq, value, throttle, ms, n = REPLY.unpack_from(self._buf)
            if kind not in (REPORT, ANSWER, ERROR) or n > MAX_BODY:
                raise ValueError("the sandbox sent a malformed reply")
            if len(self._buf) < REPLY.size + n:
                break
            body = bytes(self._buf[REPLY.size : REPLY.size + n])
            del self._buf[: REPLY.size + n]
            out.append((kind, seq, value, throttle, ms, body))
        return out
