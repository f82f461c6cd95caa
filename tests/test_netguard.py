"""Finding 3 (slowloris) and finding 5 (compressed frames), and the guard on its own.

The guard (rolle/netguard.py) sits below HTTP: a header timeout for a connection's
first request, caps on connections not yet past the token check (overall and per
address, evicting the oldest), a total below the file-descriptor limit, and accept
errors counted once per interval. The websocket takes no compression and no message
larger than a few control messages.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import statistics
import time

import aiohttp
import fakecar
import pytest
from conftest import TOKEN, next_json
from helpers import TICK, steer_us, wait_until
from netclients import AttackProcess, RawWebSocket, bomb, deflated

from rolle.netguard import Limits, NetGuard
from rolle.server import MAX_CONTROL_BYTES


class Hello(asyncio.Protocol):
    """Answers each request head with "ok"; a head that carries the token is trusted."""

    def __init__(self, guard: NetGuard) -> None:
        self.guard, self.buf = guard, b""

    def connection_made(self, transport) -> None:
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        self.buf += data
        if b"\r\n\r\n" in self.buf:
            if b"token" in self.buf:
                self.guard.trust(self.transport)
            self.transport.write(b"ok\n")
            self.buf = b""


@pytest.fixture
async def guarded_server():
    """An asyncio server behind a guard: yields (guard, port)."""
    servers = []

    async def start(**limits):
        guard = NetGuard(Limits(**{"grace_s": 0.0, **limits}))
        server = await guard.start_server(lambda: Hello(guard), "127.0.0.1", 0)
        servers.append((guard, server))
        return guard, server.sockets[0].getsockname()[1]

    yield start
    for guard, server in servers:
        server.close()
        guard.close()


_WRITERS: list[asyncio.StreamWriter] = []  # a dropped StreamWriter closes its connection


@pytest.fixture(autouse=True)
async def _keep_writers():
    yield
    for w in _WRITERS:
        w.transport.abort()
    _WRITERS.clear()


async def connect(port: int, source: str = "127.0.0.1", head: bytes = b"GET / HTTP/1.1\r\n"):
    reader, writer = await asyncio.open_connection("127.0.0.1", port, local_addr=(source, 0))
    _WRITERS.append(writer)
    writer.write(head)
    await writer.drain()
    return reader, writer


async def closed_by_server(reader, timeout: float = 5.0) -> bool:
    try:
        while await asyncio.wait_for(reader.read(100), timeout):
            pass
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False
    return True


async def settle(guard: NetGuard, accepted: int) -> None:
    """Until the server has seen `accepted` connections."""
    deadline = time.monotonic() + 5
    while guard.counts["accepted"] + guard.counts["refused"] < accepted:
        assert time.monotonic() < deadline, dict(guard.counts)
        await asyncio.sleep(0.01)


# -- the guard on its own --


async def test_a_connection_that_sends_no_request_head_in_time_is_closed(guarded_server):
    guard, port = await guarded_server(header_timeout_s=0.3)
    slow, _ = await connect(port)
    done, _ = await connect(port, head=b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
    assert await done.readline() == b"ok\n"
    assert await closed_by_server(slow)
    assert guard.counts["timed_out"] == 1
    assert not await closed_by_server(done, timeout=0.6)  # past the timeout, still open


async def test_a_newcomer_over_the_cap_evicts_the_oldest_stranger(guarded_server):
    guard, port = await guarded_server(max_unauthenticated=4, max_per_address=100)
    first = [await connect(port) for _ in range(4)]
    await settle(guard, 4)
    newcomer, writer = await connect(port, head=b"GET / HTTP/1.1\r\ntoken\r\n\r\n")
    assert await newcomer.readline() == b"ok\n"
    assert await closed_by_server(first[0][0])
    assert guard.counts["evicted"] == 1 and guard.waiting == 3
    assert not any([r.at_eof() for r, _ in first[1:]])


async def test_one_address_cannot_take_every_slot(guarded_server):
    guard, port = await guarded_server(max_unauthenticated=64, max_per_address=2)
    mine, _ = await connect(port, "127.0.0.1")
    attackers = [await connect(port, "127.0.0.2") for _ in range(6)]
    await settle(guard, 7)
    assert guard.counts["evicted"] == 4
    assert guard.waiting == 3  # two of the attacker's and mine
    assert not mine.at_eof()
    for reader, _ in attackers[:4]:
        assert await closed_by_server(reader)


async def test_a_stranger_still_sending_its_head_goes_before_an_idle_one(guarded_server):
    guard, port = await guarded_server(max_unauthenticated=2, max_per_address=100)
    idle, _ = await connect(port, head=b"GET / HTTP/1.1\r\n\r\n")  # asked without a token
    assert await idle.readline() == b"ok\n"
    trickling, _ = await connect(port)
    await settle(guard, 2)
    await connect(port)
    assert await closed_by_server(trickling)
    assert not await closed_by_server(idle, timeout=0.2)


async def test_a_burst_of_young_connections_is_admitted_over_the_caps(guarded_server):
    guard, port = await guarded_server(max_unauthenticated=4, max_per_address=2, grace_s=30)
    burst = [await connect(port, head=b"GET / HTTP/1.1\r\ntoken\r\n\r\n") for _ in range(20)]
    for reader, _ in burst:
        assert await reader.readline() == b"ok\n"
    assert guard.counts["evicted"] == 0 and guard.counts["trusted"] == 20


async def test_trusted_connections_are_never_evicted_or_timed_out(guarded_server):
    guard, port = await guarded_server(
        header_timeout_s=0.2, max_unauthenticated=2, max_per_address=2
    )
    pilot, writer = await connect(port, head=b"GET / HTTP/1.1\r\ntoken\r\n\r\n")
    assert await pilot.readline() == b"ok\n"
    for _ in range(10):
        await connect(port)
    await settle(guard, 11)
    await asyncio.sleep(0.4)
    writer.write(b"GET / HTTP/1.1\r\n\r\n")
    assert await asyncio.wait_for(pilot.readline(), 5) == b"ok\n"
    assert guard.counts["trusted"] == 1


async def test_connections_stay_below_the_file_descriptor_budget(guarded_server):
    guard, port = await guarded_server(max_connections=3)
    trusted = [await connect(port, head=b"GET / HTTP/1.1\r\ntoken\r\n\r\n") for _ in range(3)]
    for reader, _ in trusted:
        assert await reader.readline() == b"ok\n"
    refused, _ = await connect(port)
    assert await closed_by_server(refused)
    assert guard.counts["refused"] == 1 and guard.open_connections == 3


async def test_accept_errors_are_logged_once_per_interval(guarded_server, caplog):
    loop = asyncio.get_running_loop()
    others = []
    loop.set_exception_handler(lambda loop, context: others.append(context["message"]))
    guard, _port = await guarded_server(log_interval_s=60)
    caplog.set_level(logging.INFO, logger="rolle.netguard")
    for _ in range(1000):
        loop.call_exception_handler(
            {
                "message": "socket.accept() out of system resource",
                "exception": OSError(errno.EMFILE, "Too many open files"),
            }
        )
    loop.call_exception_handler({"message": "something else"})
    records = [r for r in caplog.records if r.name == "rolle.netguard"]
    assert len(records) == 1 and "Too many open files" in records[0].getMessage()
    assert guard.counts["accept_errors"] == 1000
    assert others == ["something else"]  # the loop's own handler still gets the rest
    guard.close()
    loop.set_exception_handler(None)


async def test_closed_connections_are_counted_not_logged_one_by_one(guarded_server, caplog):
    caplog.set_level(logging.INFO, logger="rolle.netguard")
    guard, port = await guarded_server(max_unauthenticated=1, max_per_address=100)
    for _ in range(50):
        await connect(port)
    await settle(guard, 50)
    assert guard.counts["evicted"] == 49
    assert len([r for r in caplog.records if r.name == "rolle.netguard"]) == 1


# -- the daemon under attack (a subprocess with a low file-descriptor limit) --


async def test_1100_slow_half_open_connections_keep_no_authenticated_client_out(tmp_path):
    log = tmp_path / "daemon.log"
    proc = fakecar.start(
        "serve", "--sim", "--host", "127.0.0.1", "--port", "0", "--token", TOKEN,
        "--data-dir", str(tmp_path / "data"),
        nofile=256, log=log,
    )  # fmt: skip
    bearer = {"Authorization": f"Bearer {TOKEN}"}
    try:
        url = await asyncio.to_thread(fakecar.ready_url, proc)
        port = int(url.rsplit(":", 1)[1])
        async with aiohttp.ClientSession() as s:
            pilot = await s.ws_connect(f"{url}/ws", headers=bearer)
            await next_json(pilot, "hello")
            attack = AttackProcess("127.0.0.1", port, 1100, source="127.0.0.2")
            await asyncio.to_thread(attack.__enter__)  # all 1100 opened (and reopened)
            try:
                # For 5 s of the attack: every half second a new client, with the token and
                # a fresh connection, gets in, and the pilot's replies stay fast (a reply:
                # the error for an unknown type).
                rtts = []
                until = time.monotonic() + 5
                while time.monotonic() < until:
                    async with (
                        aiohttp.ClientSession() as fresh,
                        fresh.get(
                            f"{url}/api/status",
                            headers=bearer,
                            timeout=aiohttp.ClientTimeout(total=10),
                        ) as r,
                    ):
                        assert r.status == 200
                    for _ in range(5):
                        t0 = time.perf_counter()
                        await pilot.send_str('{"type": "fly"}')
                        await next_json(pilot, "error")
                        rtts.append(time.perf_counter() - t0)
                    await asyncio.sleep(0.5)
                assert statistics.median(rtts) < 0.25, rtts
            finally:
                await asyncio.to_thread(attack.__exit__, None, None, None)
            await pilot.close()
        assert attack.stats["closed_by_server"] >= 1000, attack.stats  # met, and came back
    finally:
        fakecar.stop(proc)
    assert log.stat().st_size < 64 * 1024, log.read_text()[-2000:]


# -- the websocket's transport --


async def test_compressed_frames_are_not_accepted(daemon):
    ws = await RawWebSocket.connect(
        "127.0.0.1",
        daemon.daemon.port,
        TOKEN,
        extensions="permessage-deflate; client_max_window_bits",
    )
    assert "sec-websocket-extensions" not in ws.headers  # compression is never agreed
    ws.send(bomb(4 * 1024 * 1024), rsv1=True)  # 4 MB of JSON in a few KiB
    assert await ws.close_code() == 1002  # protocol error: the frame is never inflated
    ws.abort()
    ws2 = await RawWebSocket.connect("127.0.0.1", daemon.daemon.port, TOKEN)
    ws2.send(deflated(b'{"type":"heartbeat"}'), rsv1=True)
    assert await ws2.close_code() == 1002
    ws2.abort()
    pilot = await daemon.ws()  # the server carries on
    await pilot.send_json({"type": "drive", "steering": 0.5, "throttle": 0.0})
    await wait_until(lambda: abs(steer_us(daemon) - 1650) < TICK)
    await pilot.close()


async def test_a_message_over_the_control_limit_is_answered_and_one_far_over_is_closed(daemon):
    ws = await daemon.ws()
    await next_json(ws, "hello")
    await ws.send_str('{"type": "drive", "pad": "' + "x" * MAX_CONTROL_BYTES + '"}')
    assert "too large" in (await next_json(ws, "error"))["error"]
    await ws.send_str('{"type": "drive", "pad": "' + "x" * (1024 * 1024) + '"}')
    msg = await ws.receive(timeout=5)
    assert msg.type == aiohttp.WSMsgType.CLOSE and msg.data == 1009  # message too big
    pilot = await daemon.ws()
    await pilot.send_json({"type": "drive", "steering": -1.0, "throttle": 0.0})
    await wait_until(lambda: abs(steer_us(daemon) - 1200) < TICK)
    await pilot.close()


async def test_a_stranger_never_reaches_the_http_handler_before_its_head_is_whole():
    made = []

    class Recorder(asyncio.Protocol):
        def connection_made(self, transport):
            made.append(transport)

        def data_received(self, data):
            made.append(data)

    guard = NetGuard(Limits(header_timeout_s=5))
    server = await guard.start_server(Recorder, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        _, writer = await connect(port, head=b"GET / HTTP/1.1\r\nHost: x\r\n")
        await asyncio.sleep(0.2)
        assert made == []  # trickling: no handler exists for it
        writer.write(b"X: y\r\n\r\nbody")
        deadline = time.monotonic() + 5
        while len(made) < 2:
            assert time.monotonic() < deadline
            await asyncio.sleep(0.01)
        assert made[1] == b"GET / HTTP/1.1\r\nHost: x\r\nX: y\r\n\r\nbody"  # every byte, once
    finally:
        server.close()
        guard.close()
