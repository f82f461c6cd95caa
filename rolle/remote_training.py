"""Training on another RollE daemon (`[trainer] url`): a car without PyTorch, a laptop with it.

The job is the same `train` job the page follows (rolle.training_jobs), only its work
is done elsewhere. In the job's low-priority thread, on an event loop of its own (the
car's loop never waits on the network), it:

1. sends each chosen run that the trainer lacks or holds with other content: the run's
   digest is asked first (`GET /api/runs/{id}/digest`), and only a difference sends the
   run's zip, streamed chunk by chunk (`PUT /api/runs/{id}?digest=`). A cut transfer is
   simply sent again; the trainer never keeps half a run nor a run twice;
2. starts the training there with the same recipe (`POST /api/train`);
3. copies the trainer's job fields (epoch, loss, val_loss, samples/s, history, ...) into
   its own job every POLL_S, so the car's page shows the trainer's progress;
4. fetches the new model and its card (`GET /api/models/{name}/file`, `GET /api/models`)
   into the car's staging folder and keeps it as an upload: validated in the sandbox.

A trainer that cannot be reached, stops answering or vanishes ends the job with
`trainer_lost`; one that refuses the work or fails its training, with `trainer_failed`
(the trainer's own code and text in the error line). Cancel cancels the trainer's job.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from pathlib import Path

import aiohttp

from rolle import training_jobs
from rolle.car import codes
from rolle.car.codes import Refused
from rolle.config import TrainerConfig
from rolle.train.card import card_path

log = logging.getLogger("rolle.training")

POLL_S = 0.5
CONNECT_S = 10.0
READ_S = 30.0  # a trainer silent this long in the middle of an answer is gone
LIVE = ("stage", "epoch", "epochs", "batch", "batches", "loss", "val_loss")
LIVE_SET = ("samples_per_s", "eta_s", "device", "history")


class Trainer:
    """The trainer's HTTP API, as this car uses it (one session, its own event loop)."""

    def __init__(self, cfg: TrainerConfig, session: aiohttp.ClientSession) -> None:
        self.base = cfg.base()
        self.session = session
        self.headers = {"Authorization": f"Bearer {cfg.token}"}

    def lost(self, exc: BaseException) -> Refused:
        why = str(exc) or type(exc).__name__
        return Refused(codes.TRAINER_LOST, f"the trainer at {self.base} went away: {why}")

    async def call(self, method: str, path: str, ok=(200,), **kwargs):
        """The answer's JSON body and status; Refused(trainer_failed) for a refusal."""
        try:
            async with self.session.request(
                method, self.base + path, headers=self.headers, **kwargs
            ) as r:
                text = await r.text()
                status = r.status
        except (aiohttp.ClientError, TimeoutError, ConnectionError) as exc:
            raise self.lost(exc) from None
        try:
            body = json.loads(text)
        except ValueError:
            body = {"error": text.strip()[:200] or f"HTTP {status}"}
        if status not in ok:
            if status == 404 and ok == (200, 404):
                return body, status
            error = body.get("error", f"HTTP {status}") if isinstance(body, dict) else body
            code = body.get("code", status) if isinstance(body, dict) else status
            raise Refused(
                codes.TRAINER_FAILED, f"the trainer at {self.base} refused: {error} ({code})"
            )
        return body, status

    async def send_run(self, car, run_id: str, job) -> bool:
        """The run, unless the trainer has it with this content; True if it was sent."""
        digest = await car.run_digest(run_id)
        there, status = await self.call("GET", f"/api/runs/{run_id}/digest", ok=(200, 404))
        if status == 200 and there.get("digest") == digest:
            return False
        chunks = car.run_zip(run_id)
        sent = 0

        async def stream():
            nonlocal sent
            end = object()
            try:
                while (chunk := await asyncio.to_thread(next, chunks, end)) is not end:
                    sent += len(chunk)
                    job.detail["sent_bytes"] = sent
                    yield chunk
            finally:
                chunks.close()

        await self.call(
            "PUT", f"/api/runs/{run_id}", ok=(200, 201), params={"digest": digest}, data=stream()
        )
        return True

    async def fetch_model(self, name: str, staged: Path) -> None:
        """The trainer's model file into `staged` (chunk by chunk) and its card beside it."""
        listed, _ = await self.call("GET", "/api/models")
        card = next((m.get("card") for m in listed if m.get("name") == name), None)
        try:
            async with self.session.get(
                f"{self.base}/api/models/{name}/file", headers=self.headers
            ) as r:
                if r.status != 200:
                    raise Refused(
                        codes.TRAINER_FAILED,
                        f"the trainer at {self.base} did not give model {name} (HTTP {r.status})",
                    )
                with open(staged, "wb") as f:
                    async for chunk in r.content.iter_chunked(256 * 1024):
                        await asyncio.to_thread(f.write, chunk)
        except (aiohttp.ClientError, TimeoutError, ConnectionError) as exc:
            raise self.lost(exc) from None
        if isinstance(card, dict):
            card = {**card, "trainer": self.base, "trainer_model": name}
            card_path(staged).write_text(json.dumps(card, indent=1), encoding="utf-8")


def _follow(job, remote: dict) -> None:
    """The trainer's job fields into ours (the page reads them as a local job's)."""
    for key in LIVE:
        if key in remote:
            job.detail[key] = remote[key]
    for key in LIVE_SET:
        if remote.get(key) is not None:
            job.detail[key] = remote[key]
    job.progress = min(float(remote.get("progress", 0.0)), 0.999)


async def _work(job, car, cfg: TrainerConfig, req, staged: Path, keep) -> dict:
    from rolle.jobs import Cancelled

    timeout = aiohttp.ClientTimeout(total=None, connect=CONNECT_S, sock_read=READ_S)
    # No kept-alive connections: each poll finds out afresh whether the trainer is there.
    connector = aiohttp.TCPConnector(force_close=True)
    async with aiohttp.ClientSession(timeout=timeout, connector=connector) as session:
        trainer = Trainer(cfg, session)
        job.detail.update(stage="sending", trainer=trainer.base, sent_runs=[])
        for run_id in req.run_ids + ([req.holdout] if req.holdout else []):
            job.gate()  # runs are read only while the car is not driving itself; Cancelled
            job.detail["sending"] = run_id
            if await trainer.send_run(car, run_id, job):
                job.detail["sent_runs"] = [*job.detail["sent_runs"], run_id]
        job.detail.pop("sending", None)
        job.detail["stage"] = "starting"
        started, _ = await trainer.call("POST", "/api/train", ok=(202,), json=req.body())
        remote_job = started["job"]
        job.detail["trainer_job"] = remote_job
        while True:
            remote, _ = await trainer.call("GET", f"/api/jobs/{remote_job}")
            _follow(job, remote)
            if remote.get("state") != "running":
                break
            if job.stopping():
                await trainer.call("DELETE", f"/api/jobs/{remote_job}", ok=(200, 202))
                raise Cancelled
            await asyncio.sleep(POLL_S)
        if remote.get("state") != "done":
            error = remote.get("error") or remote.get("state")
            raise Refused(codes.TRAINER_FAILED, f"the training on {trainer.base} failed: {error}")
        name = remote["result"]["model"]
        job.detail["stage"] = "fetching"
        await trainer.fetch_model(name, staged)
    job.detail["stage"] = "validating"
    kept = keep(staged)
    result = {"model": kept, "card": card_path(kept).name, "trainer": trainer.base}
    result["trainer_model"] = name
    if "evaluation" in remote["result"]:  # the trainer's, against the trainer's active model
        result["evaluation"] = remote["result"]["evaluation"]
    return result


async def start(car, jobs, body: dict, cfg: TrainerConfig) -> str:
    """`POST /api/train` on a car with a trainer: checked here, trained there; the job id."""
    req = training_jobs.check(car, jobs, body)
    staged, _listed = await training_jobs.stage_model(car)
    keep = training_jobs.keeper(asyncio.get_running_loop(), car)

    def work(job) -> dict:
        job.detail.update(runs=req.run_ids, recipe=req.recipe.as_dict(), stage="starting")
        if req.holdout is not None:
            job.detail["holdout"] = req.holdout
        began = time.monotonic()
        try:
            return asyncio.run(_work(job, car, cfg, req, staged, keep))
        finally:
            log.info("remote training job %s ended after %.1f s", job.id, time.monotonic() - began)

    return training_jobs.start_job(car, jobs, staged, work)
