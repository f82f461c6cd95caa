"""The control core on its own: every transition and every refusal, with a fake clock and
FakeBus, no daemon, no event loop and no sleep. Asserts are on the chip's pulses."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest
from helpers import TICK

from rolle.car import codes
from rolle.car.calibration import calibrated
from rolle.car.codes import Refused
from rolle.car.control import BusFault, Control, frame_timeout_s
from rolle.config import Config
from rolle.hw.actuators import Steering, Throttle
from rolle.hw.fakebus import FakeBus, pulse_us
from rolle.hw.pca9685 import PCA9685

STEER, THROTTLE = 0, 8  # the default channels
TIMEOUT = Config().failsafe.command_timeout_s


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += seconds


@dataclass
class Rig:
    bus: FakeBus
    core: Control
    clock: Clock
    notices: list[dict] = field(default_factory=list)
    deadlines: list[float | None] = field(default_factory=list)
    sessions: list[dict] = field(default_factory=list)
    fatal: list[BaseException] = field(default_factory=list)

    def us(self) -> tuple[float, float]:
        """(steering, throttle) pulses on the chip."""
        return pulse_us(self.bus, STEER), pulse_us(self.bus, THROTTLE)

    def named(self, type_: str) -> list[dict]:
        return [n for n in self.notices if n["type"] == type_]

    def autonomous(self, pilot: str = "a") -> None:
        self.core.drive(pilot, 0.0, 0.0)
        self.core.set_mode(pilot, "autonomous", model_loaded=True)


def rig(**sections: dict) -> Rig:
    cfg = Config().replace(**sections) if sections else Config()
    bus, clock = FakeBus(), Clock()
    pwm = PCA9685(bus)
    r: Rig
    core = Control(
        cfg,
        pwm,
        Steering(pwm, cfg.steering),
        Throttle(pwm, cfg.throttle),
        clock=clock,
        wall=lambda: 1_700_000_000.0 + clock.t,
        notice=lambda m: r.notices.append(m),
        lease_changed=lambda d: r.deadlines.append(d),
        session_ended=lambda s: r.sessions.append(s),
        fatal=lambda e: r.fatal.append(e),
    )
    r = Rig(bus, core, clock)
    core.arm()
    return r


def steering_us(v: float) -> float:
    return 1500 + v * 300  # the default three points: 1200, 1500, 1800


def throttle_us(v: float) -> float:
    return 1500 + v * 0.5 * 500  # max_forward 0.5 of the 1500..2000 range


NEUTRAL = (1500.0, 1500.0)


def assert_us(r: Rig, steering: float, throttle: float) -> None:
    s, t = r.us()
    assert s == pytest.approx(steering, abs=TICK) and t == pytest.approx(throttle, abs=TICK)


# -- manual driving and the lease --


@pytest.mark.parametrize(
    "steering, throttle", [(0.0, 0.0), (0.5, 0.4), (-1.0, 1.0), (1.0, -1.0), (7, 3.5)]
)
def test_a_manual_drive_writes_its_values_to_the_chip_clamped(steering, throttle):
    r = rig()
    r.core.drive("a", steering, throttle)
    clamp = lambda v: max(-1.0, min(1.0, v))  # noqa: E731
    assert_us(r, steering_us(clamp(steering)), throttle_us(clamp(throttle)))
    assert r.core.holder == "a" and r.named("control") == [{"type": "control", "pilot": "a"}]


def test_each_drive_moves_the_lease_deadline_to_one_timeout_later():
    r = rig()
    r.core.drive("a", 0.0, 0.5)
    r.clock.advance(0.2)
    r.core.drive("a", 0.0, 0.5)
    assert r.core.lease_deadline == pytest.approx(r.clock.t + TIMEOUT)
    assert r.deadlines[-1] == r.core.lease_deadline


def test_a_silent_pilot_is_stopped_when_the_deadline_passes_and_not_before():
    r = rig()
    r.core.drive("a", 0.3, 0.5)
    r.clock.advance(TIMEOUT - 0.001)
    r.core.expire()  # a timer that fires early waits on
    assert_us(r, steering_us(0.3), throttle_us(0.5))
    assert r.deadlines[-1] == r.core.lease_deadline
    r.clock.advance(0.002)
    r.core.expire()
    assert r.us()[1] == pytest.approx(1500, abs=TICK)
    assert r.named("failsafe")[-1]["code"] == codes.NO_COMMAND
    assert r.named("control")[-1] == {"type": "control", "pilot": None}
    assert r.core.holder is None and r.core.latched and r.deadlines[-1] is None


def test_a_heartbeat_does_not_keep_a_manual_throttle_alive():
    r = rig()
    r.core.drive("a", 0.0, 0.5)
    r.clock.advance(TIMEOUT * 0.8)
    r.core.heartbeat("a")
    r.clock.advance(TIMEOUT * 0.3)
    r.core.expire()
    assert r.named("failsafe")[-1]["code"] == codes.NO_COMMAND


def test_a_heartbeat_keeps_an_autonomous_car_alive():
    r = rig()
    r.autonomous()
    r.clock.advance(TIMEOUT * 0.8)
    r.core.heartbeat("a")
    r.clock.advance(TIMEOUT * 0.3)
    r.core.expire()
    assert r.named("failsafe") == [] and r.core.mode == "autonomous"


@pytest.mark.parametrize("code", [codes.PILOT_DISCONNECTED, codes.PILOT_SILENT, codes.BROKER_LOST])
def test_the_holders_release_is_neutral_at_once_and_frees_the_lease(code):
    r = rig()
    r.core.drive("a", 0.2, 0.6)
    r.core.release("b", code, "not the holder")
    assert r.named("failsafe") == []
    r.core.release("a", code, "gone")
    assert_us(r, *NEUTRAL)
    assert r.named("failsafe")[-1] == {
        "type": "failsafe",
        "code": code,
        "reason": "gone: throttle neutral",
    }
    assert r.core.holder is None
    r.core.drive("b", 0.0, 0.0)  # another pilot may now take control
    assert r.core.holder == "b"


# -- every refusal: a refusal changes nothing --


def _another_holds(r: Rig) -> None:
    r.core.drive("a", 0.1, 0.2)


def _stopped(r: Rig) -> None:
    r.core.drive("a", 0.1, 0.0)
    r.core.stop()


def _autonomous(r: Rig) -> None:
    r.autonomous()


def _nothing(r: Rig) -> None:
    pass


NEW_STEERING = {"left_us": 1100, "center_us": 1520, "right_us": 1900}


@pytest.mark.parametrize(
    "setup, action, code",
    [
        (_nothing, lambda c: c.drive("a", math.nan, 0.0), codes.BAD_MESSAGE),
        (_nothing, lambda c: c.drive("a", 0.0, math.inf), codes.BAD_MESSAGE),
        (_nothing, lambda c: c.drive("a", True, 0.0), codes.BAD_MESSAGE),
        (_nothing, lambda c: c.drive("a", "0.5", 0.0), codes.BAD_MESSAGE),
        (_nothing, lambda c: c.drive("a", 10**400, 0.0), codes.BAD_MESSAGE),
        (_nothing, lambda c: c.set_mode("a", "fast", model_loaded=True), codes.BAD_MESSAGE),
        (_nothing, lambda c: c.set_autopilot_throttle("a", None), codes.BAD_MESSAGE),
        (_another_holds, lambda c: c.drive("b", 0.9, 0.9), codes.ANOTHER_PILOT),
        (_another_holds, lambda c: c.heartbeat("b"), codes.ANOTHER_PILOT),
        (
            _another_holds,
            lambda c: c.set_mode("b", "autonomous", model_loaded=True),
            codes.ANOTHER_PILOT,
        ),
        (_another_holds, lambda c: c.set_autopilot_throttle("b", 0.9), codes.ANOTHER_PILOT),
        (_another_holds, lambda c: c.claim("b"), codes.ANOTHER_PILOT),
        (
            _another_holds,
            lambda c: c.calibrate("b", calibrated(c.cfg, NEW_STEERING, None)),
            codes.ANOTHER_PILOT,
        ),
        (
            _another_holds,
            lambda c: c.set_mode("a", "autonomous", model_loaded=False),
            codes.NO_MODEL,
        ),
        (
            _stopped,
            lambda c: c.set_mode("a", "autonomous", model_loaded=True),
            codes.STOP_LATCHED,
        ),
        (
            _autonomous,
            lambda c: c.calibrate("a", calibrated(c.cfg, NEW_STEERING, None)),
            codes.CALIBRATING,
        ),
    ],
)
def test_every_refusal_has_its_code_and_changes_nothing(setup, action, code):
    r = rig()
    setup(r)
    before = (r.us(), r.core.mode, r.core.holder, r.core.latched, r.core.autopilot_throttle)
    with pytest.raises(Refused) as refused:
        action(r.core)
    assert refused.value.code == code and str(refused.value)
    after = (r.us(), r.core.mode, r.core.holder, r.core.latched, r.core.autopilot_throttle)
    assert after == before


# -- the latch --


def test_a_stop_latches_neutral_until_the_throttle_is_centred_and_tells_once():
    r = rig()
    r.core.drive("a", 0.0, 0.8)
    r.core.stop()  # from anyone: it takes no control and keeps the lease
    assert_us(r, *NEUTRAL)
    assert r.named("failsafe")[-1]["code"] == codes.STOP_PRESSED
    assert r.core.latched and r.core.holder == "a"
    with pytest.raises(Refused) as refused:
        r.core.drive("a", 0.4, 0.8)
    assert refused.value.code == codes.STOP_LATCHED
    r.core.drive("a", 0.5, 0.8)  # told once per latch; the wheels still steer
    assert_us(r, steering_us(0.5), 1500)
    r.core.drive("a", 0.0, 0.0)  # centred: the latch lets go
    assert not r.core.latched
    r.core.drive("a", 0.0, 0.8)
    assert_us(r, 1500, throttle_us(0.8))


@pytest.mark.parametrize(
    "halt",
    [
        lambda r: r.core.stop(),
        lambda r: (r.clock.advance(TIMEOUT + 0.01), r.core.expire()),
        lambda r: r.core.release("a", codes.PILOT_DISCONNECTED, "gone"),
        lambda r: r.core.shutting_down(),
    ],
)
def test_every_halt_latches_the_throttle(halt):
    r = rig()
    r.core.drive("a", 0.0, 0.8)
    halt(r)
    assert r.core.latched and r.us()[1] == pytest.approx(1500, abs=TICK)
    with pytest.raises(Refused, match="centre the throttle"):
        r.core.drive("a", 0.0, 0.8)
    assert r.us()[1] == pytest.approx(1500, abs=TICK)


# -- autonomous mode, takeover and the model --


def test_autonomous_mode_lets_the_model_steer_at_the_constant_throttle():
    r = rig()
    assert r.core.autonomous_step(0.5) is False  # manual: the model's answer goes nowhere
    assert_us(r, *NEUTRAL)
    r.autonomous()
    assert r.named("mode") == [{"type": "mode", "mode": "autonomous"}]
    assert r.core.autonomous_step(0.5) is True
    assert_us(r, steering_us(0.5), throttle_us(Config().autopilot.throttle))
    r.core.set_autopilot_throttle("a", 0.6)
    r.core.autonomous_step(-0.25)
    assert_us(r, steering_us(-0.25), throttle_us(0.6))


def test_a_model_without_a_pilot_never_drives():
    r = rig()
    r.autonomous()
    r.core.release("a", codes.PILOT_DISCONNECTED, "gone")
    assert r.core.mode == "manual" and r.core.autonomous_step(0.5) is False
    assert_us(r, *NEUTRAL)


def test_a_takeover_steers_counts_one_intervention_and_hands_back():
    r = rig()
    r.autonomous()
    r.core.drive("a", -0.4, 0.2, takeover=True)
    r.core.drive("a", -0.5, 0.2, takeover=True)
    assert_us(r, steering_us(-0.5), throttle_us(0.2))
    assert r.core.autonomous_step(0.9) is False  # the pilot has the wheel
    assert r.core.autonomy.current.interventions == 1
    r.core.drive("a", 0.0, 0.0)  # no takeover: hands off
    assert r.core.autonomous_step(0.9) is True
    r.core.drive("a", 0.1, 0.2, takeover=True)
    r.core.heartbeat("a")  # a heartbeat hands back too
    assert not r.core.autonomy.taking_over and r.core.autonomy.current.interventions == 2


def test_a_drive_without_takeover_does_not_move_an_autonomous_car():
    r = rig()
    r.autonomous()
    r.core.autonomous_step(0.5)
    r.core.drive("a", -1.0, 1.0)
    assert_us(r, steering_us(0.5), throttle_us(Config().autopilot.throttle))


def test_leaving_autonomous_mode_is_neutral_and_ends_the_session():
    r = rig()
    r.autonomous()
    r.core.autonomous_step(0.5)
    r.clock.advance(3.0)
    r.core.set_mode("a", "manual", model_loaded=True)
    assert_us(r, *NEUTRAL)
    assert not r.core.latched  # leaving the mode is no failsafe
    (summary,) = r.sessions
    assert summary["autonomous_s"] == pytest.approx(3.0) and summary["interventions"] == 0
    assert r.named("session")[-1]["autonomy"] == 100.0
    assert r.named("mode")[-1] == {"type": "mode", "mode": "manual"}


@pytest.mark.parametrize(
    "fail, code",
    [
        (lambda c: c.model_failed(codes.MODEL_FAILED, "boom"), codes.MODEL_FAILED),
        (lambda c: c.model_failed(codes.MODEL_STALLED, "hung"), codes.MODEL_STALLED),
        (lambda c: c.autonomous_step(math.nan), codes.MODEL_FAILED),
        (lambda c: c.autonomous_step(0.1, math.nan), codes.MODEL_FAILED),
        (lambda c: c.autonomous_step(0.1, math.inf), codes.MODEL_FAILED),
        (lambda c: c.camera_failed(OSError("unplugged")), codes.CAMERA_FAILED),
    ],
)
def test_a_fault_stops_an_autonomous_car_and_only_reports_in_manual(fail, code):
    r = rig()
    r.autonomous()
    r.core.autonomous_step(0.5)
    fail(r.core)
    assert_us(r, *NEUTRAL)
    assert r.core.mode == "manual" and r.core.latched
    assert r.named("failsafe")[-1]["code"] == code
    assert r.core.holder == "a"  # the pilot keeps control of a stopped car
    m = rig()
    m.core.drive("a", 0.2, 0.4)
    fail(m.core)
    assert_us(m, steering_us(0.2), throttle_us(0.4))  # manual: the pilot drives on
    assert m.named("fault")[-1]["code"] == code and m.named("failsafe") == []


# -- the watchdogs --


def test_no_frame_for_the_frame_timeout_stops_an_autonomous_car():
    r = rig()
    r.autonomous()
    limit = frame_timeout_s(r.core.cfg.camera.fps)
    for _ in range(3):
        r.clock.advance(limit * 0.9)
        r.core.frame_captured()
        r.core.autonomous_step(0.2)
        r.core.heartbeat("a")
        r.core.check_alive()
    assert r.core.mode == "autonomous"
    r.clock.advance(limit + 0.01)
    r.core.heartbeat("a")
    r.core.check_alive()
    assert r.named("failsafe")[-1]["code"] == codes.CAMERA_FAILED
    assert_us(r, *NEUTRAL)


def test_a_model_that_stops_steering_stops_the_car_unless_the_pilot_has_the_wheel():
    r = rig()
    r.autonomous()
    limit = max(frame_timeout_s(r.core.cfg.camera.fps), TIMEOUT)
    r.core.drive("a", 0.3, 0.3, takeover=True)
    for _ in range(4):  # frames arrive, the model answers nothing: the pilot steers
        r.clock.advance(limit * 0.5)
        r.core.frame_captured()
        r.core.drive("a", 0.3, 0.3, takeover=True)
        r.core.check_alive()
    assert r.core.mode == "autonomous"
    r.core.heartbeat("a")  # hands off: the model gets a full timeout from now
    r.clock.advance(limit * 0.9)
    r.core.frame_captured()
    r.core.heartbeat("a")
    r.core.check_alive()
    assert r.core.mode == "autonomous"
    r.clock.advance(limit * 0.2)
    r.core.frame_captured()
    r.core.heartbeat("a")
    r.core.check_alive()
    assert r.named("failsafe")[-1]["code"] == codes.MODEL_STALLED
    assert_us(r, *NEUTRAL)


def test_the_watchdogs_leave_a_manual_car_alone():
    r = rig()
    r.core.drive("a", 0.0, 0.4)
    r.clock.advance(TIMEOUT * 0.9)
    r.core.check_alive()
    assert r.named("failsafe") == [] and r.us()[1] == pytest.approx(throttle_us(0.4), abs=TICK)


# -- the bus --


def test_a_bus_fault_is_one_halt_and_the_daemon_is_told_to_exit():
    r = rig()
    r.autonomous()
    r.core.autonomous_step(0.4)
    r.bus.fail_always()
    assert r.core.autonomous_step(0.4) is False
    told = [n["type"] for n in r.notices[-5:]]
    assert told == ["fault", "session", "failsafe", "control", "mode"]
    assert r.named("failsafe")[-1]["code"] == codes.BUS_FAULT
    assert r.core.mode == "manual" and r.core.latched and r.core.holder is None
    assert len(r.fatal) == 1 and isinstance(r.fatal[0], BusFault)
    assert r.core.wheels.throttle.value == 0.0  # nobody may believe it drives
    r.bus.heal()
    count = len(r.bus.log)
    r.core.drive("a", 0.0, 0.0)  # "exit": a faulted car writes nothing more
    assert len(r.bus.log) == count


def test_with_retry_a_bus_fault_does_not_end_the_daemon_and_recovery_is_told():
    r = rig(hw={"on_bus_error": "retry"})
    r.core.drive("a", 0.0, 0.4)
    r.bus.fail_next(2)  # one write, and the driver's own retry
    r.core.drive("a", 0.0, 0.4)
    assert r.fatal == [] and r.named("failsafe")[-1]["code"] == codes.BUS_FAULT
    r.core.check_bus()  # the bus is back: neutral again, and the fault cleared
    assert r.named("fault")[-1] == {"type": "fault", "code": codes.BUS_FAULT, "error": None}
    assert_us(r, *NEUTRAL)


# -- calibration --


def test_a_calibration_rewrites_the_values_in_force_through_the_new_points():
    r = rig()
    r.core.drive("a", 0.5, 0.0)
    r.core.calibrate("a", calibrated(r.core.cfg, NEW_STEERING, None))
    assert r.us()[0] == pytest.approx(1520 + 0.5 * 380, abs=TICK)
    assert r.core.cfg.steering.center_us == 1520


# -- shutdown --


def test_the_safe_stop_leaves_neutral_and_no_lease_timer():
    r = rig()
    r.autonomous()
    r.core.autonomous_step(0.7)
    r.core.safe_stop()
    assert_us(r, *NEUTRAL)
    assert r.core.mode == "manual" and r.core.lease_deadline is None and r.deadlines[-1] is None
    r.clock.advance(10)
    r.core.expire()  # no timer left to fire, and nothing happens if one does
    assert r.named("failsafe") == []


def test_shutting_down_tells_everyone_and_frees_the_lease():
    r = rig()
    r.core.drive("a", 0.0, 0.6)
    r.core.shutting_down()
    assert_us(r, *NEUTRAL)
    assert r.named("failsafe")[-1]["code"] == codes.SHUTDOWN and r.core.holder is None


# -- a model's predicted throttle --

# (autopilot_throttle, steps of (seconds since the last, predicted), throttles written);
# throttle_rise_per_s is the default 2.0 per second.
RAMPS = [
    ("steering-only: constant", 0.3, [(0.1, None), (0.1, None)], [0.3, 0.3]),
    ("within the cap, rising slowly", 0.5, [(0.1, 0.1), (0.1, 0.2)], [0.1, 0.2]),
    ("a jump rises at the rate", 0.5, [(0.05, 0.5), (0.05, 0.5), (0.1, 0.5)], [0.1, 0.2, 0.4]),
    ("falling is immediate", 0.5, [(0.5, 0.5), (0.01, 0.0)], [0.5, 0.0]),
    ("clipped to the cap", 0.3, [(1.0, 0.9)], [0.3]),
    ("never reverse", 0.3, [(1.0, -0.5)], [0.0]),
    ("a negative cap: no forward at all", -0.2, [(1.0, 0.5)], [0.0]),
    ("no time, no rise", 0.5, [(0.0, 0.5)], [0.0]),
]


@pytest.mark.parametrize("cap, steps, expected", [r[1:] for r in RAMPS], ids=[r[0] for r in RAMPS])
def test_a_predicted_throttle_is_clipped_to_the_cap_and_rises_at_the_configured_rate(
    cap, steps, expected
):
    r = rig()
    r.autonomous()
    r.core.set_autopilot_throttle("a", cap)
    written = []
    for seconds, predicted in steps:
        r.clock.advance(seconds)
        r.core.heartbeat("a")
        assert r.core.autonomous_step(0.0, predicted) is True
        written.append(r.core.wheels.throttle.value)
        assert r.us()[1] == pytest.approx(throttle_us(written[-1]), abs=TICK)
    assert written == pytest.approx(expected)


def test_the_rise_rate_is_a_config_key_and_restarts_from_the_pilots_throttle():
    r = rig(autopilot={"throttle_rise_per_s": 1.0, "throttle": 0.8})
    r.autonomous()
    r.clock.advance(0.1)
    r.core.autonomous_step(0.0, 0.8)
    assert r.core.wheels.throttle.value == pytest.approx(0.1)
    r.core.drive("a", 0.0, 0.6, takeover=True)
    r.clock.advance(0.1)
    r.core.drive("a", 0.0, 0.6)  # hands back at 0.6: the model goes on from there
    r.clock.advance(0.1)
    r.core.autonomous_step(0.0, 0.8)
    assert r.core.wheels.throttle.value == pytest.approx(0.7)
