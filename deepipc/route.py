"""Route progress: which two route points the model is given at each step.

Paper: route points are about 12 m apart; two are given at a time; the first is dropped once the vehicle is within
4 m of it, and the last point stays until the end of the route. Pure state machine over (lat, lon) degrees; feed it
the ego position each step and transform its output with :func:`deepipc.geodesy.route_points_to_local`.
"""

from __future__ import annotations

import numpy as np

from .geodesy import latlon_to_offset_m

PAPER_REACH_RADIUS_M = 4.0


class RouteProgress:
    def __init__(self, route_latlon_deg, reach_radius_m: float = PAPER_REACH_RADIUS_M) -> None:
        route = np.asarray(route_latlon_deg, dtype=np.float64)
        if route.ndim != 2 or route.shape[1] != 2 or len(route) == 0:
            raise ValueError(f"route must be a non-empty (N, 2) array of (lat, lon) degrees, got shape {route.shape}")
        if not np.all(np.isfinite(route)):
            raise ValueError("route contains NaN or inf coordinates")
        if not reach_radius_m > 0:
            raise ValueError(f"reach_radius_m must be > 0, got {reach_radius_m}")
        self.route = route
        self.reach_radius_m = float(reach_radius_m)
        self.index = 0

    def reset(self) -> None:
        self.index = 0

    @property
    def reached_goal(self) -> bool:
        """True once the vehicle has come within the reach radius of the last point."""
        return self.index >= len(self.route)

    def distance_to(self, i: int, ego_lat_deg: float, ego_lon_deg: float) -> float:
        east, north = latlon_to_offset_m(self.route[i, 0], self.route[i, 1], ego_lat_deg, ego_lon_deg)
        return float(np.hypot(east, north))

    def update(self, ego_lat_deg: float, ego_lon_deg: float) -> np.ndarray:
        """Advance past every point now within the reach radius; return the next two points as a (2, 2) array of
        (lat, lon). When only the last point remains (or the goal was reached) it is returned twice."""
        last = len(self.route) - 1
        while self.index <= last and self.distance_to(self.index, ego_lat_deg, ego_lon_deg) <= self.reach_radius_m:
            self.index += 1
        first = min(self.index, last)
        second = min(first + 1, last)
        return self.route[[first, second]].copy()
