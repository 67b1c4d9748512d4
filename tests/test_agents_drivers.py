"""The simulated humans and moving agents: the safety driver sees a pedestrian crossing and names it (the
benchmark counts it apart from a standing object); the expert stops for it and drives on after."""

from __future__ import annotations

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
