"""`RollE/Track-v0`: the simulator as a Gymnasium environment.

The same simulator, car and camera as `rolle eval`: an action is written through the
actuators (rolle.hw.actuators) into the emulated PCA9685's registers, and the car acts
on the pulses the chip puts out, after the car's latency chain (rolle.sim.loop). One
step is one camera frame (1 / camera.fps of simulated time, 31.25 ms at 32 fps).

    env = TrackEnv("oval", observation="state")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step([0.0, 0.3])  # [steering, throttle]

docs/gym.md describes the spaces, the reward and every option.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import gymnasium as gym
import numpy as np

from rolle import config as configs
from rolle.config import Config
from rolle.hw.camera import Capture
from rolle.hw.wiring import emulated_actuators
from rolle.pipeline.preprocess import INPUT_SHAPE, crop_rows, preprocess
from rolle.sim.loop import ClosedLoop
from rolle.sim.simulator import Simulator
from rolle.sim.track import DEFAULT_TRACK, Track, load_track

OBSERVATIONS = ("camera", "pilotnet", "state")
ON_LEAVE = ("terminate", "intervene")
STATE_FIELDS = (
    "speed_m_s",  # along the car's heading; negative when reversing
    "yaw_rate_rad_s",  # counter-clockwise
    "cte_m",  # the car's centre from the centreline, positive to its left
    "heading_error_rad",  # the car's heading minus the path's, in [-pi, pi)
    "lap_fraction",  # where the car is along the track from the start line, 0..1
    "steering",  # the front wheels' angle as a command, -1 full left .. +1 full right
    "curvature_0_5m",  # the path's curvature 0.5 m ahead (1/m, positive to the left)
    "curvature_1m",  # and 1 m ahead
)
AHEAD_M = (0.5, 1.0)
MAX_OFF_PATH_M = 2.0  # the simulator puts a car back 2.5 m past the edge whatever happens
BELOW_ONE = float(np.nextafter(np.float32(1), np.float32(0)))  # lap_fraction stays in [0, 1)
TRACE_MAX = 20000  # centre positions kept for the top view (10 minutes at 32 fps)
RENDER_SCALE = 2  # the top view: the page's map (at most 320 px), twice the size


class TrackEnv(gym.Env):
    """One simulated RollE car on one track. See docs/gym.md for the spaces and options."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 32}

    def __init__(
        self,
        track: str | Path | Track | None = None,
        *,
        observation: str = "camera",
        world_seed: int | None = 0,
        randomize: bool | None = None,
        latency: bool | None = None,
        latency_s: float | None = None,
        friction: float | None = None,
        max_seconds: float = 60.0,
        on_leave: str = "terminate",
        off_path_m: float = 0.0,
        leave_penalty: float = 1.0,
        random_start: bool = False,
        config: Config | str | Path | None = None,
        sim: dict | None = None,
        render_mode: str | None = None,
    ) -> None:
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation {observation!r} is not one of {', '.join(OBSERVATIONS)}")
        if on_leave not in ON_LEAVE:
            raise ValueError(f"on_leave {on_leave!r} is not one of {', '.join(ON_LEAVE)}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode {render_mode!r} is not supported: use 'rgb_array' or None"
            )
        _finite("max_seconds", max_seconds, low=1e-3)
        _finite("off_path_m", off_path_m, low=0.0, high=MAX_OFF_PATH_M)
        _finite("leave_penalty", leave_penalty, low=0.0)
        if world_seed is not None and (
            isinstance(world_seed, bool) or not isinstance(world_seed, int)
        ):
            raise ValueError(f"world_seed must be a whole number or None, got {world_seed!r}")
        self.track = load_track(track if track is not None else DEFAULT_TRACK)
        self.config = _config(config, sim, randomize, latency, latency_s, friction)
        self.observation = observation
        self.world_seed = world_seed
        self.on_leave = on_leave
        self.off_path_m = float(off_path_m)
        self.leave_penalty = float(leave_penalty)
        self.random_start = bool(random_start)
        self.render_mode = render_mode
        cam = self.config.camera
        self.dt = 1.0 / cam.fps
        self.frames = max(1, round(max_seconds * cam.fps))
        self.max_seconds = self.frames * self.dt
        self.metadata = {**self.metadata, "render_fps": cam.fps}
        self.crop = self.config.preprocess
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = self._space()
        self.sim: Simulator | None = None
        self.episode = 0  # counts resets: policies that keep state per drive read it
        self._capture: Capture | None = None
        self._loop: ClosedLoop | None = None
        self._ahead = [max(1, round(d / self.track.ds)) for d in AHEAD_M]
        self._curvature = self.track.curvature.tolist()
        self._hint: int | None = None
        self._trace: list[list[tuple[float, float]]] = []
        self._background: np.ndarray | None = None

    # -- spaces --

    def _space(self) -> gym.spaces.Box:
        if self.observation == "state":
            return gym.spaces.Box(*self._state_bounds(), dtype=np.float32)
        if self.observation == "pilotnet":
            return gym.spaces.Box(0.0, 255.0, INPUT_SHAPE, np.float32)
        w, h = self.config.camera.width, self.config.camera.height
        if self.config.camera.rotation in (90, 270):
            w, h = h, w  # upright frames of a camera on its side are portrait
        return gym.spaces.Box(0, 255, (h, w, 3), np.uint8)

    def _state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Limits no drive can reach: faster than twice the top speed, further than the
        world's edge (where the simulator puts the car back), more curved than the track."""
        s = self.config.sim
        k = float(np.max(np.abs(self.track.curvature)))
        high = [2 * s.top_speed_m_s + 1, 50.0, self.track.width / 2 + 3.0, math.pi, 1.0, 2.0, k, k]
        high = np.array(high, np.float32)
        low = -high
        low[4] = 0.0  # lap_fraction
        return low, high

    # -- the Gymnasium API --

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new drive: the car at rest on the start line (or, with random_start, at a
        random point of the centreline), simulated time 0. `options` may set
        "start_index" (a centreline point, 0 the start line) and "sensor_seed" (the camera
        noise's seed; by default drawn from the environment's random generator)."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"start_index", "sensor_seed"}
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {sorted(unknown)}: use start_index, sensor_seed"
            )
        rng = self.np_random
        world = self.world_seed if self.world_seed is not None else int(rng.integers(2**31))
        start = int(rng.integers(self.track.n)) if self.random_start else 0
        sensor_seed = int(rng.integers(2**31))
        start = int(options.get("start_index", start))
        sensor_seed = int(options.get("sensor_seed", sensor_seed))
        if self.sim is None or self.sim.seed != world:
            self._build(world)
        # The drive starts with the pins at centre and neutral, as `rolle eval`'s does.
        self._steering.center()
        self._throttle.neutral()
        self.sim.restart(start, sensor_seed)
        self._loop = ClosedLoop(self.config, self.sim, self._steering, self._throttle)
        self._k = 0
        self._hint = None
        self._trace = [[self.sim.car.centre]]
        self.episode += 1
        self._arrival = self._loop.ready(0.0)
        return self._observe(), self._info(skipped=False)

    def step(self, action):
        if self._loop is None:
            raise RuntimeError("call reset() before step()")
        steer, thr = check_action(action)
        sim, loop = self.sim, self._loop
        skipped = self._arrival is None  # the autopilot was still busy: the car's Pi skips it too
        if not skipped:
            loop.command(self._k * self.dt, self._arrival, steer, thr)
        progress0, interventions0 = sim.progress_m, sim.interventions
        loop.advance((self._k + 1) * self.dt)
        self._k += 1
        put_back = sim.interventions - interventions0
        terminated = (
            self.on_leave == "terminate" and abs(sim.cte) > self.track.width / 2 + self.off_path_m
        )
        reward = sim.progress_m - progress0 - self.leave_penalty * (put_back + terminated)
        truncated = not terminated and self._k >= self.frames
        self._remember(put_back)
        self._arrival = loop.ready(self._k * self.dt)
        return (
            self._observe(),
            float(reward),
            bool(terminated),
            bool(truncated),
            self._info(skipped),
        )

    @property
    def stats(self):
        """The drive's statistics since the reset, as `rolle eval` keeps them
        (rolle.sim.loop.LoopStats: frames, decisions, mean |cte|, max lateral acceleration)."""
        return None if self._loop is None else self._loop.stats

    def render(self) -> np.ndarray | None:
        """The top view (RGB): the lawn, the path, the start line, the car's trace since
        the reset and the car itself. None without render_mode="rgb_array"."""
        if self.render_mode != "rgb_array":
            return None
        if self.sim is None:
            raise RuntimeError("call reset() before render()")
        from rolle.gym.topview import draw

        if self._background is None:
            png = np.frombuffer(self.sim.map_png(), np.uint8)
            small = cv2.imdecode(png, cv2.IMREAD_COLOR)
            self._background = cv2.resize(
                small, None, fx=RENDER_SCALE, fy=RENDER_SCALE, interpolation=cv2.INTER_LINEAR
            )
        m = self.sim.map_transform()
        return draw(self._background, m, RENDER_SCALE, self._trace, self.sim.car)

    def close(self) -> None:
        if self._capture is not None:
            self._capture.close()
            self._capture = None
        if self.sim is not None:
            self._bus.close()
            self.sim = None
        self._loop = None

    # -- the world --

    def _build(self, world_seed: int) -> None:
        """A simulator on a new world (built on the first frame; cached on disk after)."""
        self.close()
        self._bus, self._steering, self._throttle = emulated_actuators(self.config)
        self.sim = Simulator(
            self.config,
            self._bus,
            self.track,
            seed=world_seed,
            realtime=False,
            reset_off_path=self.on_leave == "intervene",
        )
        self._background = None
        if self.observation != "state":
            if self.observation == "pilotnet":
                # Only the rows the crop keeps are rendered, as `rolle eval` does for a model.
                height = self.sim.camera_model.height
                self.sim.camera.rows = crop_rows(height, self.crop.crop_top, self.crop.crop_bottom)
            self._capture = Capture(self.sim.camera, self.config.camera.rotation)
            self._capture.open()

    # -- what the agent sees and is told --

    def _observe(self) -> np.ndarray:
        if self.observation == "state":
            return self._state()
        frame = self._capture.read()
        if self.observation == "pilotnet":
            return preprocess(frame.image, self.crop)
        return cv2.cvtColor(frame.image, cv2.COLOR_BGR2RGB)

    def _state(self) -> np.ndarray:
        sim, track, car = self.sim, self.track, self.sim.car
        cx, cy = car.centre
        i, s, cte = track.locate(cx, cy, self._hint)
        self._hint = i
        heading = math.remainder(car.s.yaw - track.yaw(i), 2 * math.pi)
        k = self._curvature
        n = track.n
        return np.array(
            [
                car.s.speed,
                car.s.yaw_rate,
                sim.cte,
                heading,
                min(s / track.length, BELOW_ONE),
                -car.s.steer / car.p.max_steer_rad,
                k[(i + self._ahead[0]) % n],
                k[(i + self._ahead[1]) % n],
            ],
            np.float32,
        )

    def _info(self, skipped: bool) -> dict:
        sim = self.sim
        return {
            "t": sim.t,
            "cte": sim.cte,
            "speed": sim.car.s.speed,
            "on_path": sim.on_path,
            "progress_m": sim.progress_m,
            "distance_m": sim.distance_m,
            "laps": sim.laps,
            "lap_times_s": list(sim.laps_timer.times),
            "wrong_way": sim.laps_timer.wrong_way,
            "wrong_way_s": sim.laps_timer.wrong_way_s,
            "interventions": sim.interventions,
            "skipped": skipped,
        }

    def _remember(self, put_back: int) -> None:
        """The car's centre for the top view; a put-back starts a new piece of trace."""
        if self.render_mode is None:
            return
        if put_back:
            self._trace.append([])
        if sum(len(p) for p in self._trace) < TRACE_MAX:
            self._trace[-1].append(self.sim.car.centre)


def check_action(action) -> tuple[float, float]:
    """[steering, throttle], each a finite number in [-1, 1]; anything else is a ValueError
    (never clipped: a NaN or a 1.5 is a bug in the agent, and the car must not guess)."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (2,):
        raise ValueError(f"action must be [steering, throttle], got an array of shape {a.shape}")
    steer, thr = float(a[0]), float(a[1])
    for name, v in (("steering", steer), ("throttle", thr)):
        if not math.isfinite(v):
            raise ValueError(f"{name} is {v}: an action must be finite numbers in [-1, 1]")
        if not -1.0 <= v <= 1.0:
            raise ValueError(f"{name} {v:g} is outside [-1, 1]")
    return steer, thr


def _finite(name: str, value, low: float | None = None, high: float | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if low is not None and value < low:
        raise ValueError(f"{name} must be at least {low:g}, got {value:g}")
    if high is not None and value > high:
        raise ValueError(f"{name} must be at most {high:g}, got {value:g}")


def _config(config, sim, randomize, latency, latency_s, friction) -> Config:
    """The config the environment drives with: always the simulator's hardware, with the
    options laid over its [sim] section (each validated as in rolle.toml)."""
    cfg = config if isinstance(config, Config) else configs.load(config)
    overrides = dict(sim or {})
    for key, value in (
        ("randomize", randomize),
        ("latency", latency),
        ("latency_s", latency_s),
        ("friction", friction),
    ):
        if value is not None:
            overrides[key] = value
    return cfg.replace(hw={"backend": "sim"}, camera={"source": "sim"}, sim=overrides)
