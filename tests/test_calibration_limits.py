"""Finding 9: the failsafe pulse is never whatever calibration says.

Neutral must sit in a safe window (default 1400-1600 us) unless the config says
`throttle.neutral_override = true`; the failsafe and the ESC's arming never write
a pulse outside the calibrated reverse..forward range; `rolle calibrate` and the
page's calibrate message both honour the window.
"""

from __future__ import annotations

import pytest
from conftest import next_json
from helpers import TICK, throttle_us
from test_calibrate import calibrate, car  # noqa: F401  (car is a fixture)

from rolle import config
from rolle.config import ConfigError, ThrottleConfig
from rolle.hw.actuators import Throttle
from rolle.hw.fakebus import FakeBus, pulse_us
from rolle.hw.pca9685 import PCA9685


def test_neutral_outside_the_safe_window_is_a_one_line_config_error():
    with pytest.raises(ConfigError) as info:
        config.Config().replace(throttle={"neutral_us": 1950})
    text = str(info.value)
    assert "\n" not in text
    assert "throttle.neutral_us = 1950 us is outside the safe neutral window 1400..1600 us" in text
    assert "throttle.neutral_override = true" in text


def test_the_override_allows_a_neutral_outside_the_window(tmp_path):
    p = tmp_path / "rolle.toml"
    p.write_text("[throttle]\nreverse_us = 1000.0\nneutral_us = 1100.0\nneutral_override = true\n")
    assert config.load(p).throttle.neutral_us == 1100.0


def test_the_window_can_be_narrowed_and_must_be_ordered():
    cfg = config.Config().replace(throttle={"neutral_min_us": 1450, "neutral_max_us": 1550})
    with pytest.raises(ConfigError, match="outside the safe neutral window 1450..1550 us"):
        cfg.replace(throttle={"neutral_us": 1580})
    with pytest.raises(ConfigError, match="neutral_min_us 1600 must be below"):
        config.Config().replace(
            throttle={"neutral_min_us": 1600, "neutral_max_us": 1400, "neutral_override": True}
        )


@pytest.mark.parametrize("window", [(1450, 1700), (1300, 1500), (1000, 2000)])
def test_moving_the_window_outside_1400_1600_needs_the_override(window):
    low, high = window
    with pytest.raises(ConfigError) as info:
        config.Config().replace(throttle={"neutral_min_us": low, "neutral_max_us": high})
    text = str(info.value)
    assert "\n" not in text
    assert f"neutral_max_us = {low}..{high} us reaches outside the safe neutral window" in text
    assert "throttle.neutral_override = true" in text
    # With the override (an ESC measured to stop there), the same window is accepted.
    cfg = config.Config().replace(
        throttle={"neutral_min_us": low, "neutral_max_us": high, "neutral_override": True}
    )
    assert (cfg.throttle.neutral_min_us, cfg.throttle.neutral_max_us) == (low, high)


def test_the_window_moved_without_the_override_cannot_let_neutral_sit_at_1950(tmp_path):
    """Finding 8: the window alone must not be the way around the safe neutral."""
    p = tmp_path / "rolle.toml"
    p.write_text(
        "[throttle]\nneutral_us = 1950.0\nneutral_min_us = 1900.0\nneutral_max_us = 2000.0\n"
    )
    with pytest.raises(ConfigError, match="neutral_override = true"):
        config.load(p)


def test_failsafe_neutral_never_leaves_the_calibrated_range_even_unvalidated():
    bus = FakeBus()
    pwm = PCA9685(bus, frequency_hz=60.0)
    pwm.init()
    # Built without validate(): a neutral beyond full forward.
    t = Throttle(pwm, ThrottleConfig(reverse_us=1000, neutral_us=2300, forward_us=2000))
    t.set(0.5)
    t.neutral()
    assert pulse_us(bus, 8) == pytest.approx(2000, abs=TICK)
    assert t.pulse_us == 2000 and t.value == 0.0


async def test_calibrating_and_saving_neutral_1950_is_refused_and_nothing_written(daemon):
    ws = await daemon.ws()
    await ws.send_json(
        {
            "type": "calibrate",
            "throttle": {"neutral_us": 1950},
            "confirm_throttle": True,
            "save": True,
        }
    )
    err = await next_json(ws, "error")
    assert "outside the safe neutral window 1400..1600 us" in err["error"]
    assert "\n" not in err["error"]
    assert not daemon.car.config_file.exists()
    assert daemon.car.cfg.throttle.neutral_us == 1500
    # The pilot drives, then a Stop: the failsafe pulse is still the safe neutral.
    await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.5})
    await ws.send_json({"type": "stop"})
    await next_json(ws, "failsafe")
    assert throttle_us(daemon) == pytest.approx(1500, abs=TICK)
    await ws.close()


def test_rolle_calibrate_keeps_neutral_inside_the_window(car):  # noqa: F811
    path, bus = car
    answers = [
        "ok", "ok", "ok",  # steering as configured
        "y",  # wheels off the ground
        "1950", "ok",  # neutral: typed beyond the window, stopped at 1600
        "y", "++", "ok",  # forward 1650
        "y", "--", "ok",  # reverse 1550
        "y",  # write
    ]  # fmt: skip
    code, console = calibrate(path, bus, answers)
    assert code == 0, console.text
    assert config.load(path).throttle.neutral_us == 1600.0
    assert "the safe neutral window is 1400..1600 us" in console.text
