"""GNSS latitude/longitude to metres and into the vehicle's local frame (paper eqs. 2-4).

Conventions used throughout the project:

- World offsets: ``east`` (+ towards east) and ``north`` (+ towards north), metres, from the paper's spherical
  approximation: ``east = dlon * C_e * cos(lat_ego) / 360``, ``north = dlat * C_m / 360`` with the equatorial and
  meridional circumferences C_e = 40,075 km and C_m = 40,008 km. Good to ~0.5 % over the few tens of metres a
  route point is away, which is far below the GNSS/IMU error the model learns to absorb.
- Bearing: radians **clockwise from north** (a vehicle heading east has bearing +pi/2), as a compass or the IMU's
  heading gives it. An optional IMU mounting bias (the authors' code adds 7.5 deg, see
  :data:`PAPER_IMU_MOUNTING_BIAS_RAD`) is added to it; it defaults to 0.
- Local frame: x right, y forward, metres, origin at the vehicle. Eq. 4 writes ``[x, y] = R(theta)^T [east, north]``
  with R the counter-clockwise 2-D rotation; with a clockwise bearing b this is theta = -b, i.e.
  ``x = cos(b) east - sin(b) north`` and ``y = sin(b) east + cos(b) north``. Check: heading east (b = pi/2), a point
  d metres due north is at x = -d (left), y = 0; a point due east is at x = 0, y = d (ahead).
"""

from __future__ import annotations

import math

import numpy as np

EQUATORIAL_CIRCUMFERENCE_M = 40_075_000.0
MERIDIONAL_CIRCUMFERENCE_M = 40_008_000.0
PAPER_IMU_MOUNTING_BIAS_RAD = math.radians(7.5)


def _finite(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return arr


def _check_latlon(lat: np.ndarray, lon: np.ndarray, what: str) -> None:
    if np.any(np.abs(lat) > 90.0):
        raise ValueError(f"{what} latitude must be within [-90, 90] degrees, got {lat}")
    if np.any(np.abs(lon) > 180.0):
        raise ValueError(f"{what} longitude must be within [-180, 180] degrees, got {lon}")


def latlon_to_offset_m(lat_deg, lon_deg, ref_lat_deg: float, ref_lon_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(east, north) metres of point(s) ``lat_deg, lon_deg`` relative to the reference (the ego position).

    Eqs. 2-3 of the paper; the longitude difference is wrapped to [-180, 180) so routes across the antimeridian
    work. Raises ValueError for NaN/inf or out-of-range coordinates."""
    lat, lon = _finite("latitude", lat_deg), _finite("longitude", lon_deg)
    ref_lat, ref_lon = _finite("ego latitude", ref_lat_deg), _finite("ego longitude", ref_lon_deg)
    _check_latlon(lat, lon, "point")
    _check_latlon(ref_lat, ref_lon, "ego")
    dlon = (lon - ref_lon + 180.0) % 360.0 - 180.0
    east = dlon * EQUATORIAL_CIRCUMFERENCE_M * np.cos(np.radians(ref_lat)) / 360.0
    north = (lat - ref_lat) * MERIDIONAL_CIRCUMFERENCE_M / 360.0
    return east, north


def offset_m_to_latlon(east_m, north_m, ref_lat_deg: float, ref_lon_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`latlon_to_offset_m` (for simulated GNSS and tests)."""
    east, north = _finite("east", east_m), _finite("north", north_m)
    ref_lat, ref_lon = _finite("ego latitude", ref_lat_deg), _finite("ego longitude", ref_lon_deg)
    _check_latlon(ref_lat, ref_lon, "ego")
    cos_lat = np.cos(np.radians(ref_lat))
    if np.any(cos_lat < 1e-9):
        raise ValueError("east offsets are undefined at the poles")
    lat = ref_lat + north * 360.0 / MERIDIONAL_CIRCUMFERENCE_M
    lon = ref_lon + east * 360.0 / (EQUATORIAL_CIRCUMFERENCE_M * cos_lat)
    lon = (lon + 180.0) % 360.0 - 180.0
    return lat, lon


def world_to_local(east_m, north_m, bearing_rad: float,
                   mounting_bias_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(x right, y forward) of world offsets for a vehicle with clockwise-from-north ``bearing_rad`` (eq. 4)."""
    east, north = _finite("east", east_m), _finite("north", north_m)
    b = float(_finite("bearing", bearing_rad)) + float(_finite("mounting bias", mounting_bias_rad))
    c, s = math.cos(b), math.sin(b)
    return c * east - s * north, s * east + c * north


def local_to_world(x_m, y_m, bearing_rad: float, mounting_bias_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`world_to_local`: (east, north) of local (x right, y forward) offsets."""
    x, y = _finite("x", x_m), _finite("y", y_m)
    b = float(_finite("bearing", bearing_rad)) + float(_finite("mounting bias", mounting_bias_rad))
    c, s = math.cos(b), math.sin(b)
    return c * x + s * y, -s * x + c * y


def route_points_to_local(points_latlon_deg, ego_lat_deg: float, ego_lon_deg: float, bearing_rad: float,
                          mounting_bias_rad: float = 0.0) -> np.ndarray:
    """(N, 2) array of (lat, lon) degrees -> (N, 2) array of local (x right, y forward) metres."""
    pts = np.asarray(points_latlon_deg, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"route points must be an (N, 2) array of (lat, lon) degrees, got shape {pts.shape}")
    east, north = latlon_to_offset_m(pts[:, 0], pts[:, 1], ego_lat_deg, ego_lon_deg)
    x, y = world_to_local(east, north, bearing_rad, mounting_bias_rad)
    return np.stack([x, y], axis=1)
