"""Routes as the vehicle is given them, and route progress: which two route points the model is given at each step.

:class:`GeoRoute` is a named list of (lat, lon) route points (read from a file by :mod:`deepipc.route_file`).
Paper: route points are about 12 m apart; two are given at a time; the first is dropped once the vehicle is within
4 m of it, and the last point stays until the end of the route. :class:`RouteProgress` is that rule, a pure state
machine over (lat, lon) degrees; feed it the ego position each step and transform its output with
:func:`deepipc.geodesy.route_points_to_local`.
"""

from __future__ import annotations

import numpy as np

from .geodesy import latlon_to_offset_m

PAPER_REACH_RADIUS_M = 4.0
MIN_ROUTE_POINTS = 2  # a first point and a goal: a single point gives no direction to drive in


class GeoRoute:
    """A named route: (lat, lon) degrees of its route points in driving order, with the along-route lengths."""

    def __init__(self, name: str, points_latlon_deg) -> None:
        try:
            pts = np.asarray(points_latlon_deg, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"route {name!r}: points must be a list of [lat, lon] numbers") from None
        if pts.size == 0:
            pts = pts.reshape(0, 2)  # no points: said as too few, below
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"route {name!r}: points must be a list of [lat, lon], got shape {pts.shape}")
        if len(pts) < MIN_ROUTE_POINTS:
            raise ValueError(f"route {name!r}: has {len(pts)} point(s); a route needs at least {MIN_ROUTE_POINTS}")
        bad = np.flatnonzero(~np.isfinite(pts).all(axis=1))
        if len(bad):
            raise ValueError(f"route {name!r}: point {int(bad[0])} is not finite: {pts[bad[0]].tolist()}")
        bad = np.flatnonzero((np.abs(pts[:, 0]) > 90) | (np.abs(pts[:, 1]) > 180))
        if len(bad):
            raise ValueError(f"route {name!r}: point {int(bad[0])} {pts[bad[0]].tolist()} is not a latitude in "
                             f"[-90, 90] and a longitude in [-180, 180]")
        self.name = name
        self.points = pts
        e, n = latlon_to_offset_m(pts[:, 0], pts[:, 1], pts[0, 0], pts[0, 1])
        seg = np.hypot(np.diff(e), np.diff(n))
        # remaining[i] = along-route length from point i to the last point
        self.remaining = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])
        self.length_m = float(self.remaining[0])
        if not self.length_m > 0:
            raise ValueError(f"route {name!r}: all its points are the same place (length 0 m)")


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
