"""Geographic anchoring of the simulated world, with the paper's equations.

The world frame is x east, y north, metres from a geographic origin (lat0, lon0). The paper converts a
latitude/longitude difference to metres with the equatorial and meridional circumferences:

    dx = dlon * 40,075,000 * cos(lat) / 360        dy = dlat * 40,008,000 / 360

and the world uses exactly these, with cos(lat0) for the whole map (over a town a few hundred metres across the
difference to cos(lat_ego) is below 2 cm, under the RTK noise), so that route points and GNSS fixes made here
convert back to the same metres with the formulas the localization node uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

C_EQUATORIAL_M = 40_075_000.0
C_MERIDIONAL_M = 40_008_000.0


@dataclass(frozen=True)
class GeoOrigin:
    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    @property
    def m_per_deg_lon(self) -> float:
        return C_EQUATORIAL_M * math.cos(math.radians(self.lat_deg)) / 360.0

    @property
    def m_per_deg_lat(self) -> float:
        return C_MERIDIONAL_M / 360.0

    def to_latlon(self, xy: np.ndarray) -> np.ndarray:
        """World metres (..., 2) -> (..., 2) [lat_deg, lon_deg]."""
        xy = np.asarray(xy, dtype=np.float64)
        lat = self.lat_deg + xy[..., 1] / self.m_per_deg_lat
        lon = self.lon_deg + xy[..., 0] / self.m_per_deg_lon
        return np.stack([lat, lon], axis=-1)

    def to_xy(self, latlon: np.ndarray) -> np.ndarray:
        """(..., 2) [lat_deg, lon_deg] -> world metres (..., 2) [x east, y north]."""
        ll = np.asarray(latlon, dtype=np.float64)
        x = (ll[..., 1] - self.lon_deg) * self.m_per_deg_lon
        y = (ll[..., 0] - self.lat_deg) * self.m_per_deg_lat
        return np.stack([x, y], axis=-1)


def wrap_pi(a):
    """Angle(s) wrapped to (-pi, pi]."""
    w = np.mod(np.asarray(a, dtype=np.float64) + math.pi, 2 * math.pi) - math.pi
    w = np.where(w <= -math.pi, w + 2 * math.pi, w)
    return float(w) if np.ndim(w) == 0 else w


def bearing_from_yaw(yaw_rad):
    """Compass bearing (clockwise from north) from a world yaw (counter-clockwise from east)."""
    return wrap_pi(math.pi / 2 - np.asarray(yaw_rad, dtype=np.float64))


def yaw_from_bearing(bearing_rad):
    return wrap_pi(math.pi / 2 - np.asarray(bearing_rad, dtype=np.float64))
