"""The web front-end: HTTP and the websocket over the car API. The only module that imports aiohttp.web.

Routes and messages follow docs/interfaces.md. The server is an adapter: it checks
access, parses and validates messages, hands them to a car API session, and turns
refusals into error messages with their codes. It holds no car state. Each websocket
client has its own sender task that reads the newest frame, so a stalled client only
misses frames.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import hmac
import json
import logging
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web
from aiohttp.http_exceptions import HttpProcessingError

from rolle import remote_training, training_jobs
from rolle.car import Car, Refused, Session, codes, command_value
from rolle.errors import UserError
from rolle.jobs import JobBusy, Jobs
from rolle.modelstore import MAX_MODEL_BYTES
from rolle.netguard import NetGuard
from rolle.pipeline import review, scoring
from rolle.readers import (
    RETRY_AFTER_S,
    ReaderBusy,
    ReaderFailed,
    ReaderLimits,
    ReaderPaused,
    RunReader,
)
from rolle.resources import static_dir

log = logging.getLogger("rolle.server")

STATIC_DIR = static_dir()
COOKIE = "rolle_token"
MAX_CONTROL_BYTES = 4096  # a control message is tiny; anything bigger is refused, not parsed
MAX_WS_BYTES = 4 * MAX_CONTROL_BYTES  # beyond this aiohttp closes the socket (1009)
MAX_JSON_DEPTH = 32  # a control message is at most three levels deep (calibrate)
UPLOAD_IDLE_S = 10.0  # an upload whose body stops arriving for this long is abandoned
MAX_REVIEW_BODY = 1024 * 1024  # a list of frame ranges; far below a model upload
MAX_UPLOAD_BODY = MAX_MODEL_BYTES + 1024 * 1024  # the model and its multipart framing
MAX_RUN_BODY = 16 * 1024**3  # a run sent to this daemon as its trainer (a zip of JPEGs)
# After refusing a body, this much more of it (at most) is read and dropped before the
# connection is closed, so that the answer reaches the client ahead of the close.
LINGER_BYTES = 1024 * 1024
LINGER_S = 1.0
OUTBOX = 256
# Frames a second shared out among the watchers (every client but the pilot's): up to 37
# watchers each get every frame at 32 fps; 200 get about 6 fps each, so a crowd cannot
# slow the pilot's commands. The pilot always gets every frame.
WATCHER_FRAMES_PER_S = 1200.0


class TelemetryText:
    """Each frame's telemetry serialised once per value of `control` ("you", "other", "none")."""

    def __init__(self) -> None:
        self.seq: int | None = None
        self.texts: dict[str, str] = {}

    def get(self, seq: int, telemetry: dict, control: str) -> str:
        if seq != self.seq:
            self.seq, self.texts = seq, {}
        text = self.texts.get(control)
        if text is None:
            text = self.texts[control] = json.dumps(dict(telemetry, control=control))
        return text


@dataclass
class Site:
    """What the handlers need: the car and the access token."""

    car: Car
    token: str
    clients: set = field(default_factory=set)  # open websockets, closed on shutdown
    telemetry: TelemetryText = field(default_factory=TelemetryText)  # shared by the senders


SITE: web.AppKey[Site] = web.AppKey("site", Site)
GUARD: web.AppKey[NetGuard] = web.AppKey("guard", NetGuard)


def _car(request: web.Request) -> Car:
    return request.app[SITE].car


class HttpRefused(Refused):
    """A refusal that says its own HTTP status (and headers): `Refused` with more to say."""

    def __init__(self, code: str, text: str, status: int, headers: dict | None = None) -> None:
        super().__init__(code, text)
        self.status, self.headers = status, headers or {}


HTTP_STATUS = {  # a refusal's status by code; any other code is 400
    codes.NOT_FOUND: 404,
    codes.MODEL_NOT_FOUND: 404,
    codes.MODEL_SHIPPED: 403,
    codes.MODEL_ACTIVE: 409,
    codes.BUSY: 409,
    codes.NOTHING_TO_UNDO: 409,
    codes.STORAGE: 507,
    codes.UNAUTHORIZED: 401,
    codes.FORBIDDEN_ORIGIN: 403,
    codes.TOO_LARGE: 413,
    codes.NO_TRAINER: 501,
    codes.BAD_RUN: 422,
    codes.TRAINER_LOST: 502,
    codes.TRAINER_FAILED: 502,
}


def _answer(exc: Refused) -> web.Response:
    """The one way a refusal becomes HTTP: `{"error": text, "code": code}` and its status."""
    if isinstance(exc, HttpRefused):
        status, headers = exc.status, exc.headers
    else:
        status, headers = HTTP_STATUS.get(exc.code, 400), {}
    return web.json_response({"error": exc.text, "code": exc.code}, status=status, headers=headers)


@web.middleware
async def refusals(request: web.Request, handler):
    """Every `Refused` a route (or the access check) raises, answered as HTTP."""
    try:
        return await handler(request)
    except Refused as exc:
        return _answer(exc)


# -- access --


def _credential(request: web.Request) -> tuple[str | None, str | None]:
    """The token the request carries and where: "bearer", "query", "cookie" (or None).

    An empty `?token=` or an Authorization header other than Bearer is no token: the
    cookie, if any, is what authenticates such a request."""
    auth = request.headers.get("Authorization", "")
    if auth.startswith("Bearer "):
        return auth[7:].strip(), "bearer"
    if request.query.get("token"):
        return request.query["token"], "query"
    if COOKIE in request.cookies:
        return request.cookies[COOKIE], "cookie"
    return None, None


def _authorised(request: web.Request) -> bool:
    given, _where = _credential(request)
    want = request.app[SITE].token
    return given is not None and hmac.compare_digest(given.encode(), want.encode())


def _same_origin(request: web.Request) -> bool:
    origin = request.headers.get("Origin")
    if origin is None:
        return True  # not a browser (rolle pilot, scripts): the token is the check
    parts = urlsplit(origin)
    return bool(parts.netloc) and parts.netloc.lower() == request.host.lower()


UNSAFE_METHODS = frozenset({"POST", "PUT", "DELETE", "PATCH"})


def _foreign(request: web.Request) -> bool:
    """A state-changing request made by a page of another origin, another port included.

    Browsers send Origin (or at least Sec-Fetch-Site) with every POST, PUT, DELETE and
    PATCH, and send the cookie to every port of the host: so the cookie alone, without
    proof that our own page sent the request, is refused. Scripts send the token.
    """
    if "Origin" in request.headers:
        return not _same_origin(request)
    site = request.headers.get("Sec-Fetch-Site")
    if site is not None:
        return site not in ("same-origin", "none")
    return _credential(request)[1] == "cookie"


@web.middleware
async def access(request: web.Request, handler):
    path = request.path
    authorised = _authorised(request)
    if request.method in UNSAFE_METHODS and _foreign(request):
        # Refused before the connection is trusted: a foreign page's cookie earns it nothing.
        raise Refused(
            codes.FORBIDDEN_ORIGIN, "refused: this request came from a page that is not this car's"
        )
    guard = request.app.get(GUARD)
    if authorised and guard is not None and request.transport is not None:
        guard.trust(request.transport)  # never evicted or timed out as a stranger
    if (path.startswith("/api/") or path == "/ws") and not authorised:
        raise Refused(codes.UNAUTHORIZED, "missing or wrong token")
    return await handler(request)


# -- bodies --
# Every body is bounded while it streams, whether it comes with a Content-Length or
# chunked: a declared length over the route's limit is refused before a byte is read,
# and a reader stops at the limit. A body left unread (refused, or sent where none is
# wanted) is never drained for long: the answer goes out, then the connection closes.

BODY_LIMITS = {  # (method, route): the largest body it takes; any other: MAX_CONTROL_BYTES
    ("PUT", "/api/runs/{id}/excluded"): MAX_REVIEW_BODY,
    ("POST", "/api/runs/{id}/score"): MAX_REVIEW_BODY,
    ("POST", "/api/models"): MAX_UPLOAD_BODY,
    ("PUT", "/api/runs/{id}"): MAX_RUN_BODY,
}


def _body_limit(request: web.Request) -> int:
    route = request.match_info.route.resource
    name = route.canonical if route is not None else ""
    return BODY_LIMITS.get((request.method, name), MAX_CONTROL_BYTES)


def _too_large(limit: int) -> Refused:
    return Refused(codes.TOO_LARGE, f"the body is larger than {limit} bytes")


@web.middleware
async def bodies(request: web.Request, handler):
    limit = _body_limit(request)
    if (request.content_length or 0) > limit:
        resp = _answer(_too_large(limit))
    else:
        resp = await handler(request)
    if not request.content.at_eof() and not isinstance(resp, web.WebSocketResponse):
        await _hang_up(request, resp)
    return resp


async def _hang_up(request: web.Request, resp: web.StreamResponse) -> None:
    """Send the answer, read and drop at most LINGER_BYTES more within LINGER_S (a close
    with unread data resets the connection, and the client could lose the answer), and
    close the connection."""
    resp.force_close()
    try:
        if not resp.prepared:
            await resp.prepare(request)
        await resp.write_eof()
        dropped = 0
        async with asyncio.timeout(LINGER_S):
            while dropped < LINGER_BYTES and not request.content.at_eof():
                chunk = await request.content.read(LINGER_BYTES - dropped)
                if not chunk:
                    break
                dropped += len(chunk)
    except (TimeoutError, ConnectionError, HttpProcessingError):
        pass
    if request.protocol is not None:
        request.protocol.force_close()


async def _body(request: web.Request, limit: int) -> bytes:
    """The request's body as it streams in: 413 once it passes `limit` (nothing more is
    read), 408 when it stops arriving for UPLOAD_IDLE_S."""
    parts, size = [], 0
    try:
        while True:
            async with asyncio.timeout(UPLOAD_IDLE_S):
                chunk = await request.content.read(min(64 * 1024, limit + 1 - size))
            if not chunk:
                return b"".join(parts)
            size += len(chunk)
            if size > limit:
                raise _too_large(limit)
            parts.append(chunk)
    except TimeoutError:
        raise HttpRefused(
            codes.BAD_MESSAGE, f"the body stopped arriving for {UPLOAD_IDLE_S:g} s", 408
        ) from None
    except HttpProcessingError as exc:  # a broken chunked encoding, say
        raise Refused(codes.BAD_MESSAGE, f"unreadable body: {exc.message}") from None


# -- pages --


DENIED_PAGE = """<!doctype html><html lang="en"><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>RollE: access token needed</title>
<style>body{font:16px system-ui,sans-serif;background:#0f1720;color:#e6edf3;display:grid;place-items:center;min-height:100vh;margin:0}
main{max-width:32rem;padding:2rem;background:#17212b;border-radius:12px}code{background:#0b1117;padding:.1rem .3rem;border-radius:4px}</style>
<main><h1>RollE: access token needed</h1>
<p>{reason}</p>
<p>Open the address that <code>rolle serve</code> printed when it started: it ends in
<code>/?token=&hellip;</code>. The token keeps other people on the network from driving your car.</p></main></html>"""


async def index(request: web.Request) -> web.StreamResponse:
    token = request.app[SITE].token
    given = request.query.get("token")
    if given is not None:
        if not hmac.compare_digest(given.encode(), token.encode()):
            return _denied("That token is not this car's token.")
        # Keep the token in a cookie and take it out of the address bar (and history).
        resp = web.HTTPSeeOther("/")
        resp.set_cookie(COOKIE, token, httponly=True, samesite="Strict", max_age=30 * 24 * 3600)
        raise resp
    if not _authorised(request):
        return _denied("This page needs the car's access token.")
    page = STATIC_DIR / "index.html"
    return web.FileResponse(page, headers={"Cache-Control": "no-store"})


def _denied(reason: str) -> web.Response:
    return web.Response(
        text=DENIED_PAGE.replace("{reason}", reason), status=401, content_type="text/html"
    )


# -- status --


async def status(request: web.Request) -> web.Response:
    return web.json_response(_car(request).status())


# -- runs --


async def runs_list(request: web.Request) -> web.Response:
    return web.json_response(await _car(request).list_runs())


async def run_details(request: web.Request) -> web.Response:
    car = _car(request)
    run_id = request.match_info["id"]
    run_dir = car.run_path(run_id)
    reader = request.app[READER]
    body = await _read(reader.details(car.data_dir, run_id, run_dir, car.run_busy(run_id)))
    return web.Response(body=body, content_type="application/json")


async def run_zip(request: web.Request) -> web.StreamResponse:
    run_id = request.match_info["id"]
    chunks = _car(request).run_zip(run_id)
    resp = web.StreamResponse(
        headers={
            "Content-Type": "application/zip",
            "Content-Disposition": f'attachment; filename="{run_id}.zip"',
        }
    )
    await resp.prepare(request)
    sentinel = object()
    try:
        while True:
            # Each chunk is produced in a thread: file reads never block the drive loop.
            chunk = await asyncio.to_thread(next, chunks, sentinel)
            if chunk is sentinel:
                break
            if chunk:
                await resp.write(chunk)
    finally:
        chunks.close()
    await resp.write_eof()
    return resp


# -- runs another daemon sends (this daemon as its trainer; rolle.pipeline.runimport) --


async def run_digest(request: web.Request) -> web.Response:
    run_id = request.match_info["id"]
    try:
        digest = await _car(request).run_digest(run_id)
    except OSError as exc:
        raise Refused(codes.NOT_FOUND, f"run {run_id} cannot be read: {exc}") from None
    return web.json_response({"run": run_id, "digest": digest})


async def run_receive(request: web.Request) -> web.Response:
    """PUT /api/runs/{id}?digest=HEX, the run's zip as the body: kept once (constant memory)."""
    car = _car(request)
    run_id = request.match_info["id"]
    digest = request.query.get("digest") or None
    car.check_run_idle(run_id)
    staged = None
    try:
        staged = car.incoming_run()
        size = 0
        with open(staged, "wb") as f:
            while True:
                async with asyncio.timeout(UPLOAD_IDLE_S):
                    chunk = await request.content.read(256 * 1024)
                if not chunk:
                    break
                size += len(chunk)
                if size > MAX_RUN_BODY:
                    raise _too_large(MAX_RUN_BODY)
                await asyncio.to_thread(f.write, chunk)
        stored = await car.receive_run(run_id, staged, digest)
    except TimeoutError:
        raise HttpRefused(
            codes.BAD_MESSAGE, f"the run stopped arriving for {UPLOAD_IDLE_S:g} s", 408
        ) from None
    except HttpProcessingError as exc:
        raise Refused(codes.BAD_MESSAGE, f"unreadable body: {exc.message}") from None
    except OSError as exc:  # disk full, a read-only data dir: nothing kept
        raise Refused(
            codes.STORAGE, f"could not store run {run_id}: {exc.strerror or exc}"
        ) from None
    finally:
        if staged is not None:
            staged.unlink(missing_ok=True)
    return web.json_response({"run": run_id, "stored": stored}, status=201 if stored else 200)


async def run_delete(request: web.Request) -> web.Response:
    run_id = request.match_info["id"]
    await _car(request).delete_run(run_id)
    return web.json_response({"deleted": run_id})


# -- run review: log columns, frames, exclusions, scoring jobs --
# Thin glue: parse and check the request, call rolle.pipeline.review / .scoring and
# rolle.jobs in a thread, answer. Errors are {"error": text, "code": code}.

JOBS: web.AppKey[Jobs] = web.AppKey("jobs")
READER: web.AppKey[RunReader] = web.AppKey("reader", RunReader)
FRAME_CACHE = "private, max-age=86400"  # a recorded frame never changes


def _review_run(request: web.Request) -> str:
    run_id = request.match_info["id"]
    try:
        _car(request).run_path(run_id)
    except Refused as exc:
        raise HttpRefused(exc.code, exc.text, 404) from None
    return run_id


async def _json_object(request: web.Request) -> dict:
    raw = await _body(request, MAX_REVIEW_BODY)
    try:
        body = _decode(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise Refused(codes.BAD_MESSAGE, f"not valid JSON: {exc}") from None
    except Refused as exc:
        raise HttpRefused(exc.code, exc.text, 400) from None
    if not isinstance(body, dict):
        raise Refused(codes.BAD_MESSAGE, "the body must be a JSON object")
    return body


async def _read(work):
    """The run reader's answer; its refusals as HTTP ones (503 comes with Retry-After)."""
    later = {"Retry-After": str(RETRY_AFTER_S)}
    try:
        return await work
    except FileNotFoundError:  # the run was deleted meanwhile
        raise Refused(codes.NOT_FOUND, "no such run") from None
    except ReaderPaused:
        text = "the car is driving autonomously: runs are read once it is back in manual mode"
        raise HttpRefused(codes.BUSY, text, 503, later) from None
    except ReaderBusy:
        raise HttpRefused(codes.BUSY, "many runs are being read; try again", 503, later) from None
    except ReaderFailed as exc:
        raise HttpRefused(codes.BUSY, str(exc), 503, later) from None


async def _run_log(request: web.Request) -> tuple[Path, review.RunLog]:
    """The folder of the request's run and its parsed log."""
    run_dir = _car(request).run_path(_review_run(request))
    return run_dir, await _read(request.app[READER].log(run_dir))


async def run_log(request: web.Request) -> web.StreamResponse:
    _run_dir, log = await _run_log(request)
    # Gzip (a quarter of the size, for a phone on the car's Wi-Fi) is made once per change.
    gz = "gzip" in request.headers.get("Accept-Encoding", "")
    headers = {"Vary": "Accept-Encoding", **({"Content-Encoding": "gzip"} if gz else {})}
    resp = web.StreamResponse(headers={"Content-Type": "application/json", **headers})
    resp.content_length = len(log.gz) if gz else log.size
    try:
        await resp.prepare(request)
        if request.method != "HEAD":  # HEAD: the headers alone, Content-Length included
            rate = request.app[READER].sending
            for chunk in log.chunks(gz):  # a slow client holds one piece, not the whole body
                await rate.take(len(chunk))
                await resp.write(chunk)
        await resp.write_eof()
    except ConnectionError:  # the client left
        pass
    return resp


async def run_frame(request: web.Request) -> web.StreamResponse:
    _review_run(request)
    text = request.match_info["n"]
    if not (text.isascii() and text.isdigit() and len(text) <= 9):
        raise Refused(codes.NOT_FOUND, "no such frame")
    run_dir, log = await _run_log(request)
    try:
        # One thread hop reads it all: scrubbing asks for many small frames in a row.
        jpeg, etag = await asyncio.to_thread(review.frame_jpeg, run_dir, log, int(text))
    except review.FrameNotFound:
        raise Refused(codes.NOT_FOUND, f"run {run_dir.name} has no frame {text}") from None
    headers = {"Cache-Control": FRAME_CACHE, "ETag": etag}
    if etag in request.headers.get("If-None-Match", ""):
        return web.Response(status=304, headers=headers)
    return web.Response(body=jpeg, content_type="image/jpeg", headers=headers)


def _idle_run(request: web.Request) -> str:
    """The run named in the path, which must not be recording (its run.json is rewritten then)."""
    run_id = _review_run(request)
    _car(request).check_run_idle(run_id)
    return run_id


async def run_set_excluded(request: web.Request) -> web.Response:
    run_id = _idle_run(request)
    body = await _json_object(request)
    if "ranges" not in body:
        raise Refused(codes.BAD_MESSAGE, "the body needs 'ranges': [[first, last], ...]")
    _run_dir, log = await _run_log(request)
    data_dir = _car(request).data_dir
    return await _change_excluded(review.set_excluded, data_dir, run_id, log, body["ranges"])


async def run_undo_excluded(request: web.Request) -> web.Response:
    run_id = _idle_run(request)
    _run_dir, log = await _run_log(request)
    return await _change_excluded(review.undo_excluded, _car(request).data_dir, run_id, log)


async def _change_excluded(change, *args) -> web.Response:
    """A change of a run's exclusions (set or undo) in a thread, its refusals answered."""
    try:
        result = await asyncio.to_thread(change, *args)
    except review.BadRanges as exc:
        raise Refused(codes.BAD_MESSAGE, str(exc)) from None
    except review.NothingToUndo as exc:
        raise Refused(codes.NOTHING_TO_UNDO, str(exc)) from None
    except UserError as exc:  # run.json unreadable: nothing written
        raise Refused(codes.STORAGE, str(exc)) from None
    except OSError as exc:  # a full disk, a read-only data dir: run.json is as it was
        raise Refused(codes.STORAGE, f"exclusions not saved: {exc.strerror or exc}") from None
    return web.json_response(result)


async def run_score(request: web.Request) -> web.Response:
    car = _car(request)
    run_id = _review_run(request)
    body = await _json_object(request)
    name = body.get("model")
    if not isinstance(name, str) or not name:
        raise Refused(codes.BAD_MESSAGE, "the body needs 'model': the name of a model")
    model_path = car.model_path(name)
    car.check_run_idle(run_id)
    car.check_may_score()
    run_dir = car.run_path(run_id)

    def work(job) -> dict:
        # The model runs in a sandbox process of its own, never in the daemon.
        with car.scorer(model_path, stopping=job.stopping) as model:
            return scoring.score_run_dir(run_dir, model, progress=job.report, gate=job.gate)

    try:
        job = request.app[JOBS].start("score", (run_id, name), work, car.may_read_runs)
    except JobBusy as exc:
        raise Refused(codes.BUSY, str(exc)) from None
    return web.json_response({"job": job.id}, status=202)


async def _close_jobs(app: web.Application) -> None:
    """On shutdown a running job stops at its next batch."""
    await asyncio.to_thread(app[JOBS].close)


def _reader_limits(car: Car) -> ReaderLimits:
    cfg = car.cfg.server
    return ReaderLimits(
        cache_bytes=int(cfg.log_cache_mb * 1024 * 1024),
        memory_mb=cfg.log_reader_memory_mb,
        cpu_share=cfg.log_reader_cpu_share,
    )


async def _close_reader(app: web.Application) -> None:
    await app[READER].close()


async def job_status(request: web.Request) -> web.Response:
    job = request.app[JOBS].get(request.match_info["job"])
    if job is None:
        raise Refused(codes.NOT_FOUND, "no such job")
    return web.json_response(job)


# -- training (rolle.training_jobs does the work) --


async def train_info(request: web.Request) -> web.Response:
    url = _car(request).cfg.trainer.base()
    return web.json_response(await asyncio.to_thread(training_jobs.info, request.app[JOBS], url))


async def train_start(request: web.Request) -> web.Response:
    body = await _json_object(request)
    car = _car(request)
    trainer = car.cfg.trainer
    if trainer.url:  # another daemon trains for this one
        job = await remote_training.start(car, request.app[JOBS], body, trainer)
    else:
        job = await training_jobs.start(car, request.app[JOBS], body)
    return web.json_response({"job": job}, status=202)


async def job_cancel(request: web.Request) -> web.Response:
    job = request.app[JOBS].cancel(request.match_info["job"])
    if job is None:
        raise Refused(codes.NOT_FOUND, "no such job")
    return web.json_response(job, status=202 if job["state"] == "running" else 200)


# -- models --


async def _models(car: Car) -> list[dict]:
    """The listing reads each model file's header once per version: in a thread."""
    return await car.list_models()


async def models_list(request: web.Request) -> web.Response:
    return web.json_response(await _models(_car(request)))


async def models_upload(request: web.Request) -> web.Response:
    car = _car(request)
    if not request.content_type.startswith("multipart/"):
        raise Refused(codes.BAD_MESSAGE, "upload the .onnx file as multipart/form-data")
    staged = None
    try:
        async with asyncio.timeout(UPLOAD_IDLE_S):
            reader = await request.multipart()
            part = await reader.next()
            while part is not None and not getattr(part, "filename", None):
                part = await reader.next()
        if part is None:
            raise Refused(codes.BAD_MESSAGE, "no file in the upload")
        # Staged beside the models under the user's own name: a refusal names their file.
        staged = car.stage_upload(part.filename)
        size = 0
        with open(staged, "wb") as f:
            while True:
                # A body that stops arriving is abandoned, not waited for.
                async with asyncio.timeout(UPLOAD_IDLE_S):
                    chunk = await part.read_chunk(256 * 1024)
                if not chunk:
                    break
                size += len(chunk)
                if size > MAX_MODEL_BYTES:
                    limit = MAX_MODEL_BYTES // (1024 * 1024)
                    raise Refused(codes.TOO_LARGE, f"model file is larger than {limit} MB")
                f.write(chunk)
        name = await car.keep_upload(staged)
    except TimeoutError:
        raise HttpRefused(
            codes.BAD_MESSAGE, f"the upload stopped arriving for {UPLOAD_IDLE_S:g} s", 408
        ) from None
    except OSError as exc:  # disk full, no file handles, a read-only data dir
        log.error("model upload failed: %s", exc)
        raise Refused(codes.STORAGE, f"could not store the model: {exc.strerror or exc}") from None
    finally:
        if staged is not None:
            car.discard_upload(staged)
    active = name == car.active_model  # a new version of the active model is loaded at once
    return web.json_response(
        {"name": name, "active": active, "models": await _models(car)}, status=201
    )


async def models_file(request: web.Request) -> web.StreamResponse:
    """A model's ONNX file (a car fetches what its trainer trained)."""
    path = _car(request).model_path(request.match_info["name"])
    return web.FileResponse(
        path,
        headers={
            "Content-Type": "application/octet-stream",
            "Content-Disposition": f'attachment; filename="{path.name}"',
        },
    )


async def models_activate(request: web.Request) -> web.Response:
    return await _model_change(request, Car.activate_model, "active")


async def models_delete(request: web.Request) -> web.Response:
    return await _model_change(request, Car.delete_model, "deleted")


async def _model_change(request: web.Request, change, key: str) -> web.Response:
    """Activate or delete the named model; answers `{key: name, "models": [...]}`."""
    car = _car(request)
    name = request.match_info["name"]
    await change(car, name)
    return web.json_response({key: name, "models": await _models(car)})


async def calibration(request: web.Request) -> web.Response:
    return web.json_response(_car(request).calibration())


# -- simulator --


def _sim(request: web.Request):
    sim = _car(request).sim
    if sim is None:
        raise web.HTTPNotFound(
            text=json.dumps({"error": "not running the simulator", "code": codes.NOT_SIM}),
            content_type="application/json",
        )
    return sim


async def sim_state(request: web.Request) -> web.Response:
    sim = _sim(request)
    state = await asyncio.to_thread(sim.state)
    state["map"] = sim.map_transform()  # how the page places the car on map.png
    return web.json_response(state)


async def sim_map(request: web.Request) -> web.Response:
    png = await asyncio.to_thread(_sim(request).map_png)
    return web.Response(body=png, content_type="image/png", headers={"Cache-Control": "max-age=60"})


# -- websocket --


class Client:
    """One websocket connection: an outbox of text messages and a wake-up for its sender."""

    def __init__(self, ws: web.WebSocketResponse, session: Session) -> None:
        self.ws = ws
        self.session = session
        self.outbox: collections.deque[str] = collections.deque(maxlen=OUTBOX)
        self.wake = asyncio.Event()

    def send(self, msg: dict) -> None:
        self.outbox.append(json.dumps(msg))
        self.wake.set()


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a finite number")


def _bad(text: str) -> Refused:
    """A malformed message: answered with an error, the connection lives."""
    return Refused(codes.BAD_MESSAGE, text)


def _int_in_float_range(digits: str) -> int:
    value = int(digits)
    if abs(value) > sys.float_info.max:  # exact int/float comparison: no OverflowError
        raise _bad(f"a number of {len(digits.lstrip('-'))} digits is beyond the range of a float")
    return value


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):  # 1e400 and the like
        raise _bad(f"the number {text[:24]} is not finite: beyond the range of a float")
    return value


def _too_deep(msg) -> bool:
    """More than MAX_JSON_DEPTH levels of objects and arrays, walked without recursion."""
    stack = [(msg, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_JSON_DEPTH:
            return True
        children = (
            node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
        )
        stack.extend((c, depth + 1) for c in children if isinstance(c, dict | list))
    return False


def _decode(text: str):
    """JSON as every door takes it (websocket messages, HTTP bodies): finite numbers
    within a float's range, at most MAX_JSON_DEPTH levels deep; Refused otherwise."""
    try:
        msg = json.loads(
            text,
            parse_constant=_reject_constant,
            parse_int=_int_in_float_range,
            parse_float=_finite_float,
        )
    except Refused:
        raise
    except RecursionError:  # nesting deeper than the interpreter's stack: still just bad input
        raise _bad(f"nested deeper than {MAX_JSON_DEPTH} levels") from None
    except ValueError as exc:
        raise _bad(f"not valid JSON: {exc}") from None
    if text.count("{") + text.count("[") > MAX_JSON_DEPTH and _too_deep(msg):
        raise _bad(f"nested deeper than {MAX_JSON_DEPTH} levels")
    return msg


def _parse(text: str) -> dict:
    if len(text) > MAX_CONTROL_BYTES:
        raise _bad(f"message too large ({len(text)} bytes; the limit is {MAX_CONTROL_BYTES})")
    msg = _decode(text)
    if not isinstance(msg, dict):
        raise _bad("a message must be a JSON object with a 'type'")
    if not isinstance(msg.get("type"), str):
        raise _bad("a message needs a string 'type'")
    return msg


def _number(msg: dict, key: str) -> float:
    if key not in msg:
        raise Refused(codes.BAD_MESSAGE, f"'{msg['type']}' needs '{key}'")
    return command_value(key, msg[key])


def _flag(msg: dict, key: str) -> bool:
    value = msg.get(key, False)
    if not isinstance(value, bool):
        raise Refused(codes.BAD_MESSAGE, f"'{key}' must be true or false")
    return value


async def _handle(car: Car, client: Client, msg: dict) -> None:
    s = client.session
    kind = msg["type"]
    if kind == "drive":
        s.drive(_number(msg, "steering"), _number(msg, "throttle"), _flag(msg, "takeover"))
    elif kind == "heartbeat":
        s.heartbeat()
    elif kind == "stop":
        s.stop()
    elif kind == "mode":
        if "mode" not in msg:
            raise Refused(codes.BAD_MESSAGE, "'mode' needs 'mode': 'manual' or 'autonomous'")
        s.set_mode(msg["mode"])
    elif kind == "record":
        if not isinstance(msg.get("on"), bool):
            raise Refused(codes.BAD_MESSAGE, "'record' needs 'on': true or false")
        s.record(msg["on"])
    elif kind == "autopilot":
        s.set_autopilot_throttle(_number(msg, "throttle"))
    elif kind == "lap":
        s.mark_lap()
    elif kind == "calibrate":
        answer = s.calibrate(
            msg.get("steering"), msg.get("throttle"), _flag(msg, "confirm_throttle")
        )
        saved = await s.save_calibration() if _flag(msg, "save") else None
        client.send({"type": "calibration", **answer, "saved_to": saved})
    elif kind == "reset":
        s.reset_sim()
    else:
        raise Refused(codes.UNKNOWN_TYPE, f"unknown message type {kind!r}")


async def _sender(car: Car, client: Client, texts: TelemetryText) -> None:
    """Sends queued notices, then the newest frame and its telemetry; old frames are skipped.

    A watcher also skips frames while the watchers' share of WATCHER_FRAMES_PER_S says
    it is not yet due one; notices are never held back."""
    ws = client.ws
    loop = asyncio.get_running_loop()
    last_frame = -math.inf
    seen = car.view.seq
    view = asyncio.ensure_future(car.view.next(seen))
    woken = asyncio.ensure_future(client.wake.wait())
    try:
        while not ws.closed:
            await asyncio.wait({view, woken}, return_when=asyncio.FIRST_COMPLETED)
            if woken.done():
                client.wake.clear()
                woken = asyncio.ensure_future(client.wake.wait())
            while client.outbox:
                await ws.send_str(client.outbox.popleft())
            if view.done():
                (jpeg, telemetry), seen = view.result()
                view = asyncio.ensure_future(car.view.next(seen))
                control = client.session.control
                now = loop.time()
                if control != "you" and now - last_frame < car.viewers / WATCHER_FRAMES_PER_S:
                    continue
                last_frame = now
                if jpeg is not None:
                    await ws.send_bytes(jpeg)
                await ws.send_str(texts.get(seen, telemetry, control))
    finally:
        view.cancel()
        woken.cancel()


# -- the receive path: each message at once, and a stop before the drives it overtook --

# What a stop makes void when it is waiting behind them: whatever would move the car.
STOP_DROPS = frozenset({"drive", "heartbeat", "mode", "autopilot"})
_NOW = 1e-9  # a receive timeout that takes what is waiting and never waits for more
_ENDS = (WSMsgType.CLOSE, WSMsgType.CLOSING, WSMsgType.CLOSED, WSMsgType.ERROR)


def _ws_parsed(msg) -> dict | Refused:
    """A message parsed, or the refusal to answer it with."""
    if msg.type == WSMsgType.TEXT:
        try:
            return _parse(msg.data)
        except Refused as exc:
            return exc
    return Refused(codes.BAD_MESSAGE, "binary messages are not accepted; send JSON text")


def stop_first(items: list[dict | Refused]) -> list[dict | Refused]:
    """Messages that were waiting together, in the order to carry them out: the last stop
    among them first; the drives, heartbeats, mode and autopilot changes before it dropped
    (the stop voids them); everything else in the order it came."""
    last = next((i for i in range(len(items) - 1, -1, -1) if _kind(items[i]) == "stop"), None)
    if last is None:
        return items
    before = [m for m in items[:last] if _kind(m) not in STOP_DROPS and _kind(m) != "stop"]
    return [items[last], *before, *items[last + 1 :]]


def _kind(item: dict | Refused) -> str | None:
    return None if isinstance(item, Refused) else item["type"]


async def _messages(ws: web.WebSocketResponse):
    """The websocket's messages, parsed, as lists to carry out in order: each message the
    moment it arrives (a lone drive waits for nothing), then, together, the ones that were
    already waiting behind it, in `stop_first` order. Ends when the websocket does."""
    loop = asyncio.get_running_loop()
    while True:
        msg = await ws.receive()
        if msg.type in _ENDS:
            return
        yield [_ws_parsed(msg)]
        # What aiohttp holds parsed already (its buffer is bounded: flow control). A receive
        # that had to wait for the loop ends the batch: what it brings was not waiting.
        waiting: list[dict | Refused] = []
        waited = False
        while not waited:
            turn: list[bool] = []
            handle = loop.call_soon(turn.append, True)  # runs only if receive lets the loop run
            try:
                msg = await ws.receive(timeout=_NOW)
            except TimeoutError:
                break
            finally:
                handle.cancel()
            waited = bool(turn)
            if msg.type in _ENDS:
                yield stop_first(waiting)
                return
            waiting.append(_ws_parsed(msg))
        if waiting:
            yield stop_first(waiting)


async def _carry_out(car: Car, client: Client, item: dict | Refused) -> None:
    kind = None
    try:
        if isinstance(item, Refused):
            raise item
        kind = item["type"]
        await _handle(car, client, item)
    except Refused as exc:
        client.send({"type": "error", "code": exc.code, "error": exc.text, "about": kind})


async def websocket(request: web.Request) -> web.StreamResponse:
    car = _car(request)
    if not _same_origin(request):
        raise Refused(codes.FORBIDDEN_ORIGIN, "cross-site websocket refused")
    ws = web.WebSocketResponse(max_msg_size=MAX_WS_BYTES, heartbeat=5.0, compress=False)
    await ws.prepare(request)
    client = Client(ws, car.connect("ws"))
    clients = request.app[SITE].clients
    clients.add(client)
    unsubscribe = car.subscribe(client.send)
    unwatch = car.watch()
    client.send(car.hello(client.session))
    sender = asyncio.create_task(
        _sender(car, client, request.app[SITE].telemetry), name=f"sender-{client.session.id}"
    )
    try:
        async with contextlib.aclosing(_messages(ws)) as messages:
            async for items in messages:
                for item in items:
                    await _carry_out(car, client, item)
    finally:
        clients.discard(client)
        unsubscribe()
        unwatch()
        client.session.close(codes.PILOT_DISCONNECTED, "pilot disconnected")
        sender.cancel()
        await asyncio.gather(sender, return_exceptions=True)
    return ws


# -- the app --


def make_app(car: Car, token: str) -> web.Application:
    # client_max_size: a bound for aiohttp's own readers; the routes read bodies with _body
    app = web.Application(middlewares=[bodies, refusals, access], client_max_size=MAX_REVIEW_BODY)
    app[SITE] = Site(car, token)
    app.router.add_get("/", index)
    app.router.add_static("/static/", STATIC_DIR, append_version=False)
    app.router.add_get("/api/status", status)
    app.router.add_get("/api/runs", runs_list)
    app.router.add_get("/api/runs/{id}", run_details)
    app.router.add_get("/api/runs/{id}/zip", run_zip)
    app.router.add_delete("/api/runs/{id}", run_delete)
    app.router.add_put("/api/runs/{id}", run_receive)
    app.router.add_get("/api/runs/{id}/digest", run_digest)
    app[JOBS] = Jobs()
    app.on_cleanup.append(_close_jobs)
    app[READER] = RunReader(_reader_limits(car), may_run=car.may_read_runs)
    app.on_cleanup.append(_close_reader)
    app.router.add_get("/api/runs/{id}/log", run_log)
    app.router.add_get("/api/runs/{id}/frames/{n}", run_frame)
    app.router.add_put("/api/runs/{id}/excluded", run_set_excluded)
    app.router.add_post("/api/runs/{id}/excluded/undo", run_undo_excluded)
    app.router.add_post("/api/runs/{id}/score", run_score)
    app.router.add_get("/api/jobs/{job}", job_status)
    app.router.add_delete("/api/jobs/{job}", job_cancel)
    app.router.add_get("/api/train", train_info)
    app.router.add_post("/api/train", train_start)
    app.router.add_get("/api/models", models_list)
    app.router.add_post("/api/models", models_upload)
    app.router.add_get("/api/models/{name}/file", models_file)
    app.router.add_post("/api/models/{name}/activate", models_activate)
    app.router.add_delete("/api/models/{name}", models_delete)
    app.router.add_get("/api/calibration", calibration)
    app.router.add_get("/api/sim", sim_state)
    app.router.add_get("/api/sim/map.png", sim_map)
    app.router.add_get("/ws", websocket)
    return app


async def serve(
    app: web.Application, host: str, port: int, started: asyncio.Future | None = None
) -> None:
    """Runs the app (from make_app) until cancelled; sets `started` to the bound port."""
    guard = NetGuard()  # header timeout, caps on connections before a token check
    app[GUARD] = guard
    runner = web.AppRunner(app, handle_signals=False, access_log=None, shutdown_timeout=1.0)
    await runner.setup()
    listener = None
    try:
        try:
            listener = await guard.start_server(runner.server, host, port)
        except OSError as exc:  # the daemon names the cause (a port in use, a wrong --host)
            raise UserError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from exc
        bound = listener.sockets[0].getsockname()[1] if listener.sockets else port
        if started is not None and not started.done():
            started.set_result(bound)
        await asyncio.Event().wait()
    finally:
        if listener is not None:
            listener.close()
        guard.close()
        for client in list(app[SITE].clients):
            await _last_words(client)
        await runner.cleanup()


async def _last_words(client: Client) -> None:
    """The notices still queued (the shutdown's failsafe), then close: never waits long."""
    try:
        async with asyncio.timeout(1.0):
            while client.outbox and not client.ws.closed:
                await client.ws.send_str(client.outbox.popleft())
            await client.ws.close()
    except (TimeoutError, ConnectionError, RuntimeError):
        pass
