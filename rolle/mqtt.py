"""The MQTT bridge: the paper's topics over the car API. The only module that imports the MQTT client.

With `[mqtt] broker` set the daemon runs `run_mqtt_bridge` as one more task. The
bridge is an adapter, like the websocket server: it opens one car API session,
turns messages on `<prefix>steering`, `<prefix>throttle`, ... into session calls,
and publishes telemetry, a retained status (with a last will that marks the car
offline) and, if asked, camera frames. It holds no car state; it remembers only
the latest steering, throttle and takeover it was sent, because MQTT carries them
on separate topics. docs/mqtt.md has the topics and their payloads.

MQTT is one more pilot: the car's lease, watchdog and latched stop apply as they do
to the page. The broker going away never stops the daemon: the session is released
at once (neutral if MQTT was driving), the link state says "down", and the bridge
reconnects with a capped backoff.

Stop jumps every queue. The bridge keeps two connections to the broker: the main one
for everything else, and one that carries only `<prefix>stop`, so a stop never waits
behind a flood of drives in the main connection's TCP stream. A stop is acted on as it
arrives; the drives (and mode changes) that were already waiting then, in the main
connection's queue or in this machine's socket buffer, are dropped. Each connection's
socket is read through a `PacketGuard` (rolle/mqttguard.py): packets over the size cap
are skipped unread, and drives over the rate limit are dropped before the MQTT client
decodes them. What was dropped, and why, is counted in the link state.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import ipaddress
import json
import logging
import os
import re
import socket
import ssl
import time

import aiomqtt
from paho.mqtt.client import MQTT_CLEAN_START_FIRST_ONLY
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from rolle.car import Car, Refused, codes, command_value
from rolle.config import ConfigError, MqttConfig
from rolle.mqttguard import (
    Bucket,
    CommandQueue,
    PacketGuard,
    listening_beyond_loopback,
)

log = logging.getLogger("rolle.mqtt")

BACKOFF_FIRST_S = 0.5  # the first retry after a drop; doubled after each failed attempt
BACKOFF_MAX_S = 10.0
STEADY_S = 10.0  # a link that held this long was a good one: the next retry comes quickly
TIMEOUT_S = 5.0  # connect, subscribe and publish
SHUTDOWN_TIMEOUT_S = 1.0  # the offline status and the goodbye, each, when the daemon stops
KEEPALIVE_S = 5  # a link that went silent (no FIN) is found within 1.5 times this
STATUS_EVERY_S = 5.0  # the retained status is refreshed this often, and after every notice
MAX_PAYLOAD_BYTES = 64  # a command is a short text; anything longer is refused unread
# A packet from the broker longer than this plus the prefix is skipped unread: a command
# with its topic fits many times over. MQTT 5 brokers are told so at CONNECT and drop it.
MAX_PACKET_BYTES = 1024
OUTBOX = 256  # errors and notices waiting for the broker; the oldest go first
QUEUE = 64  # decoded messages waiting for the car; when full, the oldest drive goes
# Rate limits, as token buckets: the drive stream (a servo takes ~50 pulses a second, the
# page sends 20 drives, an autopilot on 60 fps camera frames 120 messages), the other
# commands, stops (every stop that passes stops the car, so one dropped in a flood of
# stops loses nothing) and the answers on <prefix>error (one per refused message of a
# flood would be a flood back). Each decoded drive costs the daemon about 0.5 ms here.
DRIVE_RATE_HZ, DRIVE_BURST = 150.0, 50.0
COMMAND_RATE_HZ, COMMAND_BURST = 20.0, 20.0
STOP_RATE_HZ, STOP_BURST = 50.0, 20.0
ANSWER_RATE_HZ, ANSWER_BURST = 10.0, 10.0
DROPS_LOG_S = 10.0  # drops are logged as counts, at most this often

# Commands and the QoS we accept them with: the drive stream at most once (a stale
# repeat is worse than a lost one), the rest at least once.
IN_TOPICS = {
    "steering": 0,
    "throttle": 0,
    "takeover": 0,
    "heartbeat": 0,
    "mode": 1,
    "record": 1,
    "stop": 1,
    "lap": 1,
}
# What each topic is to the guards: drives are rate-limited together and dropped when a
# stop overtakes them, as are mode changes (a stop means manual); the rest is only limited.
KINDS = {
    "steering": "drive",
    "throttle": "drive",
    "heartbeat": "drive",
    "takeover": "takeover",
    "mode": "mode",
    "record": "command",
    "lap": "command",
    "stop": "stop",
}
STOP_DROPS = {"drive", "mode"}
# ASCII digits only: Python's float() and \d also take "٩" (Arabic-Indic nine) and the like.
NUMBER = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?")
SWITCH = {"on": True, "true": True, "1": True, "off": False, "false": False, "0": False}
OFFLINE_LOST = json.dumps({"online": False, "reason": "connection lost"})
OFFLINE_SHUTDOWN = json.dumps({"online": False, "reason": "shutdown"})
DROP_WORDS = {
    "rate": "over the rate limit",
    "full": "from a full queue",
    "stopped": "overtaken by a stop",
    "oversize": "oversize packets, unread",
    "unanswered": "refusals unanswered (over the answers' rate limit)",
}


def _text(name: str, payload: bytes) -> str:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise Refused(
            codes.BAD_MESSAGE,
            f"'{name}' payload too large ({len(payload)} bytes; the limit is {MAX_PAYLOAD_BYTES})",
        )
    try:
        return payload.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise Refused(codes.BAD_MESSAGE, f"'{name}' payload is not UTF-8 text") from None


def number(name: str, payload: bytes) -> float:
    """A command value sent as text ("0.4", as paho publishes a float), clamped to [-1, 1]."""
    text = _text(name, payload)
    if not NUMBER.fullmatch(text):
        raise Refused(codes.BAD_MESSAGE, f"'{name}' must be a number such as 0.4, got {text!r}")
    return command_value(name, float(text))  # refuses 1e999 (infinite as a float)


def switch(name: str, payload: bytes) -> bool:
    text = _text(name, payload).lower()
    if text not in SWITCH:
        raise Refused(codes.BAD_MESSAGE, f"'{name}' must be on or off, got {text!r}")
    return SWITCH[text]


def _netloc(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _tls_context(cfg: MqttConfig) -> ssl.SSLContext:
    try:
        return ssl.create_default_context(cafile=cfg.ca_file or None)
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError(f"mqtt.ca_file {cfg.ca_file}: {exc.strerror or exc}") from None


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ListenerRefused(Exception):
    """The broker takes connections from other machines and the bridge has no login."""


def _unsupported_protocol(exc: aiomqtt.MqttError) -> bool:
    """A CONNACK that says "not MQTT 5" (a 3.1.1 broker answers 1; paho calls it 132)."""
    rc = getattr(exc, "rc", None)
    return isinstance(exc, aiomqtt.MqttCodeError) and getattr(rc, "value", rc) in (1, 132)


def _guard_socket(client: aiomqtt.Client, guard: functools.partial) -> None:
    """Reads `client`'s socket through `guard(sock)` on every connection it makes.

    aiomqtt has no hook of its own for this. Its paho client calls socket_open once the
    socket exists and before a byte is read (CONNECT is sent after it): there the guard
    takes the socket's place, and paho and aiomqtt both read through it."""
    paho = client._client
    opened = paho.on_socket_open

    def on_open(mqttc, userdata, sock) -> None:
        wrapped = guard(sock)
        mqttc._sock = wrapped
        opened(mqttc, userdata, wrapped)

    paho.on_socket_open = on_open


class Bridge:
    """One car's topics on one broker, for the life of the daemon."""

    def __init__(self, cfg: MqttConfig, car: Car, environ=os.environ) -> None:
        scheme, self.host, self.port = cfg.address()
        self.cfg = cfg
        self.car = car
        self.url = f"{scheme}://{_netloc(self.host, self.port)}"
        self.username, self.password = cfg.credentials(environ)
        if self.username is None and not cfg.anonymous and not _loopback(self.host):
            raise ConfigError(
                f"mqtt.broker {self.url} has no login: anyone who can reach it could drive the car; "
                "set mqtt.username and mqtt.password (with an ACL on the broker), "
                "or mqtt.anonymous = true to accept that"
            )
        self.tls = _tls_context(cfg) if scheme == "mqtts" else None
        self.prefix = cfg.prefix
        self.paper = cfg.conventions == "paper"
        self.session = car.connect("mqtt", _netloc(self.host, self.port))
        # The latest of each, as the client sent them; a drive always carries both.
        self.steering = 0.0
        self.throttle = 0.0
        self.takeover = False
        self.outbox: collections.deque[tuple[str, str]] = collections.deque(maxlen=OUTBOX)
        self.wake = asyncio.Event()
        self.status_due = True
        self._last_failure = ""
        # -- the guards --
        self.kinds = {self.topic(name): kind for name, kind in KINDS.items()}
        self._raw_kinds = {t.encode(): k for t, k in self.kinds.items()}
        self.max_packet = MAX_PACKET_BYTES + len(self.prefix.encode())
        self.protocol = aiomqtt.ProtocolVersion.V5  # 3.1.1 if the broker knows no better
        # Messages dropped, by reason: over the rate limit, the queue full, overtaken by a
        # stop, packets over the size cap (skipped unread), and refusals not answered on
        # <prefix>error (over the answers' limit). Shown in the link state.
        self.dropped = {"rate": 0, "full": 0, "stopped": 0, "oversize": 0, "unanswered": 0}
        self._logged_drops = dict(self.dropped)
        self.queue: CommandQueue | None = None  # the main connection's, while it is up
        self.guard: PacketGuard | None = None  # the main connection's socket, likewise
        self._fence = 0  # main-stream bytes received before the latest stop
        drives, commands = (
            Bucket(DRIVE_RATE_HZ, DRIVE_BURST),
            Bucket(COMMAND_RATE_HZ, COMMAND_BURST),
        )
        self._buckets = {
            "drive": drives,
            "takeover": drives,  # one drive stream
            "mode": commands,
            "command": commands,
            "stop": Bucket(STOP_RATE_HZ, STOP_BURST),
        }
        self._answers = Bucket(ANSWER_RATE_HZ, ANSWER_BURST)
        self._refusable = Bucket(ANSWER_RATE_HZ, ANSWER_BURST)  # drives while another drives

    def topic(self, name: str) -> str:
        return self.prefix + name

    # -- in: one message, one car API call --

    def handle(self, topic: str, payload: bytes, retained: bool = False) -> None:
        """Carries out one message; a refusal or a bad payload is answered on <prefix>error."""
        try:
            if retained:
                # A retained command would replay on every reconnect: never drive from one.
                raise Refused(
                    codes.BAD_MESSAGE, "retained commands are ignored: publish without retain"
                )
            self._dispatch(topic.removeprefix(self.prefix), payload)
        except Refused as exc:
            self._error(exc.code, exc.text, topic)

    def _dispatch(self, name: str, payload: bytes) -> None:
        s = self.session
        if name in ("steering", "throttle"):
            value = number(name, payload)
            # The paper's scripts: steering +1 is left, throttle -1 is forward (+0.0: no -0.0).
            value = (-value if self.paper else value) + 0.0
            if name == "steering":
                self.steering = value
            else:
                self.throttle = value
            s.drive(self.steering, self.throttle, self.takeover)
        elif name == "takeover":
            self.takeover = switch(name, payload)  # applies from the next steering or throttle
        elif name == "heartbeat":
            s.heartbeat()
        elif name == "mode":
            s.set_mode(_text(name, payload).lower())
        elif name == "record":
            s.record(switch(name, payload))
        elif name == "stop":
            self._stop()
        elif name == "lap":
            s.mark_lap()
        else:
            raise Refused(codes.UNKNOWN_TYPE, f"unknown topic {self.topic(name)!r}")

    def _stop(self) -> None:
        """Neutral now; then the drives and mode changes that were already waiting are void:
        those the MQTT client decoded, and the main stream's bytes this machine holds."""
        self.session.stop("stop from MQTT")
        if self.queue is not None:
            self.dropped["stopped"] += self.queue.purge(STOP_DROPS)
        if self.guard is not None:
            self._fence = self.guard.horizon()

    def _kind(self, message: aiomqtt.Message) -> str | None:
        return self.kinds.get(message.topic.value)

    def _admit(self, link: str, first: int, topic: bytes | None, start: int) -> bool:
        """The guard's question for each whole packet from the broker: pass it on?

        A QoS 1 publish always passes: the client must acknowledge it, or the broker,
        with enough unacknowledged, sends no more (stops included). `_decoded` limits those."""
        if topic is None or first & 0x06:
            return True  # the protocol's own packets (acks, pings), and QoS 1 publishes
        kind = self._raw_kinds.get(topic)
        if kind is None:
            return True  # not ours to limit: answered as an unknown topic, once decoded
        if link == "main" and kind in STOP_DROPS and start < self._fence:
            self.dropped["stopped"] += 1  # it was on its way before the latest stop
            return False
        # Another pilot drives: this one would be refused (another_pilot) once decoded.
        # Only as many are decoded as can be answered; the rest are not worth decoding.
        refused = kind == "drive" and self.session.control == "other"
        if refused and not self._refusable.take():
            self.dropped["unanswered"] += 1
            return False
        return self._within_rate(kind)

    def _decoded(self, message: aiomqtt.Message) -> bool:
        """The queue's question for each decoded message (acknowledged): keep it? Only QoS 1
        ones are asked here; the guard limited the others before they were decoded."""
        kind = self._kind(message)
        return not message.qos or kind is None or self._within_rate(kind)

    def _within_rate(self, kind: str) -> bool:
        if self._buckets[kind].take():
            return True
        self.dropped["rate"] += 1
        return False

    # -- out --

    def _error(self, code: str, text: str, topic: str) -> None:
        if not self._answers.take():
            self.dropped["unanswered"] += 1
            return
        self._send("error", {"code": code, "error": text, "topic": topic})

    def _notice(self, msg: dict) -> None:
        self._send("notice", msg)
        self.status_due = True

    def _send(self, name: str, msg: dict) -> None:
        self.outbox.append((self.topic(name), json.dumps(msg)))
        self.wake.set()

    def _status(self) -> str:
        return json.dumps({**self.car.snapshot(), "online": True, "t": round(time.time(), 3)})

    def _link(self, state: str, reason: str = "") -> None:
        # The drop counts are one dict, shared: they stay current without another call.
        link = {"state": state, "broker": self.url, "dropped": self.dropped}
        if reason:
            link["reason"] = reason
        self.car.set_link("mqtt", link)

    def _log_drops(self) -> None:
        new = {k: n - self._logged_drops[k] for k, n in self.dropped.items()}
        if any(new.values()):
            self._logged_drops = dict(self.dropped)
            log.warning(
                "MQTT: dropped %s",
                ", ".join(f"{n} {DROP_WORDS[k]}" for k, n in new.items() if n),
            )

    # -- the connection --

    async def run(self) -> None:
        """Connects, serves, and reconnects with backoff, until cancelled."""
        loop = asyncio.get_running_loop()
        unsubscribe = self.car.subscribe(self._notice)
        delay = BACKOFF_FIRST_S
        attempt = 0
        try:
            while True:
                _check_cancel()
                attempt += 1
                self._link("connecting")
                connected_at = None
                try:
                    async with self._client("main") as client, self._client("stop") as stops:
                        await self._check_listener(first=attempt == 1)
                        await stops.subscribe(self.topic("stop"), qos=IN_TOPICS["stop"])
                        await client.subscribe(
                            [(self.topic(n), q) for n, q in IN_TOPICS.items() if n != "stop"]
                        )
                        connected_at = loop.time()
                        await self._serve(client, stops)  # releases the session as it drops
                except ListenerRefused as exc:
                    self._link("refused", str(exc))
                    self._failed(exc, BACKOFF_MAX_S)
                    delay = BACKOFF_MAX_S
                except aiomqtt.MqttError as exc:
                    self._link("down")
                    v5 = self.protocol is aiomqtt.ProtocolVersion.V5
                    if connected_at is None and v5 and _unsupported_protocol(exc):
                        log.info("MQTT broker %s speaks MQTT 3.1.1 only", self.url)
                        self.protocol = aiomqtt.ProtocolVersion.V311
                        attempt -= 1
                        continue  # at once, in the broker's own version
                    if connected_at is None:
                        self._failed(exc, delay)
                    else:
                        log.warning("MQTT link to %s lost (%s); reconnecting", self.url, exc)
                        # A link that held a while starts the backoff afresh; one dropped at
                        # once (another client with our client_id) keeps backing off.
                        if loop.time() - connected_at >= STEADY_S:
                            delay = BACKOFF_FIRST_S
                finally:
                    self.queue = self.guard = None
                await asyncio.sleep(delay)
                delay = min(delay * 2, BACKOFF_MAX_S)
        finally:
            unsubscribe()
            self.session.close(codes.SHUTDOWN, "the daemon stops")
            self._link("down")

    def _client(self, link: str) -> aiomqtt.Client:
        """The main connection ("main": every topic but stop, the will, everything out) or
        the stop connection ("stop": <prefix>stop only)."""
        v5 = self.protocol is aiomqtt.ProtocolVersion.V5
        properties = None
        if v5:
            properties = Properties(PacketTypes.CONNECT)
            properties.MaximumPacketSize = self.max_packet  # the broker drops longer ones
        identifier = self.cfg.client_id or None
        if identifier and link == "stop":
            identifier = f"{identifier[:124]}/stop"  # a broker drops the older of two equal ids

        def queue(maxsize: int = 0) -> CommandQueue:  # aiomqtt's queue_type: called once, here
            # A stop is carried out the moment the client has decoded it, in the callback
            # that read it off the socket, not a loop iteration or two later.
            act = self._message if link == "stop" else None
            made = CommandQueue(
                limit=QUEUE, kind=self._kind, counts=self.dropped, act=act, keep=self._decoded
            )
            if link == "main":
                self.queue = made
            return made

        client = aiomqtt.Client(
            self.host,
            self.port,
            username=self.username,
            password=self.password,
            identifier=identifier,
            protocol=self.protocol,
            properties=properties,
            will=(
                aiomqtt.Will(self.topic("status"), OFFLINE_LOST, qos=1, retain=True)
                if link == "main"
                else None
            ),
            # Nothing queued for us while we are away: no stale commands.
            clean_session=None if v5 else True,
            clean_start=True if v5 else MQTT_CLEAN_START_FIRST_ONLY,  # paho: 3.1.1 takes no other
            timeout=TIMEOUT_S,
            keepalive=KEEPALIVE_S,
            tls_context=self.tls,
            logger=logging.getLogger("rolle.mqtt.client"),
            # Errors and notices leave at once, not after the broker's delayed ACK (Nagle).
            socket_options=((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),),
            queue_type=queue,
        )
        _guard_socket(client, functools.partial(self._guarded, link))
        return client

    def _guarded(self, link: str, sock) -> PacketGuard:
        guard = PacketGuard(
            sock, self.max_packet, functools.partial(self._admit, link), self.dropped
        )
        if link == "main":
            self.guard = guard
            self._fence = 0  # a new stream: nothing in it came before a stop
        return guard

    async def _check_listener(self, first: bool) -> None:
        """Without a login, only a broker that no other machine can reach may drive the car.

        Checked on every connection, as the broker may have changed: the address the
        connection reached, and the broker's port on this machine's own addresses. At
        start-up (the first attempt) a refusal is the daemon's one-line config error."""
        if self.username is not None or self.cfg.anonymous:
            return
        if self.guard is None:  # paho calls socket_open on every connection
            raise RuntimeError("the MQTT connection's socket guard is missing")
        peer = self.guard.getpeername()[0]
        beyond = await listening_beyond_loopback(peer, self.port)
        if beyond is None:
            return
        text = (
            f"mqtt.broker {self.url} takes connections from other machines "
            f"(at {_netloc(beyond, self.port)}) and the bridge has no login: anyone who can "
            "reach it could drive the car; set mqtt.username and mqtt.password (with an ACL "
            "on the broker), make the broker listen on 127.0.0.1 only, "
            "or set mqtt.anonymous = true to accept that"
        )
        if first:
            raise ConfigError(text)
        raise ListenerRefused(text)

    def _failed(self, exc: Exception, delay: float) -> None:
        text = str(exc)
        # Say each new reason once; a broker that stays away is not news every 10 s.
        level = logging.WARNING if text != self._last_failure else logging.DEBUG
        self._last_failure = text
        if isinstance(exc, ListenerRefused):
            log.log(level, "MQTT refused: %s; checking again every %g s", text, delay)
        else:
            log.log(
                level, "cannot reach MQTT broker %s (%s); retrying in %g s", self.url, text, delay
            )

    async def _serve(self, client: aiomqtt.Client, stops: aiomqtt.Client) -> None:
        """The connected link: returns never; raises MqttError when the link drops."""
        _check_cancel()
        self._last_failure = ""
        self.outbox.clear()
        self.status_due = True
        self._link("connected")
        log.info("MQTT connected to %s, topics %s*", self.url, self.prefix)
        jobs = [self._read(client), self._read(stops), self._write(client)]
        if self.cfg.telemetry_hz > 0:
            jobs.append(self._telemetry(client))
        if self.cfg.camera_hz > 0:
            jobs.append(self._camera(client))
        tasks = [asyncio.ensure_future(job) for job in jobs]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            # The daemon stops: neutral first, then the car marked offline (retained), then
            # a clean goodbye, each bounded so a broker that hangs cannot hold the shutdown.
            self.session.release(codes.SHUTDOWN, "the daemon stops")
            await _cancel(tasks)
            client.timeout = stops.timeout = SHUTDOWN_TIMEOUT_S
            with contextlib.suppress(aiomqtt.MqttError, OSError, TimeoutError):
                await client.publish(self.topic("status"), OFFLINE_SHUTDOWN, qos=1, retain=True)
            raise
        # The link dropped (or a job failed): neutral at once, before anything else.
        self.session.release(codes.BROKER_LOST, "MQTT broker connection lost")
        await _cancel(tasks)
        for task in done:
            task.result()  # the link's error
        raise aiomqtt.MqttError("the link ended")

    async def _read(self, client: aiomqtt.Client) -> None:
        """The connection's messages, in order (none on the stop connection: its queue acts
        at once); raises MqttError when the connection drops."""
        async for message in client.messages:
            _check_cancel()
            self._message(message)

    def _message(self, message: aiomqtt.Message) -> None:
        payload = message.payload
        if not isinstance(payload, bytes):
            payload = b"" if payload is None else str(payload).encode()
        self.handle(str(message.topic), payload, bool(message.retain))

    async def _write(self, client: aiomqtt.Client) -> None:
        """Errors and notices as they come, and the retained status when it changes."""
        loop = asyncio.get_running_loop()
        status_at = 0.0
        drops_at = loop.time()
        while True:
            _check_cancel()
            self.wake.clear()
            while self.outbox:
                await client.publish(*self.outbox.popleft())
            if self.status_due or loop.time() >= status_at + STATUS_EVERY_S:
                self.status_due = False
                status_at = loop.time()
                await client.publish(self.topic("status"), self._status(), qos=1, retain=True)
            if loop.time() >= drops_at + DROPS_LOG_S:
                drops_at = loop.time()
                self._log_drops()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(max(0.0, status_at + STATUS_EVERY_S - loop.time())):
                    await self.wake.wait()

    async def _paced(self, hz: float, mailbox, send) -> None:
        """The newest value of `mailbox`, at most `hz` times a second."""
        loop = asyncio.get_running_loop()
        period = 1.0 / hz
        seq = mailbox.seq
        due = loop.time()
        while True:
            _check_cancel()
            await asyncio.sleep(max(0.0, due - loop.time()))
            value, seq = await mailbox.next(seq)
            if await send(value):
                due = max(due + period, loop.time())

    async def _telemetry(self, client: aiomqtt.Client) -> None:
        topic = self.topic("telemetry")

        async def send(msg: dict) -> bool:
            await client.publish(topic, json.dumps(dict(msg, control=self.session.control)))
            return True

        await self._paced(self.cfg.telemetry_hz, self.car.telemetry, send)

    async def _camera(self, client: aiomqtt.Client) -> None:
        topic = self.topic("camera")

        async def send(view: tuple) -> bool:
            jpeg = view[0]
            if jpeg is None:
                return False
            await client.publish(topic, jpeg)
            return True

        unwatch = self.car.watch()  # the daemon encodes JPEGs only while someone watches
        try:
            await self._paced(self.cfg.camera_hz, self.car.view, send)
        finally:
            unwatch()


def _check_cancel() -> None:
    """Python 3.11's wait_for (inside the MQTT client's calls) swallows a cancel that lands
    as its wait ends; the request still counts, so loops look before each round."""
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError


async def _cancel(tasks: list[asyncio.Future]) -> None:
    """Cancels and waits; a task whose cancel was swallowed (above) is cancelled again."""
    pending = set(tasks)
    while pending:
        for task in pending:
            task.cancel()
        _, pending = await asyncio.wait(pending, timeout=0.1)
    for task in tasks:
        if not task.cancelled():
            task.exception()  # retrieved: the caller raises the one that matters


async def run_mqtt_bridge(cfg: MqttConfig, car: Car) -> None:
    """Runs the bridge for `cfg.broker` until cancelled; returns at once without one."""
    if not cfg.broker:
        return
    await Bridge(cfg, car).run()
