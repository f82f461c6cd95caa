"""The simulated camera: the path is where it should be, frames leave as the sensor's would."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rolle.config import Config
from rolle.hardware import started_actuators
from rolle.hw.camera import Capture
from rolle.sim.simulator import Simulator
from rolle.sim.track import load_track
from rolle.sim.world import World


@pytest.fixture(scope="module")
def oval_sim():
    cfg = Config()
    bus, _, _ = started_actuators(cfg)
    sim = Simulator(cfg, bus, "oval", realtime=False)
    sim.prepare()  # build the world once for the module
    return sim


def lawn_mask(row: np.ndarray) -> np.ndarray:
    b, g, r = (row[:, k].astype(int) for k in range(3))
    return g - (b + r) / 2 > 25


def path_columns(sim: Simulator, distance_m: float) -> tuple[int, np.ndarray]:
    cam = sim.camera_model
    rows = [r for r in range(cam.height) if cam.row_distance(r) <= distance_m]
    row = rows[0]
    image = sim.render()
    return row, np.nonzero(~lawn_mask(image[row]))[0]


def put_car(sim: Simulator, index: int, left_m: float = 0.0) -> None:
    t = sim.track
    x, y = t.xy[index] + t.normal[index] * left_m
    sim.car.place(x, y, t.yaw(index))


def test_the_path_is_visible_ahead_between_lawns(oval_sim):
    put_car(oval_sim, 20)  # on the oval's first straight, on the centreline
    row, cols = path_columns(oval_sim, 2.0)
    cam = oval_sim.camera_model
    assert len(cols) > 40
    assert abs(cols.mean() - cam.cx) < 0.05 * cam.width
    image = oval_sim.render()
    lawn = lawn_mask(image[row])
    assert lawn[:20].all() and lawn[-20:].all()  # lawn on both sides of the path
    # The path's edges are where the camera model projects them.
    t = oval_sim.track
    ahead = t.nearest(*(t.xy[20] + t.tangent[20] * 2.0))
    edges = np.array(
        [t.xy[ahead] + t.normal[ahead] * t.width / 2, t.xy[ahead] - t.normal[ahead] * t.width / 2]
    )
    x, y = oval_sim.car.centre
    u = cam.project(x, y, oval_sim.car.s.yaw, edges)[:, 0]
    assert cols.min() == pytest.approx(u.min(), abs=6)
    assert cols.max() == pytest.approx(u.max(), abs=6)


def test_the_path_shifts_in_the_image_when_the_car_moves_off_centre(oval_sim):
    put_car(oval_sim, 20)
    _, centred = path_columns(oval_sim, 2.0)
    put_car(oval_sim, 20, left_m=0.25)
    _, left = path_columns(oval_sim, 2.0)
    put_car(oval_sim, 20, left_m=-0.25)
    _, right = path_columns(oval_sim, 2.0)
    # Moved left, the path lies to the right of the image centre, and vice versa.
    assert left.mean() - centred.mean() > 20
    assert right.mean() - centred.mean() < -20


def test_the_bottom_of_the_frame_is_tiles_and_the_top_is_sky(oval_sim):
    put_car(oval_sim, 20)
    image = oval_sim.render()
    assert not lawn_mask(image[-1]).any()
    sky = image[0].astype(int)
    assert (sky[:, 0] > sky[:, 2]).mean() > 0.5 or sky.mean() > 150  # bluish or bright


def test_rendering_only_the_cropped_rows_gives_the_same_pixels(oval_sim):
    put_car(oval_sim, 40, left_m=0.1)
    full = oval_sim.render()
    band = oval_sim.render(rows=(84, 240))
    assert np.array_equal(band[84:], full[84:])
    assert not band[:84].any()


def test_frames_leave_upside_down_when_the_camera_is_mounted_that_way():
    frames = {}
    for rotation in (0, 180, 90):
        cfg = Config().replace(camera={"rotation": rotation})
        # First frames of fresh simulators: one seed, the same noise and the same AE state.
        sims = [Simulator(cfg, started_actuators(cfg)[0], "oval", realtime=False) for _ in "ab"]
        upright = Capture(sims[0].camera, rotation).read().image
        raw, _, info = sims[1].camera.read()
        assert raw.shape == (cfg.camera.height, cfg.camera.width, 3)  # the sensor's size
        frames[rotation] = (raw, upright)
        assert "x" in info["sim"] and "yaw" in info["sim"]
    raw0, up0 = frames[0]
    raw180, up180 = frames[180]
    assert np.array_equal(raw180, cv2.rotate(up0, cv2.ROTATE_180))
    assert np.array_equal(up180, up0)  # once Capture turns it, the frame is the same
    assert frames[90][1].shape == (320, 240, 3)  # a camera on its side sees portrait


def test_the_same_seed_builds_the_same_world_and_another_seed_another():
    track = load_track("oval")
    a, b, c = World(track, 3), World(track, 3), World(track, 4)  # not the shared cache
    assert np.array_equal(a.image, b.image)
    assert np.abs(a.image.astype(int) - c.image.astype(int)).mean() > 5


@pytest.mark.parametrize(
    "sim_cfg",
    [
        {},
        {"camera_pitch_deg": 17.0, "camera_height_m": 0.11},  # the suite's pitch and height
        {"camera_pitch_deg": 23.0, "camera_height_m": 0.13},
        {"camera_pitch_deg": 0.0, "camera_height_m": 0.02},  # the ends of their ranges
        {"camera_pitch_deg": 80.0, "camera_height_m": 1.0, "camera_hfov_deg": 170.0},
        {"camera_hfov_deg": 120.0, "camera_height_m": 0.3},
    ],
)
def test_the_grain_near_the_car_never_reaches_the_edge_of_its_tiled_texture(sim_cfg, monkeypatch):
    """The grain is warped with a constant border (fast): every pixel must come from the
    texture. Were the border 0, a pixel that reached it would come out darker than any texel."""
    import rolle.sim.camera as camera

    monkeypatch.setattr(camera, "GRAIN_BORDER", 0)
    cfg = Config().replace(sim={"motion_blur": False, **sim_cfg})
    sim = Simulator(cfg, started_actuators(cfg)[0], "oval", realtime=False)
    r = sim.renderer
    if not r._grain:
        pytest.skip("this camera sees no ground close enough for the grain")
    darkest = min(int(img.min()) for *_, img, _m in r._grain)
    rng = np.random.default_rng(3)
    x0, y0, x1, y1 = sim.track.bounds(0.5)
    poses = rng.uniform((x0, y0, -np.pi), (x1, y1, np.pi), (60, 3))
    for x, y, yaw in poses:
        r.render(x, y, yaw)
        assert int(r._grain_frame[r._grain_top :].min()) >= darkest, (x, y, yaw)
