"""The simulated town: file format and its errors, routes, regions, geodesy, per-run variation, ground grid."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drivers_mock import classes as C
from drivers_mock import testing, town
from drivers_mock.geo import C_EQUATORIAL_M, C_MERIDIONAL_M, GeoOrigin, bearing_from_yaw, wrap_pi
from drivers_mock.raster import GroundGrid
from drivers_mock.scene import WHILL_FOOTPRINT, Scene
from drivers_mock.world import World, WorldError, load_world, world_for_seed


@pytest.fixture(scope="module")
def world() -> World:
    return testing.default_world()


@pytest.fixture(scope="module")
def scene(world) -> Scene:
    return Scene(world, run_seed=0, cache_dir=testing.cache_dir())


# -- routes and regions ----------------------------------------------------------------------------------------------


def test_the_paper_map_twelve_trainval_and_six_test_routes_in_separate_regions(world):
    assert len(world.route_names("trainval")) == 12
    assert len(world.route_names("test")) == 6
    tv, te = world.regions["trainval"], world.regions["test"]
    assert tv[2] < te[0], "the test region lies apart from the train-val region"
    for name, r in world.routes.items():
        x0, y0, x1, y1 = world.regions[r.region]
        assert np.all((r.path_xy[:, 0] >= x0) & (r.path_xy[:, 0] <= x1)), name
        assert np.all((r.path_xy[:, 1] >= y0) & (r.path_xy[:, 1] <= y1)), name


def test_route_points_are_about_12_m_apart_and_routes_a_few_hundred_metres(world):
    for name, r in world.routes.items():
        gaps = np.linalg.norm(np.diff(r.xy, axis=0), axis=1)
        assert np.all(gaps <= 12.6), name
        assert np.median(gaps) > 11.4, name  # chords across corners are a little shorter than 12 m of path
        assert np.all(gaps > 8.0), name
        lo, hi = (100, 140) if r.region == "test" else (200, 380)
        assert lo <= r.length_m <= hi, (name, r.length_m)


def _turns(path: np.ndarray) -> list[str]:
    """Turns of a path: changes of heading of more than 60 degrees over 15 m."""
    h = np.unwrap(np.arctan2(*np.diff(path, axis=0).T[::-1]))
    out, k = [], 0
    while k + 15 < len(h):
        d = h[k + 15] - h[k]
        if abs(d) > math.radians(60):
            out.append("L" if d > 0 else "R")
            k += 15
        else:
            k += 1
    return out


def test_every_route_turns_left_and_right_and_drives_straight(world):
    for name, r in world.routes.items():
        turns = _turns(r.path_xy)
        assert "L" in turns and "R" in turns, (name, turns)
        seg = np.diff(r.path_xy, axis=0)
        heading = np.arctan2(seg[:, 1], seg[:, 0])
        straight = np.abs(wrap_pi(np.diff(heading))) < 1e-3
        assert straight.mean() > 0.7, name


def test_routes_are_drivable_by_the_wheelchair(world, scene):
    """Along every lane centre line (every 0.5 m) the whole WHILL outline stands on road or sidewalk and touches no
    static object, and no corner is tighter than the base can turn."""
    static_only = Scene(world, run_seed=0, cache_dir=testing.cache_dir(), variation=False)
    for name, r in world.routes.items():
        p = r.path_xy
        assert_stands_clear_along(static_only, name, p)
        # curvature from three points 1 m apart: radius at least 2.5 m (the base's tightest is 2 m)
        a, b, c = p[:-2], p[1:-1], p[2:]
        cross = np.abs((b - a)[:, 0] * (c - b)[:, 1] - (b - a)[:, 1] * (c - b)[:, 0])
        chord = np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1) * np.linalg.norm(c - a, axis=1)
        radius = chord / np.maximum(2 * cross, 1e-12)
        assert radius.min() > 2.5, (name, radius.min())


def assert_stands_clear_along(static_only: Scene, name: str, p: np.ndarray) -> None:
    """Every 0.5 m along the path ``p`` the WHILL's outline stands on road or sidewalk and keeps 0.3 m from every
    static object."""
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    for t in np.arange(0, s[-1] - 0.5, 0.5):
        x, y = np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])
        x2, y2 = np.interp(t + 0.5, s, p[:, 0]), np.interp(t + 0.5, s, p[:, 1])
        yaw = math.atan2(y2 - y, x2 - x)
        assert not static_only.off_road(x, y, yaw), (name, t)
        assert not static_only.collides(x, y, yaw, margin=0.3), (name, t)


def test_start_pose_is_the_first_route_point_facing_the_second(world):
    r = world.route("test_03")
    x, y, yaw = r.start_pose
    assert (x, y) == pytest.approx(tuple(r.xy[0]))
    d = r.xy[1] - r.xy[0]
    assert yaw == pytest.approx(math.atan2(d[1], d[0]))


# -- geodesy ---------------------------------------------------------------------------------------------------------


def test_route_points_convert_with_the_paper_equations(world):
    o = world.origin
    assert 34.0 < o.lat_deg < 35.5 and 137.0 < o.lon_deg < 138.0, "near Toyohashi, where the paper's data are"
    r = world.route("trainval_05")
    lat, lon = r.latlon[:, 0], r.latlon[:, 1]
    dx = (lon - o.lon_deg) * C_EQUATORIAL_M * math.cos(math.radians(o.lat_deg)) / 360
    dy = (lat - o.lat_deg) * C_MERIDIONAL_M / 360
    np.testing.assert_allclose(np.stack([dx, dy], 1), r.xy, atol=1e-6)
    np.testing.assert_allclose(o.to_xy(o.to_latlon(r.xy)), r.xy, atol=1e-6)


def test_bearing_is_clockwise_from_north():
    assert bearing_from_yaw(math.pi / 2) == pytest.approx(0.0)  # facing north
    assert bearing_from_yaw(0.0) == pytest.approx(math.pi / 2)  # facing east
    assert bearing_from_yaw(-math.pi / 2) == pytest.approx(math.pi)  # facing south: +pi, not -pi
    assert bearing_from_yaw(math.pi) == pytest.approx(-math.pi / 2)  # facing west


# -- seeds -----------------------------------------------------------------------------------------------------------


def test_a_seed_always_gives_the_same_town_and_another_seed_another_one():
    a, b, c = town.generate(3), town.generate(3), town.generate(4)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    assert json.dumps(a, sort_keys=True) != json.dumps(c, sort_keys=True)
    wa, wc = World.from_dict(a), World.from_dict(c)
    assert not np.allclose(wa.route("trainval_01").xy[0], wc.route("trainval_01").xy[0])


def test_world_for_seed_caches_the_file_and_reads_it_back(tmp_path):
    w1 = world_for_seed(5, tmp_path)
    files = list(tmp_path.rglob("world.json"))
    assert len(files) == 1
    w2 = world_for_seed(5, tmp_path)
    assert w2.content_hash == w1.content_hash and w2.source == str(files[0])


# -- file errors -----------------------------------------------------------------------------------------------------


def test_a_missing_world_file_is_named(tmp_path):
    with pytest.raises(WorldError, match="nope.json.*does not exist"):
        load_world(tmp_path / "nope.json")


def test_malformed_json_names_the_file(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"format": "deepipc-world", ')
    with pytest.raises(WorldError, match="bad.json: not valid JSON"):
        load_world(p)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(format="something"), r"format: expected 'deepipc-world'"),
    (lambda d: d.update(version=99), r"version: this program reads version 1"),
    (lambda d: d.pop("origin"), r"world: missing 'origin'"),
    (lambda d: d["objects"].append({"kind": "building", "center": [1, 2], "size": [4, 4]}),
     r"objects\[0\] \(building\): missing 'height'"),
    (lambda d: d["objects"].append({"kind": "car", "center": [1]}), r"objects\[0\]\.center: expected a list of 2"),
    (lambda d: d["objects"].append({"kind": "spaceship", "center": [1, 2]}), r"objects\[0\]\.kind: unknown kind"),
    (lambda d: d["ground"].append({"class": "lava", "rect": [0, 0, 1, 1]}), r"ground\[2\]\.class: unknown class"),
    (lambda d: d["ground"].append({"class": "road", "rect": [5, 0, 1, 1]}), r"ground\[2\]\.rect: expected \[x_min"),
    (lambda d: d["ground"].append({"class": "road", "material": "chocolate", "rect": [0, 0, 1, 1]}),
     r"ground\[2\]\.material: unknown material 'chocolate'"),
    (lambda d: d["routes"][0].update(region="moon"), r"routes\[0\]\.region: unknown region 'moon'"),
    (lambda d: d["routes"][0].update(points=[[34.7, 137.4]]), r"routes\[0\]\.points: a route needs at least 2"),
    (lambda d: d["objects"].append({"kind": "tree", "at": [0, 0], "crown_radius": 2, "crown_base": 5,
                                    "crown_top": 3}), r"crown_top must be above crown_base"),
])
def test_a_broken_world_file_says_what_is_wrong_where(tmp_path, edit, message):
    d = testing.world_dict()
    edit(d)
    p = tmp_path / "w.json"
    p.write_text(json.dumps(d))
    with pytest.raises(WorldError, match=message) as e:
        load_world(p)
    assert str(p) in str(e.value)


def test_an_unknown_route_lists_the_known_ones(world):
    with pytest.raises(WorldError, match=r"unknown route 'trainval_99'.*trainval_01, trainval_02"):
        world.route("trainval_99")


def test_save_and_load_round_trip(world, tmp_path):
    p = world.save(tmp_path / "copy.json")
    w2 = load_world(p)
    assert w2.content_hash == world.content_hash
    assert list(w2.routes) == list(world.routes)
    np.testing.assert_array_equal(w2.route("test_06").latlon, world.route("test_06").latlon)


# -- ground grid and per-run obstacles -------------------------------------------------------------------------------


def test_ground_grid_classes_under_known_places(world, scene):
    grid = scene.grid
    for r in world.routes.values():
        assert np.all(grid.class_at(r.xy) == C.ID["road"]), r.name
    for o in world.objects:
        if o["kind"] == "building":
            assert grid.class_at(np.array(o["center"])) == C.ID["building"]
    x0, y0, _, _ = world.extent
    assert grid.class_at(np.array([x0 - 5.0, y0 - 5.0])) == C.ID["none"], "outside the map"


def test_ground_grid_is_cached_on_disk(world):
    files_before = set(testing.cache_dir().rglob("labels.npy"))
    g = GroundGrid.for_world(world, testing.cache_dir())
    assert files_before and set(testing.cache_dir().rglob("labels.npy")) == files_before
    assert g.labels.shape == (round((world.extent[3] - world.extent[1]) / world.cell_m),
                              round((world.extent[2] - world.extent[0]) / world.cell_m))


def test_each_run_places_its_own_parked_cars_and_people(world):
    a = Scene(world, 0, cache_dir=testing.cache_dir())
    a2 = Scene(world, 0, cache_dir=testing.cache_dir())
    b = Scene(world, 1, cache_dir=testing.cache_dir())
    assert a.placed == a2.placed
    assert a.placed != b.placed
    for s in (a, b):
        assert s.count("car") >= 5 and s.count("person") >= 40, "enough obstacles to meet on the routes"
    # placed objects never stand inside static ones or each other
    static = a.static
    for o in a.placed:
        if o["kind"] == "person":
            x, y = o["at"]
            assert not static.overlaps_rect(x, y, 0.0, 0.2, 0.2).any(), o


def test_some_parked_cars_stand_at_the_roadside_of_routes_and_the_start_is_kept_clear(world):
    r = world.route("test_02")
    start = r.start_pose
    s = Scene(world, 0, keep_clear=[start[:2]], cache_dir=testing.cache_dir())
    assert not s.collides(*start)
    near = [o for o in s.placed if o["kind"] in ("car", "truck", "motorcycle") and
            np.min(np.linalg.norm(r.path_xy - np.array(o["center"]), axis=1)) < 2.5]
    total = sum(1 for rr in world.routes.values() for o in s.placed if o["kind"] in ("car", "truck", "motorcycle")
                and np.min(np.linalg.norm(rr.path_xy - np.array(o["center"]), axis=1)) < 2.5)
    assert total >= 5, "parked vehicles block the lane of some routes: the driver must go round them"
    assert all(C.DRIVABLE_LUT[s.grid.class_at(np.array(o["center"]))] for o in near)


def test_footprint_samples_cover_the_outline():
    pts = WHILL_FOOTPRINT.sample_points(0.0, 0.0, 0.0)
    assert pts[:, 0].min() == pytest.approx(-WHILL_FOOTPRINT.rear_m)
    assert pts[:, 0].max() == pytest.approx(WHILL_FOOTPRINT.front_m)
    assert np.abs(pts[:, 1]).max() == pytest.approx(WHILL_FOOTPRINT.half_width_m)


def test_origin_conversion_is_its_own_inverse():
    o = GeoOrigin(34.7, 137.4)
    xy = np.array([[0.0, 0.0], [123.4, -56.7], [-500.0, 300.0]])
    np.testing.assert_allclose(o.to_xy(o.to_latlon(xy)), xy, atol=1e-7)
