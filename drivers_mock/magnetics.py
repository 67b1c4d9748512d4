"""The magnetic field of large metal objects: what bends a compass next to a parked car.

A vehicle's steel body is magnetised twice over: induced by the Earth's field (along it) and permanently (mostly
along the body's length, either way round). Seen from a few metres it is a magnetic dipole, whose field falls with
the cube of the distance: ``B = mu0/4pi * (3 (m.r) r - m) / |r|^3``. The moment grows with the vehicle's mass; a
car's (600 A m^2) gives about 4 uT 2 m from its middle (1 m from its side), a few degrees of heading error where
the horizontal geomagnetic field is 30 uT, and under 1 uT at 4 m. ``SOFT_CORE_M`` keeps the field finite next to
the body, which is no point. Each object's moment is drawn from the run seed and its place in the list.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

MU0_4PI = 0.1  # uT m^3 per A m^2
CAR_MOMENT = 600.0  # A m^2
MASS = {"car": 1.0, "truck": 3.0, "bus": 5.0, "motorcycle": 0.15}  # moments relative to a car's
SOFT_CORE_M = 1.0
SENSOR_ABOVE_CENTRE_M = 0.1  # the IMU sits about as high as the middle of a car body
REACH_M = 20.0  # beyond it a car's field is below 0.01 uT, a fraction of the magnetometer's noise


class MetalObjects:
    def __init__(self, objects: Iterable[dict], earth_enu_uT: np.ndarray, seed: int = 0):
        """``objects`` in world-file form (``kind``, ``center``, ``yaw_deg``); those not large metal are skipped."""
        metal = [o for o in objects if o["kind"] in MASS]
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x3A6]))
        along = np.array(earth_enu_uT, np.float64) / np.linalg.norm(earth_enu_uT)
        self.xy = np.array([o["center"] for o in metal], np.float64).reshape(-1, 2)
        moments = []
        for o in metal:
            yaw = math.radians(o.get("yaw_deg", 0.0))
            axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
            sign, vertical = rng.choice((-1.0, 1.0)), rng.normal(0.0, 0.3)
            m = 0.6 * along + 0.5 * sign * axis + np.array([0.0, 0.0, vertical])
            moments.append(CAR_MOMENT * MASS[o["kind"]] * m)
        self.m = np.array(moments, np.float64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.xy)

    def field_at(self, x: float, y: float) -> np.ndarray:
        """The objects' field (east, north, up; uT) at a point of the vehicle's path."""
        if not len(self.xy):
            return np.zeros(3)
        d = np.column_stack([x - self.xy[:, 0], y - self.xy[:, 1], np.full(len(self.xy), SENSOR_ABOVE_CENTRE_M)])
        dist = np.sqrt((d * d).sum(axis=1) + SOFT_CORE_M ** 2)
        near = dist < REACH_M
        if not near.any():
            return np.zeros(3)
        d, dist, m = d[near], dist[near, None], self.m[near]
        r = d / dist
        b = MU0_4PI * (3 * (m * r).sum(axis=1, keepdims=True) * r - m) / dist ** 3
        return b.sum(axis=0)
