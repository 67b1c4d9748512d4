"""Paper eqs. 2-4 (lat/lon -> metres -> local frame) and the route-point switching rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepipc.geodesy import (
    PAPER_IMU_MOUNTING_BIAS_RAD,
    latlon_to_offset_m,
    local_to_world,
    offset_m_to_latlon,
    route_points_to_local,
    world_to_local,
)
from deepipc.route import RouteProgress

LAT0, LON0 = 34.7, 137.4  # near Toyohashi


def test_latlon_to_metres_hand_computed():
    # north: 0.001 deg * 40,008,000 m / 360 = 111.1333 m
    # east: 0.001 deg * 40,075,000 m * cos(34.7 deg) / 360 = 111.3194 * 0.822144 = 91.5206 m
    east, north = latlon_to_offset_m(LAT0 + 0.001, LON0 + 0.001, LAT0, LON0)
    assert float(north) == pytest.approx(111.1333, abs=1e-3)
    assert float(east) == pytest.approx(91.5206, abs=1e-3)
    east, north = latlon_to_offset_m(LAT0 - 0.002, LON0, LAT0, LON0)
    assert (float(east), float(north)) == pytest.approx((0.0, -222.2667), abs=1e-3)


def test_latlon_offsets_wrap_across_the_antimeridian():
    east, _ = latlon_to_offset_m(0.0, -179.9995, 0.0, 179.9995)
    assert float(east) == pytest.approx(0.001 * 40_075_000 / 360, rel=1e-6)  # 0.001 deg east, not 359.999 west


def test_offset_to_latlon_inverts():
    lat, lon = offset_m_to_latlon(12.0, -7.5, LAT0, LON0)
    east, north = latlon_to_offset_m(lat, lon, LAT0, LON0)
    assert (float(east), float(north)) == pytest.approx((12.0, -7.5), abs=1e-6)


@pytest.mark.parametrize("bearing, east, north, expected", [
    (math.pi / 2, 0.0, 10.0, (-10.0, 0.0)),  # heading east, a point due north is on the left
    (math.pi / 2, 10.0, 0.0, (0.0, 10.0)),  # heading east, a point due east is ahead
    (0.0, 3.0, 4.0, (3.0, 4.0)),  # heading north: local = (east, north)
    (math.pi, 3.0, 4.0, (-3.0, -4.0)),  # heading south
    (-math.pi / 2, 0.0, 10.0, (10.0, 0.0)),  # heading west, north is on the right
    (math.pi / 4, 0.0, 10.0, (-10 / math.sqrt(2), 10 / math.sqrt(2))),  # heading NE, north is 45 deg left
])
def test_world_to_local_bearing_convention(bearing, east, north, expected):
    x, y = world_to_local(east, north, bearing)
    assert (float(x), float(y)) == pytest.approx(expected, abs=1e-9)
    back = local_to_world(x, y, bearing)
    assert tuple(map(float, back)) == pytest.approx((east, north), abs=1e-9)


def test_mounting_bias_adds_to_the_bearing():
    assert PAPER_IMU_MOUNTING_BIAS_RAD == pytest.approx(math.radians(7.5))
    biased = world_to_local(3.0, 4.0, 0.1, mounting_bias_rad=0.2)
    assert tuple(map(float, biased)) == pytest.approx(tuple(map(float, world_to_local(3.0, 4.0, 0.3))))
    assert tuple(map(float, world_to_local(3.0, 4.0, 0.3))) != pytest.approx((3.0, 4.0))


def test_route_points_to_local_end_to_end():
    # Vehicle heading east; route points 10 m north and 20 m east of it.
    north_pt = offset_m_to_latlon(0.0, 10.0, LAT0, LON0)
    east_pt = offset_m_to_latlon(20.0, 0.0, LAT0, LON0)
    pts = np.array([[north_pt[0], north_pt[1]], [east_pt[0], east_pt[1]]])
    local = route_points_to_local(pts, LAT0, LON0, math.pi / 2)
    np.testing.assert_allclose(local, [[-10.0, 0.0], [0.0, 20.0]], atol=1e-6)


def test_geodesy_rejects_bad_values():
    with pytest.raises(ValueError, match="finite"):
        latlon_to_offset_m(float("nan"), LON0, LAT0, LON0)
    with pytest.raises(ValueError, match="latitude"):
        latlon_to_offset_m(95.0, LON0, LAT0, LON0)
    with pytest.raises(ValueError, match="bearing"):
        world_to_local(1.0, 1.0, float("inf"))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        route_points_to_local(np.zeros(3), LAT0, LON0, 0.0)


def _route(offsets):
    return np.array([offset_m_to_latlon(e, n, LAT0, LON0) for e, n in offsets]).reshape(-1, 2)


def test_route_progress_drops_the_first_point_within_4_m_and_keeps_the_last():
    route = _route([(0, 12), (0, 24), (0, 36)])
    progress = RouteProgress(route)
    np.testing.assert_allclose(progress.update(LAT0, LON0), route[[0, 1]])
    lat, lon = offset_m_to_latlon(0, 7.9, LAT0, LON0)  # 4.1 m short of point 0: keep it
    np.testing.assert_allclose(progress.update(lat, lon), route[[0, 1]])
    lat, lon = offset_m_to_latlon(0, 8.1, LAT0, LON0)  # within 4 m: switch
    np.testing.assert_allclose(progress.update(lat, lon), route[[1, 2]])
    lat, lon = offset_m_to_latlon(0, 21, LAT0, LON0)
    np.testing.assert_allclose(progress.update(lat, lon), route[[2, 2]])  # only the last point remains
    assert not progress.reached_goal
    lat, lon = offset_m_to_latlon(0, 35, LAT0, LON0)
    np.testing.assert_allclose(progress.update(lat, lon), route[[2, 2]])
    assert progress.reached_goal
    progress.reset()
    assert progress.index == 0


def test_route_progress_rejects_bad_routes():
    with pytest.raises(ValueError, match="non-empty"):
        RouteProgress(np.zeros((0, 2)))
    with pytest.raises(ValueError, match="NaN"):
        RouteProgress(np.array([[np.nan, 1.0]]))
