"""What a broker client cannot do to the MQTT bridge: the guards between the socket and the car.

Anyone who can publish to the car's topics can send it anything, as fast as the broker
forwards it. The bridge (rolle/mqtt.py) puts these between the broker and the car:

- `PacketGuard` wraps the broker connection's socket. It reads the MQTT framing itself,
  in blocks, before the MQTT client sees a byte: a packet longer than `max_bytes` is
  skipped as it arrives, never held whole (a 200 MB publish costs a 64 KB buffer), and
  a packet `admit` refuses (a drive over the rate, a drive from before a stop) is
  dropped at the cost of its header. Only whole packets that pass reach the client,
  and at most TURN_BYTES are read in one go: a flood is taken a block per turn of the
  event loop, never in one endless callback.
- `Bucket`: the rate limit, a token bucket on an injected clock.
- `CommandQueue` holds what the client has decoded for the bridge: a bounded queue where
  the oldest drive goes first when it is full, and a stop can purge the drives that
  were waiting when it came.
- `listening_beyond_loopback` and `is_loopback`: does the broker take connections from
  other machines (the address the connection reached; the broker's port on this
  machine's own network addresses)? If so, a bridge without a login refuses to drive.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import fcntl
import ipaddress
import socket
import struct
import termios
import time
from collections.abc import Callable
from pathlib import Path

READ_BYTES = 4096  # one read from the socket: at most about 130 small packets at once
SKIP_BYTES = 65536  # reads while skipping an oversize packet: discarded as they come
# Bytes read in one go before the guard says "nothing more now" and lets the event loop
# run: the socket is still readable, so the rest comes on the loop's next turn. A flood
# cannot hold the loop (and the stop connection behind it) in one callback.
TURN_BYTES = 8192
PUBLISH = 3  # the packet type in a fixed header's high nibble
PROBE_TIMEOUT_S = 0.5


class Bucket:
    """A token bucket: `rate` a second on average, bursts of up to `burst`."""

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic):
        self.rate = rate
        self.burst = burst
        self.clock = clock
        self._tokens = burst
        self._at = clock()

    def take(self) -> bool:
        now = self.clock()
        self._tokens = min(self.burst, self._tokens + (now - self._at) * self.rate)
        self._at = now
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True


class PacketGuard:
    """A broker connection's socket as the MQTT client reads it: whole packets that pass.

    `admit(first, topic, start)` sees each whole packet that fits: its first byte (the
    type and flags), its topic if it is a PUBLISH (else None), and its offset in the
    stream; False drops it. The client's other calls on the socket (send, fileno,
    close, ...) pass straight through.
    """

    def __init__(
        self,
        sock,
        max_bytes: int,
        admit: Callable[[int, bytes | None, int], bool],
        counts: dict[str, int],
    ) -> None:
        self._sock = sock
        self.max_bytes = max_bytes
        self._admit = admit
        self._counts = counts  # counts["oversize"]: packets skipped unread
        self._buf = bytearray()
        self._at = 0  # where the part of _buf not yet cut into packets starts
        self._out = b""  # the packet being handed to the client, from _out_at on
        self._out_at = 0
        self._skip = 0  # bytes of an oversize packet still to come
        self.taken = 0  # stream offset of _buf[_at]
        self.received = 0  # bytes read from the socket
        self._turn = 0  # bytes read since the guard last said "nothing more now"

    def __getattr__(self, name: str):
        return getattr(self._sock, name)

    def recv(self, bufsize: int) -> bytes:
        if self._out_at >= len(self._out):
            self._out, self._out_at = self._next(), 0
        chunk = self._out[self._out_at : self._out_at + bufsize]
        self._out_at += len(chunk)
        return chunk

    def pending(self) -> int:
        """Bytes the client can read now without waiting for the socket (the MQTT client asks
        this of a TLS socket): a whole packet in the buffer, or TLS's own decrypted bytes."""
        inner = self._sock.pending() if hasattr(self._sock, "pending") else 0
        unread = len(self._buf) - self._at
        return inner + (unread if unread and self._whole() else 0)

    def horizon(self) -> int:
        """The stream offset just past every byte this machine has received so far: read
        by the guard, or waiting in the kernel's socket buffer (or in TLS's)."""
        queued = 0
        with contextlib.suppress(OSError, ValueError):
            raw = fcntl.ioctl(self._sock.fileno(), termios.FIONREAD, b"\0\0\0\0")
            queued = struct.unpack("i", raw)[0]
        inner = self._sock.pending() if hasattr(self._sock, "pending") else 0
        return self.received + queued + inner

    # -- framing --

    def _next(self) -> bytes:
        """The next packet that passes; b"" at the end of the stream. Raises BlockingIOError
        (or TLS's want-read) when no whole packet has arrived yet: the client tries later."""
        while True:
            cut = self._cut()
            if cut is not None:
                buf, (i, head, total) = self._buf, cut
                first, topic = buf[i], None
                if first >> 4 == PUBLISH and total >= head + 2:
                    n = buf[i + head] << 8 | buf[i + head + 1]
                    topic = bytes(buf[i + head + 2 : i + head + 2 + n])
                if self._admit(first, topic, self.taken - total):
                    return bytes(buf[i : i + total])
                continue
            if self._turn >= TURN_BYTES:
                self._turn = 0
                if self._tls_pending():  # decrypted already: no socket event would bring it
                    continue
                raise BlockingIOError  # the client tries again on the loop's next turn
            want = SKIP_BYTES if self._skip else READ_BYTES
            try:
                data = self._sock.recv(want)
            except BaseException:  # nothing there now (or TLS wants more): a fresh turn next
                self._turn = 0
                raise
            if not data:
                return b""
            self._take(data)
            self._turn = 0 if len(data) < want else self._turn + len(data)

    def _take(self, data: bytes) -> None:
        if self._at:
            del self._buf[: self._at]
            self._at = 0
        self.received += len(data)
        self._buf += data

    def _tls_pending(self) -> bool:
        """Takes what TLS has decrypted but not handed over into the buffer; True if any."""
        n = self._sock.pending() if hasattr(self._sock, "pending") else 0
        if n:
            self._take(self._sock.recv(n))
        return bool(n)

    def _head(self) -> tuple[int, int] | None:
        """(header bytes, packet bytes) of the next packet in the buffer, once known."""
        buf, at = self._buf, self._at
        have = len(buf) - at
        if have < 2:
            return None
        byte = buf[at + 1]
        if byte < 0x80:  # a packet under 128 bytes: nearly all of them
            return 2, 2 + byte
        length, shift = 0, 0
        for i in range(1, min(have, 5)):
            byte = buf[at + i]
            length |= (byte & 0x7F) << shift
            if not byte & 0x80:
                return i + 1, i + 1 + length
            shift += 7
        if have >= 5:
            raise ConnectionResetError("malformed MQTT packet length from the broker")
        return None

    def _whole(self) -> bool:
        if self._skip:
            return True
        head = self._head()
        return head is not None and (
            head[1] > self.max_bytes or len(self._buf) - self._at >= head[1]
        )

    def _cut(self) -> tuple[int, int, int] | None:
        """The next whole packet that fits, as (where it starts in _buf, header bytes,
        packet bytes), moved past; None until one has arrived. Oversize ones go unseen."""
        while True:
            have = len(self._buf) - self._at
            if self._skip:
                n = min(self._skip, have)
                self._at += n
                self.taken += n
                self._skip -= n
                if self._skip:
                    return None
                continue
            head = self._head()
            if head is None:
                return None
            total = head[1]
            if total > self.max_bytes:
                self._counts["oversize"] += 1
                self._skip = total
                continue
            if have < total:
                return None
            start = self._at
            self._at += total
            self.taken += total
            return start, head[0], total


class CommandQueue(asyncio.Queue):
    """The decoded messages waiting for the bridge, at most `limit` of them.

    `kind(message)` names each one ("drive", "mode", ...). A message `keep(message)`
    refuses is dropped as it is put. When the queue is full the oldest drive goes (else
    the oldest message), counted in counts["full"]. With `act`, nothing waits: each
    message is handed to act(message) as it is put."""

    def __init__(
        self,
        maxsize: int = 0,
        *,
        limit: int,
        kind: Callable,
        counts: dict[str, int],
        act: Callable | None = None,
        keep: Callable = lambda message: True,
    ) -> None:
        self._limit = limit
        self._kind = kind
        self._counts = counts
        self._act = act
        self._keep = keep
        super().__init__(0)  # never "full" to the client: the bound is ours, and it drops

    def _init(self, maxsize: int) -> None:
        self._queue: collections.deque = collections.deque()

    def _put(self, item) -> None:
        if not self._keep(item):
            return
        if self._act is not None:
            self._act(item)
            return
        queue = self._queue
        if len(queue) >= self._limit:
            victim = next((m for m in queue if self._kind(m) == "drive"), queue[0])
            queue.remove(victim)
            self._counts["full"] += 1
        queue.append(item)

    def _get(self):
        return self._queue.popleft()

    def purge(self, kinds: set[str]) -> int:
        """Drops the waiting messages of these kinds; returns how many."""
        kept = [m for m in self._queue if self._kind(m) not in kinds]
        dropped = len(self._queue) - len(kept)
        self._queue.clear()
        self._queue.extend(kept)
        return dropped


# -- who can reach the broker --


def is_loopback(address: str) -> bool:
    try:
        return ipaddress.ip_address(address.partition("%")[0]).is_loopback
    except ValueError:
        return False


def local_addresses(proc: Path = Path("/proc/net")) -> list[str]:
    """This machine's own addresses beyond loopback (IPv6 link-local ones with their %zone).

    Linux lists them in /proc; elsewhere the host name's addresses stand in."""
    found: list[str] = []
    with contextlib.suppress(OSError):
        last = ""
        for line in (proc / "fib_trie").read_text().splitlines():
            text = line.strip()
            if text.startswith(("|--", "+--")):
                last = text[3:].strip().split("/")[0]
            elif text.startswith("/32 host LOCAL") and last:
                found.append(last)
    with contextlib.suppress(OSError):
        for line in (proc / "if_inet6").read_text().splitlines():
            fields = line.split()
            if len(fields) < 6:
                continue
            address = str(ipaddress.IPv6Address(bytes.fromhex(fields[0])))
            found.append(f"{address}%{fields[5]}" if int(fields[3], 16) == 0x20 else address)
    if not found:
        with contextlib.suppress(OSError):
            found = [info[4][0] for info in socket.getaddrinfo(socket.gethostname(), None)]
    return sorted({a for a in found if not is_loopback(a)})


async def _accepts(address: str, port: int) -> bool:
    loop = asyncio.get_running_loop()
    try:
        infos = await loop.getaddrinfo(address, port, type=socket.SOCK_STREAM)
    except OSError:
        return False
    family, kind, proto, _, sockaddr = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setblocking(False)
        try:
            async with asyncio.timeout(PROBE_TIMEOUT_S):
                await loop.sock_connect(s, sockaddr)
        except (OSError, TimeoutError):
            return False
    return True


async def listening_beyond_loopback(
    peer: str, port: int, addresses: list[str] | None = None
) -> str | None:
    """Where the broker takes connections from other machines, or None if only on loopback.

    `peer` is the address the bridge's connection reached; the broker's port is then
    tried on each of this machine's own addresses (`local_addresses()` unless given)."""
    if not is_loopback(peer):
        return peer
    addresses = local_addresses() if addresses is None else addresses
    answers = await asyncio.gather(*(_accepts(a, port) for a in addresses))
    for address, accepted in zip(addresses, answers, strict=True):
        if accepted:
            return address
    return None
