"""Training jobs: `rolle train` in a child process at a background priority, watched.

A training job never runs in the daemon's process, let alone on its event loop. The job
runner's low-priority thread (rolle.jobs) starts `python -m rolle train ...`, which takes
the priority of background work (rolle.realtime.background_nice: nice 10 while the
control loop is real-time, else SCHED_IDLE), and tails the JSON lines the child writes with
`--progress` (rolle.train.feed) into the job's live fields. Everything the child writes
goes into a private staging folder beside the models (`ModelStore.staging`): when the
child ends well, the model is validated as an upload is and renamed into place with its
card; a cancel, a failure or a crash of the daemon leaves only that folder, which is
removed at once (or at the next start). Nothing half-written ever sits among the models.

The request's recipe is checked here (`parse_recipe`), before anything starts: a bad
field is refused with `bad_message` and changes nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path

from rolle import parentdeath
from rolle.car import codes
from rolle.car.codes import Refused
from rolle.train.card import card_path
from rolle.train.feed import read_new

log = logging.getLogger("rolle.training")

POLL_S = 0.2  # how often the job reads the child's progress and checks for a cancel
TERM_GRACE_S = 3.0  # after SIGTERM, this long before SIGKILL
MAX_EPOCHS = 1000
MAX_SAMPLES_PER_EPOCH = 10_000_000
MAX_RUNS = 200
HISTORY = 2000  # loss points kept for the page's curves (one per progress line)
LOG_TAIL = 4096  # bytes of the child's stderr read back for its error line
DEFAULT_OUTPUTS = ("steering",)


@dataclass(frozen=True)
class Recipe:
    """What `POST /api/train` may set; the defaults are `rolle train`'s."""

    epochs: int = 10
    samples_per_epoch: int = 20_000
    batch: int = 64
    lr: float = 1e-4
    val_split: float = 0.2
    seed: int = 0
    augment: bool = True
    balance: bool = False
    takeover_weight: float = 3.0
    include_autonomous: bool = False
    outputs: tuple[str, ...] = DEFAULT_OUTPUTS

    def as_dict(self) -> dict:
        return asdict(self) | {"outputs": list(self.outputs)}


def _defaults() -> Recipe:
    from rolle.train.data import TAKEOVER_WEIGHT

    return Recipe(takeover_weight=TAKEOVER_WEIGHT)


def defaults() -> dict:
    return _defaults().as_dict()


def _bad(text: str) -> Refused:
    return Refused(codes.BAD_MESSAGE, text)


def _int(body: dict, key: str, low: int, high: int, default: int) -> int:
    value = body.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise _bad(f"'{key}' must be a whole number from {low} to {high}, got {value!r}")
    return value


def _float(body: dict, key: str, low: float, high: float, default: float) -> float:
    value = body.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not low < value <= high:
        raise _bad(f"'{key}' must be a number above {low:g} and at most {high:g}, got {value!r}")
    return float(value)


def _flag(body: dict, key: str, default: bool) -> bool:
    value = body.get(key, default)
    if not isinstance(value, bool):
        raise _bad(f"'{key}' must be true or false, got {value!r}")
    return value


def supports_outputs() -> bool:
    """Whether this `rolle train` takes `--outputs` (models with throttle as a second output)."""
    from rolle.train.cli import add_arguments

    p = argparse.ArgumentParser(add_help=False)
    add_arguments(p)
    _args, extra = p.parse_known_args(["run", "--out", "m.onnx", "--outputs", "steering"])
    return not extra


def _outputs(body: dict) -> tuple[str, ...]:
    value = body.get("outputs", list(DEFAULT_OUTPUTS))
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",")]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise _bad("'outputs' must be a list of output names, such as [\"steering\"]")
    if value[0] != "steering" or len(set(value)) != len(value):
        raise _bad(f"'outputs' must start with 'steering' and name each output once: {value}")
    if tuple(value) not in (DEFAULT_OUTPUTS, ("steering", "throttle")):
        raise _bad(f'\'outputs\' must be ["steering"] or ["steering", "throttle"]: {value}')
    if tuple(value) != DEFAULT_OUTPUTS and not supports_outputs():
        raise _bad(f"this trainer learns steering only; 'outputs' {value} is not available")
    return tuple(value)


KNOWN = frozenset(Recipe.__dataclass_fields__) | {"runs", "holdout", "evaluate"}


def parse_recipe(body: dict) -> tuple[list[str], Recipe]:
    """The run ids and the recipe of a `POST /api/train` body; Refused(bad_message) if wrong."""
    unknown = sorted(set(body) - KNOWN)
    if unknown:
        raise _bad(f"unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(KNOWN))}")
    runs = body.get("runs")
    if not isinstance(runs, list) or not runs:
        raise _bad("the body needs 'runs': a list of one or more run ids to learn from")
    if len(runs) > MAX_RUNS or not all(isinstance(r, str) and r for r in runs):
        raise _bad(f"'runs' must hold at most {MAX_RUNS} run ids (strings)")
    if len(set(runs)) != len(runs):
        raise _bad("'runs' names a run more than once")
    d = _defaults()
    recipe = Recipe(
        epochs=_int(body, "epochs", 1, MAX_EPOCHS, d.epochs),
        samples_per_epoch=_int(
            body, "samples_per_epoch", 1, MAX_SAMPLES_PER_EPOCH, d.samples_per_epoch
        ),
        batch=_int(body, "batch", 1, 4096, d.batch),
        lr=_float(body, "lr", 0.0, 1.0, d.lr),
        val_split=_float(body, "val_split", 0.0, 0.9, d.val_split),
        seed=_int(body, "seed", 0, 2**31 - 1, d.seed),
        augment=_flag(body, "augment", d.augment),
        balance=_flag(body, "balance", d.balance),
        takeover_weight=_float(body, "takeover_weight", 0.0, 1000.0, d.takeover_weight),
        include_autonomous=_flag(body, "include_autonomous", d.include_autonomous),
        outputs=_outputs(body),
    )
    return runs, recipe


def trainer_available() -> bool:
    """Whether this daemon's Python can train (PyTorch and onnx, the `rolle[train]` extra)."""
    return all(importlib.util.find_spec(name) is not None for name in ("torch", "onnx"))


def train_argv(run_dirs: list[Path], out: Path, progress: Path, recipe: Recipe) -> list[str]:
    argv = [sys.executable, "-m", "rolle", "train", *map(str, run_dirs), "--out", str(out)]
    argv += ["--progress", str(progress), "--epochs", str(recipe.epochs)]
    argv += ["--samples-per-epoch", str(recipe.samples_per_epoch), "--batch", str(recipe.batch)]
    argv += ["--lr", repr(recipe.lr), "--val-split", repr(recipe.val_split)]
    argv += ["--seed", str(recipe.seed), "--takeover-weight", repr(recipe.takeover_weight)]
    if not recipe.augment:
        argv.append("--no-augment")
    if recipe.balance:
        argv.append("--balance")
    if recipe.include_autonomous:
        argv.append("--include-autonomous")
    if recipe.outputs != DEFAULT_OUTPUTS:
        argv += ["--outputs", ",".join(recipe.outputs)]
    return argv


def model_name(taken: set[str], now: datetime | None = None) -> str:
    """A new model's name, from the time it was started: trained-20261222-0530.onnx."""
    stamp = (now or datetime.now()).strftime("%Y%m%d-%H%M%S")
    name, n = f"trained-{stamp}.onnx", 2
    while name in taken:
        name, n = f"trained-{stamp}-{n}.onnx", n + 1
    return name


def _apply(job, line: dict, history: list) -> None:
    """One progress line into the job's live fields (and its loss history)."""
    d = job.detail
    for key in ("epoch", "epochs", "batch", "batches", "loss", "val_loss"):
        if key in line:
            d[key] = line[key]
    for key in ("samples_per_s", "eta_s", "device", "stage"):
        if line.get(key) is not None:
            d[key] = line[key]
    if line.get("stage") == "training" and line.get("loss") is not None:
        history.append([round(line["progress"] * line["epochs"], 4), line["loss"], None])
    elif line.get("stage") == "epoch":
        history.append([line["epoch"], line["loss"], line["val_loss"]])
    del history[:-HISTORY]
    d["history"] = list(history)  # a new list: the HTTP side reads it from another thread
    if "progress" in line:
        job.progress = min(float(line["progress"]), 0.999)  # 1.0 once the model is kept


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(TERM_GRACE_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _error_line(log_path: Path, returncode: int) -> str:
    try:
        with open(log_path, "rb") as f:
            f.seek(max(0, os.fstat(f.fileno()).st_size - LOG_TAIL))
            lines = f.read().decode(errors="replace").strip().splitlines()
    except OSError:
        lines = []
    errors = [ln for ln in lines if "error" in ln.lower()]
    last = (errors or lines or [f"exit status {returncode}"])[-1].strip()
    return f"training failed: {last.removeprefix('rolle train: error: ')}"


def run_training(job, argv: list[str], staged: Path, progress: Path, keep, after=None) -> dict:
    """The job's work: run the child, follow it, keep the model. In the job's thread.

    `keep(staged)` validates the staged model and renames it into place (it runs on the
    event loop; see `keeper`), returning its name. Raises Cancelled when cancelled,
    UserError when the training or the validation fails; the caller removes `staged`.
    `after(job, name)`, if given, evaluates the kept model: its answer is the result's
    `evaluation`."""
    from rolle.errors import UserError
    from rolle.jobs import Cancelled

    log_path = staged.parent / "train.log"
    history: list = []
    offset = 0
    with open(log_path, "wb") as err:
        proc = subprocess.Popen(  # it dies with the daemon, even a SIGKILLed one
            argv,
            stdin=subprocess.DEVNULL,
            stdout=err,
            stderr=err,
            start_new_session=True,
            env=parentdeath.child_env(background=True),  # and gives way to the car at once
        )
    job.detail["pid"] = proc.pid
    log.info("training job %s: process %d", job.id, proc.pid)
    try:
        while True:
            ended = proc.poll() is not None
            lines, offset = read_new(progress, offset)
            for line in lines:
                _apply(job, line, history)
            if ended:
                break
            if job.stopping():
                raise Cancelled
            time.sleep(POLL_S)
    finally:
        _stop(proc)
        job.detail.pop("pid", None)
    if proc.returncode != 0 or not staged.is_file():
        raise UserError(_error_line(log_path, proc.returncode))
    job.detail["stage"] = "validating"
    name = keep(staged)
    result = {"model": name, "card": card_path(name).name}
    if after is not None:
        result["evaluation"] = after(job, name)
    return result


def keeper(loop: asyncio.AbstractEventLoop, car):
    """`keep` for run_training: the car validates and keeps the model, on its event loop."""

    def keep(staged: Path) -> str:
        return asyncio.run_coroutine_threadsafe(car.keep_upload(staged), loop).result()

    return keep


# -- what the web routes do (rolle.server adapts them to HTTP) --


def info(jobs, trainer_url: str = "") -> dict:
    """What the Train panel needs first: can this daemon train (here or on its trainer),
    the defaults, a running job."""
    running = jobs.running("train")
    return {
        "available": bool(trainer_url) or trainer_available(),
        "trainer": trainer_url or None,
        "defaults": defaults(),
        "outputs_supported": supports_outputs(),
        "job": None if running is None else running["job"],
    }


@dataclass(frozen=True)
class Request:
    """A checked `POST /api/train`: the runs (ids and folders), the recipe, the holdout."""

    run_ids: list[str]
    run_dirs: list[Path]
    recipe: Recipe
    holdout: str | None
    holdout_dir: Path | None
    evaluate: bool

    def body(self) -> dict:
        """The request as `POST /api/train` takes it (for a remote trainer)."""
        body = {"runs": self.run_ids, **self.recipe.as_dict(), "evaluate": self.evaluate}
        if self.holdout is not None:
            body["holdout"] = self.holdout
        return body


def check(car, jobs, body: dict) -> Request:
    """A `POST /api/train` body checked against the car; Refused (bad_message, not_found,
    busy) changes nothing."""
    run_ids, recipe = parse_recipe(body)
    run_dirs = [car.run_path(r) for r in run_ids]  # not_found for an unknown run
    holdout = body.get("holdout")
    if holdout is not None and (not isinstance(holdout, str) or holdout in run_ids):
        raise _bad("'holdout' must name one run id that is not among 'runs'")
    holdout_dir = None if holdout is None else car.run_path(holdout)
    evaluate = _flag(body, "evaluate", True)
    recording = [r for r in run_ids if car.run_busy(r)]
    if recording:
        raise Refused(codes.BUSY, f"run {recording[0]} is being recorded; stop recording first")
    if not car.may_read_runs():  # the scoring gate: heavy work waits while it drives
        raise Refused(
            codes.BUSY, "the car is driving autonomously; train when it is back in manual"
        )
    if jobs.running() is not None:
        raise Refused(codes.BUSY, "a job is running; wait for it to finish or cancel it")
    return Request(run_ids, run_dirs, recipe, holdout, holdout_dir, evaluate)


async def stage_model(car) -> tuple[Path, list[dict]]:
    """A staging path for the new model, under a fresh name, and the models listed."""
    try:
        listed = await car.list_models()
        taken = {m["name"] for m in listed}
        return car.stage_upload(model_name(taken)), listed
    except OSError as exc:
        raise Refused(codes.STORAGE, f"cannot stage the model: {exc.strerror or exc}") from None


def start_job(car, jobs, staged: Path, work) -> str:
    """Start `work(job)` as the training job; the staged model is removed when it ends."""
    from rolle.jobs import JobBusy

    def run(job) -> dict:
        try:
            return work(job)
        finally:
            car.discard_upload(staged)

    try:
        return jobs.start("train", (staged.name,), run).id
    except JobBusy as exc:  # another request started one meanwhile
        car.discard_upload(staged)
        raise Refused(codes.BUSY, str(exc)) from None


async def start(car, jobs, body: dict) -> str:
    """Check a `POST /api/train` body against the car and start the job; its id.

    (With `[trainer] url` set, rolle.remote_training.start trains there instead.)
    Refused (no_trainer, bad_message, not_found, busy, storage) changes nothing."""
    if not trainer_available():
        raise Refused(
            codes.NO_TRAINER,
            "this daemon cannot train: its Python has no PyTorch (install the rolle[train] "
            "extra; see docs/learning.md) and no [trainer] url is set",
        )
    req = check(car, jobs, body)
    staged, listed = await stage_model(car)
    progress = staged.parent / "progress.jsonl"
    argv = train_argv(req.run_dirs, staged, progress, req.recipe)
    keep = keeper(asyncio.get_running_loop(), car)
    active = next((m for m in listed if m["active"]), None)

    def after(job, name: str) -> dict:
        from rolle import training_eval

        subjects = [("model", car.model_path(name), "trained")]
        if active is not None:
            try:
                path = car.model_path(active["name"])
                subjects.append(("active", path, (active.get("card") or {}).get("source")))
            except Refused:  # deleted meanwhile
                pass
        found = training_eval.evaluate(
            job, subjects, req.holdout_dir, lambda path: car.scorer(path, stopping=job.stopping)
        )
        training_eval.add_to_card(car.model_path(name), found)
        return found

    def work(job) -> dict:
        job.detail.update(runs=req.run_ids, recipe=req.recipe.as_dict(), stage="starting")
        if req.holdout is not None:
            job.detail["holdout"] = req.holdout
        return run_training(job, argv, staged, progress, keep, after if req.evaluate else None)

    return start_job(car, jobs, staged, work)
