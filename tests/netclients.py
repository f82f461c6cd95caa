"""Badly behaved network clients, for the tests and bench/hostile.py.

- `Slowloris`: many connections that trickle a request head and never finish it,
  reconnecting when the server closes them, as the attack tools do;
- `RawWebSocket`: a websocket client that writes frames by hand, so it can send what
  no library would (permessage-deflate frames the server never agreed to);
- `RawMqtt`: a blocking MQTT 3.1.1 publisher that writes packets by hand, as fast as
  the socket takes them (a flood), or of any size.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import os
import socket
import struct
import zlib


class Slowloris:
    """`n` half-open requests from `source` (a local address such as 127.0.0.2)."""

    def __init__(
        self,
        host: str,
        port: int,
        n: int,
        *,
        source: str = "127.0.0.1",
        trickle_s: float = 1.0,
        reconnect_s: float = 0.5,
    ) -> None:
        self.host, self.port, self.n, self.source = host, port, n, source
        self.trickle_s, self.reconnect_s = trickle_s, reconnect_s
        self.connects = 0  # connections opened
        self.closed_by_server = 0
        self.connect_timeouts = 0
        self.open = 0
        self._tasks: list[asyncio.Task] = []
        self._stopping = False

    async def _one(self, i: int) -> None:
        # asyncio.timeout, not wait_for: on 3.11 wait_for can swallow the cancellation
        # that stop() sends, and the connection would trickle on for ever.
        while not self._stopping:
            writer = None
            try:
                async with asyncio.timeout(10):
                    reader, writer = await asyncio.open_connection(
                        self.host, self.port, local_addr=(self.source, 0)
                    )
                self.connects += 1
                self.open += 1
                try:
                    writer.write(b"GET /api/status HTTP/1.1\r\nHost: car\r\n")
                    while not self._stopping:
                        try:  # the trickle's pause, watching for the server closing
                            async with asyncio.timeout(self.trickle_s):
                                if not await reader.read(1024):
                                    break
                        except TimeoutError:
                            pass
                        writer.write(b"X-a: %d\r\n" % i)  # never the blank line
                        await writer.drain()
                finally:
                    self.open -= 1
                self.closed_by_server += 1
            except TimeoutError:  # the connect itself: the server's backlog is full
                self.connect_timeouts += 1
            except OSError:
                self.closed_by_server += 1
            finally:
                if writer is not None:
                    writer.transport.abort()
            await asyncio.sleep(self.reconnect_s)

    def start(self) -> None:
        self._tasks = [asyncio.create_task(self._one(i)) for i in range(self.n)]

    async def stop(self) -> None:
        self._stopping = True
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)


def frame(payload: bytes, opcode: int = 0x1, *, rsv1: bool = False) -> bytes:
    """One masked client frame (FIN set)."""
    head = bytes([0x80 | (0x40 if rsv1 else 0) | opcode])
    n = len(payload)
    if n < 126:
        head += bytes([0x80 | n])
    elif n < 65536:
        head += bytes([0x80 | 126]) + struct.pack("!H", n)
    else:
        head += bytes([0x80 | 127]) + struct.pack("!Q", n)
    mask = os.urandom(4)
    body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    return head + mask + body


def deflated(payload: bytes) -> bytes:
    """permessage-deflate's encoding of one message (RFC 7692: raw deflate, tail removed)."""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    data = c.compress(payload) + c.flush(zlib.Z_SYNC_FLUSH)
    return data[:-4] if data.endswith(b"\x00\x00\xff\xff") else data


def bomb(expanded_bytes: int) -> bytes:
    """A compressed frame's payload that expands to `expanded_bytes` of JSON-ish padding."""
    return deflated(b'{"type":"drive","pad":"' + b"x" * expanded_bytes + b'"}')


class RawWebSocket:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, headers):
        self.reader, self.writer, self.headers = reader, writer, headers

    @classmethod
    async def connect(
        cls, host: str, port: int, token: str, *, extensions: str | None = None
    ) -> RawWebSocket:
        reader, writer = await asyncio.open_connection(host, port)
        key = base64.b64encode(os.urandom(16)).decode()
        lines = [
            "GET /ws HTTP/1.1",
            f"Host: {host}:{port}",
            "Upgrade: websocket",
            "Connection: Upgrade",
            f"Sec-WebSocket-Key: {key}",
            "Sec-WebSocket-Version: 13",
            f"Authorization: Bearer {token}",
        ]
        if extensions:
            lines.append(f"Sec-WebSocket-Extensions: {extensions}")
        writer.write(("\r\n".join(lines) + "\r\n\r\n").encode())
        status = await reader.readline()
        if b" 101 " not in status:
            raise ConnectionError(f"handshake refused: {status!r}")
        headers = {}
        while (line := await reader.readline()) not in (b"\r\n", b""):
            name, _, value = line.decode().partition(":")
            headers[name.strip().lower()] = value.strip()
        return cls(reader, writer, headers)

    def send(self, payload: bytes, opcode: int = 0x1, *, rsv1: bool = False) -> None:
        self.writer.write(frame(payload, opcode, rsv1=rsv1))

    async def read(self, timeout: float = 5.0) -> tuple[int, bytes]:
        """The next frame from the server: (opcode, payload). Server frames are unmasked."""
        async with asyncio.timeout(timeout):
            b0, b1 = await self.reader.readexactly(2)
            n = b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack("!H", await self.reader.readexactly(2))
            elif n == 127:
                (n,) = struct.unpack("!Q", await self.reader.readexactly(8))
            return b0 & 0x0F, await self.reader.readexactly(n)

    async def close_code(self, timeout: float = 5.0) -> int | None:
        """Reads until the server's close frame; its code, or None if the socket just ended."""
        try:
            while True:
                opcode, payload = await self.read(timeout)
                if opcode == 0x8:
                    return struct.unpack("!H", payload[:2])[0] if len(payload) >= 2 else 1005
        except (asyncio.IncompleteReadError, ConnectionError):
            return None

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self.writer.transport.abort()


# -- a separate attacking process, so its churn never slows the client being measured --


async def _attack_main(kind: str, host: str, port: int, n: int, source: str) -> None:
    import json
    import sys

    if kind != "slowloris":
        raise SystemExit(f"unknown attack {kind!r}")
    attack = Slowloris(host, port, n, source=source)
    attack.start()
    while attack.connects < n:
        await asyncio.sleep(0.05)
    print(json.dumps({"opened": attack.connects}), flush=True)
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.readline)  # until told
    await attack.stop()
    print(json.dumps({"connects": attack.connects, "closed_by_server": attack.closed_by_server,
                      "connect_timeouts": attack.connect_timeouts}), flush=True)  # fmt: skip


def mqtt_packet(kind: int, body: bytes) -> bytes:
    """A whole MQTT packet: the first byte, the remaining length (7 bits a byte), the body."""
    head, n = bytearray([kind]), len(body)
    while True:
        n, byte = divmod(n, 128)
        head.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(head) + body


def mqtt_string(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("!H", len(raw)) + raw


def mqtt_publish(topic: str, payload: bytes, qos: int = 0, packet_id: int = 1) -> bytes:
    ident = struct.pack("!H", packet_id) if qos else b""
    return mqtt_packet(0x30 | qos << 1, mqtt_string(topic) + ident + payload)


class RawMqtt:
    """A blocking MQTT 3.1.1 client that connects, then writes whatever bytes it is given."""

    def __init__(self, host: str, port: int, client_id: str = "raw", source: str = "") -> None:
        self.sock = socket.create_connection((host, port), 5, (source, 0) if source else None)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        connect = mqtt_string("MQTT") + bytes([4, 0x02]) + struct.pack("!H", 60)
        self.sock.sendall(mqtt_packet(0x10, connect + mqtt_string(client_id)))
        ack = self.sock.recv(4)
        if len(ack) < 4 or ack[0] != 0x20 or ack[3] != 0:
            raise ConnectionError(f"the broker refused the connection: {ack!r}")

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendall(b"\xe0\x00")  # DISCONNECT
        self.sock.close()


class AttackProcess:
    """`python tests/netclients.py slowloris HOST PORT N SOURCE` as a context manager:
    entered once all N connections were opened; `stats` once it has stopped."""

    def __init__(self, host: str, port: int, n: int, source: str = "127.0.0.2") -> None:
        self.argv = [host, str(port), str(n), source]
        self.stats: dict = {}

    def __enter__(self) -> AttackProcess:
        import json
        import subprocess
        import sys

        self.proc = subprocess.Popen(
            [sys.executable, __file__, "slowloris", *self.argv],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the attack process ended (exit {self.proc.wait()})")
        self.opened = json.loads(line)["opened"]
        return self

    def __exit__(self, *exc) -> None:
        import json
        import threading

        try:
            self.proc.stdin.write("stop\n")
            self.proc.stdin.flush()
            lines: list[str] = []
            reader = threading.Thread(target=lambda: lines.append(self.proc.stdout.readline()))
            reader.start()
            reader.join(30)
            self.stats = json.loads(lines[0]) if lines and lines[0] else {}
        finally:
            self.proc.kill()
            self.proc.wait()


if __name__ == "__main__":
    import faulthandler
    import resource
    import signal
    import sys

    faulthandler.register(signal.SIGUSR1)

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, min(hard, 8192)), hard))
    kind, host, port, n, source = sys.argv[1:6]
    asyncio.run(_attack_main(kind, host, int(port), int(n), source))
