"""Steering models on disk: the shipped ones and the uploaded ones, and which is active.

Every model is validated before the daemon uses it, because a small ONNX file can ask
for gigabytes or loop for ever: an upload is run in a separate, killable process with
memory and time limits (`rolle.pipeline.model.validate_isolated`); an activation, and
the model named at start, start the model's sandbox process (`rolle.sandbox`), which
validates it the same way before it answers a frame. The daemon never loads a model
into its own process: scoring runs one in a sandbox process too. Only one validation
runs at a time; another is refused as busy. A bad file never replaces the active model.

Uploads never shadow a shipped model: an upload named like one is refused, and a
shipped model wins over an old upload of the same name left in the data dir.
Uploads are staged in a private folder beside the models and renamed into place, so a
failed or refused upload leaves nothing behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
import re
import shutil
import tempfile
import threading
from datetime import UTC, datetime
from pathlib import Path

from rolle import realtime
from rolle.car import codes
from rolle.car.codes import Refused
from rolle.config import AutopilotConfig, Config, PreprocessConfig
from rolle.errors import UserError
from rolle.pipeline.model import check_file
from rolle.pipeline.onnxinfo import file_info
from rolle.resources import DEFAULT_MODEL, builtin_models_dir
from rolle.sandbox.client import Limits, SandboxedModel
from rolle.sandbox.scoring import ScoringModel
from rolle.threads import OwnThread
from rolle.train import card as cards

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}\.onnx$")
MAX_MODEL_BYTES = 64 * 1024 * 1024
BUILTIN_DIR = builtin_models_dir()
STAGING_PREFIX = ".upload-"


class ModelNotFound(KeyError):
    pass


class ModelBusy(UserError):
    """Another model is being validated right now (code `busy`)."""

    code = "busy"


def _iso(timestamp: float) -> str:
    return datetime.fromtimestamp(timestamp, UTC).astimezone().isoformat(timespec="seconds")


def clean_name(filename: str) -> str:
    """An uploaded file's name, reduced to a safe .onnx name or an error."""
    base = os.path.basename(filename or "").strip()
    base = re.sub(r"[^A-Za-z0-9_.-]", "_", base)
    if not base.lower().endswith(".onnx"):
        raise UserError(f"model file must end in .onnx, got {filename!r}")
    base = base[:-5] + ".onnx"
    if not NAME.fullmatch(base):
        raise UserError(
            f"model name {filename!r} is not usable; use letters, digits, '-', '_' and '.'"
        )
    return base


class ModelStore:
    def __init__(
        self,
        data_dir: Path,
        threads: int = 1,
        builtin_dir: Path = BUILTIN_DIR,
        *,
        memory_mb: int = AutopilotConfig.validate_memory_mb,
        timeout_s: float = AutopilotConfig.validate_timeout_s,
        sandbox: Limits | None = None,
    ) -> None:
        self.dir = Path(data_dir) / "models"
        self.builtin_dir = builtin_dir
        self.threads = threads
        self.memory_mb = memory_mb
        self.timeout_s = timeout_s
        # What a model's sandbox process may use (driving, scoring).
        self.sandbox = sandbox or Limits(
            memory_mb=memory_mb, validate_timeout_s=timeout_s, threads=threads
        )
        self.active: str | None = None
        self._validating = threading.Lock()
        self._validated: dict[tuple, dict] = {}  # file identity -> the validator's report
        self._info: dict[tuple, dict] = {}  # file identity -> outputs and metadata, for list()
        # Copying uploads waits in a thread of its own: never the default executor, which
        # the camera and disk work share.
        self._executor = OwnThread("models")
        self._remove_stale_staging()

    @classmethod
    def from_config(cls, cfg: Config, data_dir: Path) -> ModelStore:
        a = cfg.autopilot
        return cls(
            data_dir,
            threads=a.threads,
            memory_mb=a.validate_memory_mb,
            timeout_s=a.validate_timeout_s,
            sandbox=Limits.from_config(a),
        )

    # -- which models there are --

    def _builtin(self) -> dict[str, Path]:
        if not self.builtin_dir.is_dir():
            return {}
        return {p.name: p for p in self.builtin_dir.glob("*.onnx") if NAME.fullmatch(p.name)}

    def _uploaded(self) -> dict[str, Path]:
        if not self.dir.is_dir():
            return {}
        return {p.name: p for p in self.dir.glob("*.onnx") if NAME.fullmatch(p.name)}

    def _all(self) -> dict[str, Path]:
        return {**self._uploaded(), **self._builtin()}  # a shipped model wins its name

    def path(self, name: str) -> Path:
        if not NAME.fullmatch(name or ""):
            raise ModelNotFound(name)
        found = self._all().get(name)
        if found is None:
            raise ModelNotFound(name)
        return found

    def list(self) -> list[dict]:
        builtin = self._builtin()
        out = []
        for name, p in sorted(self._all().items()):
            try:
                st = p.stat()
            except OSError:  # deleted between the listing and now
                continue
            info = self._file_info(p, st)
            out.append(
                {
                    "name": name,
                    "bytes": st.st_size,
                    "builtin": name in builtin,
                    "active": name == self.active,
                    "modified": _iso(st.st_mtime),
                    "created": info["metadata"].get("rolle.created"),
                    "outputs": info["outputs"],
                    "validation": self._validation(p),
                    "card": self._card(p, info, st.st_size, name in builtin),
                }
            )
        return out

    def _file_info(self, path: Path, st: os.stat_result) -> dict:
        """Outputs and metadata read from the file itself (no onnxruntime), once per version."""
        key = (str(path), st.st_ino, st.st_size, st.st_mtime_ns)
        info = self._info.get(key)
        if info is None:
            try:
                info = file_info(path)
            except (OSError, ValueError) as exc:
                info = {"outputs": None, "metadata": {}, "error": str(exc)}
            if len(self._info) > 64:  # old versions of re-uploaded files
                self._info.clear()
            self._info[key] = info
        return info

    @staticmethod
    def _card(path: Path, info: dict, size: int, builtin: bool) -> dict:
        """The card kept beside the model, else what the file itself says (`known`). A
        shipped model's own card (models/make_default.sh's training) says `shipped`."""
        card = cards.read(cards.card_path(path))
        if card is None:
            return cards.known(info, size, builtin)
        return card | {"bytes": size} | ({"source": "shipped"} if builtin else {})

    def _validation(self, path: Path) -> dict | None:
        """What the validator reported for this very file, or None: not validated since start."""
        try:
            report = self._validated.get(self._identity(path))
        except OSError:
            return None
        if report is None:
            return None
        return {"ok": bool(report.get("ok", True))} | {
            k: report[k] for k in ("seconds", "model_mb") if k in report
        }

    # -- deleting an upload --

    def delete(self, name: str) -> None:
        """Delete an uploaded model. Refused (`model_not_found`, `model_shipped`,
        `model_active`) changes nothing; OSError when the file cannot be removed."""
        if name in self._builtin():
            raise Refused(codes.MODEL_SHIPPED, f"{name} ships with RollE and cannot be deleted")
        path = self._uploaded().get(name) if NAME.fullmatch(name or "") else None
        if path is None:  # only an upload's own file is ever removed
            raise Refused(codes.MODEL_NOT_FOUND, f"no model named {name!r}")
        if name == self.active:
            raise Refused(
                codes.MODEL_ACTIVE,
                f"{name} is the active model; activate another one before deleting it",
            )
        resolved = str(path.resolve())
        path.unlink()
        with contextlib.suppress(OSError):
            cards.card_path(path).unlink()
        for key in [k for k in self._validated if k[0] == resolved]:
            self._validated.pop(key, None)

    # -- validation: in a separate process, one at a time --

    @staticmethod
    def _identity(path: Path) -> tuple:
        st = Path(path).stat()
        return (str(Path(path).resolve()), st.st_ino, st.st_size, st.st_mtime_ns)

    @property
    def validating(self) -> bool:
        """A validator process is running now."""
        return self._validating.locked()

    def _claim(self) -> None:
        if not self._validating.acquire(blocking=False):
            raise ModelBusy("another model is being validated; try again when it is done")

    async def validate(self, path: str | os.PathLike) -> dict:
        """Validate in a child process without using a thread of this process: the event
        loop waits for it, kills it when its time is up, and carries on meanwhile."""
        from rolle.pipeline.model import STARTUP_S, validation_verdict, validator_command

        path = Path(path)
        key = self._known(path)
        if key is None:
            return self._validated[self._identity(path)]
        check_file(path)
        self._claim()
        try:
            argv, env = validator_command(path, self.memory_mb, self.timeout_s, self.threads)
            proc = await asyncio.create_subprocess_exec(
                *argv,
                env=env,
                stdin=asyncio.subprocess.DEVNULL,
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
            )
            try:
                # asyncio.timeout, not wait_for: on Python 3.11 wait_for can swallow a cancel.
                async with asyncio.timeout(self.timeout_s + STARTUP_S):
                    out, err = await proc.communicate()
                returncode = proc.returncode
            except TimeoutError:
                out, err, returncode = b"", b"", None
            finally:
                if proc.returncode is None:  # timed out or cancelled: never leave it running
                    proc.kill()
                    await proc.wait()
        finally:
            self._validating.release()
        report = validation_verdict(
            path,
            returncode,
            out.decode(errors="replace"),
            err.decode(errors="replace"),
            memory_mb=self.memory_mb,
            timeout_s=self.timeout_s,
        )
        self._validated[key] = report
        return report

    def _known(self, path: Path) -> tuple | None:
        """None when this very file (same inode, size and mtime) passed already, else its key."""
        try:
            key = self._identity(path)
        except OSError:
            return ("missing", str(path))  # validation names the problem
        return None if key in self._validated else key

    # -- a model's sandbox process --

    async def start(self, path: str | os.PathLike, crop: PreprocessConfig) -> SandboxedModel:
        """A sandbox process for the autopilot, once the model has loaded and passed
        validation there (it counts as this model's one validation at a time). ModelError
        with one line when it does not fit, ModelBusy while another is validated."""
        path = Path(path)
        check_file(path)
        self._claim()
        try:
            model = await SandboxedModel.start(path, self.sandbox, crop)
        finally:
            self._validating.release()
        with contextlib.suppress(OSError):
            self._validated[self._identity(path)] = model.report
        return model

    def scorer(self, path: str | os.PathLike, stopping=lambda: False) -> ScoringModel:
        """A sandbox process for a scoring job (blocking: call it from the job's thread),
        at the priority of background work (rolle.realtime.background_nice); use it as a
        context manager."""
        limits = dataclasses.replace(self.sandbox, threads=1, nice=realtime.background_nice())
        return ScoringModel(path, limits, stopping=stopping)

    # -- uploads --

    async def add_async(self, filename: str, data_path: Path) -> str:
        """An upload already in a temporary file: staged beside the models, validated in a
        child process, renamed into place. Returns its name; nothing is left on failure.
        OSError for a full disk and the like, UserError (ModelError, ModelBusy) otherwise."""
        name = self.upload_name(filename)
        staged = self.staging(name)
        try:
            loop = asyncio.get_running_loop()
            await loop.run_in_executor(self._executor, shutil.copyfile, data_path, staged)
            return await self.keep(staged)
        finally:
            self.discard(staged)

    def upload_name(self, filename: str) -> str:
        """The name an upload will be kept under; a shipped model's name is refused."""
        name = clean_name(filename)
        if name in self._builtin():
            raise UserError(
                f"{name} is the name of a model shipped with RollE; rename the file to upload it"
            )
        return name

    def staging(self, name: str) -> Path:
        """A private path for an upload in progress, on the same disk as the models."""
        self.dir.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=self.dir)) / name

    async def keep(self, staged: Path) -> str:
        """Validate a staged upload, then rename it into place. Returns its name."""
        await self.validate(staged)
        dest = self.dir / staged.name
        report = self._validated.get(self._identity(staged))
        card, dest_card = cards.card_path(staged), cards.card_path(dest)
        os.replace(staged, dest)  # same filesystem: atomic, needs no space
        # The card goes with its model; a new version uploaded without one drops the old one.
        with contextlib.suppress(FileNotFoundError):
            if card.is_file():
                os.replace(card, dest_card)
            else:
                dest_card.unlink()
        if report is not None:
            self._validated[self._identity(dest)] = report
        return staged.name

    def discard(self, staged: Path) -> None:
        """Remove a staged upload's folder (nothing once `keep` moved the file out)."""
        shutil.rmtree(staged.parent, ignore_errors=True)

    def default(self) -> Path | None:
        """The shipped model the simulator starts with (None when none ships)."""
        return self._builtin().get(DEFAULT_MODEL)

    def _remove_stale_staging(self) -> None:
        """Uploads cut off by a crash or power loss."""
        if self.dir.is_dir():
            for stale in self.dir.glob(STAGING_PREFIX + "*"):
                shutil.rmtree(stale, ignore_errors=True)
