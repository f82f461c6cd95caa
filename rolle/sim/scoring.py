"""One scored drive: a closed loop in simulated time, scored as NVIDIA scored PilotNet.

The driver's steering goes through the actuators, the PCA9685 driver and the fake
bus's registers to the simulated car, as on the real car, after the car's latency
chain (see loop.py); a model drives at the configured autonomous throttle, the expert
at the speed its grip-aware profile allows, up to that throttle. When the car's centre
leaves the path it is put back (an intervention, 6 s each in the autonomy score).
Same seed, same output. `rolle eval` (evaluate.py) and the suite (suite.py) use it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from rolle.config import Config
from rolle.hw.camera import Capture
from rolle.hw.wiring import emulated_actuators
from rolle.pipeline.preprocess import crop_rows
from rolle.sim.expert import PurePursuit, SpeedProfile
from rolle.sim.loop import Chain, ClosedLoop, LoopStats
from rolle.sim.simulator import Simulator
from rolle.sim.track import Track

SECONDS_PER_INTERVENTION = 6.0  # NVIDIA's PilotNet paper


@dataclass
class Result:
    track: str
    driver: str
    seconds: float
    distance_m: float
    laps: int
    interventions: int
    autonomy: float
    mean_abs_cte_m: float
    max_lateral_accel_m_s2: float = 0.0
    lap_times_s: list[float] = field(default_factory=list)
    best_lap_s: float | None = None
    wrong_way_s: float = 0.0  # seconds the car went against the track (laps.py)
    mean_speed_m_s: float = 0.0  # the car's speed, sampled at every frame
    max_speed_m_s: float = 0.0

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def of(cls, sim: Simulator, stats: LoopStats, driver: str, seconds: float) -> Result:
        """The score of a drive of `seconds` that has ended: the simulator's counters and
        the closed loop's statistics (rolle.gym scores its episodes with this too)."""
        laps = [round(t, 3) for t in sim.laps_timer.times]
        return cls(
            track=sim.track.name,
            driver=driver,
            seconds=round(seconds, 3),
            distance_m=round(sim.distance_m, 3),
            laps=sim.laps,
            interventions=sim.interventions,
            autonomy=round(autonomy(sim.interventions, seconds), 2),
            mean_abs_cte_m=round(stats.mean_abs_cte, 4),
            max_lateral_accel_m_s2=round(stats.max_lateral_accel, 3),
            lap_times_s=laps,
            best_lap_s=min(laps) if laps else None,
            wrong_way_s=round(sim.laps_timer.wrong_way_s, 3),
            mean_speed_m_s=round(stats.mean_speed, 3),
            max_speed_m_s=round(stats.max_speed, 3),
        )


def autonomy(interventions: int, elapsed_s: float) -> float:
    if elapsed_s <= 0:
        return 0.0
    return max(0.0, 100.0 * (1.0 - interventions * SECONDS_PER_INTERVENTION / elapsed_s))


class ExpertDriver:
    """Pure pursuit on the true centreline, with a speed profile that respects grip (or
    the configured throttle all the way, with `speed_profile=False`). It needs no
    camera, so nothing is rendered; it decides on the car's state at the frame's time."""

    name = "expert"
    needs_frames = False

    def __init__(self, sim: Simulator, cfg: Config, speed_profile: bool = True) -> None:
        self.sim = sim
        self.pursuit = PurePursuit(sim.track, sim.car.p)
        self.throttle = cfg.autopilot.throttle
        self.profile = (
            SpeedProfile(sim.track, sim.car.p, cfg.autopilot.throttle, cfg.throttle.max_forward)
            if speed_profile and cfg.autopilot.throttle > 0
            else None
        )
        # How long its command takes to act: the sensing delay, the chain, half a PWM period.
        self.ahead_s = sim.sensor.sensing_delay() + Chain.from_config(cfg).after_arrival() + 0.01

    def decide(self, frame=None) -> tuple[float, float]:
        car = self.sim.car.s
        steer = self.pursuit.steering(car)
        thr = self.throttle if self.profile is None else self.profile.throttle(car, self.ahead_s)
        return steer, thr


class ModelDriver:
    """An ONNX steering model on the camera frames: the daemon's own autopilot step. A
    model that predicts throttle drives with its own, under the cap (`[autopilot]
    throttle`) and rise rate the car applies (rolle.car.throttle); NaN is a ModelError."""

    needs_frames = True

    def __init__(self, path: str, cfg: Config) -> None:
        from rolle.pipeline.model import SteeringModel  # onnxruntime only when a model drives

        self.name = Path(path).name
        self.model = SteeringModel(path, threads=cfg.autopilot.threads)
        # The crop the model was trained with, as the daemon's autopilot uses it.
        self.crop = getattr(self.model, "trained_preprocess", None) or cfg.preprocess
        self.throttle = cfg.autopilot.throttle
        self.rise_per_s = cfg.autopilot.throttle_rise_per_s
        self.dt = 1.0 / cfg.camera.fps
        self.driven = 0.0  # the throttle the model last drove with

    def decide(self, frame) -> tuple[float, float]:
        from rolle.car.throttle import ThrottleFault, model_throttle
        from rolle.pipeline.model import ModelError, autopilot_prediction

        steer, predicted = autopilot_prediction(self.model, frame.image, self.crop)
        if predicted is None:
            return steer, self.throttle
        try:
            self.driven = model_throttle(
                predicted,
                previous=self.driven,
                dt_s=self.dt,
                cap=self.throttle,
                rise_per_s=self.rise_per_s,
            )
        except ThrottleFault as exc:
            raise ModelError(f"{self.name}: {exc}") from None
        return steer, self.driven


def evaluate(
    cfg: Config,
    track: str | Track,
    seconds: float,
    seed: int = 0,
    model: str | None = None,
    *,
    speed_profile: bool = True,
) -> Result:
    """Drive `seconds` of simulated time with the expert (model None) or an ONNX model."""
    bus, steering, throttle = emulated_actuators(cfg)
    sim = Simulator(cfg, bus, track, seed=seed, realtime=False, reset_off_path=True)
    if model is None:
        driver = ExpertDriver(sim, cfg, speed_profile)
    else:
        driver = ModelDriver(model, cfg)
    capture = None
    if driver.needs_frames:
        # Only the rows the crop keeps are rendered: the same pixels as in a full frame.
        p = driver.crop
        sim.camera.rows = crop_rows(sim.camera_model.height, p.crop_top, p.crop_bottom)
        capture = Capture(sim.camera, cfg.camera.rotation)
        capture.open()
    frames = max(1, round(seconds * cfg.camera.fps))
    loop = ClosedLoop(cfg, sim, steering, throttle, capture)
    stats = loop.run(frames, driver.decide, lambda *_: None)
    return Result.of(sim, stats, driver.name, stats.seconds)
