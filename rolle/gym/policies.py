"""Policies for TrackEnv: the simulator's expert, and ONNX models such as `rolle train`'s.

A policy is called with one observation and returns one action, float32 [steering,
throttle]. `predict(obs, state, episode_start, deterministic)` answers as Stable-Baselines3
policies do, (actions, None), so imitation libraries (behaviour cloning, DAgger, GAIL)
can take either as their expert.

    expert = expert_policy(env)       # privileged: it reads the env's car, not the observation
    pilot = onnx_policy("models/pilotnet.onnx", env)
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from rolle.car.throttle import ThrottleFault, model_throttle
from rolle.gym.env import TrackEnv
from rolle.pipeline.model import (
    STEERING_THROTTLE,
    ModelError,
    check_file,
    named_outputs,
    trained_preprocess,
)
from rolle.pipeline.preprocess import INPUT_SHAPE, preprocess
from rolle.sim.scoring import ExpertDriver

KNOWN_OUTPUTS = STEERING_THROTTLE  # a model's metadata OUTPUTS_KEY, e.g. "steering,throttle"


class _Policy:
    def __call__(self, obs) -> np.ndarray:  # pragma: no cover - every policy has its own
        raise NotImplementedError

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        """Stable-Baselines3's signature: one observation, or a batch of them."""
        single = np.asarray(obs).shape == self._obs_shape
        if single:
            return self(obs), state
        return np.stack([self(o) for o in obs]), state


class ExpertPolicy(_Policy):
    """`rolle eval --expert` as a policy: pure pursuit on the true centreline with the
    grip-aware speed profile, up to `[autopilot] throttle` (see rolle.sim.scoring). It
    reads the state of `env`'s car, whatever the observation, so one expert serves one
    environment (make one per environment of a vector)."""

    name = "expert"

    def __init__(self, env, speed_profile: bool = True) -> None:
        self.env: TrackEnv = env.unwrapped
        self.speed_profile = speed_profile
        self._obs_shape = self.env.observation_space.shape
        self._driver: ExpertDriver | None = None
        self._episode = -1

    def __call__(self, obs=None) -> np.ndarray:
        env = self.env
        if env.sim is None:
            raise RuntimeError("reset() the environment before asking its expert")
        if self._driver is None or self._driver.sim is not env.sim:
            self._driver = ExpertDriver(env.sim, env.config, self.speed_profile)
        elif self._episode != env.episode:
            self._driver.pursuit.reset()
            if self._driver.profile is not None:
                self._driver.profile.reset()
        self._episode = env.episode
        return np.array(self._driver.decide(), np.float32)


def expert_policy(env, speed_profile: bool = True) -> ExpertPolicy:
    """The simulator's expert driving `env` (a TrackEnv, wrapped or not)."""
    return ExpertPolicy(env, speed_profile)


class OnnxPolicy(_Policy):
    """An ONNX model as a policy.

    - A PilotNet (input [N, 3, 66, 200], the car's model input): on "pilotnet"
      observations as they are, on "camera" observations preprocessed exactly as the car
      does it, with the crop the model was trained with (its metadata) or the config's.
    - Any other model whose input is the observation's shape (say, a state policy
      exported from Stable-Baselines3): the observation as float32.

    Outputs: one [N, 1] output is steering, and the throttle is the constant `throttle`
    (default `[autopilot] throttle`, as `rolle eval` drives a model). Two columns (one
    [N, 2] output, or two [N, 1] outputs) are steering and throttle when the model's
    metadata `rolle.outputs` (or its output names) says so; the throttle is then the
    model's under the car's one rule (rolle.car.throttle: clipped to [0, `throttle`],
    rising at most `[autopilot] throttle_rise_per_s` from the last frame's, from 0 at
    each reset). A NaN or an infinity raises ModelError: it is never clipped.
    """

    def __init__(
        self, path: str | os.PathLike, env, throttle: float | None = None, threads: int = 1
    ) -> None:
        self.env: TrackEnv = env.unwrapped
        p = Path(path)
        check_file(p)
        self.name = p.name
        self._session = _session(p, threads)
        meta = self._session.get_modelmeta()
        self.metadata: dict[str, str] = dict(meta.custom_metadata_map or {})
        self.crop = trained_preprocess(self.metadata) or self.env.config.preprocess
        self._obs_shape = self.env.observation_space.shape
        self._input, self._pilotnet = self._check_input()
        self.outputs, self._columns = self._check_outputs()
        cap = self.env.config.autopilot.throttle if throttle is None else float(throttle)
        if not -1.0 <= cap <= 1.0:
            raise ValueError(f"throttle {cap:g} is outside [-1, 1]")
        self.throttle = cap
        self.rise_per_s = self.env.config.autopilot.throttle_rise_per_s
        self.driven = 0.0  # the throttle the model last drove with, as the car keeps it
        self._episode = -1

    def _check_input(self) -> tuple[str, bool]:
        inputs = self._session.get_inputs()
        if len(inputs) != 1:
            raise ModelError(f"{self.name} has {len(inputs)} inputs, expected 1")
        shape = tuple(d if isinstance(d, int) else None for d in inputs[0].shape)
        obs = self.env.observation
        if shape[1:] == INPUT_SHAPE:
            if obs == "state":
                raise ValueError(
                    f"{self.name} is a PilotNet (input [N,3,66,200]): it needs "
                    'observation="camera" or "pilotnet", not "state"'
                )
            return inputs[0].name, True
        if shape[1:] == tuple(self._obs_shape):
            return inputs[0].name, False
        raise ModelError(
            f"{self.name} takes input {list(shape)}: expected [N,3,66,200] (a PilotNet) "
            f"or [N,{','.join(str(d) for d in self._obs_shape)}] (this observation)"
        )

    def _check_outputs(self) -> tuple[tuple[str, ...], int]:
        outs = self._session.get_outputs()
        columns = sum(_width(o.shape) or 0 for o in outs)
        names = named_outputs(self.metadata) or tuple(o.name for o in outs)
        if columns == 1:
            return ("steering",), 1
        if columns == 2 and tuple(names) == KNOWN_OUTPUTS:
            return KNOWN_OUTPUTS, 2
        raise ModelError(
            f"{self.name} answers {columns} values per frame named {list(names)}: expected "
            'one (steering), or two named ["steering", "throttle"] in its metadata "rolle.outputs"'
        )

    def model_input(self, obs) -> np.ndarray:
        """The batch of one the model takes for this observation."""
        x = np.asarray(obs)
        if self._pilotnet and self.env.observation == "camera":
            x = preprocess(cv2.cvtColor(x, cv2.COLOR_RGB2BGR), self.crop)
        return np.ascontiguousarray(x, dtype=np.float32)[None]

    def __call__(self, obs) -> np.ndarray:
        try:
            ys = self._session.run(None, {self._input: self.model_input(obs)})
        except Exception as exc:  # onnxruntime's errors share no useful base class
            raise ModelError(f"{self.name} failed to run: {str(exc).splitlines()[0]}") from None
        y = np.concatenate([np.asarray(v, np.float64).reshape(1, -1) for v in ys], axis=1)[0]
        for name, v in zip(self.outputs, y, strict=False):
            if not np.isfinite(v):
                raise ModelError(f"{self.name} answered {v} {name}, not a finite number")
        steer = float(np.clip(y[0], -1.0, 1.0))
        if self._columns == 1:
            return np.array([steer, self.throttle], np.float32)
        if self._episode != self.env.episode:
            self._episode, self.driven = self.env.episode, 0.0
        try:
            self.driven = model_throttle(
                float(y[1]),
                previous=self.driven,
                dt_s=self.env.dt,
                cap=self.throttle,
                rise_per_s=self.rise_per_s,
            )
        except ThrottleFault as exc:
            raise ModelError(f"{self.name}: {exc}") from None
        return np.array([steer, self.driven], np.float32)


def onnx_policy(path: str | os.PathLike, env, throttle: float | None = None) -> OnnxPolicy:
    """An ONNX model driving `env`; see OnnxPolicy."""
    return OnnxPolicy(path, env, throttle)


def _session(path: Path, threads: int) -> ort.InferenceSession:
    """One onnxruntime session on one thread, as `rolle eval` runs a model."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # InvalidProtobuf, NoSuchFile, ...
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise ModelError(f"{path.name} does not load in onnxruntime: {first}") from None


def _width(shape) -> int | None:
    """Values per frame of an output shaped [N] or [N, k]."""
    if len(shape) == 1:
        return 1
    if len(shape) == 2 and isinstance(shape[1], int):
        return shape[1]
    return None
