"""Tracks: load and validate the track JSON, smooth and resample its centreline, and
answer the geometry questions the simulator asks (nearest point, cross-track error).

The format (INTERFACES.md): {"name": str, "width": metres, "points": [[x, y], ...]},
a closed centreline in metres, in driving order, either winding, any origin.
Everything here is in world metres: x east, y north, yaw counter-clockwise from +x.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np

from rolle.errors import UserError

SPACING_M = 0.025  # resampled centreline spacing
DEFAULT_TRACK = "paper"


class TrackError(UserError, ValueError):
    """A track file that cannot be driven; the message is one line naming the file."""


def shipped_tracks() -> list[str]:
    """Names of the tracks that ship inside the package."""
    folder = resources.files("rolle.sim") / "tracks"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json"))


@dataclass(frozen=True, eq=False)
class Track:
    name: str
    width: float
    xy: np.ndarray  # N x 2 resampled centreline, closed (the first point is not repeated)
    tangent: np.ndarray  # N x 2 unit vectors along the driving direction
    normal: np.ndarray  # N x 2 unit vectors to the left of the driving direction
    curvature: np.ndarray  # N, 1/m, positive where the track turns left
    s: np.ndarray  # N, arc length from the first point
    length: float
    source: str = ""

    @property
    def n(self) -> int:
        return len(self.xy)

    @property
    def ds(self) -> float:
        return self.length / self.n

    @property
    def min_radius(self) -> float:
        k = float(np.max(np.abs(self.curvature)))
        return math.inf if k == 0 else 1.0 / k

    def bounds(self, margin: float = 0.0) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the centreline, grown by `margin` metres."""
        lo, hi = self.xy.min(axis=0), self.xy.max(axis=0)
        return lo[0] - margin, lo[1] - margin, hi[0] + margin, hi[1] + margin

    def yaw(self, i: int) -> float:
        t = self.tangent[i % self.n]
        return math.atan2(t[1], t[0])

    def pose(self, i: int) -> tuple[float, float, float]:
        """The point i of the centreline and the heading along it."""
        x, y = self.xy[i % self.n]
        return float(x), float(y), self.yaw(i)

    def nearest(self, x: float, y: float, hint: int | None = None) -> int:
        """Index of the centreline point nearest (x, y).

        With a hint (the last answer) the search walks from it along the centreline, so
        the answer never jumps to another part of a track that passes close by. Away
        from the path, where a bend could fool the walk, the whole track is searched.
        """
        if hint is not None:
            i = self._walk(x, y, hint % self.n)
            if i is not None:
                return i
        d = self.xy - (x, y)
        return int(np.argmin(np.einsum("ij,ij->i", d, d)))

    @cached_property
    def _points(self) -> tuple[list[float], list[float]]:
        return self.xy[:, 0].tolist(), self.xy[:, 1].tolist()

    def _walk(self, x: float, y: float, i: int) -> int | None:
        """Downhill from i to the nearest point (plain floats: this runs every physics
        step); None when the walk ends far from the path or goes on too long."""
        xs, ys = self._points
        n = self.n
        best = (xs[i] - x) ** 2 + (ys[i] - y) ** 2
        for step in (1, -1):
            moved = 0
            while moved < 200:
                j = (i + step) % n
                d = (xs[j] - x) ** 2 + (ys[j] - y) ** 2
                if d >= best:
                    break
                i, best, moved = j, d, moved + 1
            if moved >= 200:
                return None
            if moved:
                break
        return i if best <= (0.75 * self.width) ** 2 else None

    @cached_property
    def _frames(self) -> list[tuple[float, ...]]:
        """(x, y, tangent x, tangent y, normal x, normal y, s) of each point as plain floats."""
        table = np.column_stack([self.xy, self.tangent, self.normal, self.s])
        return [tuple(row) for row in table.tolist()]

    def locate(self, x: float, y: float, hint: int | None = None) -> tuple[int, float, float]:
        """(nearest index, arc length s, signed cross-track error): the error is
        positive to the left of the centreline, negative to the right."""
        i = self.nearest(x, y, hint)
        px, py, tx, ty, nx, ny, s = self._frames[i]
        dx, dy = x - px, y - py
        along = dx * tx + dy * ty
        cte = dx * nx + dy * ny
        return i, float((s + along) % self.length), float(cte)

    def to_json(self) -> dict:
        pts = [[round(float(x), 4), round(float(y), 4)] for x, y in self.xy[::2]]
        return {"name": self.name, "width": self.width, "points": pts}


# -- loading and validation --


def load_track(spec: str | Path | Track | None) -> Track:
    """A Track from a JSON file path, a shipped track's name, or None/"" for the default."""
    if isinstance(spec, Track):
        return spec
    spec = str(spec or "").strip() or DEFAULT_TRACK
    path = Path(spec).expanduser()
    if not path.exists() and "/" not in spec and not spec.endswith(".json"):
        if spec in shipped_tracks():
            text = (resources.files("rolle.sim") / "tracks" / f"{spec}.json").read_text("utf-8")
            return parse_track(text, source=f"{spec}.json")
        raise TrackError(
            f"{spec}: no such track file, nor a shipped track (shipped: {', '.join(shipped_tracks())})"
        )
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TrackError(f"{path}: no such track file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TrackError(f"{path}: cannot read the track file ({exc})") from None
    return parse_track(text, source=str(path), default_name=path.stem)


def parse_track(text: str, source: str = "track", default_name: str = "track") -> Track:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TrackError(f"{source}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict):
        raise TrackError(f'{source}: expected a JSON object {{"name", "width", "points"}}')
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name.strip():
        raise TrackError(f"{source}: name must be a non-empty string")
    width = data.get("width")
    if width is None:
        raise TrackError(f"{source}: width is missing (the path's width in metres)")
    if isinstance(width, bool) or not isinstance(width, int | float) or not math.isfinite(width):
        raise TrackError(f"{source}: width must be a finite number of metres, got {width!r}")
    if width <= 0:
        raise TrackError(f"{source}: width must be greater than 0, got {width!r}")
    pts = data.get("points")
    if not isinstance(pts, list):
        raise TrackError(f"{source}: points must be a list of [x, y] pairs in metres")
    for i, p in enumerate(pts):
        if (
            not isinstance(p, list | tuple)
            or len(p) != 2
            or any(isinstance(v, bool) or not isinstance(v, int | float) for v in p)
        ):
            raise TrackError(f"{source}: points[{i}] must be an [x, y] pair of numbers, got {p!r}")
        if not all(math.isfinite(v) for v in p):
            raise TrackError(f"{source}: points[{i}] is {p!r}: every coordinate must be finite")
    raw = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    keep = _distinct(raw)
    if len(keep) < 3:
        raise TrackError(f"{source}: a track needs at least 3 distinct points, got {len(keep)}")
    check_simple(raw[keep], keep, source)
    return build_track(raw[keep], float(width), name.strip(), source)


def _distinct(raw: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Indices of the points left after dropping repeats (and a closing copy of the first)."""
    keep = [0]
    for i in range(1, len(raw)):
        if np.hypot(*(raw[i] - raw[keep[-1]])) > eps:
            keep.append(i)
    while len(keep) > 1 and np.hypot(*(raw[keep[-1]] - raw[0])) <= eps:
        keep.pop()
    return np.asarray(keep)


def check_simple(p: np.ndarray, index: np.ndarray, source: str) -> None:
    """Raise TrackError if the closed polyline folds back on or crosses itself."""
    n = len(p)
    d = np.roll(p, -1, axis=0) - p  # segment k runs from point k to point k+1
    seg_len = np.hypot(d[:, 0], d[:, 1])
    nxt = np.roll(d, -1, axis=0)
    cos_turn = np.einsum("ij,ij->i", d, nxt) / (seg_len * np.roll(seg_len, -1))
    folds = np.nonzero(cos_turn < -0.999)[0]
    if len(folds):
        k = int(index[(folds[0] + 1) % n])
        raise TrackError(f"{source}: the centreline turns back on itself at points[{k}]")
    pair = _first_crossing(p, d)
    if pair is not None:
        a, b = (int(index[k]) for k in pair)
        raise TrackError(f"{source}: points {a} and {b} cross: the centreline self-intersects")
    area = 0.5 * abs(float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])))
    if area < 1e-6 * max(1.0, float(seg_len.sum()) ** 2):
        raise TrackError(f"{source}: the points enclose no area: the centreline is not a loop")


def _first_crossing(p: np.ndarray, d: np.ndarray) -> tuple[int, int] | None:
    """The first pair of non-adjacent segments that touch, found through a grid of cells."""
    n = len(p)
    q = p + d
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    cell = max(float(np.max(hi - lo)), float(np.max(p.max(0) - p.min(0))) / 256, 1e-9)
    c_lo = np.floor((lo - p.min(0)) / cell).astype(np.int64)
    c_hi = np.floor((hi - p.min(0)) / cell).astype(np.int64)
    buckets: dict[tuple[int, int], list[int]] = {}
    for k in range(n):
        for cx in range(c_lo[k, 0], c_hi[k, 0] + 1):
            for cy in range(c_lo[k, 1], c_hi[k, 1] + 1):
                buckets.setdefault((cx, cy), []).append(k)
    pairs = set()
    for members in buckets.values():
        for ia, a in enumerate(members):
            for b in members[ia + 1 :]:
                i, j = (a, b) if a < b else (b, a)
                if j - i > 1 and not (i == 0 and j == n - 1):
                    pairs.add((i, j))
    if not pairs:
        return None
    ij = np.array(sorted(pairs))
    i, j = ij[:, 0], ij[:, 1]
    hit = _segments_touch(p[i], q[i], p[j], q[j])
    if not hit.any():
        return None
    k = int(np.argmax(hit))
    return int(i[k]), int(j[k])


def _segments_touch(a, b, c, d) -> np.ndarray:
    def orient(p, q, r):
        return (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0])

    eps = 1e-12
    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    proper = (o1 * o2 < -eps) & (o3 * o4 < -eps)

    def on_seg(p, q, r, o):  # r collinear with p-q and within its box
        return (
            (np.abs(o) <= eps)
            & (np.minimum(p[:, 0], q[:, 0]) - 1e-9 <= r[:, 0])
            & (r[:, 0] <= np.maximum(p[:, 0], q[:, 0]) + 1e-9)
            & (np.minimum(p[:, 1], q[:, 1]) - 1e-9 <= r[:, 1])
            & (r[:, 1] <= np.maximum(p[:, 1], q[:, 1]) + 1e-9)
        )

    touch = on_seg(a, b, c, o1) | on_seg(a, b, d, o2) | on_seg(c, d, a, o3) | on_seg(c, d, b, o4)
    return proper | touch


# -- smoothing and resampling --


def build_track(points: np.ndarray, width: float, name: str, source: str = "") -> Track:
    """Smooth a closed polyline (Gaussian along its arc length) and resample it evenly."""
    fine, h = _resample(points, 0.005)
    seg = np.hypot(*np.diff(np.vstack([points, points[:1]]), axis=0).T)
    # Smooth away the kinks between input points, not the track's own curves.
    sigma_m = float(np.clip(1.5 * np.median(seg), 0.05, 0.3))
    smooth = _circular_gaussian(fine, sigma_m / h)
    xy, _ = _resample(smooth, SPACING_M)
    n = len(xy)
    length = float(np.sum(np.hypot(*(np.roll(xy, -1, axis=0) - xy).T)))
    ds = length / n
    d = (np.roll(xy, -1, axis=0) - np.roll(xy, 1, axis=0)) / 2
    tangent = d / np.hypot(d[:, 0], d[:, 1])[:, None]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
    dh = np.angle(np.exp(1j * (np.roll(heading, -1) - np.roll(heading, 1))))
    curvature = _circular_gaussian(dh / (2 * ds), 0.05 / ds)  # derivatives amplify noise
    s = np.arange(n) * ds
    for a in (xy, tangent, normal, curvature, s):
        a.setflags(write=False)
    return Track(name, float(width), xy, tangent, normal, curvature, s, length, source)


def _resample(points: np.ndarray, spacing: float) -> tuple[np.ndarray, float]:
    """Points evenly spaced along the closed polyline; returns them and the exact spacing."""
    closed = np.vstack([points, points[:1]])
    seg = np.hypot(*np.diff(closed, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    n = max(8, int(round(total / spacing)))
    t = np.arange(n) * (total / n)
    x = np.interp(t, cum, closed[:, 0])
    y = np.interp(t, cum, closed[:, 1])
    return np.stack([x, y], axis=1), total / n


def _circular_gaussian(values: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur along axis 0 of a closed loop's samples (sigma in samples)."""
    if sigma < 0.5:
        return values
    k = np.fft.fftfreq(len(values))
    kernel = np.exp(-2 * (math.pi * k * sigma) ** 2)  # the Gaussian's Fourier transform
    kernel = kernel.reshape((-1,) + (1,) * (values.ndim - 1))
    return np.real(np.fft.ifft(np.fft.fft(values, axis=0) * kernel, axis=0))


# -- generated tracks, for tests and data diversity --


def random_track_data(
    rng: np.random.Generator,
    min_radius: float = 0.8,
    width: float | None = None,
    spacing: float = 0.08,
    name: str = "random",
) -> dict:
    """A track file's contents: a smooth closed loop with random bends whose radius
    never drops below `min_radius`.

    A star-shaped polar curve r(theta) = R (1 + a few harmonics) cannot cross itself;
    it is scaled up until its tightest bend meets the radius limit. The origin,
    rotation, starting point and winding direction are random too.
    """
    width = float(rng.uniform(0.8, 1.3)) if width is None else float(width)
    harmonics = int(rng.integers(1, 4))
    ks = np.arange(2, 2 + harmonics)
    amps = rng.uniform(0.05, 0.35, size=harmonics) / np.sqrt(ks - 1)
    phases = rng.uniform(0, 2 * math.pi, size=harmonics)
    size, squash = float(rng.uniform(2.0, 3.5)), float(rng.uniform(0.6, 1.0))
    theta = np.linspace(0, 2 * math.pi, 720, endpoint=False)
    while True:  # gentler bends until the loop stays a garden's size
        r = 1 + np.sum(amps[:, None] * np.cos(ks[:, None] * theta + phases[:, None]), axis=0)
        r = np.maximum(r, 0.3) * size
        shape = np.stack([r * np.cos(theta), r * np.sin(theta) * squash], axis=1)
        while True:
            probe = build_track(_resample(shape, spacing)[0], width, name)
            if probe.min_radius >= min_radius * 1.05:
                break
            shape = shape * 1.08
        if probe.length < 60.0:
            break
        amps = amps * 0.7
    a = rng.uniform(0, 2 * math.pi)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    pts = shape @ rot.T + rng.uniform(-50, 50, size=2)
    if rng.random() < 0.5:
        pts = pts[::-1]
    pts = np.roll(pts, -int(rng.integers(len(pts))), axis=0)
    coarse, _ = _resample(pts, spacing)
    return {"name": name, "width": round(width, 3), "points": np.round(coarse, 4).tolist()}


def random_track(rng: np.random.Generator, **kwargs) -> Track:
    data = random_track_data(rng, **kwargs)
    return parse_track(json.dumps(data), source=data["name"])
