"""Moving agents: their motion is a pure function of (agent, time), a run places the same ones for a seed, the
world file describes them (with errors that name the field), and the mock plant collides with them."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from drivers_mock import testing
from drivers_mock.agents import Agent, read_agent
from drivers_mock.scene import Scene
from drivers_mock.whill import MockWhill
from drivers_mock.world import World, WorldError
from tests.test_mock_whill import drive

CROSSING = {"kind": "person", "path": [[8.0, 3.0], [8.0, -4.5]], "speed_mps": 0.5, "start_s": 0.0}


def test_an_agent_walks_waits_and_walks_on():
    a = Agent("person", np.array([[0.0, 0.0], [10.0, 0.0]]), 1.0, start_s=2.0, pauses=((3.0, 2.0),))
    assert a.state_at(1.0)[:2] == (0.0, 0.0) and a.state_at(1.0)[3] == 0.0  # not started: stands at the start
    assert a.state_at(4.0)[0] == pytest.approx(2.0) and a.state_at(4.0)[3] == 1.0
    assert a.state_at(6.0)[0] == pytest.approx(3.0) and a.state_at(6.0)[3] == 0.0  # waiting
    assert a.state_at(8.0)[0] == pytest.approx(4.0)
    assert a.state_at(100.0)[0] == pytest.approx(10.0) and a.state_at(100.0)[3] == 0.0  # at the end: stays
    assert a.frozen().state_at(100.0)[:2] == (0.0, 0.0)


def test_a_world_files_agents_are_read_and_bad_ones_named():
    w = testing.tiny_world(agents=[CROSSING])
    assert len(w.agents) == 1 and w.agents[0].kind == "person"
    assert read_agent(w.agents[0].to_dict(), "x").state_at(3.0) == w.agents[0].state_at(3.0)
    assert testing.tiny_world().agents == ()  # a world without agents is today's
    bad = [({**CROSSING, "path": [[0, 0]]}, "agents[0].path"),
           ({**CROSSING, "kind": "dog"}, "agents[0].kind"),
           ({**CROSSING, "speed_mps": 30}, "agents[0].speed_mps"),
           ({**CROSSING, "pauses": [[5, 1], [2, 1]]}, "agents[0].pauses[1]"),
           ({**CROSSING, "wings": 2}, "unknown field(s) wings")]
    for agent, words in bad:
        with pytest.raises(WorldError, match=re.escape(words)):
            World.from_dict(testing.world_dict(agents=[agent]), source="w.json")


def _agents(world, route, seed):
    s = Scene(world, seed, keep_clear=[world.route(route).start_pose[:2]], cache_dir=testing.cache_dir(),
              agents="moving", lane_xy=world.route(route).path_xy)
    return s.agents


def test_a_run_places_the_same_moving_agents_for_a_seed_and_others_for_another():
    world = testing.default_world()
    a1, a2 = _agents(world, "test_03", 1), _agents(world, "test_03", 1)
    assert a1 and [a.to_dict() for a in a1] == [a.to_dict() for a in a2]
    for t in (0.0, 7.3, 30.0, 61.9):
        assert [a.state_at(t) for a in a1] == [a.state_at(t) for a in a2]
    assert [a.to_dict() for a in _agents(world, "test_03", 2)] != [a.to_dict() for a in a1]
    kinds = [a.kind for seed in range(4) for a in _agents(world, "test_03", seed)]
    assert {"person", "rider", "car"} <= set(kinds)
    moving = [a for seed in range(4) for a in _agents(world, "test_03", seed)]
    assert any(a.pauses for a in moving), "some agents stop and start"
    # the run's own agents are only there with moving agents: static is today's scene
    static = Scene(world, 1, cache_dir=testing.cache_dir(), lane_xy=world.route("test_03").path_xy)
    assert static.agents == []


def test_most_runs_have_pedestrians_crossing_from_sidewalk_to_sidewalk_over_its_lane():
    from drivers_mock import classes as C

    world = testing.default_world()
    lane = world.route("test_03").path_xy
    runs = 0
    for seed in range(1, 7):
        scene = Scene(world, seed, keep_clear=[tuple(lane[0])], cache_dir=testing.cache_dir(), agents="moving",
                      lane_xy=lane)
        crossing = [a for a in scene.agents if a.kind == "person" and len(a.path) == 2]
        runs += bool(crossing)
        for a in crossing:
            assert (scene.class_at(a.path) == C.ID["sidewalk"]).all()
            # its ends lie on either side of the lane: the lane's nearest point sees one left, one right
            i = int(np.argmin(np.linalg.norm(lane - a.path.mean(axis=0), axis=1)))
            t = lane[min(i + 1, len(lane) - 1)] - lane[max(i - 1, 0)]
            sides = [np.sign(t[0] * (p[1] - lane[i][1]) - t[1] * (p[0] - lane[i][0])) for p in a.path]
            assert sides[0] == -sides[1], (seed, a.to_dict())
    assert runs >= 4, "most runs have a pedestrian crossing"


def test_a_short_section_gets_its_crossing_and_a_long_route_what_it_always_had():
    """A ~24 m section (``deepipc collect --starts obstacles``) among moving agents: the second crossing's window
    lies past its end; the section still gets the first one."""
    world = testing.default_world()
    route = world.route("test_03")
    crossings = 0
    for k in range(0, len(route.xy) - 2, 3):
        sec = route.section(k, k + 2)
        length = float(np.linalg.norm(np.diff(sec.path_xy, axis=0), axis=1).sum())
        for seed in (0, 1):
            scene = Scene(world, seed, keep_clear=[sec.start_pose[:2]], cache_dir=testing.cache_dir(),
                          agents="moving", lane_xy=sec.path_xy)
            cross = [a for a in scene.agents if a.kind == "person" and len(a.path) == 2]
            crossings += len(cross)
            for a in cross:  # it crosses the section's lane, not past its end
                d = np.linalg.norm(sec.path_xy - a.path.mean(axis=0), axis=1)
                assert 10.0 < float(np.cumsum(np.r_[0, np.linalg.norm(np.diff(sec.path_xy, axis=0), axis=1)])
                                     [int(np.argmin(d))]) < length - 5.0
    assert crossings >= 2
    # the whole route: pinned (a change here changes every drive among moving agents: rerun their results)
    whole = _agents(world, "test_03", 1)
    assert [(a.kind, round(float(a.start_s), 3)) for a in whole] == [
        ("person", 8.467), ("person", 52.961), ("person", 69.553), ("rider", 23.76), ("car", 31.325)]


def test_the_plant_collides_with_a_pedestrian_where_it_is_at_that_time():
    moving = Scene(testing.tiny_world(agents=[CROSSING]), agents="moving", cache_dir=testing.cache_dir())
    w = MockWhill(moving, (0.0, 0.0, 0.0))
    seen = drive(w, 12.0, cmd=lambda t: (0.0, 1.0))
    hit = [(t, f) for t, f in seen["sim.pose"] if f["collision"]]
    assert hit and w.counters["collisions"] >= 1
    t, f = hit[0]
    x, y, _, _ = moving.agents[0].state_at(f["sim_time_ns"] / 1e9)
    assert abs(y) < 0.6 and f["x_m"] < 8.0
    # static: the same pedestrian stands at the kerb where it starts, and the vehicle passes
    still = Scene(testing.tiny_world(agents=[CROSSING]), agents="static", cache_dir=testing.cache_dir())
    w = MockWhill(still, (0.0, 0.0, 0.0))
    seen = drive(w, 12.0, cmd=lambda t: (0.0, 1.0))
    assert not any(f["collision"] for _, f in seen["sim.pose"]) and seen["sim.pose"][-1][1]["x_m"] > 10.0
