"""The ground seen from above: grey tiles with grout lines along the track, textured lawn
everywhere else, shadows cast across both. Built once per world as a BGR image in
which pixel (u, v) covers world point (x0 + u * res, y1 - v * res): north is up.

Everything that varies (colours, tile size and bond, lawn texture, mowing stripes,
the sun's direction, the shadows, the light's colour) is drawn from one seeded
numpy Generator, so a seed is a place and a time of day.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from rolle.sim import worldcache
from rolle.sim.track import Track

MARGIN_M = 3.0  # lawn around the track's bounding box
BASE_RES_M = 0.005  # metres per map pixel
MAX_PIXELS = 16_000_000  # bigger tracks get a coarser map rather than gigabytes
MAX_SIDE = 8000  # OpenCV's warps need sides well under 32767


@dataclass(frozen=True)
class Look:
    """The seeded appearance of one world."""

    tile_bgr: tuple[float, float, float]
    tile_m: float  # across the path
    tile_aspect: float  # length along the path / width across
    tile_offset: float  # where the first grout line across lies, in tiles from the edge
    staggered: bool
    grout_m: float
    grout_dark: float
    lawn_bgr: tuple[float, float, float]
    stripes: bool
    light_bgr: tuple[float, float, float]  # the light's colour and strength
    sun_azimuth: float
    shadow_strength: float
    # What `[sim] randomize` varies beyond the above (these defaults: the plain garden).
    style: str = "concrete"
    speckle: float = 0.05  # grain of the stone, per pixel
    mottle: float = 0.04  # cloudiness across a tile
    grout_bgr: tuple[float, float, float] | None = None  # None: a darker shade of the tile
    edge: str = "plain"  # "plain", "line" (painted), "tape" or "kerb"
    edge_bgr: tuple[float, float, float] = (0.0, 0.0, 0.0)
    edge_w: float = 0.0  # metres across
    edge_inset: float = 0.0  # metres from the path's edge to the line's outer side
    flowers: float = 0.0  # share of the lawn in daisies and buttercups
    leaves: int = 0  # fallen leaves per square metre of lawn
    shadow_factor: float = 1.0  # how many shadows, relative to the plain garden's
    props: float = 0.0  # things beside the path (cones, chairs, feet) per metre of path

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Look:
        grey = rng.uniform(115, 180)
        warm = rng.uniform(-8, 8)
        lawn_g = rng.uniform(95, 150)
        temp = rng.uniform(-1, 1)  # -1 cool morning light .. +1 warm evening light
        gain = rng.uniform(0.75, 1.2)
        return cls(
            tile_bgr=(grey - warm, grey, grey + warm),
            tile_m=float(rng.uniform(0.28, 0.5)),
            tile_aspect=float(rng.choice([1.0, rng.uniform(1.0, 1.6)])),
            tile_offset=float(rng.choice([0.0, rng.uniform(0, 1)])),
            staggered=bool(rng.random() < 0.5),
            grout_m=float(rng.uniform(0.008, 0.016)),
            grout_dark=float(rng.uniform(0.45, 0.65)),
            lawn_bgr=(
                lawn_g * rng.uniform(0.25, 0.45),
                lawn_g,
                lawn_g * rng.uniform(0.55, 0.85),
            ),
            stripes=bool(rng.random() < 0.4),
            light_bgr=(gain * (1 - 0.07 * temp), gain, gain * (1 + 0.07 * temp)),
            sun_azimuth=float(rng.uniform(0, 2 * math.pi)),
            shadow_strength=float(rng.uniform(0.35, 0.6)),
        )


# Tile styles for `[sim] randomize`: (B, G, R) low and high, tile size across (m), aspects,
# speckle, mottle, and the grout's colours. Evaluation's "unseen textures" draws from
# UNSEEN_STYLES only, which randomize never uses: a model never trains on them.
STYLES = {
    "concrete": ((115, 115, 115), (180, 180, 180), (0.28, 0.5), (1.0, 1.6), 0.05, 0.04),
    "sandstone": ((120, 150, 175), (160, 185, 215), (0.3, 0.6), (1.0, 1.5), 0.04, 0.10),
    "granite": ((105, 105, 110), (170, 170, 175), (0.3, 0.6), (1.0, 1.2), 0.16, 0.03),
    "brick": ((45, 65, 115), (80, 100, 170), (0.1, 0.2), (2.0, 2.0), 0.07, 0.06),
    "bluestone": ((110, 100, 90), (145, 130, 120), (0.4, 0.7), (1.0, 1.8), 0.05, 0.05),
}
UNSEEN_STYLES = {
    "terracotta": ((55, 100, 165), (90, 140, 210), (0.2, 0.3), (1.0, 1.0), 0.04, 0.05),
    "slate": ((70, 80, 72), (100, 105, 98), (0.35, 0.6), (1.0, 1.4), 0.03, 0.06),
}
TAPE_BGR = [
    (200, 110, 20),
    (30, 200, 230),
    (40, 40, 200),
    (35, 35, 35),
    (235, 235, 235),
    (30, 130, 240),
]


def draw_random_look(rng: np.random.Generator, unseen: bool = False) -> Look:
    """A randomised world's look: the tile style, grout, edges, lawn, sun and shadows."""
    styles = UNSEEN_STYLES if unseen else STYLES
    style = str(rng.choice(sorted(styles)))
    lo, hi, size, aspect, speckle, mottle = styles[style]
    # One shade between the style's darkest and lightest, and a little tint of its own.
    shade = rng.uniform(0, 1)
    tile = tuple(
        float(a + shade * (b - a) + j) for a, b, j in zip(lo, hi, rng.normal(0, 4, 3), strict=True)
    )
    grout_kind = rng.choice(["dark", "light", "moss"], p=[0.6, 0.25, 0.15])
    if grout_kind == "dark":
        grout = tuple(0.5 * v for v in tile)
    elif grout_kind == "light":
        grout = tuple(float(v) for v in np.array([150, 175, 190]) + rng.uniform(0, 30))
    else:
        grout = tuple(float(v) for v in np.array([40, 80, 60]) + rng.uniform(0, 25))
    edge = str(rng.choice(["plain", "line", "tape", "kerb"], p=[0.4, 0.2, 0.2, 0.2]))
    if edge == "line":
        edge_bgr = ((230, 230, 230), (40, 200, 230))[int(rng.integers(2))]
        edge_w, inset = float(rng.uniform(0.03, 0.06)), float(rng.uniform(0.02, 0.12))
    elif edge == "tape":
        edge_bgr = TAPE_BGR[int(rng.integers(len(TAPE_BGR)))]
        edge_w, inset = float(rng.uniform(0.025, 0.05)), 0.0
    elif edge == "kerb":
        k = rng.uniform(0.55, 1.3)
        edge_bgr = tuple(min(230.0, k * v) for v in tile)
        edge_w, inset = float(rng.uniform(0.08, 0.14)), 0.0
    else:
        edge_bgr, edge_w, inset = (0.0, 0.0, 0.0), 0.0, 0.0
    lawn_g = rng.uniform(85, 160)
    dry = rng.uniform(0, 1) ** 2  # mostly green, sometimes parched
    temp = rng.uniform(-1, 1)
    gain = rng.uniform(0.65, 1.3)
    return Look(
        tile_bgr=tile,
        tile_m=float(rng.uniform(*size)),
        tile_aspect=float(aspect[0] if aspect[0] == aspect[1] else rng.uniform(*aspect)),
        tile_offset=float(rng.uniform(0, 1)),
        staggered=bool(style == "brick" or rng.random() < 0.5),
        grout_m=float(rng.uniform(0.006, 0.02)),
        grout_dark=0.55,
        lawn_bgr=(
            lawn_g * rng.uniform(0.2, 0.5),
            lawn_g,
            lawn_g * (rng.uniform(0.5, 0.85) + 0.35 * dry),
        ),
        stripes=bool(rng.random() < 0.4),
        light_bgr=(gain * (1 - 0.12 * temp), gain, gain * (1 + 0.12 * temp)),
        sun_azimuth=float(rng.uniform(0, 2 * math.pi)),
        shadow_strength=float(rng.uniform(0.3, 0.75)),
        style=style,
        speckle=speckle * float(rng.uniform(0.7, 1.3)),
        mottle=mottle * float(rng.uniform(0.7, 1.3)),
        grout_bgr=grout,
        edge=edge,
        edge_bgr=tuple(float(v) for v in edge_bgr),
        edge_w=edge_w,
        edge_inset=inset,
        flowers=float(rng.choice([0.0, rng.uniform(0.002, 0.02)])),
        leaves=int(rng.choice([0, int(rng.integers(2, 15))])),
        shadow_factor=float(rng.uniform(0.0, 2.5)),
        props=float(rng.uniform(0.0, 0.4)),
    )


def noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: float) -> np.ndarray:
    """Smooth value noise in about [-1, 1] with features about `cell_px` pixels across."""
    h, w = shape
    gh, gw = max(2, int(h / cell_px) + 2), max(2, int(w / cell_px) + 2)
    grid = rng.standard_normal((gh, gw)).astype(np.float32) * np.float32(0.6)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)


class World:
    """The top-down ground map of a track, and the transform from world metres to it."""

    def __init__(
        self,
        track: Track,
        seed: int = 0,
        shadows: bool = True,
        *,
        randomize: bool = False,
        unseen: bool = False,
        image: np.ndarray | None = None,
    ) -> None:
        """`image`: this world's map as an earlier build made it (see worldcache); the
        look, the props and the transforms are drawn again, which is cheap."""
        self.track = track
        rng = np.random.default_rng([seed, 0x6C61776E])  # a stream of its own: "lawn"
        self.look = draw_random_look(rng, unseen) if randomize else Look.draw(rng)
        self.randomized = randomize
        self.res, self.x0, self.y1, self.size = World.geometry(track)
        light = np.asarray(self.look.light_bgr, np.float32)
        self.props = None
        if self.look.props > 0:
            from rolle.sim.props import Props

            self.props = Props.scatter(
                np.random.default_rng([seed, 0x70726F70]),
                track,
                self.look.props,  # "prop"
            )
        if image is not None:
            if image.shape != (self.size[1], self.size[0], 3) or image.dtype != np.uint8:
                raise ValueError(
                    f"a map of {image.shape} {image.dtype} is not this world's "
                    f"{self.size[1]}x{self.size[0]}x3 uint8"
                )
        else:
            image = self._build(rng, seed, light, shadows)
        if image.flags.writeable:
            image.setflags(write=False)  # shared between simulators: see world_for
        self.image = image
        self.border_bgr = tuple(float(c) * 0.95 for c in np.asarray(self.look.lawn_bgr) * light)
        self.cache_name: str | None = None  # the world cache's file for this map (world_for)
        self._pyramids: dict[tuple[int, int, int], list] = {}
        self._pyramid_lock = threading.Lock()

    @staticmethod
    def geometry(track: Track) -> tuple[float, float, float, tuple[int, int]]:
        """The map's metres per pixel, its west and north edges, and its (width, height)."""
        x0, y0, x1, y1 = track.bounds(MARGIN_M + track.width / 2)
        area = (x1 - x0) * (y1 - y0)
        res = max(BASE_RES_M, math.sqrt(area / MAX_PIXELS), max(x1 - x0, y1 - y0) / MAX_SIDE)
        size = (int(math.ceil((x1 - x0) / res)), int(math.ceil((y1 - y0) / res)))
        return res, x0, y1, size

    def _build(self, rng: np.random.Generator, seed: int, light, shadows: bool) -> np.ndarray:
        image = self._lawn(rng, light)
        if self.look.flowers or self.look.leaves:
            self._lawn_litter(np.random.default_rng([seed, 0x6C697474]), image, light)
        vv, uu, tiles, alpha = self._path(rng)
        lawn = image[vv, uu].astype(np.float32)
        image[vv, uu] = np.clip(lawn + alpha[:, None] * (tiles * light - lawn), 0, 255).astype(
            np.uint8
        )
        if shadows:
            image = self._cast_shadows(rng, image)
        return image

    def pyramid(
        self, factor: int, count: int, min_side: int
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """The map and up to count - 1 coarser copies of it, each `factor` times smaller
        (area-averaged), with their map_from_world transforms; no level's shorter side falls
        below min_side. Made once per world, and kept in the world cache beside the map."""
        with self._pyramid_lock:
            levels = self._pyramids.get((factor, count, min_side))
            if levels is None:
                levels = [(self.image, self.map_from_world)]
                while len(levels) < count and min(levels[-1][0].shape[:2]) > min_side * factor:
                    levels.append(self._coarser_level(levels[-1], factor, len(levels)))
                self._pyramids[(factor, count, min_side)] = levels
            return levels

    def _coarser_level(self, finer, factor: int, level: int) -> tuple[np.ndarray, np.ndarray]:
        image, m = finer
        h, w = image.shape[0] // factor, image.shape[1] // factor
        name = None if self.cache_name is None else f"{self.cache_name[:-4]}-x{factor}-{level}.npy"
        small = worldcache.load(name, (h, w, 3)) if name else None
        if small is not None:
            return small, coarser_transform(m, image.shape, small.shape)
        small, m = coarser(image, m, factor)
        small.setflags(write=False)
        if name:
            worldcache.store(name, small)
        return small, m

    # -- transforms --

    @property
    def map_from_world(self) -> np.ndarray:
        """3x3: homogeneous world metres to map pixel coordinates (pixel centres at +0.5)."""
        r = self.res
        return np.array([[1 / r, 0, -self.x0 / r - 0.5], [0, -1 / r, self.y1 / r - 0.5], [0, 0, 1]])

    # -- layers --

    def _lawn(self, rng: np.random.Generator, light: np.ndarray) -> np.ndarray:
        w, h = self.size
        px_m = 1 / self.res
        patches = noise(rng, (h, w), 2.0 * px_m)  # dry and lush patches, metres across
        clumps = noise(rng, (h, w), 0.12 * px_m)
        # Grass blades: short strokes, from a tile of noise (drawing 10^7 normals is slow).
        tile = cv2.blur(rng.standard_normal((512, 512), dtype=np.float32), (1, 3))
        # Map-sized temporaries are reused in place (dst=): at 12.8 Mpx each costs 51 MB
        # and, new, the kernel's page faults: a fresh process built a garden twice as slowly.
        bright = cv2.addWeighted(patches, 0.10, clumps, 0.08, 1.0, dst=clumps)
        strip = np.tile(tile, (1, w // 512 + 1))[:, :w]  # one band of blades, 512 rows
        for top in range(0, h, 512):
            rows = bright[top : top + 512]
            cv2.scaleAdd(strip[: len(rows)], 0.15, rows, dst=rows)
        if self.look.stripes:  # mowing stripes about half a metre wide, soft-edged
            a = float(rng.uniform(0, math.pi))
            u = np.arange(0, w, 4, dtype=np.float32) * self.res
            v = np.arange(0, h, 4, dtype=np.float32)[:, None] * -self.res
            phase = (u * math.cos(a) + v * math.sin(a)) / 0.5
            band = np.where(np.floor(phase) % 2 == 0, np.float32(0.06), np.float32(-0.06))
            bright += cv2.resize(band, (w, h), interpolation=cv2.INTER_LINEAR)
        dry = np.maximum(patches, 0, out=patches)  # yellowing where it is dry
        dry *= np.float32(18)
        base = np.asarray(self.look.lawn_bgr, np.float32) * light
        # dst = bright * colour + dry * (-0.5, 0, 1) * light, saturated straight into uint8
        b = cv2.addWeighted(bright, float(base[0]), dry, -0.5 * float(light[0]), 0, dtype=cv2.CV_8U)
        g = cv2.addWeighted(bright, float(base[1]), dry, 0.0, 0, dtype=cv2.CV_8U)
        r = cv2.addWeighted(bright, float(base[2]), dry, float(light[2]), 0, dtype=cv2.CV_8U)
        return cv2.merge([b, g, r])

    def _path(self, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        """The tiles' pixels: rows, columns, BGR values and coverage (edges are anti-aliased).
        Tiles are laid along the centreline."""
        t, look = self.track, self.look
        w, h = self.size
        # The nearest centreline sample for every pixel near the path: a distance
        # transform to the rasterised centreline (at half resolution: plenty to name
        # the nearest sample), whose labels name the nearest centreline pixel.
        hw, hh = w // 2 + 1, h // 2 + 1
        dense = np.arange(0, t.n, 0.25)
        i0 = np.floor(dense).astype(int) % t.n
        f = (dense - np.floor(dense))[:, None]
        pts = t.xy[i0] * (1 - f) + t.xy[(i0 + 1) % t.n] * f
        m = self.map_from_world
        pu = np.clip(np.floor((pts[:, 0] * m[0, 0] + m[0, 2] + 0.5) / 2).astype(int), 0, hw - 1)
        pv = np.clip(np.floor((pts[:, 1] * m[1, 1] + m[1, 2] + 0.5) / 2).astype(int), 0, hh - 1)
        src = np.full((hh, hw), 255, np.uint8)
        src[pv, pu] = 0
        dist, labels = cv2.distanceTransformWithLabels(
            src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
        )
        lut = np.zeros(int(labels.max()) + 1, np.int32)
        lut[labels[pv, pu]] = np.round(dense).astype(np.int32) % t.n
        half = t.width / 2
        bv, bu = np.nonzero(dist <= (half + 0.05) / (2 * self.res) + 1)
        # Each half-resolution pixel stands for four map pixels.
        vv = (2 * bv[:, None] + np.array([0, 0, 1, 1])).ravel()
        uu = (2 * bu[:, None] + np.array([0, 1, 0, 1])).ravel()
        idx = np.repeat(lut[labels[bv, bu]], 4)
        inside = (vv < h) & (uu < w)
        vv, uu, idx = vv[inside], uu[inside], idx[inside]
        # Offsets from the nearest sample in float64 (the origin may be far away), then float32.
        x = (self.x0 - t.xy[idx, 0] + (uu + 0.5) * self.res).astype(np.float32)
        y = (self.y1 - t.xy[idx, 1] - (vv + 0.5) * self.res).astype(np.float32)
        tangent, normal = t.tangent.astype(np.float32), t.normal.astype(np.float32)
        along = x * tangent[idx, 0] + y * tangent[idx, 1]
        across = x * normal[idx, 0] + y * normal[idx, 1]
        s = np.mod(t.s.astype(np.float32)[idx] + along, np.float32(t.length))

        # Smooth noise is sampled at half resolution: only the band's pixels need it.
        half_v, half_u = vv // 2, uu // 2
        edge_wobble = noise(rng, (hh, hw), 0.04 / self.res)[half_v, half_u] * np.float32(0.012)
        cover = np.clip((half + edge_wobble - np.abs(across)) / self.res + 0.5, 0, 1)

        # Tiles are laid from a random line across the path, so the grout lines need not
        # fall on the centreline; the columns at the edges are cut to fit.
        n_along = max(1, round(t.length / (look.tile_m * look.tile_aspect)))
        tile_s = t.length / n_along
        tile_n = look.tile_m
        n_across = int(math.ceil(t.width / tile_n)) + 1
        v_t = (across + np.float32(half + look.tile_offset * tile_n)) / np.float32(tile_n)
        col = np.clip(np.floor(v_t), 0, n_across - 1).astype(np.int32)
        u_t = s / np.float32(tile_s) + (np.float32(0.5) * (col % 2) if look.staggered else 0)
        row = np.floor(u_t).astype(np.int32) % n_along
        # Grout in metres on the ground: tiles on a bend are wedges.
        stretch = np.maximum(1 - t.curvature.astype(np.float32)[idx] * across, np.float32(0.2))
        fu, fv = u_t - np.floor(u_t), v_t - np.floor(v_t)
        d_along = np.minimum(fu, 1 - fu) * np.float32(tile_s) * stretch
        d_across = np.minimum(fv, 1 - fv) * np.float32(tile_n)
        d = np.minimum(d_along, d_across)
        grout = np.clip((look.grout_m / 2 - d) / self.res + 0.5, 0, 1)  # anti-aliased

        shade = rng.normal(1.0, 0.05, size=(n_along, n_across)).astype(np.float32)
        speck = rng.standard_normal(len(vv)).astype(np.float32)
        mottle = noise(rng, (hh, hw), 0.03 / self.res)[half_v, half_u]
        bright = shade[row, col] * (1 + look.speckle * speck + look.mottle * mottle)
        bright *= 1 - 0.10 * np.clip(1 - d / 0.02, 0, 1)  # worn, darker edges by the grout

        keep = cover > 0
        tile = np.asarray(look.tile_bgr, np.float32)
        if look.grout_bgr is None:  # the plain garden: grout a darker shade of the tile
            bright += grout * (look.grout_dark * (1 + 0.08 * speck) - bright)
            tiles = bright[keep, None] * tile
        else:
            tiles = bright[keep, None] * tile
            g = grout[keep, None]
            grout_bgr = np.asarray(look.grout_bgr, np.float32) * (1 + 0.08 * speck[keep, None])
            tiles += g * (grout_bgr - tiles)
        if look.edge != "plain":
            side = (np.abs(across) - edge_wobble)[keep]  # from the centre, following the edge
            self._edges(tiles, side, s[keep], speck[keep], half)
        return vv[keep], uu[keep], tiles, cover[keep].astype(np.float32)

    def _edges(self, tiles, side, s, speck, half: float) -> None:
        """Paint, tape or a kerb of border stones along both edges of the path."""
        look = self.look
        outer = half - look.edge_inset
        mid = outer - look.edge_w / 2
        near = np.nonzero(np.abs(side - mid) < look.edge_w / 2 + self.res)[0]  # the band only
        side, s, speck = side[near], s[near], speck[near]
        inside = np.clip((look.edge_w / 2 - np.abs(side - mid)) / self.res + 0.5, 0, 1)
        colour = np.asarray(look.edge_bgr, np.float32)
        if look.edge == "kerb":  # its own stones, a quarter of a metre long, with grout
            f = np.mod(s / 0.25, 1.0)
            joint = np.clip((0.005 - np.minimum(f, 1 - f) * 0.25) / self.res + 0.5, 0, 1)
            inner = np.clip((0.005 - np.abs(side - (outer - look.edge_w))) / self.res + 0.5, 0, 1)
            dark = 1 - 0.5 * np.maximum(joint, inner)
            paint = colour[None, :] * ((1 + 0.05 * speck) * dark)[:, None]
        else:  # paint and tape: flat colour, a little worn
            paint = colour[None, :] * (1 + 0.03 * speck)[:, None]
        tiles[near] += inside[:, None] * (paint - tiles[near])

    def _lawn_litter(self, rng: np.random.Generator, image: np.ndarray, light) -> None:
        """Daisies and buttercups in the grass, and fallen leaves: small stamps, set all
        at once (there are thousands)."""
        w, h = self.size
        area = w * h * self.res**2
        look, light = self.look, np.asarray(light, np.float32)
        n_flowers = int(look.flowers * area / 0.0004)  # a flower covers about 2 x 2 cm
        if n_flowers:
            r = max(1, int(round(0.008 / self.res)))
            colours = np.where(
                (rng.random(n_flowers) < 0.4)[:, None],
                np.float32([40, 210, 235]),
                np.float32([235, 240, 240]),
            )
            self._stamp(rng, image, n_flowers, _disk(r), colours * light)
        n_leaves = int(look.leaves * area)
        if n_leaves:
            colours = rng.uniform([20, 60, 90], [50, 120, 170], (n_leaves, 3)).astype(np.float32)
            a, b = max(1, int(0.03 / self.res)), max(1, int(0.012 / self.res))
            for k, angle in enumerate((0, 45, 90, 135)):  # a few orientations
                part = colours[k::4]
                self._stamp(rng, image, len(part), _ellipse(a, b, angle), part * light)

    @staticmethod
    def _stamp(rng, image, n: int, offsets: np.ndarray, colours: np.ndarray) -> None:
        h, w = image.shape[:2]
        vs, us = rng.integers(0, h, n), rng.integers(0, w, n)
        vv = np.clip(vs[:, None] + offsets[None, :, 0], 0, h - 1)
        uu = np.clip(us[:, None] + offsets[None, :, 1], 0, w - 1)
        image[vv, uu] = np.clip(colours, 0, 255).astype(np.uint8)[:, None, :]

    def _cast_shadows(self, rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
        """Darken the ground under cast shadows; shade is a little bluer than sunlight."""
        t, look = self.track, self.look
        w, h = self.size
        scale = max(1, int(round(0.02 / self.res)))  # shadows are drawn at 2 cm
        sw, sh = w // scale + 1, h // scale + 1
        solid = np.zeros((sh, sw), np.float32)
        leafy = np.zeros((sh, sw), np.float32)
        sun = np.array([math.cos(look.sun_azimuth), math.sin(look.sun_azimuth)])
        side = np.array([-sun[1], sun[0]])
        m = self.map_from_world

        def to_px(p):
            q = np.stack([p[:, 0] * m[0, 0] + m[0, 2], p[:, 1] * m[1, 1] + m[1, 2]], 1)
            return np.round(q / scale).astype(np.int32)

        count = int((rng.integers(2, 5) + t.length / 6) * look.shadow_factor)
        for _ in range(count):
            at = t.xy[rng.integers(t.n)] + rng.normal(0, 0.3 + t.width / 2, size=2)
            kind = rng.choice(["pole", "tree", "wall"], p=[0.45, 0.4, 0.15])
            if kind == "pole":  # a post or a lamp: a long thin shadow along the sun
                length, thick = rng.uniform(1.5, 5.0), rng.uniform(0.04, 0.18)
                a, b = at - sun * length / 2, at + sun * length / 2
                quad = np.array(
                    [
                        a - side * thick,
                        a + side * thick,
                        b + side * thick * 1.6,
                        b - side * thick * 1.6,
                    ]
                )
                cv2.fillPoly(solid, [to_px(quad)], 1.0)
            elif kind == "tree":  # a canopy: a cluster of blobs, dappled with holes
                for _ in range(int(rng.integers(3, 8))):
                    c = at + rng.normal(0, 0.35, size=2)
                    r = rng.uniform(0.2, 0.6) / self.res / scale
                    centre = tuple(int(v) for v in to_px(c[None])[0])
                    axes = (int(r), int(r * rng.uniform(0.6, 1.0)))
                    cv2.ellipse(leafy, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
            else:  # a wall or a hedge: a broad band over part of the path
                length, depth = rng.uniform(1.0, 3.0), rng.uniform(0.3, 1.2)
                quad = np.array(
                    [
                        at - side * length,
                        at + side * length,
                        at + side * length + sun * depth,
                        at - side * length + sun * depth,
                    ]
                )
                cv2.fillPoly(solid, [to_px(quad)], 1.0)
        if self.props is not None:
            self.props.cast_shadows(solid, to_px, sun)
        holes = noise(rng, (sh, sw), 0.15 / (self.res * scale)) > 0.3
        leafy[holes] *= 0.25  # sunlight through the leaves
        mask = cv2.GaussianBlur(np.maximum(solid, leafy), (0, 0), 1.2)  # the penumbra
        if not mask.any():
            return image
        mask = cv2.resize(mask, (w, h), interpolation=cv2.INTER_LINEAR)
        k = look.shadow_strength * 255
        light = [
            cv2.addWeighted(mask, -k * tint, mask, 0, 255, dtype=cv2.CV_8U)
            for tint in (0.96, 1.0, 1.02)
        ]
        return cv2.multiply(image, cv2.merge(light), scale=1 / 255)


def _disk(r: int) -> np.ndarray:
    """(dv, du) offsets of the pixels within r of a centre."""
    dv, du = np.mgrid[-r : r + 1, -r : r + 1]
    keep = dv**2 + du**2 <= r * r
    return np.stack([dv[keep], du[keep]], 1)


def _ellipse(a: int, b: int, angle_deg: float) -> np.ndarray:
    mask = np.zeros((2 * a + 1, 2 * a + 1), np.uint8)
    cv2.ellipse(mask, (a, a), (a, b), angle_deg, 0, 360, 1, -1)
    dv, du = np.nonzero(mask)
    return np.stack([dv - a, du - a], 1)


def coarser(
    image: np.ndarray, map_from_world: np.ndarray, factor: int
) -> tuple[np.ndarray, np.ndarray]:
    """An image `factor` times smaller, area-averaged, and the transform that goes with it."""
    size = (image.shape[1] // factor, image.shape[0] // factor)
    small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return small, coarser_transform(map_from_world, image.shape, small.shape)


def coarser_transform(map_from_world: np.ndarray, shape, small_shape) -> np.ndarray:
    """map_from_world for a resized copy of a map (pixel centres at +0.5 on both)."""
    sx, sy = small_shape[1] / shape[1], small_shape[0] / shape[0]
    scale = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
    return scale @ map_from_world


def _from_disk_or_built(name: str, track: Track, seed: int, **switches: bool) -> World:
    """The World, its map read from the disk cache when an earlier process built it."""
    w, h = World.geometry(track)[3]
    image = worldcache.load(name, (h, w, 3))
    if image is not None:
        world = World(track, seed, image=image, **switches)
    else:
        world = World(track, seed, **switches)
        worldcache.store(name, world.image)
    world.cache_name = name
    return world


_CACHE: OrderedDict[str, World] = OrderedDict()
_CACHE_LOCK = threading.Lock()
CACHED_WORLDS = 2


def world_for(
    track: Track,
    seed: int = 0,
    shadows: bool = True,
    randomize: bool = False,
    unseen: bool = False,
) -> World:
    """The World for a track and seed, shared with earlier callers in this process: an
    evaluation loop or a test suite need not build the same garden twice; and kept on
    disk (rolle.sim.worldcache), so the next process need not either. Both caches go by
    the same key."""
    switches = {"shadows": bool(shadows), "randomize": bool(randomize), "unseen": bool(unseen)}
    name = worldcache.key(track.xy, track.width, seed, **switches)
    with _CACHE_LOCK:
        world = _CACHE.get(name)
        if world is not None:
            _CACHE.move_to_end(name)
            return world
    world = _from_disk_or_built(name, track, int(seed), **switches)
    with _CACHE_LOCK:
        _CACHE[name] = world
        while len(_CACHE) > CACHED_WORLDS:
            _CACHE.popitem(last=False)
    return world


class Lighting:
    """Light that drifts over time as clouds pass: a brightness gain per simulated second."""

    def __init__(self, seed: int = 0) -> None:
        rng = np.random.default_rng([seed, 0x6C696768])  # "ligh"
        periods = rng.uniform(4.0, 40.0, size=3).tolist()
        amps = rng.uniform(0.02, 0.08, size=3).tolist()
        phases = rng.uniform(0, 2 * math.pi, size=3).tolist()
        # Plain floats: gain() runs every frame, and numpy costs more than the sums for three.
        self._waves = list(zip(amps, periods, phases, strict=True))

    def gain(self, t: float) -> float:
        return 1.0 + sum(a * math.sin(2 * math.pi * t / p + f) for a, p, f in self._waves)
