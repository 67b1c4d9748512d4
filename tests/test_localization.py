"""Localization: the paper's switching rule and the transform into the vehicle frame, hand-computed."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from deepipc.geodesy import offset_m_to_latlon
from bus.codec import decode, encode
from bus.core import CoreRunner
from deepipc.route import GeoRoute
from nodes.localization import LocalizationCore
from bus.messages import example
from units import NS as S

LAT0, LON0 = 34.0, 135.0  # any origin


def ll(east, north):
    lat, lon = offset_m_to_latlon(east, north, LAT0, LON0)
    return [float(lat), float(lon)]


ROUTE = GeoRoute("line", [ll(0, 0), ll(0, 12), ll(0, 24), ll(12, 24)])  # north 24 m, then east 12 m


def fix(east, north, valid=True, rtk="fixed", h_acc_m=0.02):
    f, _ = example("GnssFix")
    lat, lon = ll(east, north)
    f.update(lat_deg=lat, lon_deg=lon, rtk=rtk, fix_quality=4 if rtk == "fixed" else 5, h_acc_m=h_acc_m)
    return f, valid


def heading(bearing):
    f, _ = example("Heading")
    f.update(bearing_rad=bearing, mag_ok=True)
    return f


def feed(r, t, east, north, bearing, rtk="fixed", valid=True, h_acc_m=0.02):
    fields, v = fix(east, north, valid, rtk, h_acc_m)
    r.receive("heading", *encode("Heading", heading(bearing), seq=0, stamp_ns=t, source="t", gen=1), t)
    r.receive("gnss", *encode("GnssFix", fields, seq=0, stamp_ns=t, source="t", gen=1, valid=v), t)
    out = r.step(t)
    return decode(out[0].payload)


def test_transform_heading_north_and_east():
    r = CoreRunner(LocalizationCore(ROUTE), start_ns=0)
    m = feed(r, S, 0, -10, 0.0)  # 10 m south of the start, heading north
    assert m.valid
    np.testing.assert_allclose(m["rp1"], [0, 10], atol=0.05)  # straight ahead
    np.testing.assert_allclose(m["rp2"], [0, 22], atol=0.05)
    m = feed(r, 2 * S, 0, -10, math.pi / 2)  # same place, heading east: north is to the left
    np.testing.assert_allclose(m["rp1"], [-10, 0], atol=0.05)
    np.testing.assert_allclose(m["rp2"], [-22, 0], atol=0.05)


def test_switching_rule_drops_the_first_point_within_4_m_and_keeps_the_last():
    r = CoreRunner(LocalizationCore(ROUTE), start_ns=0)
    m = feed(r, S, 0, -4.5, 0.0)
    assert m["index"] == 0
    m = feed(r, 2 * S, 0, -3.9, 0.0)  # within 4 m of point 0: now points 1 and 2
    assert m["index"] == 1
    np.testing.assert_allclose(m["rp1"], [0, 15.9], atol=0.05)
    m = feed(r, 3 * S, 0, 20.5, 0.0)  # near point 2, but point 1 was never reached: no skipping ahead
    assert m["index"] == 1
    m = feed(r, 4 * S, 0, 8.5, 0.0)  # within 4 m of point 1
    assert m["index"] == 2
    np.testing.assert_allclose(m["rp1"], [0, 15.5], atol=0.05)
    m = feed(r, 5 * S, 0, 20.5, 0.0)  # within 4 m of point 2 (at 0, 24): points 3 and 3
    assert m["index"] == 3
    np.testing.assert_allclose(m["rp1"], m["rp2"])
    np.testing.assert_allclose(m["rp1"], [12, 3.5], atol=0.05)
    assert not m["arrived"]
    m = feed(r, 6 * S, 10, 24, 0.0)
    assert m["arrived"] and m["distance_to_go_m"] == 0 and m["progress"] == 1.0


def test_progress_and_distance_to_go():
    r = CoreRunner(LocalizationCore(ROUTE), start_ns=0)
    m = feed(r, S, 0, -3, 0.0)  # point 0 reached: next is point 1, 15 m ahead, then 12 + 12 m of route
    assert m["index"] == 1
    assert m["distance_to_go_m"] == pytest.approx(15 + 24, abs=0.1)
    assert m["progress"] == pytest.approx(1 - 39 / 36, abs=0.01) or m["progress"] == 0.0
    m = feed(r, 2 * S, 0, 9, 0.0)  # point 1 reached: 15 m to point 2, then 12 m
    assert m["distance_to_go_m"] == pytest.approx(15 + 12, abs=0.1)
    assert m["progress"] == pytest.approx(1 - 27 / 36, abs=0.01)


def test_invalid_inputs_give_an_invalid_output_with_the_reason():
    r = CoreRunner(LocalizationCore(ROUTE, min_fix="fixed"), start_ns=0)
    m = feed(r, S, 0, -10, 0.0, rtk="float")
    assert not m.valid
    assert "below the required fixed" in r.core.note
    m = feed(r, 2 * S, 0, -10, 0.0, valid=False)
    assert not m.valid


def test_a_fix_worse_than_the_accepted_accuracy_makes_the_route_invalid():
    # a multipath jump near buildings: the receiver still says float, but its own estimate covers metres
    r = CoreRunner(LocalizationCore(ROUTE), start_ns=0)
    assert feed(r, S, 0, -10, 0.0, rtk="float", h_acc_m=0.35).valid  # an ordinary float fix is accepted
    m = feed(r, 2 * S, 0, -10, 0.0, rtk="float", h_acc_m=2.6)
    assert not m.valid and "horizontal accuracy 2.60 m worse than the accepted 1 m" in r.core.note
    assert feed(r, 3 * S, 0, -10, 0.0, h_acc_m=math.nan).valid  # no estimate (GGA without GST): not checked
    r = CoreRunner(LocalizationCore(ROUTE, max_h_acc_m=3.0), start_ns=0)
    assert feed(r, S, 0, -10, 0.0, rtk="float", h_acc_m=2.6).valid
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="max_h_acc_m"):
            LocalizationCore(ROUTE, max_h_acc_m=bad)


def _built(argv):
    import argparse

    from nodes import localization as L

    p = argparse.ArgumentParser()
    L.add_args(p)
    return L.build(p.parse_args(argv))


def test_the_node_takes_its_route_from_a_file_and_names_a_bad_one(tmp_path):
    """--route-file is the only source (no simulated world); --route picks one of several, and a wrong name, a
    missing choice or a missing file stops the start with the file and the reason."""
    from deepipc.route_file import RouteFileError, geojson_routes

    p = tmp_path / "routes.geojson"
    p.write_text(json.dumps(geojson_routes([("line", ROUTE.points, {}), ("back", ROUTE.points[::-1], {})])))
    core = _built(["--route-file", str(p), "--route", "back"])
    assert core.route.name == "back"
    np.testing.assert_array_equal(core.route.points, ROUTE.points[::-1])
    with pytest.raises(RouteFileError, match=f"{p}: holds 2 routes \\(line, back\\)"):
        _built(["--route-file", str(p)])
    with pytest.raises(RouteFileError, match=f"{p}: no route named 'test_01'; it has: line, back"):
        _built(["--route-file", str(p), "--route", "test_01"])
    with pytest.raises(RouteFileError, match="route file not found"):
        _built(["--route-file", str(tmp_path / "nope.geojson")])
    with pytest.raises(SystemExit):  # argparse: --route-file is required
        _built(["--route", "line"])


def test_the_node_refuses_bad_route_files_at_start_with_the_reason(tmp_path):
    """Run as a process: the error line names the file and the reason, exit 2 before any session (no READY)."""
    import subprocess
    import sys

    p = tmp_path / "r.geojson"
    p.write_text(json.dumps({"type": "LineString", "coordinates": [[34.7, 137.4], [34.71, 137.4]]}))
    r = subprocess.run([sys.executable, "-m", "nodes.localization", "--route-file", str(p)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "READY" not in r.stdout
    assert f"cannot start: route file {p}" in r.stdout and "GeoJSON is [lon, lat]" in r.stdout, r.stdout + r.stderr


def test_a_restarted_node_resumes_the_route_where_the_last_one_was(tmp_path, monkeypatch):
    """Under a launcher the progress survives a restart: a new life does not give the first point again."""
    from nodes import localization as L

    monkeypatch.setenv("DEEPIPC_RUN_DIR", str(tmp_path))
    route_file = tmp_path / "line.json"
    route_file.write_text(json.dumps({"name": "line", "points": ROUTE.points.tolist()}))

    def built():
        return _built(["--route-file", str(route_file)])

    r = CoreRunner(built(), start_ns=0)
    feed(r, S, 0, -3.9, 0.0)
    assert feed(r, 2 * S, 0, 8.5, 0.0)["index"] == 2
    assert json.loads((tmp_path / L.PROGRESS_FILE).read_text())["index"] == 2

    again = built()  # built as a standby is, long before it runs: nothing applied yet
    assert again.progress.index == 0
    m = feed(CoreRunner(again, start_ns=0), 3 * S, 0, 10, 0.0)
    assert m["index"] == 2  # not point 0, 10 m behind
    np.testing.assert_allclose(m["rp1"], [0, 14], atol=0.05)

    other = tmp_path / "other.json"  # another route: its own first point
    other.write_text(json.dumps({"name": "other", "points": ROUTE.points.tolist()}))
    fresh = _built(["--route-file", str(other)])
    assert feed(CoreRunner(fresh, start_ns=0), 3 * S, 0, -10, 0.0)["index"] == 0
