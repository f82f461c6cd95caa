"""The simulator as the daemon uses it: a paced camera, the car's state, the page's map."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from rolle.config import Config
from rolle.hardware import started_actuators
from rolle.hw.camera import Capture
from rolle.sim.simulator import Simulator


@pytest.fixture
def daemon_sim():
    cfg = Config()
    bus, steering, throttle = started_actuators(cfg)
    sim = Simulator(cfg, bus, "oval")
    return sim, steering, throttle


def test_the_camera_paces_itself_and_the_car_moves_in_wall_clock_time(daemon_sim):
    sim, _, throttle = daemon_sim
    capture = Capture(sim.camera, sim.cfg.camera.rotation)
    capture.open()
    capture.read()
    throttle.set(1.0)  # +1 is the limited max_forward 0.5: about 3 m/s
    start = time.perf_counter()
    frames = [capture.read() for _ in range(16)]
    elapsed = time.perf_counter() - start
    throttle.neutral()
    capture.close()
    assert elapsed == pytest.approx(16 / sim.cfg.camera.fps, rel=0.25)
    assert frames[-1].info["sim"]["t"] == pytest.approx(elapsed, abs=0.1)
    assert frames[-1].info["sim"]["distance_m"] > 0.3
    assert frames[-1].image.shape == (240, 320, 3)
    assert frames[-1].t == pytest.approx(time.time(), abs=1.0)


def test_state_names_the_pose_the_track_and_the_counters(daemon_sim):
    sim, _, _ = daemon_sim
    st = sim.state()
    for key in (
        "track",
        "x",
        "y",
        "yaw",
        "speed",
        "cte",
        "on_path",
        "lap",
        "distance_m",
        "interventions",
    ):
        assert key in st
    assert st["track"] == "oval" and st["on_path"] is True and st["laps"] == 0
    # The car starts at rest on the start line: its first lap starts when it drives off.
    assert st["lap"] == {
        "count": 0,
        "current_s": None,
        "last_s": None,
        "best_s": None,
        "wrong_way": False,
    }


def test_reset_puts_the_car_back_at_the_start(daemon_sim):
    sim, _, _ = daemon_sim
    start = sim.state()
    sim.car.place(1.0, 1.0, 2.0)
    sim.distance_m = 5.0
    sim.reset()
    again = sim.state()
    assert (again["x"], again["y"], again["yaw"], again["distance_m"]) == (
        start["x"],
        start["y"],
        start["yaw"],
        0.0,
    )


def test_the_daemon_lets_the_car_onto_the_lawn_but_not_off_the_world(daemon_sim):
    sim, _, _ = daemon_sim
    t = sim.track
    sim.car.place(*(t.xy[10] + t.normal[10] * 1.0), t.yaw(10))
    sim.step(0.01)
    assert not sim.state()["on_path"] and sim.interventions == 0
    sim.car.place(*(t.xy[10] + t.normal[10] * 50.0), t.yaw(10))
    sim.step(0.01)
    assert sim.state()["on_path"] and sim.interventions == 1


def test_the_map_is_a_png_of_the_size_its_transform_names(daemon_sim):
    sim, _, _ = daemon_sim
    m = sim.map_transform()
    img = cv2.imdecode(np.frombuffer(sim.map_png(), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[:2] == (m["height"], m["width"])
    assert max(img.shape[:2]) <= 320
    u = (sim.track.xy[:, 0] - m["x0"]) * m["px_per_m"]
    v = (m["y1"] - sim.track.xy[:, 1]) * m["px_per_m"]
    assert (u >= 0).all() and (u < m["width"]).all() and (v >= 0).all() and (v < m["height"]).all()
    centre = img[int(v[100]), int(u[100])].astype(int)
    assert abs(centre[1] - centre[0]) < 30  # the path is grey on the green map
    with_car = cv2.imdecode(np.frombuffer(sim.map_png(car=True), np.uint8), cv2.IMREAD_COLOR)
    assert with_car.shape == img.shape and not np.array_equal(with_car, img)


def test_state_can_be_read_while_the_capture_thread_steps(daemon_sim):
    sim, _, throttle = daemon_sim
    throttle.set(0.5)
    sim.camera.open()
    errors = []

    def capture():
        try:
            for _ in range(10):
                sim.camera.read()
        except Exception as exc:  # pragma: no cover - the assertion reports it
            errors.append(exc)

    th = threading.Thread(target=capture)
    th.start()
    while th.is_alive():
        st = sim.state()
        assert np.isfinite(st["x"])
    th.join()
    assert not errors


def test_the_simulators_tools_always_drive_an_emulated_chip_started_at_neutral(monkeypatch):
    import rolle.hw.bus
    from rolle.hw.fakebus import FakeBus, pulse_us
    from rolle.hw.wiring import emulated_actuators

    def no_real_bus(n):
        raise AssertionError("a simulation opened the real I2C bus")

    monkeypatch.setattr(rolle.hw.bus, "open_smbus", no_real_bus)
    cfg = Config().replace(hw={"backend": "pi"}, camera={"source": "opencv"})
    bus, steering, throttle = emulated_actuators(cfg)
    assert isinstance(bus, FakeBus)
    assert pulse_us(bus, cfg.throttle.channel) == pytest.approx(1500, abs=5)
    assert pulse_us(bus, cfg.steering.channel) == pytest.approx(1500, abs=5)
    assert throttle.value == 0.0 and steering.value == 0.0
