"""HTTP requests written by hand, for the tests and bench/hostile_http.py: bodies that no
library sends the way an attacker does (chunked, far past any limit, lengths that lie)."""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import dataclass

CHUNK = 64 * 1024


@dataclass
class Answer:
    status: int
    body: bytes
    sent_before: int  # body bytes written before the answer arrived
    sent: int  # body bytes written in all (the server took them, or the kernel did)
    refused_more: bool  # the server closed while more was being sent


def _head(method: str, path: str, headers: dict) -> bytes:
    fields = [f"{k}: {v}" for k, v in headers.items()]
    return ("\r\n".join([f"{method} {path} HTTP/1.1", "Host: car", *fields]) + "\r\n\r\n").encode()


async def _response(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    """The status and body of one response (Content-Length, or until the close)."""
    status_line = await reader.readline()
    if not status_line:
        raise ConnectionError("closed without an answer")
    status = int(status_line.split()[1])
    length = None
    while True:
        line = await reader.readline()
        if line in (b"\r\n", b"\n", b""):
            break
        name, _, value = line.decode("latin-1").partition(":")
        if name.strip().lower() == "content-length":
            length = int(value.strip())
    body = await (reader.readexactly(length) if length is not None else reader.read())
    return status, body


async def send_body(
    host: str,
    port: int,
    method: str,
    path: str,
    total: int,
    *,
    headers: dict | None = None,
    chunked: bool = True,
    piece: bytes = b"[" * CHUNK,
    keep_sending: bool = False,
    timeout: float = 60.0,
) -> Answer:
    """Send up to `total` bytes of body (chunked, or under a Content-Length of `total`),
    stopping once the server answers, or with `keep_sending` only once it stops taking
    them."""
    reader, writer = await asyncio.open_connection(host, port)
    framing = {"Transfer-Encoding": "chunked"} if chunked else {"Content-Length": str(total)}
    all_headers = {"Content-Type": "application/json", **framing, **(headers or {})}
    sent, before, refused = 0, None, False
    answer = asyncio.ensure_future(_response(reader))
    try:
        writer.write(_head(method, path, all_headers))
        async with asyncio.timeout(timeout):
            while sent < total and (keep_sending or not answer.done()):
                if answer.done() and before is None:
                    before = sent
                n = min(len(piece), total - sent)
                writer.write(b"%x\r\n%s\r\n" % (n, piece[:n]) if chunked else piece[:n])
                try:
                    await writer.drain()
                except ConnectionError:
                    refused = True
                    break
                sent += n
                await asyncio.sleep(0)
            if chunked and sent == total and not writer.is_closing():
                with contextlib.suppress(ConnectionError):
                    writer.write(b"0\r\n\r\n")
                    await writer.drain()
            status, body = await answer
        return Answer(status, body, sent if before is None else before, sent, refused)
    finally:
        if not answer.done():  # cut short (a timeout, a cancel): nobody waits for it
            answer.cancel()
        writer.close()
        with contextlib.suppress(ConnectionError, OSError):
            await writer.wait_closed()
