"""Issue 26, findings 5 and 6: request bodies are bounded while they stream, and deep JSON
is bad input.

Before: a chunked 60 MiB PUT `excluded` was read whole before its 413 (eight at once:
+421 MB), and JSON nested 1,500 levels deep gave a 500 with a RecursionError traceback.
Now every body stops being read at its route's limit, whether it comes with a
Content-Length or chunked; a body sent where none is wanted is not drained for long; and
deep JSON on any route gets 400 `bad_message` in one line.
"""

from __future__ import annotations

import asyncio
import json
import logging
import tracemalloc

import pytest
from rawhttp import send_body

from rolle.train.synthetic import write_road_run

MIB = 1 << 20
BODY = 60 * MIB
LIMIT = MIB  # PUT excluded and POST score take at most 1 MiB
# What the client may have written before the answer reached it: the limit, what the
# server reads and drops after refusing (1 MiB), and the kernel's socket buffers.
SLACK = 16 * MIB


def road(d, run_id="road"):
    return write_road_run(d.daemon.data_dir, 20, seed=3, run_id=run_id).path


def host_port(d):
    return "127.0.0.1", d.daemon.port


@pytest.mark.parametrize(
    "method, path",
    [("PUT", "/api/runs/road/excluded"), ("POST", "/api/runs/road/score")],
    ids=["excluded", "score"],
)
async def test_a_chunked_body_past_the_limit_is_413_before_the_rest_is_sent(daemon, method, path):
    road(daemon)
    before = (daemon.daemon.data_dir / "runs" / "road" / "run.json").read_bytes()
    a = await send_body(*host_port(daemon), method, path, BODY, headers=daemon.headers)
    assert a.status == 413 and json.loads(a.body)["code"] == "too_large"
    assert a.sent_before < LIMIT + SLACK, a  # not after the whole 60 MiB
    assert (daemon.daemon.data_dir / "runs" / "road" / "run.json").read_bytes() == before


async def test_a_refused_body_is_not_drained_the_connection_closes(daemon):
    """After the 413 the client keeps sending: the server reads a little and hangs up,
    instead of reading (and dropping) the rest for seconds."""
    road(daemon)
    a = await send_body(
        *host_port(daemon), "PUT", "/api/runs/road/excluded", BODY,
        headers=daemon.headers, keep_sending=True,
    )  # fmt: skip
    assert a.status == 413
    assert a.refused_more and a.sent < LIMIT + SLACK, a


async def test_a_body_sent_where_none_is_wanted_is_not_drained(daemon):
    """Activating a model reads no body: a chunked one sent with it is not read to its end."""
    a = await send_body(
        *host_port(daemon), "POST", "/api/models/nothing.onnx/activate", BODY,
        headers=daemon.headers, keep_sending=True,
    )  # fmt: skip
    assert a.status == 404 and json.loads(a.body)["code"] == "model_not_found"
    assert a.refused_more and a.sent < SLACK, a


async def test_an_upload_declaring_more_than_64_mb_is_413_before_a_byte_is_read(daemon):
    reader, writer = await asyncio.open_connection(*host_port(daemon))
    auth = daemon.headers["Authorization"]
    writer.write(
        b"POST /api/models HTTP/1.1\r\nHost: car\r\nAuthorization: %s\r\n"
        b"Content-Type: multipart/form-data; boundary=x\r\nContent-Length: %d\r\n\r\n"
        % (auth.encode(), 65 * MIB + MIB + 1)
    )
    await writer.drain()
    async with asyncio.timeout(5):  # not the 10 s an upload may pause for
        status_line = await reader.readline()
    writer.close()
    assert status_line.split()[1] == b"413"
    assert not [m for m in daemon.daemon.models.list() if not m["builtin"]]


async def test_eight_chunked_bodies_at_once_leave_the_daemons_memory_flat(daemon):
    road(daemon)
    tracemalloc.start()
    try:
        answers = await asyncio.gather(
            *(
                send_body(
                    *host_port(daemon),
                    "PUT",
                    "/api/runs/road/excluded",
                    BODY,
                    headers=daemon.headers,
                )  # fmt: skip
                for _ in range(8)
            )
        )
        _now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert [a.status for a in answers] == [413] * 8
    assert peak < 48 * MIB, f"{peak / MIB:.0f} MiB held at the peak"


async def test_a_chunked_body_within_the_limit_is_read_whole(daemon):
    road(daemon)
    body = json.dumps({"ranges": [[2, 4]]}).encode()
    a = await send_body(
        *host_port(daemon), "PUT", "/api/runs/road/excluded", len(body),
        headers=daemon.headers, piece=body,
    )  # fmt: skip
    assert a.status == 200, a
    assert json.loads(a.body)["excluded"] == [[2, 4]]


async def test_a_broken_chunked_body_is_400_bad_message(daemon):
    road(daemon)
    reader, writer = await asyncio.open_connection(*host_port(daemon))
    writer.write(
        b"PUT /api/runs/road/excluded HTTP/1.1\r\nHost: car\r\nAuthorization: %s\r\n"
        b"Transfer-Encoding: chunked\r\n\r\nzz\r\n{}\r\n0\r\n\r\n"
        % daemon.headers["Authorization"].encode()
    )
    await writer.drain()
    async with asyncio.timeout(5):
        answer = await reader.read(4096)
    writer.close()
    assert answer.split()[1] == b"400"


# -- deep JSON (finding 6) --

DEEP = 1500


def nested(levels: int) -> str:
    return "[" * levels + "]" * levels


DEEP_BODIES = [
    ("PUT", "/api/runs/road/excluded", '{"ranges": ' + nested(DEEP) + "}"),
    ("PUT", "/api/runs/road/excluded", nested(DEEP)),
    ("POST", "/api/runs/road/score", '{"model": ' + nested(DEEP) + "}"),
    ("POST", "/api/runs/road/score", '{"a": ' * DEEP + "1" + "}" * DEEP),
    ("PUT", "/api/runs/road/excluded", '{"ranges": ' + nested(100) + "}"),  # within the stack
]


@pytest.mark.parametrize("method, path, body", DEEP_BODIES)
async def test_json_nested_deeper_than_32_levels_is_400_bad_message_in_one_line(
    daemon, caplog, method, path, body
):
    road(daemon)
    before = (daemon.daemon.data_dir / "runs" / "road" / "run.json").read_bytes()
    with caplog.at_level(logging.ERROR):
        async with daemon.session.request(
            method, daemon.url + path, data=body.encode(),
            headers={**daemon.headers, "Content-Type": "application/json"},
        ) as r:  # fmt: skip
            answer = await r.json()
    assert r.status == 400 and answer["code"] == "bad_message"
    assert "nested deeper than 32 levels" in answer["error"]
    assert "\n" not in answer["error"] and "Traceback" not in answer["error"]
    assert not [rec for rec in caplog.records if rec.levelno >= logging.ERROR]
    assert (daemon.daemon.data_dir / "runs" / "road" / "run.json").read_bytes() == before


async def test_json_numbers_beyond_a_float_are_400_on_http_as_on_the_websocket(daemon):
    road(daemon)
    for body in ('{"ranges": [[1e400, 2]]}', '{"ranges": [[' + "9" * 400 + ", 2]]}"):
        async with daemon.session.put(
            daemon.url + "/api/runs/road/excluded", data=body.encode(),
            headers={**daemon.headers, "Content-Type": "application/json"},
        ) as r:  # fmt: skip
            answer = await r.json()
        assert r.status == 400 and answer["code"] == "bad_message", body
