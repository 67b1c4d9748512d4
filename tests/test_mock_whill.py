"""Mock WHILL: the (steering, throttle) mapping, differential-drive kinematics, the 200 ms command hold, manual
override, collisions and leaving the drivable area."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers_mock import kinematics as K
from drivers_mock import testing
from drivers_mock.scene import Scene
from drivers_mock.whill import ENCODER_UNIT_MPS, MockWhill
from bus.core import Core, Out
from bus.lockstep import Lockstep, decoded
from units import NS
from vehicle import whill as V
from vehicle.whill import COMMAND_HOLD_S


class Joystick(Core):
    """Publishes drive commands at 20 Hz from ``fn(t_s) -> (steering, throttle) | None`` (None: send nothing)."""

    rate_hz = 20.0
    inputs: dict = {}

    def __init__(self, fn, key="control.cmd"):
        super().__init__()
        self.fn = fn
        self.key = key
        self.name = "joystick_" + key.split(".")[1]
        self.outputs = (key,)

    def step(self, inp, now_ns):
        c = self.fn(now_ns / NS)
        if c is None:
            return []
        return [Out(self.key, {"steering": float(c[0]), "throttle": float(c[1]), "plan_seq": -1})]


def drive(whill: MockWhill, seconds: float, cmd=None, manual=None, start_s: float = 0.0):
    """Runs the WHILL with the given joysticks (from ``start_s`` on the simulated clock); returns
    {key: [(t_s, fields)]}."""
    ls = Lockstep(int(start_s * NS))
    seen: dict[str, list] = {}
    ls.tap(lambda m, t: seen.setdefault(m.name, []).append((t / NS, decoded(m).fields)))
    ls.add(whill)
    if cmd:
        ls.add(Joystick(cmd))
    if manual:
        ls.add(Joystick(manual, "control.manual"))
    ls.run_for(seconds)
    return seen


# -- the mapping -----------------------------------------------------------------------------------------------------


def test_throttle_sets_the_speed_and_steering_the_curvature():
    assert V.command_to_wheels(0.0, 1.0) == pytest.approx((V.DriveLimits().v_max, V.DriveLimits().v_max))
    assert V.command_to_wheels(0.7, 0.0) == (0.0, 0.0), "no throttle, no motion, whatever the steering"
    left, right = V.command_to_wheels(0.5, 0.6)
    v, omega = V.wheels_to_twist(left, right)
    assert v == pytest.approx(0.6 * V.DriveLimits().v_max)
    assert omega / v == pytest.approx(-0.5 * V.CURVATURE_MAX), "positive steering turns right (clockwise)"
    assert left > right
    # full steering at full throttle: the outer wheel is held at top speed, the curvature is kept
    left, right = V.command_to_wheels(-1.0, 1.0)
    v, omega = V.wheels_to_twist(left, right)
    assert max(left, right) == pytest.approx(V.DriveLimits().v_max) and omega / v == pytest.approx(V.CURVATURE_MAX)
    # out-of-range inputs are clipped
    assert V.command_to_wheels(3.0, 2.0) == V.command_to_wheels(1.0, 1.0)


def test_exact_arc_integration():
    x, y, yaw = 0.0, 0.0, 0.0
    for _ in range(100):  # a quarter circle of radius 2 m in 100 steps
        x, y, yaw = K.DiffDrive.advance(x, y, yaw, math.pi, math.pi / 2, 0.01)
    assert (x, y, yaw) == pytest.approx((2.0, 2.0, math.pi / 2), abs=1e-9)


# -- the plant ---------------------------------------------------------------------------------------------------------


def test_a_constant_command_drives_the_expected_arc_with_the_expected_wheel_speeds():
    steering, throttle = 0.4, 0.6
    seen = drive(MockWhill(None, (0.0, 0.0, 0.0)), 20.0, cmd=lambda t: (steering, throttle))
    v = throttle * V.DriveLimits().v_max
    radius = 1 / (steering * V.CURVATURE_MAX)  # 5 m, clockwise: the centre is to the right, at (0, -5)
    poses = [(t, f) for t, f in seen["sim.pose"] if t > 3.0]
    xy = np.array([[f["x_m"], f["y_m"]] for _, f in poses])
    centre = np.array([0.0, -radius])
    r = np.linalg.norm(xy - centre, axis=1)
    # while the wheels spin up the path is a little wider; after that a circle of the commanded radius, whose
    # centre has moved by the spin-up offset only
    fit_c = _circle_centre(xy)
    assert np.linalg.norm(xy - fit_c, axis=1) == pytest.approx(radius, abs=0.01)
    assert np.linalg.norm(fit_c - centre) < 1.0 and r.std() < 0.5
    assert all(f["v_mps"] == pytest.approx(v, abs=1e-9) and f["omega_radps"] == pytest.approx(-v / radius, abs=1e-9)
               for _, f in poses)
    yaw = np.unwrap([f["yaw_rad"] for _, f in poses])
    assert yaw[-1] < yaw[0], "clockwise"
    omega = -v / radius
    wl = (v - omega * V.TRACK_WIDTH_M / 2) / V.WHEEL_RADIUS_M
    wr = (v + omega * V.TRACK_WIDTH_M / 2) / V.WHEEL_RADIUS_M
    unit = ENCODER_UNIT_MPS / V.WHEEL_RADIUS_M
    states = [f for t, f in seen["whill.state"] if t > 3.0]
    assert all(abs(s["left_radps"] - wl) <= 1.5 * unit and abs(s["right_radps"] - wr) <= 1.5 * unit for s in states)
    assert all(s["applied_source"] == "cmd" and s["applied_steering"] == steering for s in states)
    # rates of the key table
    assert len(seen["sim.pose"]) == pytest.approx(50 * 20, abs=2)
    assert len(seen["whill.state"]) == pytest.approx(20 * 20, abs=2)


def _circle_centre(xy: np.ndarray) -> np.ndarray:
    """Least-squares circle centre (algebraic fit)."""
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    b = (xy ** 2).sum(axis=1)
    c = np.linalg.lstsq(A, b, rcond=None)[0]
    return c[:2]


def test_the_whill_stops_200_ms_after_the_last_command():
    last = 2.0
    seen = drive(MockWhill(None, (0.0, 0.0, 0.0)), 4.0, cmd=lambda t: (0.0, 0.5) if t <= last + 1e-9 else None)
    v = {round(t, 3): f["v_mps"] for t, f in seen["sim.pose"]}
    cruise = v[last]
    assert cruise == pytest.approx(0.5 * V.DriveLimits().v_max)
    assert v[round(last + COMMAND_HOLD_S, 3)] == pytest.approx(cruise), "still driving at 200 ms"
    assert v[round(last + COMMAND_HOLD_S + 0.04, 3)] < cruise - 0.03, "braking right after"
    stop_by = last + COMMAND_HOLD_S + cruise / V.DECEL_MAX + 0.05
    assert all(f == 0.0 for t, f in v.items() if t > stop_by)
    src = {round(t, 2): f["applied_source"] for t, f in seen["whill.state"]}
    assert src[2.2] == "cmd" and src[2.25] == "none"


def test_manual_overrides_cmd_while_it_is_fresh():
    seen = drive(MockWhill(None, (0.0, 0.0, 0.0)), 5.0, cmd=lambda t: (0.0, 0.6),
                 manual=lambda t: (0.3, 0.2) if 2.0 <= t <= 3.0 else None)
    src = {round(t, 2): (f["applied_source"], f["applied_throttle"]) for t, f in seen["whill.state"]}
    assert src[1.5] == ("cmd", 0.6)
    assert src[2.5] == ("manual", 0.2)
    assert src[3.15][0] == "manual", "the last manual command holds for 200 ms"
    assert src[3.5] == ("cmd", 0.6)


def test_invalid_commands_are_not_applied():
    class Bad(Joystick):
        def step(self, inp, now_ns):
            return [Out("control.cmd", {"steering": 0.0, "throttle": 0.8, "plan_seq": -1}, valid=False)]

    w = MockWhill(None, (0.0, 0.0, 0.0))
    ls = Lockstep()
    ls.add(w)
    ls.add(Bad(None))
    ls.run_for(1.0)
    assert w.drive.v == 0.0 and w.applied[2] == "none"


@pytest.fixture(scope="module")
def walled(tmp_path_factory) -> Scene:
    w = testing.tiny_world(objects=[{"kind": "wall", "from": [8.0, -3.0], "to": [8.0, 3.0], "height": 1.5}])
    return Scene(w, cache_dir=tmp_path_factory.mktemp("cache"))


def test_driving_into_a_wall_is_a_collision_and_stops_the_vehicle(walled):
    w = MockWhill(walled, (0.0, 0.0, 0.0))
    seen = drive(w, 12.0, cmd=lambda t: (0.0, 0.7))
    last = seen["sim.pose"][-1][1]
    assert last["collision"] and last["v_mps"] == 0.0
    front = last["x_m"] + w.footprint.front_m
    assert 7.85 <= front <= 7.9 + 0.02, "stopped at the wall's face, not through it"
    first_hit = next(t for t, f in seen["sim.pose"] if f["collision"])
    assert all(not f["collision"] for t, f in seen["sim.pose"] if t < first_hit)
    assert w.counters["collisions"] == 1


def test_leaving_the_road_is_reported(walled):
    # the road of the test world is 6 m wide along the x axis: head north-east off it
    w = MockWhill(walled, (0.0, 0.0, math.radians(45)))
    seen = drive(w, 6.0, cmd=lambda t: (0.0, 0.5))
    off = [(t, f["off_road"], f["y_m"]) for t, f in seen["sim.pose"]]
    assert not off[0][1] and off[-1][1]
    t_off, _, y_off = next(o for o in off if o[1])
    # off as soon as a corner of the outline crosses y = 3 m (the outline reaches ~0.77 m further than its centre)
    assert 3.0 - 0.8 < y_off < 3.0


def test_the_vehicle_starts_at_the_route_start():
    world = testing.default_world()
    from drivers_mock.sim import build_sim

    sim = build_sim(world, "test_04", devices=("whill",), cache_dir=testing.cache_dir())
    r = world.route("test_04")
    ls = Lockstep()
    poses = []
    ls.tap(lambda m, t: poses.append(decoded(m).fields) if m.name == "sim.pose" else None)
    ls.add(sim.whill)
    ls.run_for(0.05)
    p = poses[0]
    assert (p["x_m"], p["y_m"]) == pytest.approx(tuple(r.xy[0]))
    d = r.xy[1] - r.xy[0]
    assert p["yaw_rad"] == pytest.approx(math.atan2(d[1], d[0]))
    assert not p["collision"] and not p["off_road"]


class ReferencePid(Core):
    """The paper's controller on the true pose: waypoints 1, 2, 3 s ahead on the lane centre line at 1.25 m/s,
    aim point (wp1 + wp2) / 2, lateral error (angle - 90) * 0.075 (positive = left), desired speed
    1.75 * ||wp2 - wp1||, measured speed from the wheels, PIDs with the authors' gains (integral = mean of the last
    15 errors, derivative = last difference), planned at 4 Hz and re-sent at 20 Hz as the actuator does. The schema's
    steering is positive to the right, so the command is minus the lateral PID."""

    name = "reference_pid"
    inputs = {"pose": "sim.pose", "whill": "whill.state"}
    outputs = ("control.cmd",)
    rate_hz = 20.0
    PAPER_SPEED = 1.25

    def __init__(self, path):
        super().__init__()
        self.path = path
        self.s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        self.lat, self.lon = [0.0] * 15, [0.0] * 15
        self.cmd = (0.0, 0.0)
        self.ticks = 0
        self.k = 0

    @staticmethod
    def pid(hist, e, kp, ki, kd):
        hist.append(e)
        del hist[0]
        return kp * e + ki * float(np.mean(hist)) + kd * (hist[-1] - hist[-2])

    def step(self, inp, now_ns):
        pose, state = inp.latest.get("pose"), inp.latest.get("whill")
        if pose is None or state is None:
            return []
        if self.ticks % 5 == 0:  # a plan at 4 Hz
            x, y, yaw = pose["x_m"], pose["y_m"], pose["yaw_rad"]
            # progress only moves forward (a route may pass near its earlier parts, in the other lane)
            window = self.path[self.k:self.k + 30]
            self.k += int(np.argmin(np.linalg.norm(window - (x, y), axis=1)))
            k = self.k
            if self.s[-1] - self.s[k] < 4.0:
                self.cmd = (0.0, 0.0)
            else:
                ahead = [np.array([np.interp(self.s[k] + self.PAPER_SPEED * t, self.s, self.path[:, i])
                                   for i in (0, 1)]) - (x, y) for t in (1, 2, 3)]
                fwd, right = np.array([math.cos(yaw), math.sin(yaw)]), np.array([math.sin(yaw), -math.cos(yaw)])
                wp = [np.array([a @ right, a @ fwd]) for a in ahead]
                aim = (wp[0] + wp[1]) / 2
                angle = math.degrees(min(max(math.atan2(aim[1], aim[0]), 0.0), math.pi))
                steer = float(np.clip(self.pid(self.lat, (angle - 90.0) * 0.075, 0.5, 0.25, 0.15), -1, 1))
                desired = 1.75 * float(np.linalg.norm(wp[1] - wp[0]))
                speed = (state["left_radps"] + state["right_radps"]) / 2 * 0.15
                thr = float(np.clip(self.pid(self.lon, desired - speed, 1.5, 0.25, 0.5), 0, 1))
                self.cmd = (-steer, thr)
        self.ticks += 1
        return [Out("control.cmd", {"steering": self.cmd[0], "throttle": self.cmd[1], "plan_seq": -1})]


def _distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(np.einsum("pkj,kj->pk", points[:, None, :] - a[None], ab) / np.einsum("kj,kj->k", ab, ab), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2).min(axis=1)


def test_the_reference_pid_drives_the_plant_along_a_route():
    """The paper's controller asks for ~2.2 m/s and so holds full throttle: with the WHILL's top speed set to the
    paper's 1.25 m/s it drives at 1.25 m/s, and its lateral PID keeps it in its lane through every turn."""
    world = testing.default_world()
    route = world.route("trainval_12")
    scene = Scene(world, variation=False, cache_dir=testing.cache_dir())  # no parked cars: nothing to avoid
    paper = ReferencePid.PAPER_SPEED
    w = MockWhill(scene, route.start_pose, limits=V.DriveLimits(v_max=paper))
    ls = Lockstep()
    poses = []
    ls.tap(lambda m, t: poses.append(decoded(m).fields) if m.name == "sim.pose" else None)
    ls.add(w)
    ls.add(ReferencePid(route.path_xy))
    ls.run_for(route.length_m / paper + 15)
    xy = np.array([[p["x_m"], p["y_m"]] for p in poses])
    assert np.linalg.norm(xy[-1] - route.path_xy[-1]) < 5.0, "reached the end of the route"
    cross = _distance_to_path(xy[::10], route.path_xy)
    assert cross.max() < 0.5, "stays in its lane through every turn"
    assert not any(p["off_road"] or p["collision"] for p in poses)
    v = np.array([p["v_mps"] for p in poses])
    assert np.median(v[len(v) // 5: -len(v) // 5]) == pytest.approx(paper, abs=0.02)


# -- a restart does not move the world -------------------------------------------------------------------------------


def _built(run_dir, monkeypatch, *argv):
    import argparse

    from drivers_mock import whill as W

    monkeypatch.setenv("DEEPIPC_RUN_DIR", str(run_dir))
    p = argparse.ArgumentParser()
    W.add_args(p)
    return W.build(p.parse_args(["--route", "test_01", *argv]))


def test_a_restarted_plant_resumes_where_the_last_one_was_standing(tmp_path, monkeypatch):
    from drivers_mock.whill import PLANT_FILE

    first = _built(tmp_path, monkeypatch)
    start = (first.drive.x, first.drive.y)
    drive(first, 4.0, cmd=lambda t: (0.0, 0.6))
    moved = (first.drive.x, first.drive.y)
    assert math.dist(start, moved) > 1.5 and (tmp_path / PLANT_FILE).is_file()

    second = _built(tmp_path, monkeypatch)  # the next life, built like a standby: nothing applied until it runs
    assert (second.drive.x, second.drive.y) == pytest.approx(start)
    seen = drive(second, 0.2, start_s=4.5)  # half a second after the last life's last step
    x0, y0 = seen["sim.pose"][0][1]["x_m"], seen["sim.pose"][0][1]["y_m"]
    assert math.dist((x0, y0), moved) < 0.15  # written at 10 Hz: within one period's travel
    assert seen["sim.pose"][0][1]["v_mps"] == 0.0  # standing: the WHILL stopped when its driver died
    # the world's clock goes on from the last life's (moving agents do not jump back to their starts)
    assert seen["sim.pose"][0][1]["sim_time_ns"] / NS == pytest.approx(4.5, abs=0.15)

    third = _built(tmp_path, monkeypatch, "--run-seed", "1")  # another run of the route: its own start
    drive(third, 0.2, start_s=5.0)
    assert (third.drive.x, third.drive.y) == pytest.approx(start)


@pytest.mark.parametrize("content, why", [
    ("{not json", "starting at the start"),
    ('{"wall_ns": 1, "x_m": 0, "y_m": 0, "yaw_rad": 0}', "s old: starting at the start"),
])
def test_an_unusable_plant_file_starts_at_the_start_and_says_why(tmp_path, monkeypatch, caplog, content, why):
    from drivers_mock.whill import PLANT_FILE

    (tmp_path / PLANT_FILE).write_text(content)
    w = _built(tmp_path, monkeypatch)
    start = (w.drive.x, w.drive.y)
    with caplog.at_level("INFO"):
        drive(w, 0.1)
    assert (w.drive.x, w.drive.y) == pytest.approx(start, abs=1e-6)
    assert why in caplog.text


def test_a_fresh_plant_file_of_this_place_but_not_whole_is_not_trusted(tmp_path, monkeypatch):
    w = _built(tmp_path, monkeypatch)
    start = (w.drive.x, w.drive.y)
    now = 10 * NS
    for broken in ({"wall_ns": now, "place": w.place_id, "x_m": 1.0},  # truncated by hand: no y, yaw, battery
                   {"wall_ns": now, "place": w.place_id, "x_m": "a", "y_m": 0, "yaw_rad": 0, "battery_pct": 90},
                   {"wall_ns": "soon", "place": w.place_id}):
        why = w.resume(broken, now)
        assert why.endswith("starting at the start"), why
        assert (w.drive.x, w.drive.y) == pytest.approx(start)
