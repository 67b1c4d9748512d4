"""Standing-up things as simple solids: boxes, vertical cylinders and tree crowns, in struct-of-arrays form.

A world file describes objects by what they are (a building, a parked car, a person); ``compile_objects`` turns
each into one or more primitives that the renderer can ray-cast and the WHILL mock can collide with:

* BOX: an oriented rectangle footprint extruded from z0 to z1 (buildings, walls, fences, hedges, car bodies,
  sign panels);
* CYL: a vertical cylinder from z0 to z1, optionally with a dome of height ``cap`` (poles, trunks, people, bushes);
* CROWN: an ellipsoid of revolution between z0 and z1 (tree crowns).

A primitive with z0 > 0 is *floating* (crowns, sign panels, lamp heads): the renderer draws those in a separate
pass because they do not occlude what is below them. ``solid`` marks what a wheelchair can hit (anything that
reaches below 1.3 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import cached_property
from typing import Any

import numpy as np

from drivers_mock import classes as C
from drivers_mock import materials as MAT

BOX, CYL, CROWN = 0, 1, 2
VEHICLE_HEIGHT_M = 1.3  # a WHILL with its rider: things higher above the ground pass over


@dataclass
class Primitives:
    kind: np.ndarray  # uint8
    x: np.ndarray  # centre, world metres
    y: np.ndarray
    cos: np.ndarray  # box orientation (length axis); 1, 0 for round ones
    sin: np.ndarray
    hl: np.ndarray  # half length (box) or radius
    hw: np.ndarray  # half width (box) or radius
    z0: np.ndarray
    z1: np.ndarray
    cap: np.ndarray  # dome height on top of a cylinder
    cls: np.ndarray  # uint8 class id
    mat_side: np.ndarray  # material of the face along the length axis on its left (+y local); all of a round one
    mat_back: np.ndarray  # material of the face along the length axis on its right (-y local)
    mat_end: np.ndarray  # material of the two end faces
    vscale: np.ndarray  # local height scale of the texture

    def __len__(self) -> int:
        return len(self.kind)

    @cached_property
    def radius(self) -> np.ndarray:
        """Bounding circle radius of the footprint (computed once: collision queries run every step)."""
        return np.where(self.kind == BOX, np.hypot(self.hl, self.hw), self.hl)

    @property
    def floating(self) -> np.ndarray:
        return self.z0 > 1e-6

    @cached_property
    def solid(self) -> np.ndarray:
        return self.z0 < VEHICLE_HEIGHT_M

    def take(self, idx) -> "Primitives":
        return Primitives(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def concat(parts: list["Primitives"]) -> "Primitives":
        parts = [p for p in parts if len(p)]
        if not parts:
            return _Builder().build()
        return Primitives(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Primitives)})

    # -- collision ---------------------------------------------------------------------------------------------
    def overlaps_rect(self, cx: float, cy: float, yaw: float, half_l: float, half_w: float,
                      margin: float = 0.0) -> np.ndarray:
        """Which solid primitives overlap an oriented rectangle (centre, yaw, half sizes), grown by ``margin``."""
        hl_r, hw_r = half_l + margin, half_w + margin
        near = np.hypot(self.x - cx, self.y - cy) <= self.radius + math.hypot(hl_r, hw_r)
        hit = np.zeros(len(self), bool)
        idx = np.nonzero(near & self.solid)[0]
        if not len(idx):
            return hit
        ca, sa = math.cos(yaw), math.sin(yaw)
        if len(idx) <= 8:  # the usual case (a few things nearby): plain floats beat numpy's per-call overhead
            for i in idx.tolist():
                hit[i] = _overlap_one(float(self.x[i]) - cx, float(self.y[i]) - cy, ca, sa, hl_r, hw_r,
                                      int(self.kind[i]) == BOX, float(self.cos[i]), float(self.sin[i]),
                                      float(self.hl[i]), float(self.hw[i]))
            return hit
        p = self.take(idx)
        box = p.kind == BOX
        # round ones: distance from the circle centre to the rectangle
        lx = (p.x - cx) * ca + (p.y - cy) * sa
        ly = -(p.x - cx) * sa + (p.y - cy) * ca
        dx = np.maximum(np.abs(lx) - hl_r, 0.0)
        dy = np.maximum(np.abs(ly) - hw_r, 0.0)
        round_hit = np.hypot(dx, dy) <= p.hl
        # boxes: separating axis test on the four face normals
        box_hit = _sat(cx, cy, ca, sa, hl_r, hw_r, p)
        hit[idx] = np.where(box, box_hit, round_hit)
        return hit


def _overlap_one(dx: float, dy: float, ca: float, sa: float, hl: float, hw: float, box: bool,
                 pc: float, ps: float, phl: float, phw: float) -> bool:
    """One primitive against the rectangle (same tests as the vectorised path): ``dx, dy`` = its centre minus
    the rectangle's."""
    if not box:
        lx = dx * ca + dy * sa
        ly = -dx * sa + dy * ca
        return math.hypot(max(abs(lx) - hl, 0.0), max(abs(ly) - hw, 0.0)) <= phl
    for ax, ay in ((ca, sa), (-sa, ca), (pc, ps), (-ps, pc)):
        dist = abs(dx * ax + dy * ay)
        ra = hl * abs(ca * ax + sa * ay) + hw * abs(-sa * ax + ca * ay)
        rb = phl * abs(pc * ax + ps * ay) + phw * abs(-ps * ax + pc * ay)
        if dist > ra + rb:
            return False
    return True


def _sat(cx, cy, ca, sa, hl, hw, p: Primitives) -> np.ndarray:
    dxc, dyc = p.x - cx, p.y - cy
    ok = np.ones(len(p), bool)
    axes = [(ca, sa), (-sa, ca), (p.cos, p.sin), (-p.sin, p.cos)]  # scalars broadcast: no per-call arrays
    for ax, ay in axes:
        dist = np.abs(dxc * ax + dyc * ay)
        ra = hl * np.abs(ca * ax + sa * ay) + hw * np.abs(-sa * ax + ca * ay)
        rb = p.hl * np.abs(p.cos * ax + p.sin * ay) + p.hw * np.abs(-p.sin * ax + p.cos * ay)
        ok &= dist <= ra + rb
    return ok


class _Builder:
    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def box(self, x, y, yaw, length, width, z0, z1, cls, side, end=None, vscale=1.0, back=None):
        self.rows.append((BOX, x, y, math.cos(yaw), math.sin(yaw), length / 2, width / 2, z0, z1, 0.0,
                          C.ID[cls], MAT.material(side), MAT.material(back or side), MAT.material(end or side),
                          vscale))

    def cyl(self, x, y, r, z0, z1, cls, mat, cap=0.0, vscale=1.0):
        m = MAT.material(mat)
        self.rows.append((CYL, x, y, 1.0, 0.0, r, r, z0, z1, cap, C.ID[cls], m, m, m, vscale))

    def crown(self, x, y, r, z0, z1, mat):
        m = MAT.material(mat)
        self.rows.append((CROWN, x, y, 1.0, 0.0, r, r, z0, z1, 0.0, C.ID["vegetation"], m, m, m,
                          MAT.MATERIALS[m].height_m / max(z1 - z0, 0.1)))

    def build(self) -> Primitives:
        cols = list(zip(*self.rows)) if self.rows else [[] for _ in range(15)]
        dtypes = [np.uint8] + [np.float64] * 9 + [np.uint8, np.int32, np.int32, np.int32, np.float64]
        return Primitives(*(np.asarray(c, dtype=t) for c, t in zip(cols, dtypes)))


# Overall sizes (length, width, height) of vehicles, metres.
VEHICLE_SIZE = {"car": (4.4, 1.75, 1.48), "truck": (6.0, 2.0, 2.8), "bus": (10.5, 2.5, 3.0),
                "motorcycle": (2.0, 0.7, 1.15), "bicycle": (1.75, 0.5, 1.0), "rider": (1.75, 0.5, 1.75)}


def _vehicle(b: _Builder, kind: str, x: float, y: float, yaw: float, color: int) -> None:
    ca, sa = math.cos(yaw), math.sin(yaw)
    L, W, H = VEHICLE_SIZE[kind]
    if kind == "car":
        c = color % len(MAT.CAR_COLORS)
        b.box(x, y, yaw, L, W, 0.0, 0.95, "car", f"car_side_{c}", f"car_end_{c}")
        b.box(x - 0.3 * ca, y - 0.3 * sa, yaw, 2.4, W - 0.12, 0.0, H, "car", f"car_side_{c}", f"car_end_{c}")
    elif kind in ("truck", "bus"):
        c = color % 2
        if kind == "truck":
            b.box(x + (L / 2 - 0.9) * ca, y + (L / 2 - 0.9) * sa, yaw, 1.8, W - 0.1, 0.0, 2.3, "truck",
                  f"truck_side_{c}", f"truck_end_{c}", vscale=MAT.CAR_H / 2.4)
            b.box(x - 0.9 * ca, y - 0.9 * sa, yaw, L - 1.9, W, 0.0, H, "truck", f"truck_side_{c}",
                  f"truck_end_{c}", vscale=MAT.CAR_H / 2.9)
        else:
            b.box(x, y, yaw, L, W, 0.0, H, "bus", f"bus_side_{c}", f"bus_end_{c}", vscale=MAT.CAR_H / 3.05)
    elif kind == "rider":
        b.box(x, y, yaw, 1.75, 0.45, 0.0, 1.0, "bicycle", "bicycle_side", "bicycle_end")
        b.cyl(x - 0.1 * ca, y - 0.1 * sa, 0.2, 0.75, 1.5, "rider", "person_0", vscale=1.0)
        b.cyl(x - 0.1 * ca, y - 0.1 * sa, 0.11, 0.75, 1.75, "rider", "person_0", vscale=1.0)
    else:
        b.box(x, y, yaw, L, W, 0.0, H, kind, f"{kind}_side", f"{kind}_end")


def compile_objects(objects: list[dict[str, Any]]) -> Primitives:
    """World-file objects (already validated by ``drivers_mock.world``) to primitives."""
    b = _Builder()
    for o in objects:
        k = o["kind"]
        yaw = math.radians(o.get("yaw_deg", 0.0))
        if k == "building":
            (x, y), (sx, sy) = o["center"], o["size"]
            b.box(x, y, yaw, sx, sy, 0.0, o["height"], "building", f"facade_{o['style'] % len(MAT.FACADE_COLORS)}")
        elif k in ("wall", "fence"):
            (x0, y0), (x1, y1) = o["from"], o["to"]
            a = math.atan2(y1 - y0, x1 - x0)
            b.box((x0 + x1) / 2, (y0 + y1) / 2, a, math.hypot(x1 - x0, y1 - y0), o["thickness"], 0.0,
                  o["height"], k, f"{k}_{o['style'] % 3}")
        elif k == "hedge":
            (x, y), (sx, sy) = o["center"], o["size"]
            b.box(x, y, yaw, sx, sy, 0.0, o["height"], "vegetation", "hedge")
        elif k == "bush":
            x, y = o["at"]
            b.cyl(x, y, o["radius"], 0.0, o["height"], "vegetation", "bush", cap=min(o["radius"], o["height"] / 2))
        elif k == "tree":
            x, y = o["at"]
            base, top = o["crown_base"], o["crown_top"]
            b.cyl(x, y, o["trunk_radius"], 0.0, base + 0.35 * (top - base), "vegetation", "trunk")
            b.crown(x, y, o["crown_radius"], base, top, f"crown_{o['style'] % 3}")
        elif k == "pole":
            x, y = o["at"]
            style = o["style"] % 3
            b.cyl(x, y, o["radius"], 0.0, o["height"], "pole", f"pole_{style}")
            if style == 0:  # street light: a lamp head on top
                b.cyl(x, y, 0.22, o["height"], o["height"] + 0.3, "pole", "lamp")
        elif k == "traffic_sign":
            x, y = o["at"]
            h = o["height"]
            b.cyl(x, y, 0.035, 0.0, h + 0.3, "pole", "pole_0")
            # the panel faces along yaw, 6 cm in front of the post: its length axis runs across (yaw - 90 deg),
            # so its +y face is the front
            ca, sa = math.cos(yaw), math.sin(yaw)
            b.box(x + 0.06 * ca, y + 0.06 * sa, yaw - math.pi / 2, 0.6, 0.04, h - 0.35, h + 0.35,
                  "traffic_sign", f"sign_{o['style'] % 4}", "sign_back", back="sign_back")
        elif k == "traffic_light":
            x, y = o["at"]
            h = o["height"]
            b.cyl(x, y, 0.09, 0.0, h + 0.55, "pole", "pole_0")
            ca, sa = math.cos(yaw), math.sin(yaw)
            b.box(x + 0.2 * ca, y + 0.2 * sa, yaw - math.pi / 2, 1.15, 0.3, h, h + 0.45, "traffic_light",
                  "light", "sign_back", back="sign_back")
        elif k in VEHICLE_SIZE:
            x, y = o["center"]
            _vehicle(b, k, x, y, yaw, o.get("color", 0))
        elif k == "person":
            x, y = o["at"]
            h = o["height"]
            vs = 1.7 / h  # the tile puts the head at 1.7 m of local height
            mat = f"person_{o['clothes'] % len(MAT.SHIRTS)}"
            b.cyl(x, y, 0.21, 0.0, 0.86 * h, "person", mat, cap=0.06, vscale=vs)
            b.cyl(x, y, 0.11, 0.0, h, "person", mat, cap=0.05, vscale=vs)
        else:  # the world reader only lets known kinds through
            raise AssertionError(f"no primitive for kind {k!r}")
    return b.build()
