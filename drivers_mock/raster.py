"""The ground of a world as grids: class labels, and the colour of the ground per lighting condition.

``GroundGrid`` rasterises the world file's ground areas (later ones on top) at ``cell_m``: row 0 is the north
edge (y_max), column 0 the west edge (x_min), cell centres at integer pixel coordinates. Its labels answer "what
is under this point" for the WHILL mock (drivable or not) and are what the camera sees on the ground. The colour
grid bakes everything a camera sees on the ground that does not depend on where the camera is: material colours
with their blotches and grain, paving joints, road paint, and the shadows the sun casts from the static objects
(so a colour grid belongs to one lighting condition).

Both are cached on disk as ``.npy`` files named by the world's content hash, so the four mock processes of one run
(and the next run) load them instead of baking them again.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from drivers_mock import classes as C
from drivers_mock import materials as MAT
from drivers_mock.lighting import Lighting
from atomic_file import write_bytes_atomic
from drivers_mock.world import Shape, World, default_cache_dir

SHIFT = 3  # fixed-point bits for sub-cell polygon precision in cv2 drawing
# Part of the cache path: bump it when rasterising or baking changes its output for the same world file.
RASTER_VERSION = "r1"
GROUND_MATERIALS = tuple(MAT.GROUND)
_MAT_ID = {n: i for i, n in enumerate(GROUND_MATERIALS)}


class GroundGrid:
    def __init__(self, world: World, labels: np.ndarray):
        self.world = world
        self.cell = world.cell_m
        self.x_min, self.y_min, self.x_max, self.y_max = world.extent
        self.labels = labels
        self.shape = labels.shape

    # -- coordinates ---------------------------------------------------------------------------------------------
    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """World metres (..., 2) -> continuous (col, row), cell centres at integers."""
        xy = np.asarray(xy, np.float64)
        return np.stack([(xy[..., 0] - self.x_min) / self.cell - 0.5, (self.y_max - xy[..., 1]) / self.cell - 0.5],
                        axis=-1)

    def px_matrix(self) -> np.ndarray:
        """3x3 homogeneous map from world (x, y, 1) to (col, row, 1)."""
        c = self.cell
        return np.array([[1 / c, 0, -self.x_min / c - 0.5], [0, -1 / c, self.y_max / c - 0.5], [0, 0, 1]])

    def class_at(self, xy: np.ndarray) -> np.ndarray:
        """Class ids under world points (..., 2); 0 (None) outside the map."""
        px = np.rint(self.to_px(xy)).astype(np.int64)
        h, w = self.shape
        inside = (px[..., 0] >= 0) & (px[..., 0] < w) & (px[..., 1] >= 0) & (px[..., 1] < h)
        out = np.zeros(px.shape[:-1], np.uint8)
        out[inside] = self.labels[px[..., 1][inside], px[..., 0][inside]]
        return out

    def drivable_at(self, xy: np.ndarray) -> np.ndarray:
        return C.DRIVABLE_LUT[self.class_at(xy)]

    # -- construction --------------------------------------------------------------------------------------------
    @classmethod
    def for_world(cls, world: World, cache_dir: str | Path | None = None) -> "GroundGrid":
        path = _cache(world, cache_dir) / "labels.npy"
        labels = _load(path, _grid_shape(world), np.uint8)
        if labels is None:
            labels, _ = rasterise(world)
            _save(path, labels)
        return cls(world, labels)

    def colour(self, light: Lighting, cache_dir: str | Path | None = None) -> np.ndarray:
        """The baked BGR ground colour grid for a lighting condition (cached)."""
        path = _cache(self.world, cache_dir) / f"ground_{light.name}.npy"
        img = _load(path, _grid_shape(self.world) + (3,), np.uint8)
        if img is None:
            img = bake_colour(self.world, light)
            _save(path, img)
        return img


def _grid_shape(world: World) -> tuple[int, int]:
    x0, y0, x1, y1 = world.extent
    return int(math.ceil((y1 - y0) / world.cell_m)), int(math.ceil((x1 - x0) / world.cell_m))


def _cache(world: World, cache_dir) -> Path:
    return Path(cache_dir or default_cache_dir()) / "rasters" / f"{world.content_hash}-{RASTER_VERSION}"


def _load(path: Path, shape, dtype) -> np.ndarray | None:
    if not path.is_file():
        return None
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        return None
    return a if a.shape == tuple(shape) and a.dtype == dtype else None


def _save(path: Path, a: np.ndarray) -> None:
    import io

    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    write_bytes_atomic(path, buf.getvalue())


# ---------------------------------------------------------------------------------------------------------------
# drawing world shapes into a grid


def _draw(img: np.ndarray, grid: "_Frame", shape: Shape, value) -> None:
    pts = grid.px(shape.points)
    if shape.width is None:
        cv2.fillPoly(img, [pts], value, lineType=cv2.LINE_8, shift=SHIFT)
        return
    thick = max(1, int(round(shape.width / grid.cell)))
    if shape.dash is None:
        cv2.polylines(img, [pts], False, value, thick, lineType=cv2.LINE_8, shift=SHIFT)
        return
    on, off = shape.dash
    for a, b in zip(shape.points[:-1], shape.points[1:]):
        L = float(np.linalg.norm(b - a))
        d = (b - a) / max(L, 1e-9)
        for t in np.arange(0.0, L, on + off):
            seg = np.array([a + d * t, a + d * min(L, t + on)])
            cv2.polylines(img, [grid.px(seg)], False, value, thick, lineType=cv2.LINE_8, shift=SHIFT)


class _Frame:
    def __init__(self, world: World):
        self.cell = world.cell_m
        self.x_min, _, _, self.y_max = world.extent

    def px(self, xy: np.ndarray) -> np.ndarray:
        col = (xy[:, 0] - self.x_min) / self.cell - 0.5
        row = (self.y_max - xy[:, 1]) / self.cell - 0.5
        return np.rint(np.stack([col, row], axis=1) * (1 << SHIFT)).astype(np.int32)


def rasterise(world: World) -> tuple[np.ndarray, np.ndarray]:
    """(labels, ground material ids) grids of a world."""
    shape = _grid_shape(world)
    labels = np.zeros(shape, np.uint8)
    mats = np.full(shape, _MAT_ID["grass"], np.uint8)
    fr = _Frame(world)
    for g in world.ground:
        _draw(labels, fr, g.shape, int(g.cls))
        _draw(mats, fr, g.shape, _MAT_ID[g.material])  # the world reader only lets known materials through
    return labels, mats


# ---------------------------------------------------------------------------------------------------------------
# colour


class _Noise:
    """Smooth noise with features of about ``blotch_m`` metres over the whole grid, evaluated strip by strip (a
    coarse random grid, interpolated): strips join without seams and the whole field is never in memory."""

    def __init__(self, rng: np.random.Generator, shape, cell_m: float, blotch_m: float):
        h, w = shape
        self.k = max(1.0, blotch_m / cell_m)
        self.grid = rng.standard_normal((int(h / self.k) + 4, int(w / self.k) + 4)).astype(np.float32)
        self.w = w

    def rows(self, r0: int, r1: int) -> np.ndarray:
        k = self.k
        m = np.array([[1 / k, 0, 0.5 / k - 0.5 + 1], [0, 1 / k, (r0 + 0.5) / k - 0.5 + 1]], np.float64)
        return cv2.warpAffine(self.grid, m, (self.w, r1 - r0), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)


STRIP_ROWS = 512


def bake_colour(world: World, light: Lighting) -> np.ndarray:
    labels, mats = rasterise(world)
    shape = labels.shape
    cell = world.cell_m
    rng = np.random.default_rng(np.random.SeedSequence([0x6A0D, world.seed or 0]))
    base = np.array([MAT.GROUND[n].color for n in GROUND_MATERIALS], np.float32)
    var = np.array([MAT.GROUND[n].variation for n in GROUND_MATERIALS], np.float32)
    # blotches at three scales, the same for every material; each material sets how strongly it shows them
    blotches = [(0.6, _Noise(rng, shape, cell, 6.0)), (0.3, _Noise(rng, shape, cell, 1.5)),
                (0.25, _Noise(rng, shape, cell, 0.4))]
    wear_noise = _Noise(rng, shape, cell, 0.8)
    grain_seed = int(rng.integers(1 << 31))
    fr = _Frame(world)
    paint = np.zeros(shape, np.uint8)
    for m in world.markings:
        _draw(paint, fr, m.shape, 1 if m.color == "white" else 2)
    shade = shadow_mask(world, shape, light)
    out = np.empty(shape + (3,), np.uint8)
    for r0 in range(0, shape[0], STRIP_ROWS):
        r1 = min(shape[0], r0 + STRIP_ROWS)
        m = mats[r0:r1]
        field = sum(a * n.rows(r0, r1) for a, n in blotches)
        field += 0.25 * np.random.default_rng([grain_seed, r0]).standard_normal(field.shape, dtype=np.float32)
        img = base[m] * (1.0 + var[m] * field)[..., None]
        _joints(img, m, cell, r0)
        wear = (0.8 + 0.2 * np.clip(wear_noise.rows(r0, r1), -1, 1))[..., None]
        for code, col in ((1, MAT.MARKING_BGR["white"]), (2, MAT.MARKING_BGR["yellow"])):
            sel = paint[r0:r1] == code
            img[sel] = img[sel] * (1 - wear[sel]) + np.asarray(col, np.float32) * wear[sel]
        img *= (1.0 - (light.shadow_strength / 255.0) * shade[r0:r1].astype(np.float32))[..., None]
        out[r0:r1] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def _joints(img: np.ndarray, mats: np.ndarray, cell: float, row0: int) -> None:
    """Darker joint lines of paving, every ``pitch`` metres along both axes (``row0``: the strip's first row)."""
    h, w = mats.shape
    for name, pitch_m, k in (("tiles", 0.3, 0.82), ("brick_paving", 0.2, 0.85), ("concrete", 1.5, 0.85)):
        p = max(2, int(round(pitch_m / cell)))
        lines = np.zeros((h, w), bool)
        lines[(np.arange(h) + row0) % p == 0, :] = True
        lines[:, ::p] = True
        img[(mats == _MAT_ID[name]) & lines] *= k


def shadow_mask(world: World, shape, light: Lighting) -> np.ndarray:
    """Where static objects shade the ground (uint8, 255 = full shadow, soft edges), for the sun of ``light``."""
    fr = _Frame(world)
    mask = np.zeros(shape, np.uint8)
    away = -light.sun_dir  # shadows fall away from the sun
    k = 1.0 / math.tan(math.radians(max(light.sun_elevation_deg, 3.0)))
    k = min(k, 12.0)  # a very low sun: shadows longer than this fade into the general dusk anyway
    for o in world.objects:
        kind = o["kind"]
        if kind in ("building", "hedge") or kind in ("car", "truck", "bus"):
            (x, y) = o["center"]
            if kind in ("building", "hedge"):
                sx, sy = o["size"]
                h = o["height"]
            else:
                sx, sy, h = {"car": (4.4, 1.75, 1.45), "truck": (6.0, 2.0, 2.8), "bus": (10.5, 2.5, 3.0)}[kind]
            a = math.radians(o.get("yaw_deg", 0.0))
            ca, sa = math.cos(a), math.sin(a)
            corners = np.array([[x + ca * u - sa * v, y + sa * u + ca * v]
                                for u, v in ((-sx / 2, -sy / 2), (sx / 2, -sy / 2), (sx / 2, sy / 2), (-sx / 2, sy / 2))])
            shifted = corners + away * h * k
            hull = cv2.convexHull(fr.px(np.vstack([corners, shifted])))
            cv2.fillConvexPoly(mask, hull, 255, lineType=cv2.LINE_8, shift=SHIFT)
        elif kind in ("wall", "fence"):
            a, b = np.array(o["from"]), np.array(o["to"])
            h = o["height"]
            quad = np.array([a, b, b + away * h * k, a + away * h * k])
            val = 255 if kind == "wall" else 90  # a mesh fence lets most light through
            hull = cv2.convexHull(fr.px(quad))
            cv2.fillConvexPoly(mask, hull, val, lineType=cv2.LINE_8, shift=SHIFT)
        elif kind == "tree":
            x, y = o["at"]
            zc = 0.5 * (o["crown_base"] + o["crown_top"])
            c = np.array([x, y]) + away * zc * k
            r = o["crown_radius"]
            ell_len = r * (1 + 0.5 * (zc * k) / max(zc, 1.0) * 0.2)
            centre = fr.px(c[None])[0]
            axes = (int(ell_len / fr.cell * (1 << SHIFT)), int(r / fr.cell * (1 << SHIFT)))
            ang = math.degrees(math.atan2(-away[1], away[0]))
            cv2.ellipse(mask, (int(centre[0]), int(centre[1])), axes, ang, 0, 360, 200, -1, cv2.LINE_8, SHIFT)
            trunk = np.array([[x, y], [x, y]]) + np.array([[0, 0], away * o["crown_base"] * k])
            cv2.polylines(mask, [fr.px(trunk)], False, 200, max(1, int(0.3 / fr.cell)), cv2.LINE_8, SHIFT)
        elif kind == "pole":
            x, y = o["at"]
            seg = np.array([[x, y], [x + away[0] * o["height"] * k, y + away[1] * o["height"] * k]])
            cv2.polylines(mask, [fr.px(seg)], False, 200, max(1, int(0.2 / fr.cell)), cv2.LINE_8, SHIFT)
    blur_m = 0.25 if light.sun_elevation_deg > 30 else 0.8  # a low sun gives softer, longer penumbrae
    ksize = 2 * int(blur_m / fr.cell) + 1
    return cv2.GaussianBlur(mask, (ksize, ksize), 0)  # uint8, 255 = full shadow
