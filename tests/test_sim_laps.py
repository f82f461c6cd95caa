"""Lap timing from the start line, and the wrong-way warning: in the timer, in the
simulator's state, in collect's runs and in eval's results."""

from __future__ import annotations

import pytest

from rolle.config import Config
from rolle.sim.collect import collect
from rolle.sim.laps import LapTimer


def test_a_car_starting_on_the_line_times_its_first_lap_from_the_start():
    timer = LapTimer(10.0)
    timer.reset(0.0, 0.0)
    for k in range(1, 26):  # 1 m/s for 25 s
        timer.update(float(k), float(k))
    assert timer.times == pytest.approx([10.0, 10.0])
    assert timer.state(25.0) == {
        "count": 2,
        "current_s": 5.0,
        "last_s": 10.0,
        "best_s": 10.0,
        "wrong_way": False,
    }


def test_a_car_starting_elsewhere_starts_timing_at_the_line():
    timer = LapTimer(10.0)
    timer.reset(4.0, 0.0)
    assert timer.state(0.0)["current_s"] is None
    for k in range(1, 17):  # reaches the line at t = 6, and once more at 16
        timer.update(4.0 + k, float(k))
    assert timer.times == pytest.approx([10.0])
    assert timer.state(16.0)["current_s"] == 0.0


def test_backing_over_the_line_and_crossing_again_counts_once():
    timer = LapTimer(10.0)
    timer.reset(0.0, 0.0)
    for t, pos in ((5, 9.5), (6, 10.5), (7, 9.5), (8, 10.5), (9, 11.0)):
        timer.update(pos, float(t))
    assert timer.count == 1
    assert timer.times[0] == pytest.approx(5.5)  # interpolated within the step


def test_collect_records_its_lap_times_in_the_run(tmp_path):
    cfg = Config().replace(autopilot={"throttle": 1.0})  # the expert slows for the bends
    meta = collect(cfg, "oval", 20, tmp_path, seed=3, noise=0.0)
    times = meta["sim"]["lap_times_s"]
    assert len(times) >= 1 and all(6 < t < 12 for t in times)  # 17.4 m at about 2 m/s


def test_the_simulators_state_carries_the_current_and_best_lap():
    from rolle.hardware import started_actuators
    from rolle.sim.simulator import Simulator

    cfg = Config().replace(sim={"physics": "kinematic", "latency": False})
    bus, steering, throttle = started_actuators(cfg)
    sim = Simulator(cfg, bus, "oval", realtime=False)
    throttle.set(1.0)
    t = sim.track
    for _ in range(4000):  # steer along the centreline, as if on rails
        i = t.nearest(*sim.car.centre, sim._hint)
        sim.car.place(*t.pose(i + 1), speed=sim.car.s.speed)
        sim.step(0.005)
    lap = sim.state()["lap"]
    assert lap["count"] >= 2 and lap["best_s"] <= lap["last_s"]
    assert 0 <= lap["current_s"] < lap["last_s"]


def test_a_car_resting_on_the_line_starts_the_clock_only_when_it_drives_off():
    timer = LapTimer(10.0)
    timer.reset(0.0, 0.0)
    for k in range(1, 73):  # 72 s standing on the line: no lap is running
        timer.update(0.0, float(k))
    assert timer.state(72.0)["current_s"] is None
    for k in range(1, 11):  # then 1 m/s: the clock started as it left the line
        timer.update(float(k), 72.0 + k)
    assert timer.state(82.0)["current_s"] == 0.0
    assert timer.times == pytest.approx([10.0])


def test_a_car_that_backs_off_the_line_starts_the_clock_when_it_crosses_forward():
    timer = LapTimer(10.0)
    timer.reset(0.0, 0.0)
    for t, pos in ((1, -0.5), (2, -1.0), (3, -0.5), (4, 0.5)):
        timer.update(pos, float(t))
        if t < 4:
            assert timer.state(float(t))["current_s"] is None, t
    assert timer.state(4.0)["current_s"] == pytest.approx(0.5)  # crossed at t = 3.5


def test_reset_car_leaves_the_clock_stopped_until_the_car_moves_off_forward():
    cfg = Config().replace(sim={"physics": "kinematic", "latency": False})
    sim, throttle = _sim(cfg)
    throttle.set(1.0)
    for _ in range(400):  # 2 s on rails: a lap is running
        _on_rails(sim, +1)
    assert sim.state()["lap"]["current_s"] > 1.0
    throttle.set(0.0)
    sim.reset()
    sim.step(5.0)  # standing on the start line after Reset car
    assert sim.state()["lap"]["current_s"] is None
    throttle.set(1.0)
    for _ in range(200):
        _on_rails(sim, +1)
    assert 0.5 < sim.state()["lap"]["current_s"] <= 1.0


def test_going_back_a_metre_along_the_path_is_the_wrong_way_and_half_a_metre_forward_clears_it():
    timer = LapTimer(10.0)
    timer.reset(0.0, 0.0)
    path = [0.5, 1.0, 2.0, 3.0, 2.5, 3.0, 2.5, 2.1]  # a wobble of half a metre is not
    for t, pos in enumerate(path, 1):
        timer.update(pos, float(t))
        assert not timer.state(float(t))["wrong_way"], pos
    timer.update(1.9, 9.0)  # 1.1 m behind the furthest point
    assert timer.state(9.0)["wrong_way"]
    for t, pos in ((10, 1.0), (11, 1.4)):  # forwards again, less than half a metre
        timer.update(pos, float(t))
        assert timer.wrong_way, pos
    timer.update(1.6, 12.0)
    assert not timer.wrong_way
    assert timer.wrong_way_s == pytest.approx(3.0)  # from t = 9 to t = 12


def test_laps_driven_backwards_never_count_and_the_lap_running_goes_on():
    timer = LapTimer(10.0)
    timer.reset(0.0, 0.0)
    t = 0.0
    for pos in range(1, 6):  # 5 m forwards: the first lap runs
        t += 1.0
        timer.update(float(pos), t)
    for pos in range(4, -26, -1):  # 30 m backwards: three laps the wrong way round
        t += 1.0
        timer.update(float(pos), t)
    assert timer.count == 0 and timer.wrong_way
    for pos in range(-24, 11):  # forwards all the way back, and on to the next line
        t += 1.0
        timer.update(float(pos), t)
    assert not timer.wrong_way
    assert timer.times == pytest.approx([t])  # one lap, with the time the detour cost


def test_a_simulated_car_driving_backwards_warns_and_eval_counts_no_lap():
    from rolle.sim.loop import LoopStats
    from rolle.sim.scoring import Result

    cfg = Config().replace(sim={"physics": "kinematic", "latency": False})
    sim, throttle = _sim(cfg, reset_off_path=True)  # as eval runs it
    throttle.set(1.0)
    steps = 0
    while sim.progress_m > -2.2 * sim.track.length:  # two laps and more the wrong way round
        _on_rails(sim, -1)
        steps += 1
    lap = sim.state()["lap"]
    assert lap["wrong_way"] and lap["count"] == 0 and lap["current_s"] is None
    assert sim.state()["laps"] == 0
    stats = LoopStats(seconds=steps * 0.005)
    result = Result.of(sim, stats, "backwards", stats.seconds)
    assert result.laps == 0 and result.lap_times_s == [] and result.best_lap_s is None
    assert result.interventions == 0
    assert result.wrong_way_s == pytest.approx(steps * 0.005, abs=1.0)  # all but the first metre


def test_a_car_put_back_on_the_path_is_going_the_right_way():
    cfg = Config().replace(sim={"physics": "kinematic", "latency": False})
    sim, throttle = _sim(cfg)
    throttle.set(1.0)
    for _ in range(600):
        _on_rails(sim, -1)
    assert sim.state()["lap"]["wrong_way"]
    sim.intervene()  # facing along the track
    assert not sim.state()["lap"]["wrong_way"]


def _sim(cfg, **kwargs):
    from rolle.hardware import started_actuators
    from rolle.sim.simulator import Simulator

    bus, _steering, throttle = started_actuators(cfg)
    return Simulator(cfg, bus, "oval", realtime=False, **kwargs), throttle


def _on_rails(sim, direction: int) -> None:
    """One 5 ms step along the centreline, forwards (+1) or facing and driving backwards (-1)."""
    import math

    t = sim.track
    i = t.nearest(*sim.car.centre, sim._hint)
    x, y, yaw = t.pose(i + direction)
    sim.car.place(x, y, yaw if direction > 0 else yaw + math.pi, speed=sim.car.s.speed)
    sim.step(0.005)
