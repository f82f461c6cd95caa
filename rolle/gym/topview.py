"""The environment's render(): the page's top-down map with the car's trace and its body.

The map and its transform are the simulator's (Simulator.map_png, map_transform); this
draws on a scaled copy, in world metres: u = (x - x0) * px_per_m, v = (y1 - y) * px_per_m.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from rolle.sim.car import Car

TRACE_BGR = (0, 140, 255)  # orange
BODY_BGR = (40, 40, 220)  # red
NOSE_BGR = (255, 255, 255)


def draw(
    background: np.ndarray,
    transform: dict,
    scale: float,
    trace: list[list[tuple[float, float]]],
    car: Car,
) -> np.ndarray:
    """An RGB top view: `background` (BGR, the map scaled by `scale`) with the trace's
    pieces as lines and the car's body as a rectangle, its front edge white."""
    img = background.copy()
    k = transform["px_per_m"] * scale
    sub = 4  # OpenCV's fixed point: smooth lines at sub-pixel positions

    def pixels(xy) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        uv = np.stack([(xy[:, 0] - transform["x0"]) * k, (transform["y1"] - xy[:, 1]) * k], 1)
        return np.round(uv * (1 << sub)).astype(np.int32)

    lines = [pixels(piece) for piece in trace if len(piece) > 1]
    if lines:
        cv2.polylines(img, lines, False, TRACE_BGR, 2, cv2.LINE_AA, sub)
    (cx, cy), yaw = car.centre, car.s.yaw
    half_l, half_w = car.p.length_m / 2, car.p.body_width_m / 2
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [
        (cx + c * a - s * b, cy + s * a + c * b)
        for a, b in ((half_l, half_w), (-half_l, half_w), (-half_l, -half_w), (half_l, -half_w))
    ]
    body = pixels(corners)
    cv2.fillPoly(img, [body], BODY_BGR, cv2.LINE_AA, sub)
    cv2.line(img, tuple(body[0]), tuple(body[3]), NOSE_BGR, 2, cv2.LINE_AA, sub)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
