"""Varied towns: every world seed but 0 has a street network of its own (curves, offset crossings, T-junctions,
streets of different widths, a plaza), whose routes keep the paper's shape and which the expert drives."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from drivers_mock import testing, town
from drivers_mock.routes import TEST_LENGTH_RANGE_M, LENGTH_RANGE_M
from drivers_mock.scene import Scene
from drivers_mock.town_varied import StreetGraph, VariedTownBuilder, _bend_m
from drivers_mock.world import World, world_file_for_seed
from tests.test_world import assert_stands_clear_along

SEEDS = (1, 2, 3, 4, 5, 6)
# sha256 of seed 0's world file (json.dumps, sorted keys): the training town, on which the shipped checkpoints were
# trained and every committed seed-0 result was driven, must not change with the varied towns' generator
SEED_0_SHA256 = "f97f2557957481a880bd507189ac7ff118c210529227d19c1c1c32b0095462b9"


@pytest.fixture(scope="module")
def builders() -> dict[int, VariedTownBuilder]:
    out = {}
    for seed in SEEDS:
        b = VariedTownBuilder(seed)
        b.world = b.build()
        out[seed] = b
    return out


def _angle_off_axis_deg(line: np.ndarray) -> float:
    v = line[-1] - line[0]
    a = math.degrees(math.atan2(abs(v[1]), abs(v[0])))
    return min(a, 90 - a)


def test_seed_0_is_the_training_towns_grid_unchanged():
    d = town.generate(0)
    assert d["generator"] == "drivers_mock.town t3"
    assert hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest() == SEED_0_SHA256
    assert world_file_for_seed(0, "/c").parent.name == "seed-0-t3"  # its cached file and grids stay valid
    assert world_file_for_seed(1, "/c").parent.name.startswith("seed-1-v")


def test_every_other_seed_has_curves_offset_crossings_t_junctions_widths_and_a_plaza(builders):
    for seed, b in builders.items():
        assert b.world["generator"].startswith("drivers_mock.town_varied"), seed
        for g in b.networks:
            assert isinstance(g, StreetGraph)
            roads = list(g.roads.values())
            assert max(_bend_m(r.line) for r in roads) > 2.0, (seed, g.name, "no curved street")
            assert max(_angle_off_axis_deg(r.line) for r in roads) > 4.0, (seed, g.name, "every street on the grid")
            assert any(len(n) == 3 for n in g.nodes), (seed, g.name, "no offset crossing")
            assert any(g.degree(n) == 3 for n in g.nodes), (seed, g.name, "no T-junction")
            assert len({r.section.width for r in roads}) >= 3, (seed, g.name)
        kinds = [k for _, k, _ in b.blocks]
        assert "plaza" in kinds and "buildings" in kinds, (seed, kinds)
        sizes = [min(r[2] - r[0], r[3] - r[1]) for _, k, r in b.blocks]
        assert max(sizes) > 1.8 * min(sizes), (seed, "blocks all of one size")


def test_two_seeds_give_different_street_networks(builders):
    def layout(b):  # junction positions, rounded to 1 m, and which junctions are joined
        return [sorted((tuple(np.round(g.nodes[a])), tuple(np.round(g.nodes[c]))) for a, c in g.roads)
                for g in b.networks]

    layouts = [layout(b) for b in builders.values()]
    assert all(layouts[i] != layouts[j] for i in range(len(layouts)) for j in range(i))
    grid = town.TownBuilder(1)
    grid.build()
    assert all(len(net.vstreets) and len(net.hstreets) for net in grid.networks)  # the grid layout on request
    assert town.generate(1, layout="grid")["generator"] == "drivers_mock.town t3"
    with pytest.raises(ValueError, match="unknown town layout 'ring'"):
        town.generate(1, layout="ring")


def test_a_seed_always_gives_the_same_varied_town():
    assert json.dumps(town.generate(7), sort_keys=True) == json.dumps(town.generate(7), sort_keys=True)


def test_the_routes_of_every_varied_town_keep_the_papers_shape(builders):
    """12 train-val and 6 test routes per town, inside their region, of the split's length, each turning left and
    right, the lane line smooth (no step over 1.2 m, corners no tighter than the base turns)."""
    for seed, b in builders.items():
        w = World.from_dict(b.world)
        assert len(w.route_names("trainval")) == 12 and len(w.route_names("test")) == 6, seed
        for name, r in w.routes.items():
            x0, y0, x1, y1 = w.regions[r.region]
            assert np.all((r.path_xy[:, 0] >= x0) & (r.path_xy[:, 0] <= x1)), (seed, name)
            assert np.all((r.path_xy[:, 1] >= y0) & (r.path_xy[:, 1] <= y1)), (seed, name)
            lo, hi = TEST_LENGTH_RANGE_M if r.region == "test" else LENGTH_RANGE_M
            assert lo <= r.length_m <= hi, (seed, name, r.length_m)
            turns = b.world["routes"][list(w.routes).index(name)]["turns"]
            assert "L" in turns and "R" in turns, (seed, name, turns)
            p = r.path_xy
            assert np.all(np.linalg.norm(np.diff(p, axis=0), axis=1) < 1.2), (seed, name)
            a, m, c = p[:-2], p[1:-1], p[2:]
            cross = np.abs((m - a)[:, 0] * (c - m)[:, 1] - (m - a)[:, 1] * (c - m)[:, 0])
            chord = np.linalg.norm(m - a, axis=1) * np.linalg.norm(c - m, axis=1) * np.linalg.norm(c - a, axis=1)
            assert (chord / np.maximum(2 * cross, 1e-12)).min() > 2.5, (seed, name)


def test_a_varied_towns_routes_are_drivable_by_the_wheelchair():
    """Along every lane line of world seed 1 (every 0.5 m) the WHILL's outline stands on road or sidewalk and
    touches no static object."""
    w = World.from_dict(town.generate(1))
    static_only = Scene(w, run_seed=0, cache_dir=testing.cache_dir(), variation=False)
    for name, r in w.routes.items():
        assert_stands_clear_along(static_only, name, r.path_xy)


def test_the_expert_drives_a_varied_towns_test_route_to_its_end():
    from study.collect import RunSpec, expert_drive

    w = World.from_dict(town.generate(3))
    out = expert_drive(w, RunSpec("test_02", "test", "noon", 1), max_s=200, cache_dir=testing.cache_dir())
    assert out["completed"], out


def _graph(points: dict, roads: list[tuple], width: float = 6.0) -> StreetGraph:
    from drivers_mock.town_varied import Road, Section

    g = StreetGraph("test", (0.0, 0.0, 200.0, 200.0), nodes={k: np.array(v, float) for k, v in points.items()})
    for a, b in roads:
        n = int(np.ceil(np.linalg.norm(g.nodes[b] - g.nodes[a])))
        line = g.nodes[a] + (g.nodes[b] - g.nodes[a]) * np.linspace(0, 1, n + 1)[:, None]
        g.roads[(a, b)] = Road(a, b, line, Section(width, (2.0, 2.0), (0.0, 0.0)))
    return g


def test_a_lane_path_keeps_left_and_rounds_its_corners_or_says_it_cannot():
    """East along y = 0, then left (north) at x = 50: the lane runs a quarter of the width left of each centre
    line, turns on an arc, and is None where a street is too short for the corner."""
    g = _graph({(0, 0): (0, 0), (1, 0): (50, 0), (1, 1): (50, 50)}, [((0, 0), (1, 0)), ((1, 0), (1, 1))])
    path, turns = g.lane_path([(0, 0), (1, 0), (1, 1)], 0.2, 0.8)
    assert turns == ["L"]
    assert path[0] == pytest.approx([10.0, 1.5], abs=1e-6) and path[-1] == pytest.approx([48.5, 40.0], abs=1e-6)
    assert np.all(np.linalg.norm(np.diff(path, axis=0), axis=1) < 1.05)
    corner = path[(path[:, 0] > 45.6) & (path[:, 1] > 1.6) & (path[:, 1] < 4.4)]  # the arc about (45.5, 4.5)
    assert len(corner) >= 3
    assert np.hypot(corner[:, 0] - 45.5, corner[:, 1] - 4.5) == pytest.approx(np.full(len(corner), 3.0), abs=0.05)
    short = _graph({(0, 0): (0, 0), (1, 0): (50, 0), (1, 1): (50, 4)}, [((0, 0), (1, 0)), ((1, 0), (1, 1))])
    assert short.lane_path([(0, 0), (1, 0), (1, 1)], 0.2, 0.8)[0] is None


def test_a_varied_towns_runs_have_pedestrians_crossing_its_lanes():
    """The run's own moving agents find the kerbs of a varied town's curved and tilted streets: on most test routes
    of town 1 a pedestrian crosses from sidewalk to sidewalk."""
    from drivers_mock import classes as C

    w = World.from_dict(town.generate(1))
    routes = 0
    for name in w.route_names("test"):
        lane = w.route(name).path_xy
        scene = Scene(w, 1, keep_clear=[tuple(lane[0])], cache_dir=testing.cache_dir(), agents="moving",
                      lane_xy=lane)
        crossing = [a for a in scene.agents if a.kind == "person" and len(a.path) == 2]
        routes += bool(crossing)
        for a in crossing:
            assert (scene.class_at(a.path) == C.ID["sidewalk"]).all(), (name, a.to_dict())
    assert routes >= 4, routes
