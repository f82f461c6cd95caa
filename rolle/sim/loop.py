"""Closed-loop driving in simulated time, frame by frame, with the car's latency chain.

A frame's timestamp is the middle of its exposure. From there to the wheels:

    half the exposure + half the readout    the last row is read      (sensor.py)
    + ISP and copy (`[sim] capture_s`)      the frame reaches the software
    + preprocess and inference               `[sim] pi_model` (bench/pi_budget.py) or a measured figure
    + one I2C block write                    the new pulse is in the PCA9685's registers
    + `[sim] latency_s`                      whatever else you want to add
    then the pin changes at the start of the next PWM period (simulator.py), and the
    servo turns at its rate, past its dead band and the linkage's play (car.py).

The driver's command for a frame is applied, through the actuators and the fake bus,
at the moment it would be on the car. An autopilot still busy with the last frame
skips the next (the daemon's latest-frame mailbox), as a slow Pi would.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from dataclasses import dataclass

from rolle.config import Config
from rolle.hw.actuators import Steering, Throttle
from rolle.hw.camera import Capture, Frame
from rolle.sim.simulator import Simulator

# Preprocessing + PilotNet at one onnxruntime thread, the upper ends of bench/pi_budget.py's
# estimates (measured here on 2 Xeon cores: 0.26 + 0.80 ms, scaled by 4-8x to a Pi 4 core,
# and by sysbench single-core ratios to the other Pis).
INFERENCE_S = {"pi3b+": 0.0182, "pi4": 0.0085, "pi5": 0.0045}
I2C_WRITE_S = 0.0005  # one 4-byte block write (6 bytes with address and register) at 100 kHz


@dataclass(frozen=True)
class Chain:
    """The software's part of the delay, from a frame's arrival to the new pulse."""

    enabled: bool = True
    inference_s: float = INFERENCE_S["pi4"]
    i2c_s: float = I2C_WRITE_S
    extra_s: float = 0.0

    @classmethod
    def from_config(cls, cfg: Config) -> Chain:
        s = cfg.sim
        inference = s.inference_s if s.pi_model == "measured" else INFERENCE_S[s.pi_model]
        return cls(s.latency, inference, I2C_WRITE_S, s.latency_s)

    def after_arrival(self) -> float:
        """From the frame reaching the software to the pulse being written."""
        return self.inference_s + self.i2c_s + self.extra_s if self.enabled else 0.0


@dataclass
class LoopStats:
    frames: int = 0
    decisions: int = 0
    abs_cte_sum: float = 0.0
    max_lateral_accel: float = 0.0
    seconds: float = 0.0
    speed_sum: float = 0.0  # the car's speed at each frame's end, m/s
    max_speed: float = 0.0

    @property
    def mean_abs_cte(self) -> float:
        return self.abs_cte_sum / max(1, self.frames)

    @property
    def mean_speed(self) -> float:
        return self.speed_sum / max(1, self.frames)


Decide = Callable[[Frame | None], tuple[float, float]]


class ClosedLoop:
    """Drives a simulator frame by frame: the driver decides on each frame (or on the
    car's state, when it needs no frame), and its command reaches the car after the chain."""

    def __init__(
        self,
        cfg: Config,
        sim: Simulator,
        steering: Steering,
        throttle: Throttle,
        capture: Capture | None = None,
        skip_busy: bool = True,
    ) -> None:
        self.cfg, self.sim = cfg, sim
        self.steering, self.throttle = steering, throttle
        self.capture = capture
        self.chain = Chain.from_config(cfg)
        self.skip_busy = skip_busy
        self.dt = 1.0 / cfg.camera.fps
        self._pending: collections.deque = collections.deque()  # (time, steering, throttle)
        self._busy_until = -math.inf
        self._sent: tuple[float | None, float | None] = (None, None)
        self.stats = LoopStats()

    def run(
        self, frames: int, decide: Decide, on_frame: Callable[[Frame | None, float, float], None]
    ) -> LoopStats:
        """`frames` frames; on_frame(frame, steering, throttle) sees each frame the driver decided on."""
        sim, st = self.sim, self.stats
        t0 = sim.t
        for k in range(frames):
            t_k = t0 + k * self.dt
            arrival = self.ready(t_k)
            if arrival is not None:
                frame = self.capture.read() if self.capture is not None else None
                steer, thr = decide(frame)
                self.command(t_k, arrival, steer, thr)
                on_frame(frame, steer, thr)
            self.advance(t0 + (k + 1) * self.dt)
        st.seconds = frames * self.dt
        return st

    # One frame in three calls, for a caller that drives the loop itself (rolle.gym): ready()
    # before the frame is exposed, command() with the driver's answer, advance() to the next.

    def ready(self, t_k: float) -> float | None:
        """When the frame exposed at t_k reaches the software, or None when the autopilot
        is still busy with an earlier frame and skips this one (skip_busy). Call it before
        the frame is exposed: the exposure it waits for is the one this frame gets."""
        arrival = t_k + self.sim.sensor.sensing_delay()
        if not self.skip_busy or arrival >= self._busy_until - 1e-9:
            return arrival
        return None

    def command(self, t_k: float, arrival: float, steer: float, thr: float) -> None:
        """The driver's command for the frame at t_k, which reached it at `arrival`: it is
        written through the actuators when the car's software would write it."""
        self.stats.decisions += 1
        if self.chain.enabled:
            self._busy_until = arrival + self.chain.inference_s
            act = arrival + self.chain.after_arrival()
        else:
            act = t_k
        self._pending.append((act, steer, thr))

    def advance(self, t_end: float) -> None:
        """Run the car to simulated time t_end, writing the commands that fall due on the way."""
        sim, st = self.sim, self.stats
        v0 = sim.car.cg_velocity()
        yaw0, n0 = sim.car.s.yaw, sim.interventions
        while self._pending and self._pending[0][0] <= t_end:
            at, steer, thr = self._pending.popleft()
            sim.step(at - sim.t)
            self._send(steer, thr)
        sim.step(t_end - sim.t)
        st.frames += 1
        st.abs_cte_sum += abs(sim.cte)
        speed = abs(sim.car.s.speed)
        st.speed_sum += speed
        st.max_speed = max(st.max_speed, speed)
        if sim.interventions == n0:
            # The body's lateral acceleration over the frame, from its change of velocity.
            v1 = sim.car.cg_velocity()
            mid = yaw0 + 0.5 * math.remainder(sim.car.s.yaw - yaw0, 2 * math.pi)
            a = (-(v1[0] - v0[0]) * math.sin(mid) + (v1[1] - v0[1]) * math.cos(mid)) / self.dt
            st.max_lateral_accel = max(st.max_lateral_accel, abs(a))

    def _send(self, steer: float, thr: float) -> None:
        """Write what changed through the actuators: each write is a bus write the car reads."""
        last_steer, last_thr = self._sent
        if steer != last_steer:
            self.steering.set(steer)
        if thr != last_thr:
            self.throttle.set(thr)
        self._sent = (steer, thr)
