"""The car's forward camera: a pinhole camera over a flat ground, rendered by one
perspective warp of the top-down world map per detail level, with a sky panorama
above the horizon.

The ground is a plane, so the map-to-image transform is a homography: the cost of a
frame is a few OpenCV warps of the output's size, whatever the size of the world.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from rolle.config import Config
from rolle.sim.world import Lighting, World, coarser, noise

FORWARD_M = 0.06  # the camera sits this far ahead of the car's centre, over the front axle
MIP_FACTOR = 3  # each detail level is a third of the resolution of the one before
GRAIN_M = 0.001  # the fine grain texture's texel
GRAIN_TEXELS = 480  # its side: it tiles every 0.48 m, and divides by MIP_FACTOR
GRAIN_TILES = 5  # copies of it per side in memory: warps with a constant border are fast
# The footprint never leaves the tiled grain (a test checks): were it to, the grain there
# is 128, no change. A constant border, not a reflected one: its warp is 1.8x as fast.
GRAIN_BORDER = 128
ROLLING_BANDS = 6  # a rolling shutter is drawn as this many bands of rows, each with its pose
BLUR_STEP_PX = 2.0  # motion blur: one sample of the exposure per this much image motion
MAX_BLUR_TAPS = 7
BOX_BLUR_MAX_PX = 6.0  # smaller blur: vertical boxes; larger: the exposure sampled


@dataclass(frozen=True)
class CameraModel:
    width: int  # the upright image, after the mounting rotation
    height: int
    f: float  # focal length in pixels, square pixels
    height_m: float
    pitch: float  # radians below the horizontal
    forward_m: float = FORWARD_M

    @classmethod
    def from_config(cls, cfg: Config) -> CameraModel:
        """The sensor is cfg.camera's width x height; a camera mounted at 90 or 270
        degrees gives upright frames in portrait. The field of view spans the sensor's width."""
        w, h = cfg.camera.width, cfg.camera.height
        f = (w / 2) / math.tan(math.radians(cfg.sim.camera_hfov_deg) / 2)
        if cfg.camera.rotation in (90, 270):
            w, h = h, w
        return cls(w, h, f, cfg.sim.camera_height_m, math.radians(cfg.sim.camera_pitch_deg))

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2

    @property
    def horizon_row(self) -> float:
        """Image row of the horizon (may lie above the image when pitched far down)."""
        return self.cy - self.f * math.tan(self.pitch)

    def row_distance(self, row: float) -> float:
        """Ground distance ahead of the camera seen at an image row (inf at the horizon)."""
        below = math.atan((row - self.cy) / self.f) + self.pitch
        return math.inf if below <= 0 else self.height_m / math.tan(below)

    def image_from_world(self, x: float, y: float, yaw: float) -> np.ndarray:
        """3x3 homography: ground (X, Y, 1) in world metres to image pixels, for a car
        whose centre is at (x, y) heading yaw."""
        # K @ [r0 r1 -R c] written out: this runs several times a frame.
        c, s = math.cos(yaw), math.sin(yaw)
        ct, st = math.cos(self.pitch), math.sin(self.pitch)
        px, py = x + self.forward_m * c, y + self.forward_m * s
        along = c * px + s * py
        t0 = c * py - s * px
        t1 = st * along + ct * self.height_m
        t2 = st * self.height_m - ct * along
        f, cx, cy = self.f, self.cx, self.cy
        r2 = (ct * c, ct * s, t2)
        return np.array(
            [
                [f * s + cx * r2[0], -f * c + cx * r2[1], f * t0 + cx * t2],
                [-f * st * c + cy * r2[0], -f * st * s + cy * r2[1], f * t1 + cy * t2],
                r2,
            ]
        )

    def world_from_image(self, x: float, y: float, yaw: float) -> np.ndarray:
        """The inverse of image_from_world: image pixels (u, v, 1) to ground points."""
        return inv3(self.image_from_world(x, y, yaw))

    def camera_from_world(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """(R, c): a world point P (metres, z up) is R @ (P - c) in camera coordinates
        (x right, y down, z along the optical axis)."""
        c, s = math.cos(yaw), math.sin(yaw)
        ct, st = math.cos(self.pitch), math.sin(self.pitch)
        cam = np.array([x + self.forward_m * c, y + self.forward_m * s, self.height_m])
        rot = np.array([[s, -c, 0.0], [-st * c, -st * s, -ct], [ct * c, ct * s, -st]])
        return rot, cam

    def project3d(self, x, y, yaw, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image pixels (N x 2) and depths (N) of 3D world points (N x 3, z up)."""
        rot, cam = self.camera_from_world(x, y, yaw)
        p = (points - cam) @ rot.T
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.f * p[:, 0] / z + self.cx, self.f * p[:, 1] / z + self.cy], 1)
        return uv, z

    def project(self, x, y, yaw, points: np.ndarray) -> np.ndarray:
        """Image pixels of ground points (N x 2 world metres); NaN behind the camera."""
        h = self.image_from_world(x, y, yaw)
        p = np.column_stack([points, np.ones(len(points))]) @ h.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = p[:, :2] / p[:, 2:3]
        uv[p[:, 2] <= 1e-9] = np.nan
        return uv


class Renderer:
    """Renders upright frames of a world through a camera. Not thread-safe: one per thread."""

    def __init__(
        self,
        world: World,
        cam: CameraModel,
        seed: int = 0,
        *,
        vignetting: bool = True,
        moving_shadows: float = 0.0,
    ) -> None:
        self.world, self.cam = world, cam
        self.lighting = Lighting(seed)
        rng = np.random.default_rng([seed, 0x736B79])  # "sky"
        self.ground_top = max(0, min(cam.height, int(math.floor(cam.horizon_row)) + 1))
        self._levels = self._detail_levels()
        self._grain = self._grain_levels(rng)
        self._grain_top = min((top for top, *_ in self._grain), default=cam.height)
        self._grain_frame = np.empty((cam.height, cam.width), np.uint8)
        self._sky = self._sky_panorama(rng) if self.ground_top > 0 else None
        u = np.arange(cam.width) - cam.cx
        self._sky_cols = np.round(-cam.f * np.arctan(u / cam.f)).astype(np.int64)
        if vignetting:
            # The Pi camera v2's lens shading, as the ISP leaves it after its own correction.
            yy, xx = np.mgrid[0 : cam.height, 0 : cam.width]
            r2 = ((xx - cam.cx) ** 2 + (yy - cam.cy) ** 2) / (cam.cx**2 + cam.cy**2)
            vignette = np.clip(255 * (1 - 0.25 * r2**1.5), 0, 255).astype(np.uint8)
        else:
            vignette = np.full((cam.height, cam.width), 255, np.uint8)
        self._vignette = vignette
        self._shade = np.empty_like(vignette)
        self._frame = np.empty((cam.height, cam.width, 3), np.uint8)
        self._moving = MovingShadows(seed, moving_shadows) if moving_shadows > 0 else None
        self._mask = np.empty((cam.height, cam.width), np.uint8)

    def _detail_levels(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """(first row, end row, map, map_from_world) bands: rows that see the ground from
        afar sample coarser copies of the map, so distant tiles do not sparkle."""
        maps = self.world.pyramid(MIP_FACTOR, 3, 64)
        return self._bands(maps, self.world.res, beyond_last=True)

    def _grain_levels(
        self, rng: np.random.Generator
    ) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """Bands of a fine grain texture for the rows nearest the car, where the map's own
        pixels are magnified: concrete and grass keep their texture up close. The texture
        tiles; each level is stored as GRAIN_TILES x GRAIN_TILES copies, so a frame's
        footprint always fits inside it once shifted by whole periods (see _warp_grain)."""
        size = GRAIN_TEXELS
        grain = _periodic_noise(rng, size, size, 1.0) + 0.5 * _periodic_noise(rng, size, size, 5.0)
        texture = np.clip(128 * (1 + 0.08 * grain), 0, 255).astype(np.uint8)
        r = GRAIN_M
        m = np.array([[1 / r, 0, -self.world.x0 / r], [0, -1 / r, self.world.y1 / r], [0, 0, 1]])
        levels = [(texture, m), coarser(texture, m, MIP_FACTOR)]
        tiled = [(np.tile(img, (GRAIN_TILES, GRAIN_TILES)), m) for img, m in levels]
        return self._bands(tiled, r, beyond_last=False)

    def _bands(self, levels, res: float, beyond_last: bool) -> list:
        """Group rows by the pyramid level whose texel best fits their ground footprint.
        Rows coarser than the last level use it (beyond_last) or get no band at all."""
        bands: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        for row in range(self.ground_top, self.cam.height):
            texel = self._footprint(row) / res
            level = 0
            while level < len(levels) and texel > MIP_FACTOR ** (level + 0.5):
                level += 1
            if level == len(levels):
                if not beyond_last:
                    continue
                level -= 1
            if bands and bands[-1][2] is levels[level][0] and bands[-1][1] == row:
                bands[-1] = (bands[-1][0], row + 1, *levels[level])
            else:
                bands.append((row, row + 1, *levels[level]))
        return bands

    def _footprint(self, row: int) -> float:
        d = self.cam.row_distance(row + 0.5)
        if not math.isfinite(d):
            return math.inf
        d2 = self.cam.row_distance(row + 1.5)
        along = max(d - d2, 1e-6)
        across = math.hypot(d, self.cam.height_m) / self.cam.f
        return math.sqrt(along * across)

    def _sky_panorama(self, rng: np.random.Generator) -> np.ndarray:
        """360 degrees of sky with a distant tree line, one column per pixel of azimuth."""
        cam, rows = self.cam, self.ground_top
        width = int(round(2 * math.pi * cam.f))
        elev = np.arctan((cam.horizon_row - (np.arange(rows) + 0.5)) / cam.f)  # radians up
        top = np.array(rng.uniform([200, 150, 90], [245, 200, 150]), np.float32)
        low = np.array(rng.uniform([225, 215, 200], [250, 240, 235]), np.float32)
        mix = np.clip(elev / 0.6, 0, 1)[:, None, None]
        sky = (low * (1 - mix) + top * mix) * np.ones((1, width, 1), np.float32)
        clouds = np.clip(_periodic_noise(rng, rows, width, 40) * 1.5, 0, 1)[..., None]
        sky = sky * (1 - 0.6 * clouds) + 245 * 0.6 * clouds
        # The tree line: its height varies along the horizon, a few degrees high.
        crowns = _periodic_noise(rng, 1, width, 6)[0] + 0.6 * _periodic_noise(rng, 1, width, 30)[0]
        ridge = np.radians(0.6 + 2.2 * np.clip(crowns + 0.5, 0, None))
        trees = elev[:, None] < ridge[None, :]
        foliage = np.array(rng.uniform([30, 60, 40], [60, 100, 75]), np.float32)
        leaf = 1 + 0.3 * noise(rng, (rows, width), 2)
        sky[trees] = (foliage * leaf[..., None])[trees]
        sky *= np.asarray(self.world.look.light_bgr, np.float32)
        return np.clip(sky, 0, 255).astype(np.uint8)

    def _warp(self, bands, world_from_image, out, first: int, end: int, border=None) -> None:
        """Fill rows first..end of `out` from each band's image through the homography;
        outside an image, `border` (default: the world's border colour)."""
        for top, bottom, img, map_from_world in bands:
            top, bottom = max(top, first), min(bottom, end)
            if top >= bottom:
                continue
            m = map_from_world @ world_from_image @ np.array([[1, 0, 0], [0, 1, top], [0, 0, 1.0]])
            cv2.warpPerspective(
                img,
                m,
                (self.cam.width, bottom - top),
                dst=out[top:bottom],
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=self.world.border_bgr if border is None else border,
            )

    def _warp_grain(self, world_from_image, out, first: int, end: int) -> None:
        """The grain bands, each shifted by whole texture periods so that the texel under
        its middle lies in the middle copy of the tiled texture."""
        middle = GRAIN_TILES // 2
        for top, bottom, img, map_from_world in self._grain:
            top, bottom = max(top, first), min(bottom, end)
            if top >= bottom:
                continue
            period = img.shape[0] // GRAIN_TILES  # in this level's texels
            c = map_from_world @ world_from_image @ np.array([self.cam.cx, (top + bottom) / 2, 1.0])
            du = (math.floor(c[0] / c[2] / period) - middle) * period
            dv = (math.floor(c[1] / c[2] / period) - middle) * period
            shifted = np.array([[1, 0, -du], [0, 1, -dv], [0, 0, 1.0]]) @ map_from_world
            band = [(top, bottom, img, shifted)]
            self._warp(band, world_from_image, out, top, bottom, GRAIN_BORDER)

    def render(
        self,
        x: float,
        y: float,
        yaw: float,
        t: float = 0.0,
        rows: tuple[int, int] | None = None,
        *,
        motion: tuple[float, float, float] | None = None,
        exposure_s: float = 0.0,
        readout_s: float = 0.0,
    ) -> np.ndarray:
        """The upright frame seen from a car whose centre is at (x, y) heading yaw, at
        simulated time t (for the light). Returns a new array.

        `rows` (first, end) renders only that band, black elsewhere: what a model
        that crops the frame needs, at a fraction of the cost. The band's pixels are
        the same as in a full frame.

        With the car's `motion` (world velocity of its centre, m/s, and yaw rate, rad/s),
        an exposure blurs the frame along the image motion it causes, and a readout time
        (signed: negative when the bottom row is read first) gives each band of rows the
        pose at the moment it was read: the rolling shutter."""
        cam = self.cam
        first, end = rows if rows is not None else (0, cam.height)
        frame = self._frame
        if rows is not None:
            frame[:first] = 0
            frame[end:] = 0
        shade = self._shade
        shade[first:end] = self._vignette[first:end]
        for a, b, pose in self._segments(x, y, yaw, first, end, motion, readout_s):
            world_from_image = cam.world_from_image(*pose)
            self._warp(self._levels, world_from_image, frame, a, b)
            # One multiply applies the vignette and, near the car, the grain.
            grain_first = max(a, self._grain_top)
            if grain_first < b:
                grain = self._grain_frame
                self._warp_grain(world_from_image, grain, grain_first, b)
                g = slice(grain_first, b)
                cv2.multiply(shade[g], grain[g], dst=shade[g], scale=1 / 128)
            ground = max(a, self.ground_top)
            if self._moving is not None and ground < b:
                g = slice(ground, b)
                self._moving.draw(world_from_image, self._mask, ground, b, t)
                cv2.multiply(shade[g], self._mask[g], dst=shade[g], scale=1 / 255)
            sky_end = min(self.ground_top, b)
            if self._sky is not None and a < sky_end:
                cols = (self._sky_cols + int(round(cam.f * pose[2]))) % self._sky.shape[1]
                frame[a:sky_end] = self._sky[a:sky_end][:, cols]
        props = getattr(self.world, "props", None)
        if props is not None:
            props.draw(frame, cam, x, y, yaw, first, end)
        band = slice(first, end)
        out = np.empty_like(frame)
        out[:first] = 0
        out[end:] = 0
        shade3 = cv2.cvtColor(shade[band], cv2.COLOR_GRAY2BGR)
        cv2.multiply(frame[band], shade3, dst=out[band], scale=self.lighting.gain(t) / 255)
        if motion is not None and exposure_s > 0:
            self._blur(out, x, y, yaw, motion, exposure_s, first, end)
        return out

    def _segments(self, x, y, yaw, first, end, motion, readout_s):
        """Bands of rows with the pose each was read at (one band without a rolling shutter)."""
        if motion is None or readout_s == 0 or end - first < 8:
            return [(first, end, (x, y, yaw))]
        vx, vy, r = motion
        h = self.cam.height
        edges = np.linspace(first, end, ROLLING_BANDS + 1).round().astype(int)
        out = []
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            if b <= a:
                continue
            dt = readout_s * ((a + b) / 2 / h - 0.5)
            out.append((int(a), int(b), (x + vx * dt, y + vy * dt, yaw + r * dt)))
        return out

    def _blur(self, out, x, y, yaw, motion, exposure_s, first, end) -> None:
        """Average the frame over the exposure: copies of it moved by the image motion
        between the exposure's middle and evenly spaced moments across it (the ground's
        motion is a homography; the sky only turns with the car)."""
        cam = self.cam
        vx, vy, r = motion
        half = exposure_s / 2
        mid_inv = cam.world_from_image(x, y, yaw)

        def moved(dt: float) -> np.ndarray:  # mid-exposure pixels -> pixels at mid + dt
            return cam.image_from_world(x + vx * dt, y + vy * dt, yaw + r * dt) @ mid_inv

        ground = max(first, self.ground_top + 1)
        sky_px = abs(cam.f * r * exposure_s)
        if self._sky is not None and first < min(ground, end) and sky_px >= BLUR_STEP_PX:
            k = int(round(sky_px)) | 1
            sky = out[first : min(ground, end)]
            cv2.blur(sky, (k, 1), dst=sky, borderType=cv2.BORDER_REPLICATE)
        if ground >= end:
            return
        # How far the image moves over the exposure, row by row: the ground near the car
        # streams past, the far ground hardly moves. Only rows that move are blurred.
        rows, probe = self._blur_probe(ground, end)
        a, b = moved(half) @ probe, moved(-half) @ probe
        travel = np.hypot(*(a[:2] / a[2] - b[:2] / b[2]))
        travel = np.maximum(travel[:9], travel[9:]).tolist()  # plain floats from here
        moving = [i for i, px in enumerate(travel) if px >= BLUR_STEP_PX]
        if not moving:
            return
        longest = max(travel)
        if longest <= BOX_BLUR_MAX_PX:
            # A few pixels near the bottom: the motion there is mostly down the image, and
            # a vertical box as long as it, band by band, is all the eye (or a model) sees.
            for i in moving:
                a = int(rows[i - 1]) if i > 0 else ground
                b = int(rows[i]) + 1 if i < len(rows) - 1 else end
                k = round(travel[i])
                if k >= 2:
                    part = out[a:b]
                    cv2.blur(part, (1, k), dst=part, borderType=cv2.BORDER_REPLICATE)
            return
        top = int(rows[max(0, moving[0] - 1)])
        taps = min(MAX_BLUR_TAPS, math.ceil(longest / BLUR_STEP_PX))
        band = out[top:end]
        shift = np.array([[1, 0, 0], [0, 1, top], [0, 0, 1.0]])
        unshift = np.array([[1, 0, 0], [0, 1, -top], [0, 0, 1.0]])
        acc = band.copy()
        tmp = np.empty_like(band)
        for j in range(taps):
            dt = exposure_s * ((j + 0.5) / taps - 0.5)
            # The tap's pixel p shows what the middle of the exposure saw at moved(dt)^-1 p.
            m = unshift @ inv3(moved(dt)) @ shift
            cv2.warpPerspective(
                band,
                m,
                (cam.width, end - top),
                dst=tmp,
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REPLICATE,
            )
            if j == 0:
                acc[:] = tmp
            else:  # a running mean of the taps
                cv2.addWeighted(acc, j / (j + 1), tmp, 1 / (j + 1), 0, dst=acc)
        band[:] = acc

    @functools.lru_cache(maxsize=16)  # noqa: B019 - a few bands per renderer
    def _blur_probe(self, first: int, end: int) -> tuple[list[float], np.ndarray]:
        """Rows down the band, and points at both ends of each, to measure image motion."""
        rows = np.linspace(first, end - 1, 9)
        side = np.concatenate([np.zeros(9), np.full(9, self.cam.width - 1.0)])
        return rows.tolist(), np.stack([side, np.concatenate([rows, rows]), np.ones(18)])


class MovingShadows:
    """Hard-edged shadows that sweep over the ground: leaves and branches tossed by the
    wind, clouds driven across the sun. A tiling texture in world metres, drifting."""

    RES_M = 0.02
    SIDE = 512  # texels: the pattern repeats every 10.24 m

    def __init__(self, seed: int, strength: float) -> None:
        rng = np.random.default_rng([seed, 0x6D6F7665])  # "move"
        n = self.SIDE
        field = _periodic_noise(rng, n, n, 14.0) + 0.5 * _periodic_noise(rng, n, n, 4.0)
        hard = np.clip((field - 0.25) * 12.0, 0, 1)  # sharp edges: a bright sun
        texture = np.clip(255 * (1 - strength * hard), 0, 255).astype(np.uint8)
        # Three by three copies: a band's footprint, shifted by whole periods, fits inside
        # (warps with a constant border are much faster than with a wrapping one).
        self.texture = np.tile(texture, (3, 3))
        a = rng.uniform(0, 2 * math.pi)
        speed = rng.uniform(0.4, 0.9)  # m/s
        self.wind = (speed * math.cos(a), speed * math.sin(a))
        self.sway = rng.uniform(0.1, 0.25)  # m: branches swinging
        self.sway_hz = rng.uniform(0.3, 0.8)

    def draw(self, world_from_image, out, first: int, end: int, t: float) -> None:
        wobble = self.sway * math.sin(2 * math.pi * self.sway_hz * t)
        ox = self.wind[0] * t + wobble
        oy = self.wind[1] * t + 0.5 * wobble
        r, n = self.RES_M, self.SIDE
        tex_from_world = np.array([[1 / r, 0, -ox / r], [0, -1 / r, oy / r], [0, 0, 1.0]])
        m = tex_from_world @ world_from_image
        c = m @ np.array([out.shape[1] / 2, (first + end) / 2, 1.0])
        du = (math.floor(c[0] / c[2] / n) - 1) * n
        dv = (math.floor(c[1] / c[2] / n) - 1) * n
        m = np.array([[1, 0, -du], [0, 1, -dv], [0, 0, 1.0]]) @ m
        m = m @ np.array([[1, 0, 0], [0, 1, first], [0, 0, 1.0]])
        cv2.warpPerspective(
            self.texture,
            m,
            (out.shape[1], end - first),
            dst=out[first:end],
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=255,
        )


def inv3(m: np.ndarray) -> np.ndarray:
    """The inverse of a 3x3 matrix by its adjugate: cheaper than np.linalg.inv for one."""
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    k = 1.0 / det
    return np.array(
        [
            [A * k, (c * h - b * i) * k, (b * f - c * e) * k],
            [B * k, (a * i - c * g) * k, (c * d - a * f) * k],
            [C * k, (b * g - a * h) * k, (a * e - b * d) * k],
        ]
    )


def _periodic_noise(rng: np.random.Generator, rows: int, width: int, cell: float) -> np.ndarray:
    """Smooth noise in about [-1, 1] that wraps around horizontally, for a panorama."""
    h = max(rows, 8)
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(width)[None, :]
    spectrum = np.exp(-((fx**2 + fy**2) * (math.pi * cell) ** 2))
    field = np.fft.ifft2(np.fft.fft2(rng.standard_normal((h, width))) * spectrum).real
    return (field[:rows] * (0.6 / (field.std() + 1e-12))).astype(np.float32)
