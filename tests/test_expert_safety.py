"""The expert drives every route without collision; the safety driver takes over before a scripted crash."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers_mock.expert import ExpertCore
from drivers_mock.safety import SafetyDriverCore, SafetyOptions
from drivers_mock.sim import build_sim
from drivers_mock.world import world_for_seed
from bus.core import Core, Out
from bus.lockstep import Lockstep, decoded
from units import NS as S


@pytest.fixture(scope="module")
def world():
    return world_for_seed()


class PoseLog:
    def __init__(self, ls):
        self.collisions = 0
        self.off_road = 0
        self.poses = []
        ls.tap(self)

    def __call__(self, m, t):
        if m.name == "sim.pose":
            d = decoded(m)
            self.collisions += d["collision"]
            self.off_road += d["off_road"]
            self.poses.append((d["x_m"], d["y_m"]))


def _expert_drive(world, route, run_seed):
    """The expert alone drives ``route`` in lockstep until it is done (or 2.5x the route's time at cruise)."""
    sim = build_sim(world, route=route, devices=("whill",), run_seed=run_seed)
    ls = Lockstep()
    ls.add(sim.whill)
    ex = ExpertCore(sim.route, sim.scene)
    ls.add(ex)
    log = PoseLog(ls)
    end = ls.run_until(int(2.5 * sim.route.length_m / 1.25 * S), stop=lambda: ex.done)
    return sim, ex, log, end


@pytest.mark.timeout(600)  # all 18 routes, CPU-bound: ~1 min on an idle 2-core machine, several under load
def test_expert_completes_every_route_without_collision(world):
    for name in world.routes:
        sim, ex, log, end = _expert_drive(world, name, run_seed=0)
        assert ex.done, f"{name}: not done after {end / S:.0f} s ({ex.note})"
        assert log.collisions == 0 and log.off_road == 0, name
        x, y = log.poses[-1]
        assert math.hypot(x - sim.route.path_xy[-1, 0], y - sim.route.path_xy[-1, 1]) < 3.0


class Scripted(Core):
    """A scripted autonomy with a constant steering and throttle (default: the paper's speed), whatever is in the
    way; with ``stop_after_s``, it commands a stop for good from then on (0: from the start)."""

    name = "scripted"
    outputs = ("control.cmd",)
    rate_hz = 20.0

    def __init__(self, steering: float, throttle: float = 0.74, stop_after_s: float | None = None):
        super().__init__()
        self.steering, self.throttle, self.stop_after_s, self.t0 = steering, throttle, stop_after_s, None

    def step(self, inp, now_ns):
        self.t0 = now_ns if self.t0 is None else self.t0
        stopped = self.stop_after_s is not None and (now_ns - self.t0) / S >= self.stop_after_s
        return [Out("control.cmd", {"steering": self.steering, "throttle": 0.0 if stopped else self.throttle,
                                    "plan_seq": -1})]


def _facing_an_obstacle(world, gap_m: float = 6.0):
    """A start pose ``gap_m`` in front of a solid obstacle, facing it, with free drivable ground in between."""
    for name in world.route_names("test"):
        sim = build_sim(world, route=name, devices=("whill",), run_seed=0)
        path = sim.route.path_xy
        for i in range(10, len(path) - 10, 5):
            d = path[i + 1] - path[i]
            yaw = math.atan2(d[1], d[0])
            left = np.array([-math.sin(yaw), math.cos(yaw)])
            for side in (1, -1):
                face = yaw + side * math.pi / 2  # toward the roadside: buildings, walls, fences, parked cars
                for dist in np.arange(1.0, 12.0, 0.5):
                    p = path[i] + side * left * dist
                    if sim.scene.off_road(p[0], p[1], face):
                        break
                    if sim.scene.collides(p[0], p[1], face):
                        start = path[i] + side * left * max(0.0, dist - gap_m)
                        if dist > gap_m + 0.5 and not sim.scene.collides(start[0], start[1], face, margin=0.3):
                            return name, (float(start[0]), float(start[1]), face)
                        break
    raise AssertionError("no obstacle on drivable ground to drive at in the test region")


def _drive(world, route, pose, steering, with_safety, seconds=15.0, autonomy: Core | None = None):
    sim = build_sim(world, route=route, devices=("whill",), run_seed=0, start_pose=pose)
    ls = Lockstep()
    ls.add(sim.whill)
    ls.add(autonomy or Scripted(steering))
    safety = SafetyDriverCore(sim.route, sim.scene) if with_safety else None
    if safety:
        ls.add(safety)
    log = PoseLog(ls)
    ls.run_for(seconds)
    return log, safety


def test_safety_driver_stops_before_a_scripted_collision(world):
    route, pose = _facing_an_obstacle(world)
    unsafe, _ = _drive(world, route, pose, 0.0, with_safety=False)
    assert unsafe.collisions > 0  # without it, the script drives into the obstacle
    safe, safety = _drive(world, route, pose, 0.0, with_safety=True)
    assert safe.collisions == 0
    assert safety.interventions >= 1 and safety.total_ns > 0
    assert any(r in safety.events[0]["reason"] for r in ("collision in", "leaving the drivable", "off the route"))
    if safety.counters.get("stuck_cycles"):
        # boxed in facing the obstacle: it put the vehicle back onto the lane, from where the script drives on
        assert safety.counters["repositions"] >= 1
        travelled = np.linalg.norm(np.diff(np.array(safe.poses), axis=0), axis=1)
        assert travelled[travelled < 1.0].sum() > 3.0  # drove on afterwards (the jump itself excluded)


def test_safety_driver_keeps_a_drifting_vehicle_on_the_road_and_hands_back(world):
    route = world.route_names("test")[0]
    unsafe, _ = _drive(world, route, None, 0.25, with_safety=False, seconds=30.0)
    assert unsafe.off_road > 0 or unsafe.collisions > 0  # a constant right drift leaves the road
    safe, safety = _drive(world, route, None, 0.25, with_safety=True, seconds=30.0)
    assert safe.collisions == 0 and safe.off_road == 0
    assert safety.interventions >= 2  # it handed back, the drift came back, it took over again
    travelled = np.linalg.norm(np.diff(np.array(safe.poses), axis=0), axis=1).sum()
    assert travelled > 10.0  # not merely parked


def test_the_expert_drive_in_lockstep_completes_a_test_route_faster_than_real_time(world):
    """The cores of `deploy/run_all.sh --driver expert` (all four mocks, localization, expert, monitor) in one
    process on the simulated clock."""
    import time

    from deepipc.route import GeoRoute
    from nodes.localization import LocalizationCore
    from nodes.monitor import DriveMonitorCore

    name = world.route_names("test")[0]
    sim = build_sim(world, route=name, run_seed=0)
    ls = Lockstep()
    for core in sim.cores:
        ls.add(core)
    ls.add(LocalizationCore(GeoRoute(name, sim.route.latlon)))
    ex = ExpertCore(sim.route, sim.scene)
    ls.add(ex)
    mon = DriveMonitorCore(driver="expert", video=False)
    ls.add(mon)
    # CPU time of this process, not wall time: the claim is about the simulation's cost, and a shared machine's
    # other load must not decide the test
    t0 = time.process_time()
    end = ls.run_until(int(300 * S), stop=lambda: bool(mon.route and mon.route["arrived"]))
    cpu = time.process_time() - t0
    s = mon.summary()
    assert s["completed"] and s["collisions"] == 0 and s["off_road_events"] == 0, s
    assert cpu < end / S, f"{cpu:.1f} s of CPU time for {end / S:.1f} s of driving"


def test_boxed_in_the_safety_driver_puts_the_vehicle_back_onto_the_lane(world):
    route, pose = _facing_an_obstacle(world, gap_m=1.4)  # the nose ~0.6 m from the obstacle: no arc is free
    safe, safety = _drive(world, route, pose, 0.0, with_safety=True, seconds=20.0)
    assert safe.collisions == 0
    assert safety.counters["repositions"] >= 1
    assert any(e["reason"] == "repositioned" for e in safety.events)


def test_the_expert_goes_round_on_the_side_with_room_not_through_a_squeeze(world):
    """test_05 with run seed 1 starts 4 m behind a parked truck: past its left side there is a 1.4 m gap to a
    person, on its right open road. The smallest free shift in the planner's list (left before right) is the gap,
    at the bare minimum clearance; a vehicle shifting sideways from standstill cuts the corner there and hits the
    truck. The expert must take the open side and drive the route without touching anything."""
    from drivers_mock.expert import ExpertOptions

    sim = build_sim(world, route="test_05", devices=("whill",), run_seed=1)
    x, y, yaw = sim.route.start_pose
    squeeze = ExpertCore(sim.route, sim.scene, ExpertOptions(roomy_clearance_m=0.25)).follower
    assert squeeze.command(x, y, yaw).offset_m > 0  # the old rule: the left gap
    assert ExpertCore(sim.route, sim.scene).follower.command(x, y, yaw).offset_m < 0  # the open right side
    _, ex, log, end = _expert_drive(world, "test_05", run_seed=1)
    assert ex.done, f"not done after {end / S:.0f} s ({ex.note})"
    assert log.collisions == 0 and log.off_road == 0


def test_a_vehicle_autonomy_holds_still_on_its_route_is_taken_over_and_driven_on(world):
    """A deadlock (the autonomy waits for ever behind something it will not pass) counts as an intervention: after
    idle_takeover_s the safety driver drives on along the route, and hands back only once it got idle_handback_m
    further. A vehicle that never drove (a pipeline still starting), or that stands at the route's end (it has
    arrived), is left alone."""
    route = world.route_names("test")[0]
    opt = SafetyOptions()
    for drive_s, seconds in ((2.0, 2.0 + opt.idle_takeover_s + 15.0), (0.0, opt.idle_takeover_s + 5.0)):
        log, safety = _drive(world, route, None, 0.0, True, seconds,
                             autonomy=Scripted(0.0, throttle=0.5, stop_after_s=drive_s))
        if drive_s == 0.0:
            assert safety.interventions == 0 and not safety.events
            continue
        assert log.collisions == 0
        stood = [e for e in safety.events if e["reason"].startswith("stood still")]
        assert len(stood) == 1 and stood[0]["reason"] == f"stood still for {opt.idle_takeover_s:.0f} s", safety.events
        assert opt.idle_takeover_s + 1.5 < stood[0]["t_s"] < opt.idle_takeover_s + 3.5  # after driving ~2 s
        poses = np.array(log.poses)
        at = int(np.argmin(np.hypot(*(poses - [stood[0]["x_m"], stood[0]["y_m"]]).T)))
        assert np.hypot(*(poses[-1] - poses[at])) >= opt.idle_handback_m  # driven on past the blockage
        assert not safety.intervening  # and handed back
    # arrived: standing 3 m short of the end (localization's 4 m reach radius) is no deadlock
    path = build_sim(world, route=route, devices=("whill",), run_seed=0).route.path_xy
    d = path[-1] - path[-2]
    back = path[-1] - 3.0 * d / np.hypot(*d)
    _, safety = _drive(world, route, (float(back[0]), float(back[1]), math.atan2(d[1], d[0])), 0.0, True,
                       opt.idle_takeover_s + 5.0, autonomy=Scripted(0.0, throttle=0.5, stop_after_s=0.5))
    assert safety.has_driven and safety.interventions == 0, safety.events
