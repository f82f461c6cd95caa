"""The steering model the car drives with: an ONNX file run by onnxruntime.

The car never imports torch. Any ONNX file whose input is float32 [N, 3, 66, 200]
(the YUV planes from `rolle.pipeline.preprocess`, values 0..255) can drive if its one
output is either [N, 1] (steering; the throttle is the car's constant) or [N, 2] with
metadata `rolle.outputs` = "steering,throttle" (the model chooses its throttle too).
Any other output layout is refused with code `bad_model_outputs`; `validate_model`
checks all this before a model is used. A model that answers NaN or infinity raises
`ModelError`, so the drive loop can stop the car instead of driving with garbage.

A model is code: a small file can ask onnxruntime for gigabytes or loop for ever.
`validate_isolated` therefore runs `validate_model` in a separate process, with an
address-space limit, a CPU limit and a wall clock, and kills it on expiry. The daemon
never loads a model into its own process at all: it drives, validates and scores in
sandbox processes (`rolle.sandbox`), which use the pieces below. The CLI commands
(`rolle eval`, `rolle score`, `rolle train`) load the user's own file here, in process.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from rolle.config import PreprocessConfig
from rolle.errors import UserError
from rolle.pipeline.preprocess import INPUT_SHAPE, preprocess


class ModelError(UserError, RuntimeError):
    """A model that cannot be loaded or answered badly; one line for the user. `code`,
    when set, is the refusal's machine code (else the caller's own, `bad_model`)."""

    def __init__(self, text: str, code: str | None = None) -> None:
        super().__init__(text)
        if code is not None:
            self.code = code


OUTPUTS_KEY = "rolle.outputs"  # a model's metadata: what its output columns are
STEERING = ("steering",)
STEERING_THROTTLE = ("steering", "throttle")
BAD_OUTPUTS = "bad_model_outputs"  # rolle.car.codes.BAD_MODEL_OUTPUTS


def named_outputs(metadata: dict[str, str]) -> tuple[str, ...] | None:
    """`rolle.outputs` as a list ("steering,throttle") or as JSON (["steering", "throttle"])."""
    text = metadata.get(OUTPUTS_KEY)
    if not text:
        return None
    try:
        names = json.loads(text)
    except ValueError:
        names = text.split(",")
    if not isinstance(names, list):
        return None
    return tuple(str(n).strip() for n in names)


def output_layout(width, metadata: dict[str, str], name: str = "the model") -> tuple[str, ...]:
    """What a model's one output means, from its width (values per frame) and metadata:
    ("steering",) for [N, 1] (with no `rolle.outputs`, or "steering"), ("steering",
    "throttle") for [N, 2] named so. ModelError (code bad_model_outputs) for any other."""
    names = named_outputs(metadata)
    if width == 1 and names in (None, STEERING):
        return STEERING
    if width == 2 and names == STEERING_THROTTLE:
        return STEERING_THROTTLE
    said = "no rolle.outputs" if names is None else f"rolle.outputs {','.join(names)!r}"
    raise ModelError(
        f"{name} answers {width} values per frame with {said}: expected [N,1] (steering) "
        'or [N,2] with metadata rolle.outputs = "steering,throttle"',
        code=BAD_OUTPUTS,
    )


def _session(path: Path, threads: int) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    if threads > 1:
        # Idle workers sleep instead of spinning: beside frame decoders or the car's own
        # threads, a spinning worker takes the core they need.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.log_severity_level = 3  # onnxruntime's warnings would drown the daemon's own log
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime's exceptions share no useful base class
        if type(exc).__name__ in ("InvalidProtobuf", "NoSuchFile"):
            raise ModelError(f"{path.name} is not a valid ONNX file") from None
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        first = first.split("failed:", 1)[-1].strip()[:200]  # drop onnxruntime's path preamble
        raise ModelError(f"{path.name} does not load in onnxruntime: {first}") from None


def _dims(shape) -> list:
    return [d if isinstance(d, int) else "N" for d in shape]


def _shape_text(shape) -> str:
    return "[" + ",".join(str(d) for d in _dims(shape)) + "]"


def check_file(p: Path) -> None:
    """The checks no process needs to be started for: the file is there and not empty."""
    if not p.is_file():
        raise ModelError(f"model file {p} does not exist")
    if p.stat().st_size == 0:
        raise ModelError(f"{p.name} is not a valid ONNX file (it is empty)")


class SteeringModel:
    """One loaded model. `predict` takes one preprocessed frame and returns steering in
    [-1, 1]; `predict_both` returns (steering, throttle), throttle None for a steering-only
    model. `outputs` names the model's columns (`output_layout`)."""

    def __init__(self, path: str | os.PathLike, threads: int = 1) -> None:
        p = Path(path)
        check_file(p)
        if threads < 1:
            raise ValueError("threads must be at least 1")
        self.path = p
        self.name = p.name
        self.threads = threads
        self._session = _session(p, threads)
        meta = self._session.get_modelmeta()
        self.metadata: dict[str, str] = dict(meta.custom_metadata_map or {})
        self._check_signature()
        self.trained_preprocess = trained_preprocess(self.metadata)

    def _check_signature(self) -> None:
        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        if len(inputs) != 1:
            raise ModelError(f"{self.name} has {len(inputs)} inputs, expected 1")
        if len(outputs) != 1:
            raise ModelError(
                f"{self.name} has {len(outputs)} outputs: expected one, [N,1] (steering) "
                'or [N,2] with metadata rolle.outputs = "steering,throttle"',
                code=BAD_OUTPUTS,
            )
        inp, out = inputs[0], outputs[0]
        if inp.type != "tensor(float)":
            raise ModelError(f"{self.name} input type is {inp.type}, expected tensor(float)")
        shape = _dims(inp.shape)
        if len(shape) != 4 or shape[0] not in ("N", 1) or tuple(shape[1:]) != INPUT_SHAPE:
            raise ModelError(
                f"model input shape is {_shape_text(inp.shape)}, expected [N,3,66,200]"
            )
        oshape = _dims(out.shape)
        if len(oshape) != 2 or oshape[0] not in ("N", 1) or oshape[1] not in (1, 2, "N"):
            raise ModelError(
                f"model output shape is {_shape_text(out.shape)}, expected [N,1] or [N,2]",
                code=BAD_OUTPUTS,
            )
        # A width onnxruntime cannot tell ("N") is taken at its name's word, and checked
        # against what the model answers (`_run`).
        width = (
            oshape[1]
            if isinstance(oshape[1], int)
            else len(named_outputs(self.metadata) or STEERING)
        )
        self.outputs = output_layout(width, self.metadata, self.name)
        self._input = inp.name
        self._output = out.name
        self.dynamic_batch = shape[0] == "N"

    @property
    def predicts_throttle(self) -> bool:
        return self.outputs == STEERING_THROTTLE

    def _run(self, batch: np.ndarray) -> np.ndarray:
        """[N, columns] as the model answered them (not yet checked for NaN)."""
        try:
            (y,) = self._session.run([self._output], {self._input: batch})
        except Exception as exc:  # a model that fails at run time is a model failure
            raise ModelError(f"{self.name} failed to run: {str(exc).splitlines()[0]}") from None
        y = np.asarray(y, dtype=np.float32).reshape(len(batch), -1)
        if y.shape[1] != len(self.outputs):
            raise ModelError(
                f"{self.name} answered {y.shape[1]} values per frame, expected "
                f"{len(self.outputs)} ({','.join(self.outputs)})",
                code=BAD_OUTPUTS,
            )
        return y

    def predict_both_batch(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """float32 [N, 3, 66, 200] -> (steering [N], throttle [N] or None), each in [-1, 1];
        NaN or infinity in either raises ModelError."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        if x.ndim != 4 or x.shape[1:] != INPUT_SHAPE:
            raise ValueError(f"expected a [N, 3, 66, 200] batch, got shape {list(x.shape)}")
        if len(x) == 0:
            empty = np.zeros(0, np.float32)
            return empty, (empty.copy() if self.predicts_throttle else None)
        if self.dynamic_batch:
            y = self._run(x)
        else:
            y = np.concatenate([self._run(x[i : i + 1]) for i in range(len(x))])
        for column, what in enumerate(self.outputs):
            bad = y[:, column][~np.isfinite(y[:, column])]
            if len(bad):
                raise ModelError(f"{self.name} answered {bad[0]} {what}, not a finite number")
        y = np.clip(y, -1.0, 1.0)
        return y[:, 0], (y[:, 1] if self.predicts_throttle else None)

    def predict_batch(self, x: np.ndarray) -> np.ndarray:
        """float32 [N, 3, 66, 200] -> steering [N] in [-1, 1]; NaN or infinity raises ModelError."""
        return self.predict_both_batch(x)[0]

    def predict_both(self, x_chw: np.ndarray) -> tuple[float, float | None]:
        """One preprocessed frame, float32 [3, 66, 200] (or [1, 3, 66, 200]) -> (steering,
        throttle or None)."""
        x = np.asarray(x_chw, dtype=np.float32)
        if x.shape == INPUT_SHAPE:
            x = x[None]
        steer, thr = self.predict_both_batch(x)
        return float(steer[0]), (None if thr is None else float(thr[0]))

    def predict(self, x_chw: np.ndarray) -> float:
        """One preprocessed frame, float32 [3, 66, 200] (or [1, 3, 66, 200]) -> steering."""
        return self.predict_both(x_chw)[0]

    def __repr__(self) -> str:
        return f"SteeringModel({str(self.path)!r}, threads={self.threads})"


def validate_model(path: str | os.PathLike, threads: int = 1) -> SteeringModel:
    """Load a model and prove it can drive: shapes fit, and the all-zero input and the
    camera-like frames of `rolle.pipeline.validation_frames` each give finite steering."""
    from rolle.pipeline.validation_frames import camera_like

    model = SteeringModel(path, threads=threads)
    crop = model.trained_preprocess or PreprocessConfig()
    inputs = [("blank", np.zeros(INPUT_SHAPE, np.float32))]
    inputs += [(label, preprocess(frame, crop)) for label, frame in camera_like()]
    for label, x in inputs:
        for what, y in zip(model.outputs, model._run(x[None])[0], strict=True):
            if not math.isfinite(y):
                raise ModelError(f"{model.name} answers {y} {what} for a {label} frame")
    return model


def trained_preprocess(metadata: dict[str, str]) -> PreprocessConfig | None:
    """The crop a model was trained with, from its metadata (written by `rolle train`), if any."""
    try:
        top = float(metadata["rolle.preprocess.crop_top"])
        bottom = float(metadata.get("rolle.preprocess.crop_bottom", "0"))
        cfg = PreprocessConfig(crop_top=top, crop_bottom=bottom)
        cfg.validate()
    except (KeyError, ValueError):
        return None
    return cfg


def autopilot_steering(
    model: SteeringModel, upright_bgr: np.ndarray, preprocess_cfg: PreprocessConfig
) -> float:
    """The autopilot's one step, shared by the daemon and `rolle eval`: frame -> steering.

    A model that records its training crop is driven with that crop, whatever the
    config says: its input must look like what it learned from.
    """
    return autopilot_prediction(model, upright_bgr, preprocess_cfg)[0]


def autopilot_prediction(
    model: SteeringModel, upright_bgr: np.ndarray, preprocess_cfg: PreprocessConfig
) -> tuple[float, float | None]:
    """`autopilot_steering`, with the model's throttle (None for a steering-only model)."""
    cfg = getattr(model, "trained_preprocess", None) or preprocess_cfg
    x = preprocess(upright_bgr, cfg)
    if not hasattr(model, "predict_both"):  # any steering model: `predict` alone
        return model.predict(x), None
    return model.predict_both(x)


# -- validation in a separate, killable process --

# Importing numpy and onnxruntime takes a few seconds on a Pi 3: that is not the model's
# time, so the validator's own clock starts after its imports, and the parent allows this
# much on top of the model's time before it kills the process.
STARTUP_S = 30.0
_VALIDATOR = """\
import resource, sys
path, memory_mb, timeout_s, cpu_s, threads = sys.argv[1:6]
cpu = int(cpu_s)
hard = resource.getrlimit(resource.RLIMIT_CPU)[1]
if hard != resource.RLIM_INFINITY:
    cpu = min(cpu, hard - 1)
resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 1))
try:  # if memory runs short all the same, the kernel takes this process, not the daemon
    with open("/proc/self/oom_score_adj", "w") as f:
        f.write("1000")
except OSError:
    pass
from rolle.pipeline.model import _validate_here
_validate_here(path, int(memory_mb), float(timeout_s), int(threads))
"""
_MEMORY_WORDS = ("bad_alloc", "failed to allocate", "cannot allocate memory", "memoryerror")
_TIMEOUT_SIGNALS = (signal.SIGALRM, signal.SIGXCPU, signal.SIGKILL)


def _address_space_mb(field: str = "VmSize") -> int | None:
    """This process's address space (VmSize, or its peak VmPeak) in MB, from /proc."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) // 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def limit_address_space(memory_mb: int) -> int:
    """Let this process map at most `memory_mb` MB more than it holds now (RLIMIT_AS);
    an outer limit (a container, ulimit -v) stays. Returns the address space held now, MB."""
    import resource

    base_mb = _address_space_mb() or 0
    limit = (base_mb + memory_mb) << 20
    _soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    return base_mb


def validation_report(
    path: str, base_mb: int, timeout_s: float, threads: int
) -> tuple[dict, SteeringModel | None]:
    """Validate in this process, which ends (SIGALRM) if it takes over `timeout_s` by the
    clock: the report (the validator's JSON) and the model, or None if it failed."""
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    started = time.perf_counter()
    model = None
    try:
        model = validate_model(path, threads=threads)
        result = {
            "ok": True,
            "name": model.name,
            "dynamic_batch": model.dynamic_batch,
            "outputs": list(model.outputs),
            "metadata": model.metadata,
        }
    except Exception as exc:  # ModelError, MemoryError, whatever else onnxruntime raises
        result = {"ok": False, **failure(exc)}
    signal.setitimer(signal.ITIMER_REAL, 0)
    result["seconds"] = round(time.perf_counter() - started, 3)
    peak = _address_space_mb("VmPeak")
    result["model_mb"] = None if peak is None else max(0, peak - base_mb)
    return result, model


def failure(exc: BaseException) -> dict:
    """An exception as the validator and the sandbox report it: its first line, and
    whether it reads like memory running out."""
    if isinstance(exc, MemoryError):
        return {"memory": True, "error": "out of memory"}
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    out = {"memory": any(w in text.lower() for w in _MEMORY_WORDS), "error": text[:300]}
    code = getattr(exc, "code", None)
    if isinstance(code, str):
        out["code"] = code
    return out


def _validate_here(path: str, memory_mb: int, timeout_s: float, threads: int) -> None:
    """The validator process, its imports done: the model gets `memory_mb` of address space
    on top of what the process already holds, and `timeout_s` of wall clock (SIGALRM's
    default action ends the process). One JSON line on stdout."""
    base_mb = limit_address_space(memory_mb)
    result, _model = validation_report(path, base_mb, timeout_s, threads)
    sys.stdout.write(json.dumps(result) + "\n")
    sys.stdout.flush()


def validator_command(
    path: str | os.PathLike, memory_mb: int, timeout_s: float, threads: int = 1
) -> tuple[list[str], dict[str, str]]:
    """The validator process's argv and environment (for a sync or an asyncio subprocess)."""
    cpu_s = math.ceil(timeout_s + STARTUP_S)
    argv = [sys.executable, "-c", _VALIDATOR, str(path), str(int(memory_mb))]
    argv += [repr(float(timeout_s)), str(cpu_s), str(int(threads))]
    return argv, child_environment(threads)


def child_environment(threads: int) -> dict[str, str]:
    """The environment of a process that runs a model (the validator, the sandbox)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NOTIFY_", "WATCHDOG_"))}
    package_root = str(Path(__file__).resolve().parents[2])  # rolle importable from a checkout too
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [package_root, env.get("PYTHONPATH")]))
    env["MALLOC_ARENA_MAX"] = "2"  # glibc's per-thread arenas would eat the address space
    env["OMP_NUM_THREADS"] = env["OPENBLAS_NUM_THREADS"] = str(int(threads))
    return env


def validation_verdict(
    path: str | os.PathLike,
    returncode: int | None,
    stdout: str,
    stderr: str,
    *,
    memory_mb: int,
    timeout_s: float,
) -> dict:
    """The validator's answer: its report (a dict) for a model that can drive, else ModelError.

    `returncode` None means the parent's wall clock ran out and it killed the process.
    """
    too_slow = ModelError(
        f"model did not finish one inference within {timeout_s:g} s "
        "(the limit is autopilot.validate_timeout_s)"
    )
    too_big = ModelError(
        f"model used more than {memory_mb} MB while validating "
        "(the limit is autopilot.validate_memory_mb)"
    )
    if returncode is None:
        raise too_slow
    lines = [line for line in stdout.splitlines() if line.startswith("{")]
    if returncode == 0 and lines:
        try:
            report = json.loads(lines[-1])
        except ValueError:
            report = None
        if isinstance(report, dict):
            if report.get("ok"):
                return report
            if report.get("memory"):
                raise too_big
            code = report.get("code") if isinstance(report.get("code"), str) else None
            raise ModelError(str(report.get("error") or "the model failed validation"), code)
    if returncode < 0:
        if -returncode in _TIMEOUT_SIGNALS:
            raise too_slow
        name = signal.Signals(-returncode).name if -returncode in signal.valid_signals() else ""
        raise ModelError(
            f"{Path(path).name} crashed onnxruntime while validating ({name or -returncode}); "
            f"it may need more than {memory_mb} MB"
        )
    last = (stderr.strip().splitlines() or [f"exit status {returncode}"])[-1]
    if any(w in last.lower() for w in _MEMORY_WORDS):
        raise too_big
    raise ModelError(f"the model validator failed: {last[:200]}")


def validate_isolated(
    path: str | os.PathLike, *, memory_mb: int = 256, timeout_s: float = 10.0, threads: int = 1
) -> dict:
    """Prove a model can drive without touching this process: load it and run one blank
    frame in a child process, where the model gets `memory_mb` of address space beyond the
    child's own imports and `timeout_s` of time, and the child is killed when either runs
    out. Returns the child's report (`name`, `metadata`, `seconds`, `model_mb`); raises
    ModelError with one line ("model used more than 256 MB while validating", ...).
    """
    p = Path(path)
    check_file(p)
    argv, env = validator_command(p, memory_mb, timeout_s, threads)
    try:
        done = subprocess.run(
            argv,
            env=env,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            errors="replace",
            timeout=timeout_s + STARTUP_S,
        )
    except subprocess.TimeoutExpired:  # run() has killed and reaped it
        returncode, out, err = None, "", ""
    else:
        returncode, out, err = done.returncode, done.stdout, done.stderr
    return validation_verdict(p, returncode, out, err, memory_mb=memory_mb, timeout_s=timeout_s)
