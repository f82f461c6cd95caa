"""The MQTT bridge against hostile publishers: floods, oversize packets, an open broker.

Against a real Mosquitto on a free loopback port, as test_mqtt.py does; the raw
publisher (tests/netclients.py) writes MQTT packets by hand, as fast as the socket
takes them. The guards themselves (rolle/mqttguard.py) are tested alone first.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time

import aiomqtt
import pytest
from helpers import TICK, throttle_us, wait_until
from netclients import RawMqtt, mqtt_packet, mqtt_publish
from test_mqtt import (
    LIGHT,
    Mosquitto,
    bridge_up,
    broker_fixture,  # noqa: F401  (the `broker` fixture)
    listening,
    mqtt_section,
    needs_mosquitto,
)

from rolle.car import Refused
from rolle.config import ConfigError, MqttConfig
from rolle.hw.fakebus import channel_writes
from rolle.mqtt import Bridge, number
from rolle.mqttguard import (
    READ_BYTES,
    TURN_BYTES,
    Bucket,
    CommandQueue,
    PacketGuard,
    local_addresses,
)

P = "RollE_MKII/"


# ---- numbers ----


@pytest.mark.parametrize("payload", ["٩", "١.٥", "0.٥", "１", "-٩e0", "𝟗"])
def test_digits_other_than_ascii_are_not_a_number(payload):
    with pytest.raises(Refused) as err:
        number("throttle", payload.encode())
    assert err.value.code == "bad_message"


# ---- the guards alone ----


def test_a_bucket_passes_its_burst_then_its_rate():
    now = [0.0]
    bucket = Bucket(rate=10.0, burst=3.0, clock=lambda: now[0])
    assert [bucket.take() for _ in range(4)] == [True, True, True, False]
    now[0] = 0.1  # one token's worth of time
    assert [bucket.take() for _ in range(2)] == [True, False]
    now[0] = 100.0  # a long quiet spell refills only up to the burst
    assert [bucket.take() for _ in range(4)] == [True, True, True, False]


class _Car:
    def connect(self, kind, name):
        return None


def test_a_qos_1_publish_over_the_rate_is_acknowledged_then_dropped():
    # A QoS 1 publish the guard dropped would never be acknowledged, and a broker sends
    # no more QoS 1 messages (stops among them) once enough wait for their PUBACK.
    bridge = Bridge(MqttConfig(broker="mqtt://127.0.0.1"), _Car())
    stop_qos1 = mqtt_publish(P + "stop", b"1", qos=1)
    stop_qos0 = mqtt_publish(P + "stop", b"1")

    class Message:  # what aiomqtt decodes it to
        topic = aiomqtt.Topic(P + "stop")
        qos = 1

    kept = [bridge._decoded(Message) for _ in range(100)]
    assert kept.count(True) <= 25 and bridge.dropped["rate"] >= 75  # the bucket is empty now
    assert bridge._admit("stop", stop_qos1[0], (P + "stop").encode(), 0)  # on, to be acked...
    assert not bridge._decoded(Message)  # ... and is dropped once it has been
    assert not bridge._admit("stop", stop_qos0[0], (P + "stop").encode(), 0)  # QoS 0: unread


class _Guarded:
    """A PacketGuard on one end of a socket pair, the broker's side on the other."""

    def __init__(self, max_bytes: int = 100, admit=lambda first, topic, start: True) -> None:
        self.broker, mine = socket.socketpair()
        mine.setblocking(False)
        self.counts = {"oversize": 0}
        self.guard = PacketGuard(mine, max_bytes, admit, self.counts)

    def read_packet(self) -> bytes:
        """Reads as paho does: the first byte, the length a byte at a time, then the body."""
        first = self.guard.recv(1)
        if not first:
            return b""
        head = bytearray(first)
        while True:
            head += self.guard.recv(1)
            if not head[-1] & 0x80:
                break
        length, shift = 0, 0
        for byte in head[1:]:
            length |= (byte & 0x7F) << shift
            shift += 7
        return bytes(head) + (self.guard.recv(length) if length else b"")

    def read_eventually(self, turns: int = 100) -> bytes:
        """As the client does: a "nothing more now" ends a turn of the loop; try the next."""
        for _ in range(turns):
            try:
                return self.read_packet()
            except BlockingIOError:
                continue
        raise AssertionError(f"no packet in {turns} turns")

    def close(self) -> None:
        self.broker.close()
        self.guard.close()


def test_the_guard_hands_over_whole_packets_and_skips_oversize_ones_unread():
    g = _Guarded(max_bytes=100)
    try:
        small = [mqtt_publish("t/x", b"%d" % i) for i in range(3)]
        big = mqtt_publish("t/x", b"x" * 200_000)
        g.broker.sendall(small[0] + big[:1000])
        assert g.read_packet() == small[0]
        with pytest.raises(BlockingIOError):  # the big one is being skipped: nothing yet
            g.read_packet()
        assert g.guard.pending() == 0  # not a whole packet: the client must not spin
        g.broker.sendall(big[1000:] + small[1])
        assert g.read_eventually() == small[1]  # the skip takes a few turns of the loop
        assert g.counts["oversize"] == 1
        g.broker.sendall(small[2][:3])  # a packet that arrives in two pieces
        with pytest.raises(BlockingIOError):
            g.read_packet()
        g.broker.sendall(small[2][3:])
        assert g.read_packet() == small[2]
        g.broker.close()
        assert g.read_packet() == b""  # the end of the stream
    finally:
        g.close()


def test_a_flood_is_read_a_block_per_turn_of_the_loop_not_in_one_callback():
    # Most of the flood is dropped (as over the rate): dropping must not read on for ever.
    g = _Guarded(admit=lambda first, topic, start: topic == b"t/0")
    try:
        packets = [mqtt_publish(f"t/{i % 10}", b"1") for i in range(3000)]
        g.broker.sendall(b"".join(packets))
        time.sleep(0.05)

        def one_turn() -> list[bytes]:  # aiomqtt's socket callback: reads on while pending()
            got = []
            while True:
                try:
                    got.append(g.read_packet())
                except BlockingIOError:
                    return got
                if not g.guard.pending():
                    return got

        read = []
        for _ in range(200):
            before = g.guard.received
            read.append((one_turn(), g.guard.received - before))
        assert [p for got, _ in read for p in got] == packets[::10]  # in order, all of them
        assert max(n for _, n in read) <= TURN_BYTES + READ_BYTES  # a block a turn at most
    finally:
        g.close()


def test_the_guard_asks_admit_about_each_packet_and_drops_what_it_refuses():
    seen = []

    def admit(first, topic, start):
        seen.append((first, topic, start))
        return topic in (b"t/keep", None)  # None: not a PUBLISH

    g = _Guarded(max_bytes=1000, admit=admit)
    try:
        packets = [
            mqtt_publish("t/drop", b"1"),
            mqtt_publish("t/keep", b"x" * 300, qos=1),  # two length bytes, a packet id
            mqtt_publish("t/drop", b"1"),
        ]
        g.broker.sendall(b"".join(packets))
        assert g.read_packet() == packets[1]
        assert g.guard.pending() > 0  # the third one is whole: the client reads on
        with pytest.raises(BlockingIOError):
            g.read_packet()  # ... and it is dropped
        starts = [0, len(packets[0]), len(packets[0]) + len(packets[1])]
        assert seen == [
            (p[0], t, at)
            for p, t, at in zip(packets, [b"t/drop", b"t/keep", b"t/drop"], starts, strict=True)
        ]
        g.broker.sendall(b"\xd0\x00")  # a PINGRESP: no topic
        assert g.read_packet() == b"\xd0\x00" and seen[-1] == (0xD0, None, sum(map(len, packets)))
        g.broker.sendall(b"\x30\x05")
        time.sleep(0.05)
        assert g.guard.horizon() == sum(map(len, packets)) + 4  # what this machine holds
    finally:
        g.close()


def test_the_guard_ends_a_stream_whose_packet_length_is_malformed():
    g = _Guarded()
    try:
        g.broker.sendall(b"\x30\xff\xff\xff\xff\x01")
        with pytest.raises(ConnectionResetError):
            g.read_packet()
    finally:
        g.close()


class _Msg:
    def __init__(self, kind: str, n: int) -> None:
        self.kind, self.n = kind, n


def test_a_full_command_queue_loses_its_oldest_drive_and_a_stop_purges_the_drives():
    counts = {"full": 0}
    q = CommandQueue(limit=3, kind=lambda m: m.kind, counts=counts)
    for m in [_Msg("mode", 0), _Msg("drive", 1), _Msg("drive", 2), _Msg("command", 3)]:
        q.put_nowait(m)
    assert [m.n for m in q._queue] == [0, 2, 3] and counts["full"] == 1
    q.put_nowait(_Msg("command", 4))
    assert [m.n for m in q._queue] == [0, 3, 4] and counts["full"] == 2
    q.put_nowait(_Msg("command", 5))  # no drive left to lose: the oldest goes
    assert [m.n for m in q._queue] == [3, 4, 5] and counts["full"] == 3
    q = CommandQueue(limit=10, kind=lambda m: m.kind, counts=counts)
    for m in [_Msg("drive", 0), _Msg("command", 1), _Msg("mode", 2), _Msg("takeover", 3)]:
        q.put_nowait(m)
    assert q.purge({"drive", "mode"}) == 2
    assert [q.get_nowait().n for _ in range(q.qsize())] == [1, 3]


def test_local_addresses_are_this_machine_s_own_beyond_loopback(tmp_path):
    (tmp_path / "fib_trie").write_text(
        "Main:\n  +-- 0.0.0.0/0 3 0 5\n     |-- 0.0.0.0\n        /0 universe UNICAST\n"
        "     +-- 127.0.0.0/8 2 0 2\n        |-- 127.0.0.1\n           /32 host LOCAL\n"
        "     |-- 192.0.2.0\n        /24 link UNICAST\n"
        "     |-- 192.0.2.2\n        /32 host LOCAL\n"
        "Local:\n     |-- 192.0.2.2\n        /32 host LOCAL\n"
    )
    (tmp_path / "if_inet6").write_text(
        "00000000000000000000000000000001 01 80 10 80       lo\n"
        "fd000000000000000000000000000002 02 40 00 00     eth0\n"
        "fe8000000000000000fc00fffe000001 02 40 20 80     eth0\n"
    )
    assert local_addresses(tmp_path) == ["192.0.2.2", "fd00::2", "fe80::fc:ff:fe00:1%eth0"]


# ---- the bridge in the daemon ----


@needs_mosquitto
async def test_a_stop_overtakes_the_drives_queued_before_it(start_daemon, broker):
    # A command timeout longer than the test's pause: only the stop may stop the car.
    slow = {"failsafe": {"command_timeout_s": 5.0}}
    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT, **slow) as d:
        await bridge_up(d)
        neutral = d.cfg.throttle.neutral_us
        pub = RawMqtt("127.0.0.1", broker.port, "flood")
        try:
            pub.send(mqtt_publish(P + "throttle", b"0.3"))
            await wait_until(lambda: throttle_us(d) > neutral + 50)
            channel = d.cfg.throttle.channel
            before = len(channel_writes(d.bus, channel))
            # This test runs on the daemon's loop: while it sleeps below, the broker hands
            # the daemon's sockets 300 drives, among them the 0 that would release the
            # stop's latch, and then a stop; the daemon reads none of it until the end.
            drives = [b"0.5", b"0.7"] * 100 + [b"0"] + [b"0.5", b"0.7"] * 50
            burst = b"".join(mqtt_publish(P + "throttle", v) for v in drives)
            pub.send(burst + mqtt_publish(P + "stop", b"1"))
            time.sleep(0.5)
            await asyncio.sleep(1.0)  # everything that was sent has its chance to drive
        finally:
            pub.close()
        writes = channel_writes(d.bus, channel)[before:]
        first = next(i for i, us in enumerate(writes) if abs(us - neutral) < TICK)
        assert first <= 5, f"{first} drives went before the stop"
        assert all(abs(us - neutral) < TICK for us in writes[first:])  # none after it
        assert d.car.snapshot()["latched"]
        assert d.car.links["mqtt"]["dropped"]["stopped"] > 0


@needs_mosquitto
async def test_drives_over_the_rate_limit_are_dropped_unread_and_counted(start_daemon, broker):
    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d:
        await bridge_up(d)
        pub = RawMqtt("127.0.0.1", broker.port, "flood")
        try:
            flood = b"".join(mqtt_publish(P + "steering", b"0.%d" % (i % 9)) for i in range(3000))
            pub.send(flood)
            dropped = d.car.links["mqtt"]["dropped"]
            await wait_until(lambda: dropped["rate"] + dropped["full"] >= 2000, timeout=10)
            await asyncio.sleep(0.2)
            pub.send(mqtt_publish(P + "throttle", b"0.3"))  # the link lives and drives
            await wait_until(lambda: throttle_us(d) > d.cfg.throttle.neutral_us + 50)
        finally:
            pub.close()
        assert (await d.status())["mqtt"]["dropped"]["rate"] > 0


@needs_mosquitto
async def test_a_flood_of_bad_messages_gets_a_few_answers_not_a_flood_back(start_daemon, broker):
    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d:
        await bridge_up(d)
        async with listening(broker, P + "error") as me:
            pub = RawMqtt("127.0.0.1", broker.port, "flood")
            try:
                pub.send(b"".join(mqtt_publish(P + "steering", b"abc") for _ in range(100)))
                dropped = d.car.links["mqtt"]["dropped"]
                await wait_until(lambda: dropped["unanswered"] + dropped["rate"] >= 85, timeout=10)
                await asyncio.sleep(0.3)
            finally:
                pub.close()
            assert 5 <= len(me.on(P + "error")) <= 20


@needs_mosquitto
async def test_an_oversize_publish_never_reaches_the_daemon_and_the_link_lives(
    start_daemon, broker
):
    async with start_daemon(mqtt=mqtt_section(broker), **LIGHT) as d:
        await bridge_up(d)
        async with listening(broker, P + "error") as me:
            await me.client.publish(P + "throttle", b"9" * 2_000_000)
            await me.client.publish(P + "throttle", "0.3")
            await wait_until(lambda: throttle_us(d) > d.cfg.throttle.neutral_us + 50)
            await asyncio.sleep(0.3)
            assert me.on(P + "error") == []  # not read, so not answered as too large
        assert d.car.links["mqtt"]["state"] == "connected"


@contextlib.asynccontextmanager
async def bridge_311(d, broker, prefix: str):
    """A second bridge on the daemon's car, speaking MQTT 3.1.1: the broker is told no
    size cap, and sends a 3.1.1 client only 20 QoS 1 messages it has not acknowledged."""
    bridge = Bridge(MqttConfig(broker=broker.url, prefix=prefix), d.car)
    bridge.protocol = aiomqtt.ProtocolVersion.V311
    task = asyncio.create_task(bridge.run())
    try:
        await bridge_up(d)
        yield bridge
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


@needs_mosquitto
async def test_a_broker_that_sends_oversize_packets_anyway_has_them_skipped_unread(
    start_daemon, broker
):
    prefix = "RollE/v3/"
    async with start_daemon(**LIGHT) as d, bridge_311(d, broker, prefix) as bridge:
        async with listening(broker, prefix + "error") as me:
            await me.client.publish(prefix + "throttle", b"9" * 2_000_000)
            await me.client.publish(prefix + "throttle", "0.3")
            await wait_until(lambda: throttle_us(d) > d.cfg.throttle.neutral_us + 50)
            assert me.on(prefix + "error") == []
        assert bridge.dropped["oversize"] == 1
        assert d.car.links["mqtt"]["state"] == "connected"


@needs_mosquitto
async def test_a_flood_of_stops_is_acknowledged_so_a_later_stop_still_arrives(start_daemon, broker):
    # Stops over the rate limit must still be acknowledged, or the next real one never comes.
    prefix = "RollE/v3/"
    async with start_daemon(**LIGHT) as d, bridge_311(d, broker, prefix) as bridge:
        neutral = d.cfg.throttle.neutral_us
        pub = RawMqtt("127.0.0.1", broker.port, "flood")
        bystander = RawMqtt("127.0.0.1", broker.port, "bystander")
        try:
            stops = [
                mqtt_publish(prefix + "stop", b"1", qos=1, packet_id=i + 1) for i in range(300)
            ]
            pub.send(b"".join(stops))  # far over the rate: most are dropped, all acknowledged
            await wait_until(lambda: bridge.dropped["rate"] >= 200, timeout=10)
            await asyncio.sleep(1.0)  # the stops' rate limit fills up again
            drives = mqtt_publish(prefix + "throttle", b"0") + mqtt_publish(
                prefix + "throttle", b"0.4"
            )
            pub.send(drives)
            await wait_until(lambda: throttle_us(d) > neutral + 50)
            bystander.send(mqtt_publish(prefix + "stop", b"1", qos=1, packet_id=1))
            await wait_until(lambda: abs(throttle_us(d) - neutral) < TICK, timeout=3)
        finally:
            pub.close()
            bystander.close()


# ---- who may drive ----


@pytest.fixture(name="address")
def outside_address(monkeypatch) -> str:
    """An address of this machine that other machines reach it by; and no MQTT login."""
    monkeypatch.delenv("ROLLE_MQTT_USERNAME", raising=False)
    monkeypatch.delenv("ROLLE_MQTT_PASSWORD", raising=False)
    found = [a for a in local_addresses() if "%" not in a]
    if not found:
        pytest.skip("this machine has no network address beyond loopback")
    return found[0]


@needs_mosquitto
async def test_a_broker_listening_beyond_loopback_needs_a_login_at_start(
    start_daemon, tmp_path, address
):
    from rolle.daemon import _first  # what `rolle serve` reads to exit 2 with the message

    open_broker = Mosquitto(tmp_path, bind="")  # every address, anonymous allowed
    open_broker.start()
    try:
        # The URL says loopback, but a client on the network reaches the same broker.
        RawMqtt(address, open_broker.port, "outsider").close()
        async with start_daemon(mqtt=mqtt_section(open_broker), **LIGHT) as d:
            # Today's bridge connects, and anyone on the network drives the car.
            await wait_until(d.task.done, timeout=10)
            found = _first(d.task.exception(), (ConfigError,))
        assert found is not None and "takes connections from other machines" in str(found)
        # Said so: accepted.
        async with start_daemon(mqtt=mqtt_section(open_broker, anonymous=True), **LIGHT) as d:
            await bridge_up(d)
    finally:
        open_broker.kill()


@needs_mosquitto
async def test_a_broker_that_opens_up_later_is_refused_and_nobody_drives(
    start_daemon, tmp_path, address
):
    b = Mosquitto(tmp_path)  # loopback only: the documented, accepted case
    b.start()
    try:
        async with start_daemon(mqtt=mqtt_section(b), **LIGHT) as d:
            await bridge_up(d)
            b.kill()
            b.bind = ""  # restarted on every address, same port
            b.start()
            await wait_until(lambda: d.car.links["mqtt"]["state"] == "refused", timeout=10)
            assert "takes connections from other machines" in d.car.links["mqtt"]["reason"]
            outsider = RawMqtt(address, b.port, "outsider")
            try:
                outsider.send(mqtt_publish(P + "throttle", b"0.5"))
                await asyncio.sleep(0.5)
            finally:
                outsider.close()
            assert abs(throttle_us(d) - d.cfg.throttle.neutral_us) < TICK
            assert not d.task.done()  # the daemon runs on; the page still drives
    finally:
        b.kill()


# ---- a broker that speaks MQTT 3.1.1 only ----


class OldBroker:
    """Just enough of an MQTT 3.1.1-only broker: it answers MQTT 5's CONNECT as such a
    broker does (CONNACK 1: unacceptable protocol version), accepts 3.1.1's, acknowledges
    subscriptions and QoS 1 publishes, and answers pings."""

    def __init__(self) -> None:
        self.levels: list[int] = []

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[1]

    async def _packet(self, reader) -> tuple[int, bytes]:
        first = (await reader.readexactly(1))[0]
        length, shift = 0, 0
        while True:
            byte = (await reader.readexactly(1))[0]
            length |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                break
        return first, await reader.readexactly(length)

    async def _client(self, reader, writer) -> None:
        try:
            _, body = await self._packet(reader)
            level = body[6]  # after the protocol name "\0\4MQTT"
            self.levels.append(level)
            writer.write(b"\x20\x02\x00\x01" if level != 4 else b"\x20\x02\x00\x00")
            while level == 4:
                first, body = await self._packet(reader)
                if first >> 4 == 8:  # SUBSCRIBE: grant QoS 0 to each filter
                    filters, i = 0, 2  # after the packet id: (length, filter, options)...
                    while i < len(body):
                        i += 2 + (body[i] << 8 | body[i + 1]) + 1
                        filters += 1
                    writer.write(mqtt_packet(0x90, body[:2] + b"\x00" * filters))
                elif first >> 4 == 3 and (first >> 1) & 3:  # a QoS 1 PUBLISH: PUBACK
                    i = 2 + (body[0] << 8 | body[1])
                    writer.write(b"\x40\x02" + body[i : i + 2])
                elif first >> 4 == 12:  # PINGREQ
                    writer.write(b"\xd0\x00")
                elif first >> 4 == 14:  # DISCONNECT
                    break
                await writer.drain()
            await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()

    def close(self) -> None:
        self.server.close()


async def test_a_broker_that_speaks_only_mqtt_3_1_1_is_spoken_to_in_3_1_1(start_daemon):
    old = OldBroker()
    port = await old.start()
    try:
        async with start_daemon(mqtt={"broker": f"mqtt://127.0.0.1:{port}"}, **LIGHT) as d:
            await bridge_up(d)
        assert old.levels[0] == 5 and set(old.levels[1:]) == {4}  # main and stop, in 3.1.1
    finally:
        old.close()
