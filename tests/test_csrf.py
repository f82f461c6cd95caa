"""Finding 4: cross-port request forgery.

A page on another port of the same host (a notebook server, a dev server) shares the
car's cookie: SameSite does not separate ports. Every state-changing request
(POST, PUT, DELETE, PATCH) is refused with 403 `forbidden_origin` unless it comes
from the car's own origin, and changes nothing; scripts with the token still work.
"""

from __future__ import annotations

import aiohttp
import pytest
from browser_helpers import tiny_model
from conftest import TOKEN

from rolle import server
from rolle.pipeline.runwriter import RunWriter


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return tiny_model(tmp_path_factory.mktemp("csrf") / "m.onnx", 0.25)


async def logged_in(d) -> None:
    """What the page's first visit does: the token goes into the cookie."""
    async with d.session.get(f"{d.url}/", params={"token": TOKEN}, allow_redirects=False) as r:
        assert r.status == 303


def other_port(d) -> str:
    return f"http://127.0.0.1:{d.daemon.port + 1}"


def form(model, name="m.onnx") -> aiohttp.FormData:
    f = aiohttp.FormData()
    f.add_field("file", model.read_bytes(), filename=name)
    return f


def uploaded(d) -> list[str]:
    return [m["name"] for m in d.daemon.models.list() if not m["builtin"]]


async def test_a_post_from_another_port_is_403_forbidden_origin_and_changes_nothing(
    start_daemon, model
):
    async with start_daemon(autopilot={"shipped_model": False}) as d:
        await logged_in(d)
        async with d.session.post(
            f"{d.url}/api/models", data=form(model), headers={"Origin": other_port(d)}
        ) as r:
            assert r.status == 403
            assert (await r.json())["code"] == "forbidden_origin"
        assert uploaded(d) == []
        async with d.session.post(
            f"{d.url}/api/models/pilotnet.onnx/activate", headers={"Origin": other_port(d)}
        ) as r:
            assert r.status == 403
            assert (await r.json())["code"] == "forbidden_origin"
        assert (await d.status())["model"] is None


async def test_a_delete_from_another_port_keeps_the_run(daemon):
    d = daemon
    RunWriter.create(d.daemon.data_dir, {}, fsync=False, run_id="kept").close()
    await logged_in(d)
    async with d.session.delete(f"{d.url}/api/runs/kept", headers={"Origin": other_port(d)}) as r:
        assert r.status == 403
    assert (d.daemon.data_dir / "runs" / "kept" / "run.json").is_file()


@pytest.mark.parametrize(
    "headers",
    [
        {"Sec-Fetch-Site": "same-site"},  # another port of this host, Origin stripped
        {"Sec-Fetch-Site": "cross-site"},
        {"Origin": "null"},  # a sandboxed frame or a file:// page
        {},  # the cookie alone: a browser always says where a POST comes from
    ],
    ids=["same-site", "cross-site", "null-origin", "cookie-only"],
)
async def test_a_cookie_without_proof_of_this_page_is_refused(daemon, model, headers):
    d = daemon
    await logged_in(d)
    async with d.session.post(f"{d.url}/api/models", data=form(model), headers=headers) as r:
        assert r.status == 403
        assert (await r.json())["code"] == "forbidden_origin"
    assert uploaded(d) == []


async def test_the_pages_own_posts_still_work(daemon, model):
    d = daemon
    await logged_in(d)
    own = {"Origin": d.url, "Sec-Fetch-Site": "same-origin"}
    async with d.session.post(f"{d.url}/api/models", data=form(model), headers=own) as r:
        assert r.status == 201, await r.text()
    async with d.session.post(f"{d.url}/api/models/m.onnx/activate", headers=own) as r:
        assert r.status == 200
    assert (await d.status())["model"] == "m.onnx"


async def test_a_script_with_the_token_needs_no_origin(daemon, model):
    d = daemon
    async with aiohttp.ClientSession() as s:  # no cookie at all
        async with s.post(f"{d.url}/api/models", data=form(model), headers=d.headers) as r:
            assert r.status == 201
    assert uploaded(d) == ["m.onnx"]


async def test_a_foreign_origin_with_the_token_is_still_refused(daemon, model):
    d = daemon
    headers = {**d.headers, "Origin": "http://evil.example"}
    async with d.session.post(f"{d.url}/api/models", data=form(model), headers=headers) as r:
        assert r.status == 403
    assert uploaded(d) == []


@pytest.mark.parametrize(
    "params, headers",
    [
        ({"token": ""}, {}),  # an empty ?token= is no token: the cookie is what is left
        ({"token": ""}, {"Authorization": "Basic dXNlcjpwYXNz"}),
        ({}, {"Authorization": "Basic dXNlcjpwYXNz"}),  # nor is another scheme's header
    ],
    ids=["empty-token", "empty-token-and-basic", "basic"],
)
async def test_a_cookie_is_still_only_a_cookie_beside_an_empty_token_or_another_scheme(
    daemon, model, params, headers
):
    d = daemon
    await logged_in(d)
    async with d.session.post(
        f"{d.url}/api/models", data=form(model), params=params, headers=headers
    ) as r:
        assert r.status == 403
        assert (await r.json())["code"] == "forbidden_origin"
    assert uploaded(d) == []
    async with d.session.get(f"{d.url}/api/status", params=params, headers=headers) as r:
        assert r.status == 200  # reading still works with the cookie alone


async def test_a_refused_cookie_request_earns_its_connection_no_trust(daemon, model):
    """The guard below HTTP never evicts a trusted connection: a foreign page's cookie
    must not make its connections so."""
    d = daemon
    guard = d.daemon.web_app[server.GUARD]
    before = guard.counts["trusted"]
    async with aiohttp.ClientSession(cookies={server.COOKIE: TOKEN}) as s:  # a new connection
        async with s.post(
            f"{d.url}/api/models", data=form(model), headers={"Origin": other_port(d)}
        ) as r:
            assert r.status == 403
    assert guard.counts["trusted"] == before
