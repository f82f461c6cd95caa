"""The one rule by which a model's own throttle may drive the car.

A model that predicts throttle (its one output [N, 2], `rolle.outputs` =
"steering,throttle") does not put that number on the wheels as it is. In autonomous mode
the car drives with

    min(clip(predicted, 0, cap), previous + rise_per_s * dt)

- `cap` is `[autopilot] throttle` (the page's Autonomous throttle slider): a model never
  goes faster than the user allows, and a cap of 0 or below stops it. `[throttle]
  max_forward` still scales the result, as it scales every throttle (rolle.hw.actuators).
- never below 0: a model never reverses the car (nor brakes it by reversing);
- rising at most `rise_per_s` (`[autopilot] throttle_rise_per_s`) per second from the
  throttle the model last drove with; falling is never limited (slowing is always safe);
- NaN or infinity (in the prediction, the cap or the time step) is a fault
  (`ThrottleFault`): the caller stops the car, as for a NaN steering.

Pure: no clock, no state. The caller keeps `previous` (0 when the model did not drive
the last frame) and the time between frames.
"""

from __future__ import annotations

import math


class ThrottleFault(ValueError):
    """A throttle the car must not drive with: the caller goes neutral."""


def model_throttle(
    predicted: float, *, previous: float, dt_s: float, cap: float, rise_per_s: float
) -> float:
    """The throttle a model's prediction drives with; ThrottleFault for NaN or infinity."""
    for name, value in (("throttle", predicted), ("previous throttle", previous)):
        if not math.isfinite(value):
            raise ThrottleFault(f"the model answered {value} {name}, not a finite number")
    if not (math.isfinite(cap) and math.isfinite(dt_s) and math.isfinite(rise_per_s)):
        raise ThrottleFault(f"cap {cap}, time step {dt_s} or rise {rise_per_s} is not finite")
    top = max(0.0, min(cap, 1.0))
    wanted = min(max(predicted, 0.0), top)
    ceiling = max(previous, 0.0) + max(rise_per_s, 0.0) * max(dt_s, 0.0)
    return min(wanted, ceiling)
