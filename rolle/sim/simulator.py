"""The simulator the daemon runs with no hardware, and that `rolle collect` and
`rolle eval` drive in simulated time.

    bus = FakeBus(...); sim = Simulator(cfg, bus, track)   # track: path, shipped name or None
    capture = Capture(sim.camera, cfg.camera.rotation)      # frames exactly as a real camera's

The car reads its commands from the bus (see car.py). Every write to the bus is an
event with a time; a new pulse reaches the pins at the start of the chip's next PWM
period, and the servo and the ESC act on what the pins carry. In real time (the
daemon) the camera paces itself at cfg.camera.fps and each read advances the physics
to the wall clock, with the writes at the moments they were made; in simulated time
(realtime=False) the caller advances it with `step(dt)`, and writes made between two
steps happen at the simulated time they were made.
"""

from __future__ import annotations

import collections
import math
import threading
import time

import cv2
import numpy as np

from rolle.config import Config
from rolle.hw.camera import Pacer, rotate
from rolle.hw.fakebus import FakeBus
from rolle.sim.camera import CameraModel, Renderer
from rolle.sim.car import Car, CarParams, PwmInputs
from rolle.sim.laps import LapTimer
from rolle.sim.sensor import Sensor
from rolle.sim.track import Track, load_track
from rolle.sim.world import MARGIN_M, world_for

SUBSTEP_S = 0.005  # longest physics step
MAX_CATCH_UP_S = 0.25  # a stalled capture thread must not make the car jump
MAP_MAX_PX = 320
HISTORY_S = 0.5  # real time: poses kept for frames that show the recent past


class Simulator:
    """One car on one track. Thread-safe: the physics runs under a lock."""

    def __init__(
        self,
        cfg: Config,
        bus: FakeBus,
        track: str | Track | None = None,
        *,
        seed: int | None = None,
        realtime: bool = True,
        reset_off_path: bool = False,
        start_index: int = 0,
        params: CarParams | None = None,
    ) -> None:
        self.cfg = cfg
        self.track = load_track(track if track is not None else cfg.sim.track)
        self.seed = cfg.sim.seed if seed is None else int(seed)
        self.realtime = realtime
        self.reset_off_path = reset_off_path
        self.start_index = start_index % self.track.n
        self.car = Car(params or CarParams.from_config(cfg))
        self.inputs = PwmInputs(bus, cfg)
        self.latency = cfg.sim.latency
        self.camera_model = CameraModel.from_config(cfg)
        self.sensor = Sensor(cfg, self.camera_model, self.seed)
        self.camera = SimCamera(self, realtime=realtime)
        self._lock = threading.RLock()
        self._render_lock = threading.Lock()
        self._renderer: Renderer | None = None
        self._map_png: bytes | None = None
        self.laps_timer = LapTimer(self.track.length)
        self.t = 0.0  # simulated seconds since start
        # Bus writes as (perf_counter, steering, esc), from whichever thread wrote them
        # (bounded: a simulator nobody steps must not grow without end).
        self._writes: collections.deque = collections.deque(maxlen=4096)
        self._pending: collections.deque = collections.deque()  # (sim time, steering, esc)
        self._applied = (self.inputs.steering(), self.inputs.esc())
        self._period = self.inputs.period_s()
        self._history: collections.deque = collections.deque(maxlen=int(HISTORY_S / SUBSTEP_S) + 8)
        if hasattr(bus, "on_write"):
            bus.on_write(self._on_write)
        self.reset()

    # -- the pins --

    def _on_write(self, _write) -> None:
        """After every bus write: what the pins will carry from now on."""
        self._writes.append((time.perf_counter(), self.inputs.steering(), self.inputs.esc()))

    def _take_writes(self, t_end: float, wall: float | None) -> None:
        """Move the writes made since the last step onto the simulated time line."""
        extra = self.cfg.sim.latency_s if (wall is not None and self.latency) else 0.0
        last = self._pending[-1][0] if self._pending else self.t
        while self._writes:
            perf, steering, esc = self._writes.popleft()
            self._period = self.inputs.period_s()
            if wall is None:
                at = self.t  # simulated time stands still between two steps
            else:
                at = min(t_end, max(self.t, t_end - (wall - perf))) + extra
            last = max(last, at)
            self._pending.append((last, steering, esc))

    def _next_change(self) -> float:
        """When the inputs the car acts on next change: the first pending write reaches the
        pins at the start of the PWM period after it."""
        if not self._pending:
            return math.inf
        at = self._pending[0][0]
        if not self.latency:
            return at
        p = self._period
        return math.ceil(at / p - 1e-9) * p

    def _apply_change(self, at: float) -> None:
        _, *self._applied = self._pending.popleft()
        while self._pending and self._pending[0][0] <= at + 1e-9:
            _, *self._applied = self._pending.popleft()

    # -- physics --

    def reset(self) -> None:
        """Back to the start: the car at rest on the first centreline point, counters zeroed."""
        with self._lock:
            self.car.set_steer(0.0)
            self.car.place(*self.track.pose(self.start_index))
            self._hint = self.start_index
            _, self._s, self.cte = self.track.locate(*self.car.centre, self._hint)
            self.progress_m = 0.0
            self.distance_m = 0.0
            self.interventions = 0
            self.laps_timer.reset(self._s0, self.t)
            self._history.clear()
            self.sensor.reset()

    def restart(self, start_index: int | None = None, sensor_seed: int | None = None) -> None:
        """A new drive on the same world (rolle.gym's reset): simulated time back to 0, no
        bus write still on its way to the pins, the sensor as at power-on with its noise
        drawn from `sensor_seed` (default: the world's seed), then reset() at `start_index`.
        The world and its renderer stay, so the same commands give the same frames again."""
        with self._lock:
            if start_index is not None:
                self.start_index = start_index % self.track.n
            self.t = 0.0
            self._writes.clear()
            self._pending.clear()
            self._applied = (self.inputs.steering(), self.inputs.esc())
            self._period = self.inputs.period_s()
            seed = self.seed if sensor_seed is None else sensor_seed
            self.sensor = Sensor(self.cfg, self.camera_model, seed)
            self.reset()

    @property
    def _s0(self) -> float:
        return float(self.track.s[self.start_index])

    def intervene(self) -> None:
        """What a person does when the car leaves the path: put it back on the nearest
        centreline point, facing along the track, at rest."""
        with self._lock:
            i = self.track.nearest(*self.car.centre)
            self.car.set_steer(0.0)
            self.car.place(*self.track.pose(i))
            self.interventions += 1
            self._hint = i
            _, s, self.cte = self.track.locate(*self.car.centre, i)
            self.progress_m += _wrap(s - self._s, self.track.length)
            self._s = s
            self.laps_timer.put_back(self._s0 + self.progress_m)  # facing the right way
            self._history.clear()  # no frame should show the car half-way back

    def step(self, dt: float, wall: float | None = None) -> None:
        """Advance the physics by dt simulated seconds. `wall` (perf_counter) is the wall
        time the step ends at, in real time: bus writes then take effect at the moment
        they were made (plus `[sim] latency_s`); without it they happen at the start."""
        if dt <= 0:
            return
        with self._lock:
            t_end = self.t + dt
            self._take_writes(t_end, wall)
            while True:
                change = self._next_change()
                stop = min(change, t_end)
                if stop > self.t:
                    self._advance(stop - self.t)
                    self.t = stop
                if change > t_end:
                    break
                self._apply_change(change)

    def _advance(self, dt: float) -> None:
        n = max(1, math.ceil(dt / SUBSTEP_S - 1e-9))
        h = dt / n
        t, half = self.track, self.track.width / 2
        steering, esc = self._applied
        car = self.car
        for _ in range(n):
            self.distance_m += car.step(h, steering, esc)
            self.t += h
            cx, cy = car.centre
            self._hint, s, self.cte = t.locate(cx, cy, self._hint)
            self.progress_m += _wrap(s - self._s, t.length)
            self._s = s
            self.laps_timer.update(self._s0 + self.progress_m, self.t)
            off = abs(self.cte) > half
            if off and (self.reset_off_path or abs(self.cte) > half + MARGIN_M - 0.5):
                self.intervene()  # off the path, or (in the daemon) off the edge of the world
            if self.realtime:
                self._history.append((self.t, cx, cy, car.s.yaw))

    @property
    def on_path(self) -> bool:
        return abs(self.cte) <= self.track.width / 2

    @property
    def laps(self) -> int:
        return max(0, int(self.progress_m // self.track.length))

    def motion(self) -> tuple[float, float, float]:
        """The car centre's world velocity (m/s) and its yaw rate (rad/s)."""
        s, p = self.car.s, self.car.p
        vx, vy = self.car.cg_velocity()
        # The centre is (wheelbase/2 - lr) ahead of the centre of mass.
        d = p.wheelbase_m / 2 - p.lr
        r = s.yaw_rate
        return vx - r * d * math.sin(s.yaw), vy + r * d * math.cos(s.yaw), r

    def state(self) -> dict:
        """The car's pose and the run's counters, for the page and for frame info."""
        with self._lock:
            cx, cy = self.car.centre
            s = self.car.s
            slip = math.atan2(s.lateral, abs(s.speed)) if abs(s.speed) > 0.05 else 0.0
            return {
                "track": self.track.name,
                "t": round(self.t, 4),
                "x": round(cx, 4),
                "y": round(cy, 4),
                "yaw": round(s.yaw, 5),
                "speed": round(s.speed, 4),
                "steer_deg": round(math.degrees(s.steer), 3),
                "slip_deg": round(math.degrees(slip), 2),
                "cte": round(self.cte, 4),
                "on_path": self.on_path,
                "lap": self.laps_timer.state(self.t),
                "laps": self.laps,
                "lap_fraction": round((self.progress_m / self.track.length) % 1.0, 4),
                "distance_m": round(self.distance_m, 3),
                "interventions": self.interventions,
            }

    # -- camera --

    @property
    def renderer(self) -> Renderer:
        """The world and its renderer, built on first use (about a second for a garden)."""
        with self._render_lock:
            if self._renderer is None:
                s = self.cfg.sim
                world = world_for(
                    self.track,
                    self.seed,
                    shadows=s.shadows,
                    randomize=s.randomize,
                    unseen=s.unseen_textures,
                )
                self._renderer = Renderer(
                    world,
                    self.camera_model,
                    self.seed,
                    vignetting=s.vignetting,
                    moving_shadows=s.moving_shadows,
                )
            return self._renderer

    def prepare(self) -> None:
        """Build the world now (about a second) rather than on the first frame."""
        _ = self.renderer

    def render(self, rows: tuple[int, int] | None = None) -> np.ndarray:
        """The upright scene at the car's current pose and time through an ideal pinhole
        camera (only `rows` of it, black elsewhere, when given: see Renderer.render)."""
        with self._lock:
            (x, y), yaw, t = self.car.centre, self.car.s.yaw, self.t
        return self.renderer.render(x, y, yaw, t, rows)

    def _pose_at(self, t: float) -> tuple[float, float, float]:
        """The car centre's pose at a recent simulated time (real time keeps a history)."""
        with self._lock:
            (x, y), yaw = self.car.centre, self.car.s.yaw
            if t >= self.t or not self._history:
                return x, y, yaw
            later = (self.t, x, y, yaw)
            for entry in reversed(self._history):
                if entry[0] <= t:
                    f = (t - entry[0]) / max(1e-9, later[0] - entry[0])
                    dyaw = math.remainder(later[3] - entry[3], 2 * math.pi)
                    return (
                        entry[1] + f * (later[1] - entry[1]),
                        entry[2] + f * (later[2] - entry[2]),
                        entry[3] + f * dyaw,
                    )
                later = entry
            return later[1], later[2], later[3]

    def expose(self, rows: tuple[int, int] | None = None, ago: float = 0.0) -> np.ndarray:
        """One upright frame as the Pi camera delivers it: the scene `ago` seconds before
        now (the middle of its exposure), blurred by the car's motion over the exposure,
        read out row by row, through the lens and the ISP. Advances the AE and AWB."""
        sensor = self.sensor
        with self._lock:
            x, y, yaw = self._pose_at(self.t - ago)
            t = self.t - ago
            motion = self.motion()
        src = sensor.source_rows(rows)
        readout = sensor.readout_s * sensor.readout_sign if sensor.rolling_shutter else 0.0
        scene = self.renderer.render(
            x,
            y,
            yaw,
            t,
            src,
            motion=motion,
            exposure_s=sensor.exposure_s if sensor.blur else 0.0,
            readout_s=readout,
        )
        return sensor.develop(scene, rows)

    # -- the page's map --

    def map_transform(self) -> dict:
        """How world metres map to map_png() pixels: u = (x - x0) * px_per_m,
        v = (y1 - y) * px_per_m (north up). Draw the car from state()["x"], ["y"], ["yaw"]
        (yaw counter-clockwise from east, so on the image the heading is (cos, -sin))."""
        x0, y0, x1, y1 = self.track.bounds(self.track.width / 2 + 0.3)
        k = MAP_MAX_PX / max(x1 - x0, y1 - y0)
        return {
            "width": int(math.ceil((x1 - x0) * k)),
            "height": int(math.ceil((y1 - y0) * k)),
            "px_per_m": k,
            "x0": x0,
            "y1": y1,
        }

    def map_png(self, car: bool = False) -> bytes:
        """A small top-down map of the track as PNG bytes (cached); with car=True the car
        is drawn at its current pose (not cached). The white line across is the start line."""
        if self._map_png is None or car:
            m = self.map_transform()
            k = m["px_per_m"]
            img = np.empty((m["height"], m["width"], 3), np.uint8)
            img[:] = (60, 125, 70)
            pts = self._map_points(self.track.xy, m)
            cv2.polylines(
                img, [pts], True, (150, 150, 150), max(1, round(self.track.width * k)), cv2.LINE_AA
            )
            cv2.polylines(img, [pts], True, (205, 205, 205), 1, cv2.LINE_AA)
            x, y, yaw = self.track.pose(0)
            n = np.array([-math.sin(yaw), math.cos(yaw)]) * self.track.width / 2
            a, b = self._map_points(np.array([[x, y] + n, [x, y] - n]), m)
            cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), (255, 255, 255), 2)
            if not car:
                ok, png = cv2.imencode(".png", img)
                self._map_png = png.tobytes()
                return self._map_png
            st = self.state()
            ((u, v),) = self._map_points(np.array([[st["x"], st["y"]]]), m)
            ahead = np.array([math.cos(st["yaw"]), -math.sin(st["yaw"])])  # image y points down
            side = np.array([-ahead[1], ahead[0]])
            size = max(6.0, self.car.p.length_m * k)
            tri = np.array(
                [ahead * size, (side - ahead) * size / 2, (-side - ahead) * size / 2]
            ) + (u, v)
            cv2.fillPoly(img, [np.round(tri).astype(np.int32)], (0, 0, 230), cv2.LINE_AA)
            ok, png = cv2.imencode(".png", img)
            return png.tobytes()
        return self._map_png

    @staticmethod
    def _map_points(xy: np.ndarray, m: dict) -> np.ndarray:
        k = m["px_per_m"]
        uv = np.stack([(xy[:, 0] - m["x0"]) * k, (m["y1"] - xy[:, 1]) * k], axis=1)
        return np.round(uv).astype(np.int32)


class SimCamera:
    """The simulator's camera, behind the CameraSource contract of rolle.hw.camera.

    Frames come out as the sensor delivers them: turned by the inverse of
    cfg.camera.rotation, so that Capture's rotation makes them upright again, and
    stamped with the middle of their exposure. In real time a read paces itself at the
    frame rate, advances the physics to the wall clock, and returns the frame whose
    exposure ended a sensing delay ago (readout, ISP); in simulated time it renders the
    current state, stamped `clock_origin + sim.t`, and the caller accounts for the delay.
    """

    def __init__(self, sim: Simulator, realtime: bool = True) -> None:
        self.sim = sim
        self.realtime = realtime
        cam = sim.cfg.camera
        self.width, self.height, self.fps = cam.width, cam.height, cam.fps
        self.rotation = cam.rotation
        self.rows: tuple[int, int] | None = None  # upright rows to render; None: all
        self.clock_origin = time.time()
        self._pacer: Pacer | None = None
        self._last: float | None = None

    def open(self) -> None:
        self._pacer = Pacer(self.fps) if self.realtime else None
        self._last = None
        self.sim.prepare()

    def read(self) -> tuple[np.ndarray, float, dict]:
        if self.realtime:
            if self._pacer is None:
                self._pacer = Pacer(self.fps)
            self._pacer.wait()
            now = time.perf_counter()
            if self._last is not None:
                self.sim.step(min(now - self._last, MAX_CATCH_UP_S), wall=now)
            self._last = now
            ago = self.sim.sensor.sensing_delay()
            stamp = time.time() - ago
        else:
            ago = 0.0
            stamp = self.clock_origin + self.sim.t
        image = self.sim.expose(self.rows, ago)
        raw = rotate(image, (360 - self.rotation) % 360)
        return raw, stamp, {"sim": self.sim.state()}

    def close(self) -> None:
        self._pacer = None
        self._last = None


def _wrap(ds: float, length: float) -> float:
    """An arc-length difference folded into [-length/2, length/2): progress across the start line."""
    return (ds + length / 2) % length - length / 2
