"""The simulated humans and moving agents: the safety driver sees a pedestrian crossing and names it (the
benchmark counts it apart from a standing object); the expert stops for it and drives on after; the study's
commands take ``--agents``."""

from __future__ import annotations

import pytest

from drivers_mock import testing
from drivers_mock.safety import SafetyDriverCore
from drivers_mock.scene import Scene
from drivers_mock.whill import MockWhill
from bus.lockstep import Lockstep, decoded
from study.towns import cause_of
from tests.test_mock_whill import Joystick
from units import NS

# a pedestrian walks slowly across the test world's road at x = 8 m, in the lane when the vehicle gets there
CROSSING = {"kind": "person", "path": [[8.0, 3.0], [8.0, -4.5]], "speed_mps": 0.5, "start_s": 0.0}


def _scene(agents="moving"):
    return Scene(testing.tiny_world(agents=[CROSSING]), agents=agents, cache_dir=testing.cache_dir())


def _run(cores, seconds):
    ls = Lockstep()
    poses = []
    ls.tap(lambda m, t: poses.append(decoded(m).fields) if m.name == "sim.pose" else None)
    for c in cores:
        ls.add(c)
    ls.run_for(seconds)
    return poses


def test_the_safety_driver_names_a_pedestrian_crossing_ahead_and_waits_for_it():
    scene = _scene()
    route = scene.world.route("straight")
    safety = SafetyDriverCore(route, scene)
    autonomy = Joystick(lambda t: (0.0, 1.0))  # drives straight on whatever is ahead
    poses = _run([MockWhill(scene, route.start_pose), autonomy, safety], 25.0)
    assert not any(p["collision"] for p in poses)
    first = safety.events[0]["reason"]
    assert first.startswith("collision with a pedestrian in"), first
    assert cause_of(first) == "imminent collision with a moving agent"
    assert safety.counters.get("repositions", 0) == 0, "it waited for the pedestrian, it did not push the chair"
    assert poses[-1]["x_m"] > 12.0, "the vehicle drove on once the pedestrian had crossed"


def test_without_moving_agents_the_safety_driver_has_nothing_to_do():
    scene = _scene("static")  # the pedestrian stands at the kerb
    route = scene.world.route("straight")
    safety = SafetyDriverCore(route, scene)
    _run([MockWhill(scene, route.start_pose), Joystick(lambda t: (0.0, 1.0)), safety], 12.0)
    assert not any(e["reason"].startswith("collision") for e in safety.events)


def test_the_expert_stops_for_a_pedestrian_crossing_ahead_and_drives_on_after():
    from drivers_mock.expert import ExpertCore

    scene = _scene()
    route = scene.world.route("straight")
    expert = ExpertCore(route, scene)
    ls = Lockstep()
    poses = []
    ls.tap(lambda m, t: poses.append((t / NS, decoded(m).fields)) if m.name == "sim.pose" else None)
    ls.add(MockWhill(scene, route.start_pose))
    ls.add(expert)
    ls.run_until(int(40 * NS), stop=lambda: expert.done)
    assert expert.done and not any(p["collision"] for _, p in poses)
    assert expert.counters["yield_cycles"] > 0
    walker = scene.agents[0]
    # it stood still short of the crossing while the pedestrian was in its lane, then drove on past it
    stopped = [(t, p) for t, p in poses if abs(p["v_mps"]) < 0.02 and 3.0 < p["x_m"] < 8.0]
    assert stopped, "it stopped before the crossing"
    assert any(abs(walker.state_at(p["sim_time_ns"] / NS)[1]) < 0.8 for _, p in stopped)
    assert poses[-1][1]["x_m"] > 20.0
    # the same route with the pedestrian standing at the kerb: no stop at all
    scene = _scene("static")
    expert = ExpertCore(route, scene)
    ls = Lockstep()
    ls.add(MockWhill(scene, route.start_pose))
    ls.add(expert)
    ls.run_until(int(40 * NS), stop=lambda: expert.done)
    assert expert.done and expert.counters.get("yield_cycles", 0) == 0


def test_an_expert_with_the_cameras_view_yields_only_once_the_pedestrian_is_in_sight():
    """A pedestrian walks in from far to the vehicle's right. The all-knowing expert stops while the person is
    still out of the camera's field of view; the one that collects data (``yield_view_deg``) stops once it sees
    them, still in time, and both drive on after."""
    import math

    from drivers_mock.expert import CAMERA_VIEW_DEG, ExpertCore, ExpertOptions

    walker = {"kind": "person", "path": [[10.0, -10.0], [10.0, 4.0]], "speed_mps": 1.2, "start_s": 0.0}
    onsets = {}
    for view in (None, CAMERA_VIEW_DEG):
        scene = Scene(testing.tiny_world(agents=[walker]), agents="moving", cache_dir=testing.cache_dir())
        route = scene.world.route("straight")
        expert = ExpertCore(route, scene, ExpertOptions(yield_view_deg=view))
        ls = Lockstep()
        poses, yielding = [], []
        ls.tap(lambda m, t: poses.append(decoded(m).fields) if m.name == "sim.pose" else None)
        ls.add(MockWhill(scene, route.start_pose))
        ls.add(expert)

        def watch():
            if "yielding" in expert.note and poses:
                yielding.append(poses[-1])
            return expert.done

        ls.run_until(int(40 * NS), stop=watch)
        assert expert.done and not any(p["collision"] for p in poses), view
        assert yielding, f"view {view}: it stopped for the pedestrian"
        onsets[view] = yielding[0]
    first_all, first_cam = onsets[None], onsets[CAMERA_VIEW_DEG]
    assert first_cam["sim_time_ns"] > first_all["sim_time_ns"] + 0.5 * NS

    def bearing_deg(pose):
        ax, ay = scene.agents[0].state_at(pose["sim_time_ns"] / NS)[:2]
        return abs(math.degrees(math.remainder(math.atan2(ay - pose["y_m"], ax - pose["x_m"]) - pose["yaw_rad"],
                                               math.tau)))

    assert bearing_deg(first_all) > CAMERA_VIEW_DEG / 2, "the all-knowing expert stopped for someone out of sight"
    assert bearing_deg(first_cam) <= CAMERA_VIEW_DEG / 2 + 1.0


def test_in_the_town_the_expert_yields_to_the_runs_crossing_pedestrians_and_completes_the_route():
    from drivers_mock.expert import ExpertCore
    from drivers_mock.sim import build_sim

    sim = build_sim(testing.default_world(), route="test_01", run_seed=1, devices=("whill",), agents="moving",
                    cache_dir=testing.cache_dir())
    ls = Lockstep()
    collisions = []
    ls.tap(lambda m, t: collisions.append(decoded(m)["collision"]) if m.name == "sim.pose" else None)
    ls.add(sim.whill)
    expert = ExpertCore(sim.route, sim.scene)
    ls.add(expert)
    ls.run_until(int(2.5 * sim.route.length_m / 1.25 * NS), stop=lambda: expert.done)
    assert expert.done and not any(collisions)
    assert expert.counters["yield_cycles"] > 0, "a pedestrian stepped out ahead of it: it stopped"


def test_the_study_commands_take_agents_and_keep_their_recordings_apart(tmp_path, capsys):
    import argparse
    import json

    from study import collect, eval_online

    assert collect.RunSpec("test_01", "test", "noon", 1, agents="moving").stem == "test_01_noon_r1_moving"
    assert collect.RunSpec("test_01", "test", "noon", 1).stem == "test_01_noon_r1"  # today's names unchanged
    p = argparse.ArgumentParser()
    eval_online.add_arguments(p)
    args = p.parse_args(["--untrained", "tiny", "--backend", "eager", "--routes", "test_01", "--conditions", "noon",
                         "--runs", "1", "--max-s", "2", "--out", str(tmp_path / "res"), "--json", "--threads", "1",
                         "--no-plots", "--agents", "moving"])
    args.world_cache = str(testing.cache_dir())
    assert eval_online.run(args) == 0
    rec = json.loads((tmp_path / "res" / "online.json").read_text())["runs"][0]
    assert rec["agents"] == "moving"
    with pytest.raises(SystemExit):
        p.parse_args(["--agents", "flying"])


def test_every_command_that_uses_the_world_moves_its_agents_unless_told():
    """Moving agents are every command's default (drivers_mock.agents.DEFAULT_MODE, the process list's agents var);
    --agents static gives the world of before."""
    import argparse
    import importlib
    import tomllib
    from pathlib import Path

    from drivers_mock.agents import DEFAULT_MODE
    from study import collect, compare, eval_online

    assert DEFAULT_MODE == "moving"
    adders = [m.add_arguments for m in (collect, compare, eval_online)]
    adders += [importlib.import_module(f"drivers_mock.{n}").add_args
               for n in ("camera", "whill", "gnss", "imu", "expert", "safety")]
    for add in adders:
        p = argparse.ArgumentParser()
        add(p)
        assert p.parse_args([]).agents == "moving", add.__module__
        assert p.parse_args(["--agents", "static"]).agents == "static", add.__module__
    with open(Path(__file__).resolve().parent.parent / "deploy" / "processes.toml", "rb") as f:
        assert tomllib.load(f)["vars"]["agents"] == "moving"


def test_a_driver_that_sees_only_the_cameras_view_can_stop_for_every_crossing():
    """The crossings are timed so that a camera-limited driver can see the person in time: the expert that yields
    only to what the model's view has shown it, driving as the autonomy, is never taken over by the safety driver
    (town 3's routes where people stepping off the far kerb used to walk in from outside the view)."""
    from bus.core import Out
    from drivers_mock.expert import CAMERA_VIEW_DEG, ExpertCore, ExpertOptions
    from drivers_mock.sim import build_sim
    from drivers_mock.world import world_for_seed

    class AutonomyExpert(ExpertCore):  # its commands as autonomy's, which the safety driver watches
        name = "autonomy_expert"
        outputs = ("control.cmd",)

        def step(self, inp, now_ns):
            return [Out("control.cmd", o.fields) for o in super().step(inp, now_ns)]

    cache = testing.cache_dir()
    world = world_for_seed(3, cache)
    yields = 0
    for route in ("test_01", "test_03", "test_05"):
        sim = build_sim(world, route=route, run_seed=1, devices=("whill",), agents="moving", cache_dir=cache)
        expert = AutonomyExpert(sim.route, sim.scene, ExpertOptions(yield_view_deg=CAMERA_VIEW_DEG))
        safety = SafetyDriverCore(sim.route, sim.scene)
        ls = Lockstep()
        for core in (sim.whill, expert, safety):
            ls.add(core)
        ls.run_until(int(3 * sim.route.length_m / 1.25 * NS), stop=lambda: expert.done)
        assert expert.done and safety.events == [], (route, safety.events)
        yields += expert.counters.get("yield_cycles", 0)
    assert yields > 0, "people crossed its way: it stopped for them"
