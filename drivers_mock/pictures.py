"""Pictures of the simulated world for people: the map with its routes, and camera frames side by side."""

from __future__ import annotations

import math

import cv2
import numpy as np

from drivers_mock import classes as C
from drivers_mock.primitives import BOX, Primitives
from drivers_mock.render import Frame
from drivers_mock.scene import Scene

FONT = cv2.FONT_HERSHEY_SIMPLEX
ROUTE_COLORS = [(0, 0, 255), (0, 140, 255), (0, 215, 255), (0, 200, 0), (255, 160, 0), (255, 0, 0), (200, 0, 200),
                (128, 0, 255), (60, 180, 255), (0, 128, 128), (180, 105, 255), (255, 255, 0)]


def _text(img, s, org, scale=0.5, color=(255, 255, 255), thick=1, box=True):
    """Text at ``org`` (baseline left), on a dark box so that it reads on any background."""
    if box:
        (w, h), base = cv2.getTextSize(s, FONT, scale, thick)
        x, y = org
        sub = img[max(0, y - h - 3):y + base + 1, max(0, x - 3):x + w + 3]
        sub[:] = (sub.astype(np.uint16) * 2 // 5).astype(np.uint8)
    cv2.putText(img, s, org, FONT, scale, color, thick, cv2.LINE_AA)


def _titled(img, title: str) -> np.ndarray:
    band = np.full((34, img.shape[1], 3), 32, np.uint8)
    cv2.putText(band, title, (10, 23), FONT, 0.65, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([band, img], axis=0)


def depth_colormap(depth: np.ndarray, max_m: float = 40.0) -> np.ndarray:
    """Depth as colours (near red, far blue); NaN (unknown) black, +inf (beyond range) dark grey, -inf white."""
    d = np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
    v = np.clip(d / max_m, 0, 1)
    img = cv2.applyColorMap((255 * (1 - v)).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[np.isnan(depth)] = 0
    img[np.isposinf(depth)] = 45
    img[np.isneginf(depth)] = 255
    return img


def frame_row(frame: Frame, title: str = "") -> np.ndarray:
    """RGB | depth | classes of one frame, side by side (full resolution)."""
    row = np.concatenate([frame.bgr, depth_colormap(frame.depth), C.colorize(frame.labels)], axis=1)
    if title:
        _text(row, title, (20, 50), 1.3, thick=2)
    for k, name in enumerate(("colour", "depth (0-40 m; black: unknown, grey: beyond range)", "classes")):
        _text(row, name, (k * frame.bgr.shape[1] + 20, frame.bgr.shape[0] - 25), 0.9, thick=2)
    return row


def _box_corners(p: Primitives, i: int) -> np.ndarray:
    c, s, hl, hw = p.cos[i], p.sin[i], p.hl[i], p.hw[i]
    return np.array([[p.x[i] + c * u - s * v, p.y[i] + s * u + c * v]
                     for u, v in ((-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw))])


def draw_primitives(img: np.ndarray, to_px, p: Primitives, px_per_m: float, palette=None,
                    classes=None) -> None:
    """Footprints of primitives on a map image; ``palette`` colours them by class (else a dark outline)."""
    order = np.argsort(p.z1)  # taller ones on top
    for i in order:
        cls = int(p.cls[i])
        if classes is not None and cls not in classes:
            continue
        color = tuple(int(c) for c in palette[cls]) if palette is not None else (40, 40, 40)
        if p.kind[i] == BOX:
            pts = np.rint(to_px(_box_corners(p, i))).astype(np.int32)
            cv2.fillConvexPoly(img, pts, color, cv2.LINE_AA)
        else:
            c = np.rint(to_px(np.array([[p.x[i], p.y[i]]]))[0]).astype(np.int32)
            cv2.circle(img, (int(c[0]), int(c[1])), max(1, int(round(p.hl[i] * px_per_m))), color, -1, cv2.LINE_AA)


def world_map(scene: Scene, aerial: np.ndarray, m_per_px: float = 0.4) -> np.ndarray:
    """Two panels: the town from above with routes and regions, and its classes with a legend."""
    w = scene.world
    x0, y0, x1, y1 = w.extent
    W, H = int(math.ceil((x1 - x0) / m_per_px)), int(math.ceil((y1 - y0) / m_per_px))
    k = 1.0 / m_per_px

    def to_px(xy):
        xy = np.asarray(xy, np.float64)
        return np.stack([(xy[..., 0] - x0) * k, (y1 - xy[..., 1]) * k], axis=-1)

    top = cv2.resize(aerial, (W, H), interpolation=cv2.INTER_AREA)
    draw_primitives(top, to_px, scene.static.take(np.nonzero(scene.static.cls == C.ID["building"])[0]), k,
                    palette=np.full((C.NUM_CLASSES, 3), 70, np.uint8))
    placed = scene.prims.take(np.arange(len(scene.static), len(scene.prims)))
    draw_primitives(top, to_px, placed, k, palette=C.PALETTE_BGR)
    for name, (rx0, ry0, rx1, ry1) in w.regions.items():
        a, b = to_px(np.array([[rx0, ry1], [rx1, ry0]]))
        cv2.rectangle(top, tuple(np.rint(a).astype(int)), tuple(np.rint(b).astype(int)), (255, 255, 255), 2)
        _text(top, {"trainval": "TRAIN-VAL region", "test": "TEST region"}.get(name, name),
              (int(a[0]) + 6, int(a[1]) - 8), 0.7, thick=2)
    for i, (name, r) in enumerate(w.routes.items()):
        col = ROUTE_COLORS[i % len(ROUTE_COLORS)]
        pts = np.rint(to_px(r.path_xy)).astype(np.int32)
        cv2.polylines(top, [pts], False, col, 2, cv2.LINE_AA)
        for p in np.rint(to_px(r.xy)).astype(int):
            cv2.circle(top, (int(p[0]), int(p[1])), 3, col, -1, cv2.LINE_AA)
        s = np.rint(to_px(r.xy[0])).astype(int)
        cv2.circle(top, (int(s[0]), int(s[1])), 7, col, 2, cv2.LINE_AA)
        _text(top, name.replace("trainval_", "tv").replace("test_", "t"), (int(s[0]) + 8, int(s[1]) - 6), 0.45,
              color=col)
    _scale_bar(top, k)

    sem = C.colorize(cv2.resize(scene.grid.labels, (W, H), interpolation=cv2.INTER_NEAREST))
    draw_primitives(sem, to_px, scene.prims, k, palette=C.PALETTE_BGR)
    _class_legend(sem)
    n_tv, n_test = len(w.route_names("trainval")), len(w.route_names("test"))
    seed = f"world seed {w.seed}" if w.seed is not None else w.source
    top = _titled(top, f"{seed}: {n_tv} train-val + {n_test} test routes; dots: route points (~12 m), circle: start;"
                       f" run {scene.run_seed}'s cars and people in class colours")
    sem = _titled(sem, f"ground classes and objects (Cityscapes palette), run {scene.run_seed}")
    return np.concatenate([top, sem], axis=0)


def _scale_bar(img, px_per_m):
    h = img.shape[0]
    L = int(round(50 * px_per_m))
    cv2.rectangle(img, (12, h - 22), (12 + L, h - 14), (255, 255, 255), -1)
    cv2.rectangle(img, (12, h - 22), (12 + L, h - 14), (0, 0, 0), 1)
    _text(img, "50 m", (16 + L, h - 12), 0.5)
    cv2.arrowedLine(img, (img.shape[1] - 30, h - 14), (img.shape[1] - 30, h - 54), (255, 255, 255), 2,
                    tipLength=0.35)
    _text(img, "N", (img.shape[1] - 37, h - 60), 0.6)


def _class_legend(img):
    names = [n for n in C.NAMES if n not in ("none", "train")]
    x, y = img.shape[1] - 165, 12
    cv2.rectangle(img, (x - 8, y - 4), (img.shape[1] - 4, y + 18 * len(names) + 4), (30, 30, 30), -1)
    for k, n in enumerate(names):
        col = tuple(int(c) for c in C.PALETTE_BGR[C.ID[n]])
        cv2.rectangle(img, (x, y + 18 * k), (x + 14, y + 18 * k + 12), col, -1)
        _text(img, n.replace("_", " "), (x + 20, y + 18 * k + 11), 0.42, box=False)
