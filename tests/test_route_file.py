"""Route files: GeoJSON in its three shapes and the project's JSON read to the same points; every bad file is
refused with the file and what is wrong; the simulated town's export reads back as the world's routes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepipc.route import GeoRoute
from deepipc.route_file import RouteFileError, geojson_routes, read_route, read_routes

LATLON = [[34.7, 137.4], [34.7001, 137.4], [34.7002, 137.4001]]  # lat, lon: |lon| > 90 shows a swapped order
LONLAT = [[lon, lat] for lat, lon in LATLON]


def line(coords=LONLAT):
    return {"type": "LineString", "coordinates": coords}


def feature(name, coords=LONLAT):
    props = {} if name is None else {"name": name}
    return {"type": "Feature", "properties": props, "geometry": line(coords)}


def write(tmp_path, doc, name="route.json"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


@pytest.mark.parametrize("doc, name", [
    ({"type": "FeatureCollection", "features": [feature("a"), feature("b", LONLAT[::-1])]}, "a"),
    (feature("loop"), "loop"),
    (feature(None), "campus"),  # no name: the file's
    (line(), "campus"),
    (line([[lon, lat, 12.5] for lon, lat in LONLAT]), "campus"),  # an altitude is ignored
    ({"name": "mine", "points": LATLON}, "mine"),
    ({"points": LATLON}, "campus"),
])
def test_every_format_reads_to_the_same_lat_lon_points(tmp_path, doc, name):
    r = read_route(write(tmp_path, doc, "campus.geojson"), name)
    assert r.name == name
    np.testing.assert_array_equal(r.points, LATLON)
    assert r.length_m == pytest.approx(GeoRoute("x", LATLON).length_m) and r.length_m > 20


def test_choosing_a_route_of_a_collection(tmp_path):
    p = write(tmp_path, {"type": "FeatureCollection", "features": [feature("a"), feature("b", LONLAT[::-1])]})
    assert list(read_routes(p)) == ["a", "b"]
    np.testing.assert_array_equal(read_route(p, "b").points, LATLON[::-1])
    with pytest.raises(RouteFileError, match=f"{p}: holds 2 routes \\(a, b\\); name the one to drive"):
        read_route(p)
    with pytest.raises(RouteFileError, match=f"{p}: no route named 'c'; it has: a, b"):
        read_route(p, "c")
    single = write(tmp_path, feature("only"), "one.geojson")
    assert read_route(single).name == "only"
    with pytest.raises(RouteFileError, match="no route named 'test_01'; it has: only"):
        read_route(single, "test_01")


@pytest.mark.parametrize("doc, match", [
    ("{", "is not JSON"),
    ("[1, 2]", "expected a JSON object"),
    ({"type": "FeatureCollection", "features": []}, "holds no route"),
    ({"type": "FeatureCollection"}, "needs a 'features' list"),
    ({"type": "Point", "coordinates": [137.4, 34.7]}, "GeoJSON type 'Point' holds no route"),
    ({"foo": 1}, "neither GeoJSON \\(no 'type'\\) nor the project's route JSON"),
    ({"type": "FeatureCollection", "features": [feature("a"), feature(None)]}, "features\\[1\\]: no properties.name"),
    ({"type": "FeatureCollection", "features": [feature("a"), feature("a")]}, "a second route named 'a'"),
    ({"type": "FeatureCollection", "features": [feature("a"), {"type": "Feature", "properties": {"name": "p"},
      "geometry": {"type": "Point", "coordinates": [137.4, 34.7]}}]},
     "features\\[1\\].geometry: expected a LineString geometry, got 'Point'"),
    ({"type": "FeatureCollection", "features": [line()]}, "features\\[0\\]: expected a Feature, got 'LineString'"),
    (feature(""), "properties.name must be a non-empty string"),
    (line(LATLON), "latitude 137.4 is beyond \\+-90: the file looks like \\[lat, lon\\]; GeoJSON is \\[lon, lat\\]"),
    ({"points": LONLAT}, "latitude 137.4 is beyond \\+-90: the file looks like \\[lon, lat\\]; this format is"),
    (line([[200.0, 34.7], [200.0, 34.8]]), "longitude 200.0 is beyond \\+-180"),
    (line(LONLAT[:1]), "has 1 point\\(s\\); a route needs at least 2"),
    ({"points": []}, "has 0 point\\(s\\)"),
    (line([LONLAT[0], LONLAT[0]]), "all its points are the same place"),
    ('{"points": [[34.7, 137.4], [NaN, 137.4]]}', "points\\[1\\]: not finite"),
    ('{"type": "LineString", "coordinates": [[137.4, 34.7], [137.4, Infinity]]}', "coordinates\\[1\\]: not finite"),
    ({"points": [[34.7, "137.4"], [34.8, 137.4]]}, "points\\[0\\]: coordinates must be numbers"),
    ({"points": [[34.7, 137.4, 3.0]]}, "points\\[0\\]: expected \\[lat, lon\\], got"),
    ({"points": "34.7,137.4"}, "points: expected a list of \\[lat, lon\\], got str"),
    (line([[137.4, True], [137.4, 34.8]]), "coordinates must be numbers"),
])
def test_every_bad_file_is_refused_naming_the_file_and_the_problem(tmp_path, doc, match):
    p = write(tmp_path, doc)
    with pytest.raises(RouteFileError, match=match) as e:
        read_route(p)
    assert str(p) in str(e.value)


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(RouteFileError, match=f"route file not found: {tmp_path / 'nope.geojson'}"):
        read_route(tmp_path / "nope.geojson")


def test_geojson_is_written_lon_lat_and_reads_back_exactly(tmp_path):
    pts = np.array([[34.70017010412345, 137.40548349512345], [34.7002786, 137.4055]])
    doc = geojson_routes([("r", pts, {"split": "test"})], {"world_seed": 3})
    assert doc["properties"] == {"world_seed": 3}
    assert doc["features"][0]["properties"] == {"name": "r", "split": "test"}
    assert doc["features"][0]["geometry"]["coordinates"][0] == [pts[0, 1], pts[0, 0]]
    np.testing.assert_array_equal(read_route(write(tmp_path, doc), "r").points, pts)


def test_the_simulated_towns_export_reads_back_as_the_worlds_routes(tmp_path, capsys):
    from drivers_mock.world import world_for_seed
    from drivers_mock.world_cmd import main

    out = tmp_path / "sub" / "routes.geojson"
    assert main(["--world-seed", "0", "--export-routes", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert not list(out.parent.glob("*.tmp")) and sorted(p.name for p in out.parent.iterdir()) == ["routes.geojson"]
    world = world_for_seed(0)
    doc = json.loads(out.read_text())
    assert doc["type"] == "FeatureCollection"
    assert doc["properties"]["world_seed"] == 0 and doc["properties"]["content_hash"] == world.content_hash
    routes = read_routes(out)
    assert list(routes) == list(world.routes)
    for name, wr in world.routes.items():
        np.testing.assert_array_equal(routes[name].points, wr.latlon)  # the same points, to the last bit
    props = {f["properties"]["name"]: f["properties"] for f in doc["features"]}
    assert props["test_01"]["split"] == "test" and props["trainval_01"]["split"] == "trainval"
    assert props["test_01"]["length_m"] == pytest.approx(world.route("test_01").length_m, abs=1e-3)


def test_a_world_file_is_named_in_the_export_and_a_bad_one_is_refused(tmp_path, capsys):
    from drivers_mock.world import world_for_seed
    from drivers_mock.world_cmd import main

    town = world_for_seed(0).save(tmp_path / "town.json")
    out = tmp_path / "routes.geojson"
    assert main(["--world", str(town), "--export-routes", str(out)]) == 0
    assert json.loads(out.read_text())["properties"]["world_file"] == str(town)
    bad = write(tmp_path, '{"routes": [', "bad.json")
    assert main(["--world", str(bad), "--export-routes", str(tmp_path / "x.geojson")]) == 2
    assert f"{bad}: not valid JSON" in capsys.readouterr().err and not (tmp_path / "x.geojson").exists()
    assert main(["--world-seed", "0"]) == 2
    assert "give --out DIR (pictures) and/or --export-routes FILE" in capsys.readouterr().err
