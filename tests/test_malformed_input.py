"""Finding 8 (websocket): every malformed message gets an error reply, never a dropped link.

1500-level nesting and 400-digit integers used to escape the parser (RecursionError,
OverflowError) and close the socket with 1006.
"""

from __future__ import annotations

import pytest
from conftest import next_json
from helpers import TICK, steer_us, wait_until

from rolle.car import Refused
from rolle.server import MAX_JSON_DEPTH, _parse

HUGE = "9" * 400

MALFORMED = {
    "1500 levels of arrays": "[" * 1500 + "]" * 1500,
    "1500 levels inside drive": '{"type":"drive","steering":' + "[" * 1500 + "]" * 1500 + "}",
    "33 levels of objects": '{"type":"drive","a":' + '{"a":' * 32 + "0" + "}" * 32 + "}",
    "400-digit drive": f'{{"type":"drive","steering":{HUGE},"throttle":0}}',
    "400-digit negative throttle": f'{{"type":"drive","steering":0,"throttle":-{HUGE}}}',
    "400-digit autopilot": f'{{"type":"autopilot","throttle":{HUGE}}}',
    "400-digit calibrate": (
        f'{{"type":"calibrate","throttle":{{"neutral_us":{HUGE}}},"confirm_throttle":true}}'
    ),
    "float beyond range": '{"type":"drive","steering":1e400,"throttle":0}',
}


@pytest.mark.parametrize("text", MALFORMED.values(), ids=MALFORMED.keys())
def test_parse_refuses_as_bad_message(text):
    with pytest.raises(Refused) as info:
        _parse(text)
    assert info.value.code == "bad_message"
    assert "\n" not in str(info.value)


def test_parse_keeps_a_real_calibrate_message_and_32_levels():
    msg = _parse('{"type":"calibrate","throttle":{"neutral_us":1510},"confirm_throttle":true}')
    assert msg["throttle"] == {"neutral_us": 1510}
    deep = '{"type":"x","a":' + "[" * (MAX_JSON_DEPTH - 1) + "]" * (MAX_JSON_DEPTH - 1) + "}"
    assert _parse(deep)["type"] == "x"


async def test_each_malformed_message_is_answered_and_the_connection_carries_on(daemon):
    ws = await daemon.ws()
    await next_json(ws, "hello")
    for name, text in MALFORMED.items():
        await ws.send_str(text)
        reply = await next_json(ws, "error")
        assert reply["error"], name
    assert not ws.closed
    # The same connection still drives the car.
    await ws.send_json({"type": "drive", "steering": 0.5, "throttle": 0.0})
    await wait_until(lambda: abs(steer_us(daemon) - 1650) < TICK)
    await ws.close()
