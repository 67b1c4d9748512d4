"""How much of the sky the buildings of a world hide from a GNSS antenna: what makes RTK fail near buildings.

``SkyView(world).blocked(x, y)`` is the fraction of the sky's solid angle (the upper hemisphere, as the receiver's
satellites are spread over it) that buildings hide from an antenna at (x, y): 0 in an open square, about 0.3 in a
street between rows of 10 m houses, 1 inside a building. Per azimuth (every 10 degrees) the highest building edge
seen gives an elevation mask e, and the sky below it is hidden: a fraction sin(e) of that azimuth's hemisphere.
Only buildings count: walls, fences, trees and parked cars are too low or too thin to hide satellites for long.
"""

from __future__ import annotations

import math

import numpy as np

from drivers_mock.world import World

AZIMUTHS = 36
REACH_M = 80.0  # farther buildings stand below a few degrees of elevation, under any receiver's elevation mask
CACHE_CELL_M = 0.5  # answers are kept per cell: the vehicle asks 10 times a second from nearly the same place


class SkyView:
    def __init__(self, world: World, antenna_height_m: float = 1.3):
        b = [o for o in world.objects if o["kind"] == "building"]
        self.cx = np.array([o["center"][0] for o in b], np.float64)
        self.cy = np.array([o["center"][1] for o in b], np.float64)
        self.hl = np.array([o["size"][0] / 2 for o in b], np.float64)
        self.hw = np.array([o["size"][1] / 2 for o in b], np.float64)
        yaw = np.radians([o.get("yaw_deg", 0.0) for o in b])
        self.cos, self.sin = np.cos(yaw), np.sin(yaw)
        self.rise = np.array([o["height"] for o in b], np.float64) - antenna_height_m
        a = np.arange(AZIMUTHS) * (2 * math.pi / AZIMUTHS)
        self.dx, self.dy = np.cos(a), np.sin(a)
        self._cache: dict[tuple[int, int], float] = {}

    def blocked(self, x: float, y: float) -> float:
        key = (int(math.floor(x / CACHE_CELL_M)), int(math.floor(y / CACHE_CELL_M)))
        v = self._cache.get(key)
        if v is None:
            if len(self._cache) > 100_000:
                self._cache.clear()
            v = self._cache[key] = self._blocked((key[0] + 0.5) * CACHE_CELL_M, (key[1] + 0.5) * CACHE_CELL_M)
        return v

    def _blocked(self, x: float, y: float) -> float:
        rx, ry = self.cx - x, self.cy - y
        near = np.hypot(rx, ry) - np.hypot(self.hl, self.hw) < REACH_M
        if not near.any():
            return 0.0
        c, s, hl, hw, rise = self.cos[near], self.sin[near], self.hl[near], self.hw[near], self.rise[near]
        # the antenna and the azimuths in each building's own frame (B, 1) and (B, A): a slab test per pair
        px, py = (-rx[near] * c - ry[near] * s)[:, None], (rx[near] * s - ry[near] * c)[:, None]
        du = c[:, None] * self.dx + s[:, None] * self.dy
        dv = -s[:, None] * self.dx + c[:, None] * self.dy
        du = np.where(np.abs(du) < 1e-12, 1e-12, du)
        dv = np.where(np.abs(dv) < 1e-12, 1e-12, dv)
        tu1, tu2 = (-hl[:, None] - px) / du, (hl[:, None] - px) / du
        tv1, tv2 = (-hw[:, None] - py) / dv, (hw[:, None] - py) / dv
        t_near = np.maximum(np.minimum(tu1, tu2), np.minimum(tv1, tv2))
        t_far = np.minimum(np.maximum(tu1, tu2), np.maximum(tv1, tv2))
        hit = (t_near <= t_far) & (t_far > 0)
        dist = np.maximum(t_near, 1e-3)
        elev = np.where(hit, np.arctan2(rise[:, None], dist), 0.0)
        mask = np.clip(elev.max(axis=0), 0.0, math.pi / 2)
        return float(np.sin(mask).mean())
