"""What surfaces look like: procedural textures for objects (one atlas) and colours of ground materials.

Object surfaces are tiles of one texture atlas (BGR, albedo before lighting) that the renderer samples with
``cv2.remap``. A tile is ``TILE_W`` x ``TILE_H`` texels. Vertically a tile covers ``height_m`` metres of
*local height* (height above the primitive's bottom, times the primitive's vertical scale), so that windows sit
at floor heights and a person's shirt at chest height. Horizontally a tile either repeats every ``period_m``
metres along a face (facades, walls, fences, foliage) or is stretched over the whole face (``fit``: cars,
signs), so that a car's wheels sit at its ends whatever its length.

The textures are drawn once from a fixed seed: they are part of the program, not of a world.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

TILE_W = 128
TILE_H = 512


@dataclass(frozen=True)
class Material:
    name: str
    height_m: float  # local height covered by the tile, bottom row = 0 m
    period_m: float | None  # horizontal repeat in metres; None = stretched over the face ("fit")
    draw: Callable[[np.random.Generator], np.ndarray]  # -> (TILE_H, TILE_W, 3) uint8 BGR


# ---------------------------------------------------------------------------------------------------------------
# drawing helpers


def noise(rng: np.random.Generator, h: int, w: int, cells: tuple[int, int], octaves: int = 3) -> np.ndarray:
    """Smooth value noise in about [-1, 1]: random grids upscaled and summed over octaves."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    ch, cw = cells
    for _ in range(octaves):
        g = rng.standard_normal((max(2, ch), max(2, cw))).astype(np.float32)
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
        ch, cw = ch * 2, cw * 2
    return out / total


def _fill(color_bgr, rng=None, var: float = 0.0, cells=(8, 4)) -> np.ndarray:
    t = np.empty((TILE_H, TILE_W, 3), np.float32)
    t[:] = np.asarray(color_bgr, np.float32)
    if var and rng is not None:
        t *= (1.0 + var * noise(rng, TILE_H, TILE_W, cells))[..., None]
    return t


def _row(z_m: float, height_m: float) -> int:
    """Tile row of a local height."""
    return int(round((height_m - z_m) / height_m * TILE_H))


def _u8(t: np.ndarray) -> np.ndarray:
    return np.clip(t, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------------------------
# facades, walls, fences

FACADE_COLORS = [(170, 190, 205), (220, 224, 226), (176, 178, 180), (70, 85, 150), (120, 160, 190),
                 (175, 165, 150), (180, 205, 215), (112, 110, 108)]
FACADE_H = 40.0
FLOOR_M = 3.4


def _facade(style: int):
    def draw(rng):
        t = _fill(FACADE_COLORS[style % len(FACADE_COLORS)], rng, 0.05)
        glass = np.array((92, 80, 68), np.float32) * (1 + 0.1 * (style % 3))
        ribbon = style % 2 == 1
        px_per_m = TILE_W / 6.4
        for f in range(int(FACADE_H / FLOOR_M)):
            z0 = f * FLOOR_M + (1.0 if not ribbon else 0.9)
            z1 = z0 + (1.5 if not ribbon else 1.2)
            r0, r1 = _row(z1, FACADE_H), _row(z0, FACADE_H)
            if ribbon:
                spans = [(0.0, 6.4)]
            else:
                w = 1.3 + 0.2 * (style % 3)
                spans = [(0.8, 0.8 + w), (4.0, 4.0 + w)]
            for a, b in spans:
                c0, c1 = int(a * px_per_m), int(b * px_per_m)
                win = glass + rng.normal(0, 10, 3).astype(np.float32)
                grad = np.linspace(1.25, 0.8, r1 - r0, dtype=np.float32)[:, None, None]
                t[r0:r1, c0:c1] = win * grad
                t[r0:r1, c0:c1:max(1, int(1.6 * px_per_m))] *= 0.6  # mullions
            t[r1:r1 + 2] *= 0.8  # sill shadow
        t[_row(0.35, FACADE_H):] *= 0.7  # plinth, darker near the ground
        return _u8(t)
    return draw


WALL_COLORS = [(150, 152, 154), (165, 185, 200), (95, 100, 105)]


def _wall(style: int):
    def draw(rng):
        t = _fill(WALL_COLORS[style % 3], rng, 0.08, (16, 4))
        px = TILE_W / 3.2
        for z in np.arange(0.2, 3.0, 0.2):  # block courses
            t[_row(z, 3.0)] *= 0.75
        for k, z in enumerate(np.arange(0.0, 3.0, 0.2)):
            r0, r1 = _row(z + 0.2, 3.0), _row(z, 3.0)
            off = 0.2 if k % 2 else 0.0
            for s in np.arange(off, 3.2, 0.4):
                t[r0:r1, int(s * px) % TILE_W] *= 0.8
        t[: _row(2.9, 3.0) + 1] *= 1.15  # coping
        return _u8(t)
    return draw


FENCE_COLORS = [(70, 110, 70), (140, 140, 135), (215, 215, 215)]


def _fence(style: int):
    def draw(rng):
        bg = np.array((95, 115, 105), np.float32)  # what shows through the mesh: a dull average of behind
        t = _fill(bg, rng, 0.15, (24, 6))
        col = np.array(FENCE_COLORS[style % 3], np.float32)
        yy, xx = np.mgrid[0:TILE_H, 0:TILE_W]
        mesh = ((xx + yy) % 10 < 2) | ((xx - yy) % 10 < 2)
        t[mesh] = col
        t[:, :4] = col * 0.8  # post every period
        t[_row(2.0, 2.2):_row(1.93, 2.2)] = col  # top rail
        return _u8(t)
    return draw


# ---------------------------------------------------------------------------------------------------------------
# vegetation


def _foliage(base, light, rng, gradient=True):
    n = noise(rng, TILE_H, TILE_W, (32, 8), 4)
    speck = noise(rng, TILE_H, TILE_W, (128, 32), 1)
    k = np.clip(0.5 + 0.6 * n + 0.35 * speck, 0, 1)[..., None]
    t = np.asarray(base, np.float32) * (1 - k) + np.asarray(light, np.float32) * k
    if gradient:
        t *= np.linspace(1.15, 0.75, TILE_H, dtype=np.float32)[:, None, None]
    return t


CROWN_COLORS = [((30, 70, 35), (60, 140, 85)), ((35, 85, 60), (70, 160, 130)), ((30, 60, 50), (60, 120, 110))]


def _crown(style: int):
    def draw(rng):
        base, light = CROWN_COLORS[style % 3]
        return _u8(_foliage(base, light, rng))
    return draw


def _hedge(rng):
    return _u8(_foliage((25, 65, 30), (55, 125, 70), rng, gradient=False) *
               np.linspace(1.1, 0.8, TILE_H, dtype=np.float32)[:, None, None])


def _bush(rng):
    return _u8(_foliage((30, 80, 40), (70, 150, 100), rng))


def _trunk(rng):
    t = _fill((50, 70, 90), rng, 0.1)
    streak = noise(rng, TILE_H, TILE_W, (2, 24), 2)
    t *= (1 + 0.25 * streak)[..., None]
    return _u8(t)


# ---------------------------------------------------------------------------------------------------------------
# poles, signs, lights

POLE_COLORS = [(150, 150, 148), (175, 178, 180), (60, 62, 64)]


def _pole(style: int):
    def draw(rng):
        t = _fill(POLE_COLORS[style % 3], rng, 0.04, (16, 2))
        if style % 3 == 1:  # concrete utility pole: climbing-step marks and a band
            for z in np.arange(2.0, 9.0, 0.45):
                t[_row(z, 12.0), :: 16] *= 0.5
            t[_row(2.6, 12.0):_row(2.0, 12.0)] = (40, 200, 230)
        return _u8(t)
    return draw


def _lamp(rng):
    t = _fill((200, 205, 205), rng, 0.03)
    t[TILE_H // 2:] = (235, 245, 250)
    return _u8(t)


def _sign(style: int):
    """Sign faces in local panel coordinates (0.7 m tall). Styles: blue round, red inverted triangle (stop,
    as in Japan), blue square (pedestrian crossing), yellow diamond (warning)."""
    def draw(rng):
        t = _fill((120, 120, 120), rng, 0.02)
        h, w = TILE_H, TILE_W
        panel = np.zeros((h, w), np.uint8)
        cy, cx = h // 2, w // 2
        if style % 4 == 0:
            cv2.ellipse(panel, (cx, cy), (w // 2 - 4, h // 2 - 40), 0, 0, 360, 1, -1)
            t[panel > 0] = (170, 80, 20)
            cv2.arrowedLine(t, (cx, cy + 120), (cx, cy - 120), (255, 255, 255), 14, tipLength=0.4)
        elif style % 4 == 1:
            pts = np.array([[6, 60], [w - 6, 60], [cx, h - 60]], np.int32)
            cv2.fillConvexPoly(panel, pts, 1)
            t[panel > 0] = (40, 30, 200)
            cv2.polylines(t, [pts], True, (250, 250, 250), 8)
        elif style % 4 == 2:
            t[40:h - 40, 6:w - 6] = (170, 90, 25)
            cv2.fillConvexPoly(t, np.array([[cx, 140], [w - 20, h - 140], [20, h - 140]], np.int32),
                               (250, 250, 250))
        else:
            pts = np.array([[cx, 30], [w - 4, cy], [cx, h - 30], [4, cy]], np.int32)
            cv2.fillConvexPoly(t, pts, (30, 200, 240))
            cv2.polylines(t, [pts], True, (20, 20, 20), 6)
        return _u8(t)
    return draw


def _light(rng):
    """A Japanese horizontal signal head (1.15 m x 0.45 m, stretched over the face): blue-green, yellow, red."""
    t = _fill((45, 45, 45), rng, 0.03)
    axes = (int(0.12 / 1.15 * TILE_W), int(0.12 / 0.45 * TILE_H))  # 12 cm lamps in tile texels
    for i, (c, lit) in enumerate([((200, 240, 110), True), ((40, 190, 230), False), ((40, 40, 220), False)]):
        col = c if lit else tuple(0.35 * np.array(c))
        cv2.ellipse(t, (int((0.2 + 0.3 * i) * TILE_W), TILE_H // 2), axes, 0, 0, 360, col, -1)
    return _u8(t)


# ---------------------------------------------------------------------------------------------------------------
# vehicles and people

CAR_COLORS = [(235, 235, 235), (182, 180, 178), (35, 33, 32), (40, 35, 165), (135, 70, 30), (85, 85, 88),
              (160, 190, 205), (60, 95, 55)]
CAR_H = 2.0


def _car_side(color, kind="car"):
    def draw(rng):
        body = np.asarray(color, np.float32)
        t = _fill(body, rng, 0.03)
        yy = np.arange(TILE_H)[:, None]
        xx = np.arange(TILE_W)[None, :]
        z = (TILE_H - yy) / TILE_H * CAR_H  # local height of each row
        if kind == "bus":
            win = (z > 1.2) & (z < 2.0)
            t[np.broadcast_to(win, (TILE_H, TILE_W))] = (70, 60, 50)
            t[np.broadcast_to(win & (xx % 16 < 2), (TILE_H, TILE_W))] = body * 0.8
        elif kind == "truck":
            t[:, : TILE_W // 4][np.broadcast_to(z > 1.3, (TILE_H, TILE_W // 4))] = (70, 60, 50)
        else:
            win = (z > 0.98) & (z < 1.4) & (xx > 0.27 * TILE_W) & (xx < 0.93 * TILE_W)
            t[win] = (75, 62, 52)
            t[(z > 0.98) & (z < 1.4) & (np.abs(xx - 0.6 * TILE_W) < 3)] = body * 0.6  # pillar
            t[np.abs(z[:, 0] - 0.55) < 0.01] *= 0.7  # door crease
        for wx in (0.18, 0.8):  # wheels and arches
            cx = int(wx * TILE_W)
            cv2.ellipse(t, (cx, _row(0.33, CAR_H)), (int(0.085 * TILE_W), 85), 0, 0, 360, (25, 25, 25), -1)
            cv2.ellipse(t, (cx, _row(0.33, CAR_H)), (int(0.04 * TILE_W), 40), 0, 0, 360, (120, 120, 120), -1)
        t[_row(0.12, CAR_H):] = (20, 20, 20)  # shadow under the body
        return _u8(t)
    return draw


def _car_end(color, kind="car"):
    def draw(rng):
        body = np.asarray(color, np.float32)
        t = _fill(body, rng, 0.03)
        z0w = 1.0 if kind == "car" else 1.3
        t[_row(min(CAR_H, z0w + 0.45), CAR_H):_row(z0w, CAR_H), 8:-8] = (80, 68, 58)  # windscreen
        r = _row(0.75, CAR_H)
        t[r - 20:r + 20, 4:26] = (40, 40, 200)  # lamps (tail red; a front view sees them as dim)
        t[r - 20:r + 20, -26:-4] = (40, 40, 200)
        t[_row(0.4, CAR_H):_row(0.25, CAR_H)] = (40, 40, 40)  # bumper
        t[_row(0.12, CAR_H):] = (20, 20, 20)
        return _u8(t)
    return draw


def _two_wheeler(color, bicycle: bool):
    def draw(rng):
        t = _fill((60, 62, 60), rng, 0.1)  # what shows between the spokes
        for wx in (0.2, 0.8):
            cv2.ellipse(t, (int(wx * TILE_W), _row(0.33, CAR_H)), (int(0.17 * TILE_W), 85), 0, 0, 360,
                        (20, 20, 20), 5 if bicycle else -1)
        zc = 0.75 if bicycle else 0.7
        cv2.line(t, (int(0.2 * TILE_W), _row(0.33, CAR_H)), (int(0.55 * TILE_W), _row(zc, CAR_H)), color, 6)
        cv2.line(t, (int(0.55 * TILE_W), _row(zc, CAR_H)), (int(0.8 * TILE_W), _row(0.33, CAR_H)), color, 6)
        if not bicycle:
            cv2.rectangle(t, (int(0.3 * TILE_W), _row(0.95, CAR_H)), (int(0.7 * TILE_W), _row(0.55, CAR_H)),
                          color, -1)
        return _u8(t)
    return draw


SHIRTS = [(180, 120, 60), (230, 230, 230), (40, 40, 160), (60, 140, 60), (40, 40, 40), (90, 180, 220)]
TROUSERS = [(60, 45, 35), (110, 80, 40), (40, 40, 40), (150, 150, 150), (70, 60, 50), (120, 110, 95)]
PERSON_H = 2.0  # tile height; people are scaled so that the head ends at 1.7 m of local height


def _person(k: int):
    def draw(rng):
        t = _fill(SHIRTS[k % len(SHIRTS)], rng, 0.08, (16, 4))
        t[_row(0.9, PERSON_H):] = TROUSERS[k % len(TROUSERS)]
        t[_row(0.08, PERSON_H):] = (30, 30, 30)  # shoes
        t[_row(1.70, PERSON_H):_row(1.47, PERSON_H)] = (130, 160, 200)  # face and neck
        t[_row(1.72, PERSON_H):_row(1.62, PERSON_H)] = (30, 30, 35) if k % 3 else (60, 80, 110)  # hair
        t[: _row(1.72, PERSON_H)] = (30, 30, 35)
        t *= (1 + 0.06 * noise(rng, TILE_H, TILE_W, (32, 8)))[..., None]
        return _u8(t)
    return draw


# ---------------------------------------------------------------------------------------------------------------
# the registry

MATERIALS: list[Material] = []
INDEX: dict[str, int] = {}


def _add(name: str, height_m: float, period_m: float | None, draw) -> None:
    INDEX[name] = len(MATERIALS)
    MATERIALS.append(Material(name, height_m, period_m, draw))


for _s in range(len(FACADE_COLORS)):
    _add(f"facade_{_s}", FACADE_H, 6.4, _facade(_s))
for _s in range(3):
    _add(f"wall_{_s}", 3.0, 3.2, _wall(_s))
    _add(f"fence_{_s}", 2.2, 2.0, _fence(_s))
    _add(f"crown_{_s}", 8.0, 3.0, _crown(_s))
    _add(f"pole_{_s}", 12.0, 1.0, _pole(_s))
_add("hedge", 2.5, 2.5, _hedge)
_add("bush", 2.5, 2.5, _bush)
_add("trunk", 6.0, 1.0, _trunk)
_add("lamp", 0.3, 1.0, _lamp)
for _s in range(4):
    _add(f"sign_{_s}", 0.7, None, _sign(_s))
_add("sign_back", 0.7, 1.0, lambda rng: _u8(_fill((125, 125, 122), rng, 0.03)))
_add("light", 0.45, None, _light)
for _c, _col in enumerate(CAR_COLORS):
    _add(f"car_side_{_c}", CAR_H, None, _car_side(_col))
    _add(f"car_end_{_c}", CAR_H, None, _car_end(_col))
for _c, _col in enumerate([(230, 230, 230), (160, 120, 60)]):
    _add(f"truck_side_{_c}", CAR_H, None, _car_side(_col, "truck"))
    _add(f"truck_end_{_c}", CAR_H, None, _car_end(_col, "truck"))
    _add(f"bus_side_{_c}", CAR_H, None, _car_side(_col, "bus"))
    _add(f"bus_end_{_c}", CAR_H, None, _car_end(_col, "bus"))
_add("bicycle_side", CAR_H, None, _two_wheeler((40, 40, 170), True))
_add("bicycle_end", CAR_H, None, lambda rng: _u8(_fill((50, 50, 50), rng, 0.2)))
_add("motorcycle_side", CAR_H, None, _two_wheeler((30, 30, 30), False))
_add("motorcycle_end", CAR_H, None, lambda rng: _u8(_fill((40, 40, 40), rng, 0.2)))
for _k in range(len(SHIRTS)):
    _add(f"person_{_k}", PERSON_H, 1.2, _person(_k))


def material(name: str) -> int:
    return INDEX[name]


ATLAS_COLS = 16


def build_atlas(seed: int = 20240101) -> np.ndarray:
    """All material tiles in one BGR image, tile ``i`` at column ``i % ATLAS_COLS``, row ``i // ATLAS_COLS``."""
    rng = np.random.default_rng(seed)
    rows = -(-len(MATERIALS) // ATLAS_COLS)
    atlas = np.zeros((rows * TILE_H, ATLAS_COLS * TILE_W, 3), np.uint8)
    for i, m in enumerate(MATERIALS):
        r, c = divmod(i, ATLAS_COLS)
        tile = m.draw(rng)
        assert tile.shape == (TILE_H, TILE_W, 3), m.name
        atlas[r * TILE_H:(r + 1) * TILE_H, c * TILE_W:(c + 1) * TILE_W] = tile
    return atlas


def tile_origin(index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Atlas (x0, y0) of tiles by index."""
    index = np.asarray(index)
    return (index % ATLAS_COLS) * TILE_W, (index // ATLAS_COLS) * TILE_H


TILE_HEIGHT_M = np.array([m.height_m for m in MATERIALS], np.float64)
TILE_PERIOD_M = np.array([m.period_m if m.period_m is not None else np.nan for m in MATERIALS], np.float64)


# ---------------------------------------------------------------------------------------------------------------
# ground materials: base colour (BGR), variation amplitude and the size of its blotches (m)

@dataclass(frozen=True)
class GroundMaterial:
    color: tuple[int, int, int]
    variation: float
    blotch_m: float


GROUND: dict[str, GroundMaterial] = {
    "asphalt": GroundMaterial((88, 88, 92), 0.10, 3.0),
    "asphalt_old": GroundMaterial((105, 106, 110), 0.14, 2.0),
    "concrete": GroundMaterial((168, 172, 175), 0.06, 4.0),
    "tiles": GroundMaterial((165, 170, 176), 0.05, 6.0),
    "brick_paving": GroundMaterial((95, 110, 160), 0.08, 5.0),
    "curb": GroundMaterial((185, 188, 190), 0.04, 2.0),
    "grass": GroundMaterial((55, 135, 95), 0.22, 2.5),
    "grass_dry": GroundMaterial((80, 150, 140), 0.22, 3.0),
    "dirt": GroundMaterial((95, 125, 150), 0.18, 2.0),
    "gravel": GroundMaterial((140, 148, 152), 0.12, 1.0),
    "flowerbed": GroundMaterial((35, 75, 45), 0.30, 0.8),
    "building": GroundMaterial((120, 120, 120), 0.0, 4.0),
    "wall": GroundMaterial((140, 140, 140), 0.0, 4.0),
    "fence": GroundMaterial((110, 120, 110), 0.0, 4.0),
    "vegetation": GroundMaterial((35, 80, 45), 0.25, 1.0),
    "terrain": GroundMaterial((55, 135, 95), 0.22, 2.5),
    "road": GroundMaterial((88, 88, 92), 0.10, 3.0),
    "sidewalk": GroundMaterial((165, 170, 176), 0.05, 6.0),
}
MARKING_BGR = {"white": (225, 228, 230), "yellow": (40, 180, 230)}
OUTSIDE_BGR = (70, 120, 95)  # beyond the edge of the map: fields
