"""rolle.car.throttle: how a model's own throttle may drive the car (issue 21, item 3)."""

from __future__ import annotations

import math

import pytest

from rolle.car.throttle import ThrottleFault, model_throttle

RISE = 2.0  # per second

CASES = [
    # predicted, previous, dt_s, cap, want: why
    (0.25, 0.25, 0.05, 1.0, 0.25, "within the cap and the rise: as predicted"),
    (0.9, 0.9, 0.05, 0.3, 0.3, "over the cap: the cap"),
    (1.7, 1.0, 0.05, 1.0, 1.0, "over full: the cap (1)"),
    (-0.6, 0.2, 0.05, 1.0, 0.0, "reverse: never, 0"),
    (0.5, 0.0, 0.05, 1.0, 0.1, "rising: at most rise * dt above the last"),
    (0.5, 0.3, 0.05, 1.0, 0.4, "rising from where it was"),
    (0.5, 0.0, 0.0, 1.0, 0.0, "no time passed: no rise"),
    (0.0, 0.9, 0.05, 1.0, 0.0, "falling: at once"),
    (0.5, 0.9, 0.05, 0.3, 0.3, "a cap lowered under the last: at once"),
    (0.5, 0.2, 0.05, 0.0, 0.0, "cap 0: stopped"),
    (0.5, 0.2, 0.05, -0.4, 0.0, "a negative cap never reverses"),
    (0.5, 0.0, 10.0, 0.3, 0.3, "a long gap rises no higher than the cap"),
    (0.5, 0.0, -1.0, 1.0, 0.0, "a clock that went back gives no rise"),
]


@pytest.mark.parametrize(("predicted", "previous", "dt", "cap", "want", "why"), CASES)
def test_the_model_throttle_is_clipped_and_rate_limited(predicted, previous, dt, cap, want, why):
    got = model_throttle(predicted, previous=previous, dt_s=dt, cap=cap, rise_per_s=RISE)
    assert got == pytest.approx(want, abs=1e-12), why


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_throttle_that_is_not_finite_is_a_fault(bad):
    with pytest.raises(ThrottleFault, match="not a finite number"):
        model_throttle(bad, previous=0.1, dt_s=0.05, cap=1.0, rise_per_s=RISE)


@pytest.mark.parametrize("field", ["previous", "dt_s", "cap"])
def test_a_non_finite_state_is_a_fault_too(field):
    kwargs = {"previous": 0.1, "dt_s": 0.05, "cap": 1.0, "rise_per_s": RISE, field: math.nan}
    with pytest.raises(ThrottleFault):
        model_throttle(0.2, **kwargs)


def test_rising_from_rest_to_the_cap_takes_cap_over_rate_seconds():
    thr, t, dt = 0.0, 0.0, 0.05
    while thr < 0.8 and t < 5.0:
        thr = model_throttle(1.0, previous=thr, dt_s=dt, cap=0.8, rise_per_s=RISE)
        t += dt
    assert thr == pytest.approx(0.8) and t == pytest.approx(0.8 / RISE, abs=dt)
