"""Camera realism: each effect does what a real camera does, and each switches off."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rolle.config import Config
from rolle.hardware import started_actuators
from rolle.sim.sensor import distortion_maps
from rolle.sim.simulator import Simulator

ALL_OFF = {
    "motion_blur": False,
    "noise": False,
    "auto_exposure": False,
    "white_balance": False,
    "lens_distortion": False,
}


def moving_sim(speed: float = 0.0, index: int = 30, **sim) -> Simulator:
    cfg = Config().replace(sim=sim) if sim else Config()
    bus, _, _ = started_actuators(cfg)
    s = Simulator(cfg, bus, "oval", realtime=False)
    s.car.place(*s.track.pose(index), speed=speed)
    return s


def settle(sim: Simulator, frames: int = 40) -> np.ndarray:
    """The frame after the AE and AWB have had `frames` frames (standing still) to adapt."""
    for _ in range(frames):
        image = sim.expose()
    return image


def sharpness(image: np.ndarray) -> float:
    grey = cv2.cvtColor(image[160:], cv2.COLOR_BGR2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_32F).var())


def test_with_every_effect_off_the_camera_delivers_the_pinhole_scene():
    sim = moving_sim(speed=1.0, **ALL_OFF)
    assert np.array_equal(sim.expose(), sim.render())


def test_motion_blur_grows_with_speed_and_exposure():
    still = sharpness(moving_sim(0.0, min_exposure_s=0.02).expose())
    daylight = sharpness(moving_sim(1.5).expose())
    long_exposure = sharpness(moving_sim(1.5, min_exposure_s=0.02).expose())
    assert long_exposure < 0.6 * daylight
    assert daylight < still


def test_auto_exposure_brings_the_frame_back_when_the_light_drops():
    sim = moving_sim()
    bright = settle(sim).mean()
    daylight_exposure = sim.sensor.exposure_s
    sim.sensor.light = 0.25  # a cloud in front of the sun
    first = sim.expose().mean()
    later = settle(sim).mean()
    assert first < 0.5 * bright  # the AE needs a few frames to catch up
    assert later == pytest.approx(bright, rel=0.15)
    assert sim.sensor.exposure_s > 3 * daylight_exposure


def test_low_light_means_long_exposures_high_gain_and_more_noise():
    def noise(sim):
        settle(sim)
        a, b = sim.expose().astype(int), sim.expose().astype(int)
        return float(np.abs(a - b)[120:].mean()), sim.sensor

    day, day_sensor = noise(moving_sim())
    dusk, dusk_sensor = noise(moving_sim(light=0.03))
    assert dusk_sensor.exposure_s == pytest.approx(0.95 / 32)  # as long as the frame allows
    assert dusk_sensor.gain > 2 * day_sensor.gain
    assert dusk > 1.5 * day


def test_noise_is_new_each_frame_with_the_configured_strength():
    """The noise of a still scene differs from frame to frame (a window of the bank at a
    new offset, its sign drawn too) and its standard deviation is the configured one."""
    from rolle.sim.sensor import READ_NOISE, SHOT_NOISE

    sim = moving_sim(auto_exposure=False, white_balance=False, lens_distortion=False)
    scene = sim.render()
    noises = [sim.sensor.develop(scene, None).astype(np.float32) - scene for _ in range(12)]
    level, gain = float(np.mean(scene)), sim.sensor.gain
    sigma = np.sqrt(SHOT_NOISE * level * gain + (READ_NOISE * gain) ** 2)
    want = np.sqrt(sigma**2 + 1 / 12)  # and the rounding to 8 bits
    inside = (scene > 20) & (scene < 235)  # away from black and white, where it is clipped
    for n in noises:
        assert float(np.std(n[inside])) == pytest.approx(want, rel=0.2)
    for a, b in zip(noises, noises[1:], strict=False):
        a, b = a - a.mean(), b - b.mean()
        assert abs(float((a * b).mean() / (a.std() * b.std()))) < 0.2  # not the same pattern


def test_noise_switches_off():
    sim = moving_sim(noise=False, auto_exposure=False, white_balance=False)
    assert np.array_equal(sim.expose(), sim.expose())


def test_white_balance_takes_out_part_of_the_lights_colour():
    def red_over_blue(image):
        b, _, r, _ = cv2.mean(image[120:])
        return r / b

    sim = moving_sim()  # seed 0: a cool morning light, blue over red
    cast = red_over_blue(sim.render())
    balanced = red_over_blue(settle(sim, 60))
    assert cast < 0.96
    assert cast < balanced < 1.0  # partly: AWB sees the lawn's colour as well as the light's


def test_the_lens_distorts_as_the_pi_camera_v2_calibration_says():
    map1, _ = distortion_maps(320, 240, 265.0)
    cx, cy = 159, 119
    assert tuple(map1[cy, cx]) == (cx, cy)  # the centre stays
    # Half way to the side, k1 > 0 dominates: the delivered image is stretched outwards,
    # so each of its pixels comes from nearer the centre of the pinhole image.
    src_x = map1[cy, cx + 140][0]
    assert 135 < src_x - cx < 139


def test_rolling_shutter_shears_the_frame_while_turning():
    sim = moving_sim(0.0)
    r = sim.renderer
    x, y, yaw = sim.track.pose(30)
    turning = (0.0, 0.0, 3.0)  # rad/s, on the spot
    plain = r.render(x, y, yaw, motion=turning).astype(int)
    sheared = r.render(x, y, yaw, motion=turning, readout_s=0.023).astype(int)
    diff = np.abs(plain - sheared).mean(axis=(1, 2))
    # The middle rows are read at the frame's timestamp; the top and the bottom are not.
    assert diff[110:130].mean() < 0.3 * diff[200:].mean()


def test_jpeg_artefacts_when_switched_on():
    clean = moving_sim(**ALL_OFF).expose().astype(int)
    jpeg = moving_sim(**ALL_OFF, jpeg=True).expose().astype(int)
    d = np.abs(clean - jpeg).mean()
    assert 0.2 < d < 4


def test_moving_shadows_sweep_over_the_ground():
    def change(strength):
        sim = moving_sim(moving_shadows=strength, **ALL_OFF)
        a = sim.expose().astype(int)
        sim.t += 1.0
        return float(np.abs(a - sim.expose().astype(int)).mean())

    assert change(0.7) > 3 * change(0.0)  # more than the passing clouds' light
