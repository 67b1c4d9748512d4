"""Sensor trouble of the mocks: off by default (the streams of before), deterministic for a seed, where it belongs
(multipath near buildings, a bent compass next to a parked car), and what the pipeline does about it (a float fix
below --min-fix and a GNSS outage longer than its budget stop the vehicle; recovery drives again)."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest

from deepipc.route import GeoRoute
from drivers_mock import camera, gnss, imu, testing
from drivers_mock.camera_trouble import CameraTrouble, CameraTroubleOptions
from drivers_mock.geo import GeoOrigin
from drivers_mock.gnss import GnssOptions, MockGnss
from drivers_mock.imu import MagneticField, MockImu
from drivers_mock.magnetics import MetalObjects
from drivers_mock.sim import build_sim
from drivers_mock.sky import SkyView
from drivers_mock.town import ORIGIN as TOWN_ORIGIN
from drivers_mock.trouble import ALL, TroubleError, parse_spec
from drivers_mock.world import WorldError
from bus.core import Core, Out
from bus.lockstep import Lockstep, decoded
from bus.messages import example
from nodes.actuator import ActuatorConfig, ActuatorCore
from nodes.localization import LocalizationCore
from units import NS

ORIGIN = GeoOrigin(**TOWN_ORIGIN)
FIELD = MagneticField(-7.5, 49.0, 46.5)
# a street between two rows of 8 m houses (10 m from its middle on either side), open ground beyond x = 40
STREET = [{"kind": "building", "center": [x, y], "size": [16.0, 10.0], "height": 8.0}
          for x in (-10.0, 10.0, 30.0) for y in (-15.0, 15.0)]
CAR = {"kind": "car", "center": [0.0, 0.0], "yaw_deg": 0.0}


class ScriptedPose(Core):
    """The plant reduced to what the sensors read: the pose of ``path(t)`` at 50 Hz."""

    name = "pose"
    inputs: dict = {}
    outputs = ("sim.pose",)
    rate_hz = 50.0

    def __init__(self, path):
        super().__init__()
        self.path = path

    def step(self, inp, now_ns):
        x, y, yaw, v, omega = self.path(now_ns / NS)
        return [Out("sim.pose", {"x_m": x, "y_m": y, "yaw_rad": yaw, "v_mps": v, "omega_radps": omega,
                                 "collision": False, "off_road": False, "sim_time_ns": now_ns})]


def standing(x, y, yaw=0.0):
    return ScriptedPose(lambda t: (x, y, yaw, 0.0, 0.0))


def circling(t):
    """A 5 m circle at 1 m/s: every sensor sees motion and turning."""
    a = 0.2 * t
    return 5 * math.cos(a), 5 * math.sin(a), a + math.pi / 2, 1.0, 0.2


def run(cores, seconds, keys):
    """The messages of ``keys`` as (time s, decoded) in publication order."""
    ls, out = Lockstep(), []
    ls.tap(lambda m, t: out.append((t / NS, m.name, decoded(m))) if m.name in keys else None)
    for c in cores:
        ls.add(c)
    ls.run_for(seconds)
    return out


def digest(msgs) -> str:
    h = hashlib.sha256()
    for t, name, m in msgs:
        h.update(json.dumps([t, name, m.valid, dict(m.fields)], sort_keys=True, default=float).encode())
    return h.hexdigest()[:16]


# -- specs ----------------------------------------------------------------------------------------------------------

def test_specs_presets_and_bad_names():
    assert parse_spec("") == frozenset()
    assert parse_spec("all") == frozenset(ALL)
    assert parse_spec("gnss, camera.blur") == {"gnss.float", "gnss.dropout", "gnss.multipath", "camera.blur"}
    with pytest.raises(TroubleError, match="unknown effect 'gnss.jam'.*known: gnss.float"):
        parse_spec("gnss.float,gnss.jam")
    p = argparse.ArgumentParser()
    gnss.add_args(p)
    assert p.parse_args([]).gnss_trouble == frozenset() and p.parse_args([]).sensor_trouble == frozenset()
    assert p.parse_args(["--gnss-trouble", "float,multipath"]).gnss_trouble == {"gnss.float", "gnss.multipath"}
    with pytest.raises(SystemExit):
        p.parse_args(["--gnss-trouble", "blur"])


def test_world_file_scenario_is_read_and_checked():
    w = testing.tiny_world(sensor_trouble=["gnss.multipath", "mag"])
    assert w.sensor_trouble == {"gnss.multipath", "mag.disturbance"}
    assert testing.tiny_world().sensor_trouble == frozenset()
    with pytest.raises(WorldError, match="sensor_trouble: unknown effect 'gps'"):
        testing.tiny_world(sensor_trouble=["gps"])
    with pytest.raises(WorldError, match="sensor_trouble: expected a list"):
        testing.tiny_world(sensor_trouble="all")


def test_a_scenario_world_turns_its_trouble_on_in_the_processes_and_in_lockstep(tmp_path):
    world = tmp_path / "scenario.json"
    testing.tiny_world(objects=STREET + [dict(CAR, center=[5.0, -4.0])],
                       sensor_trouble=["gnss.multipath", "mag.disturbance"]).save(world)
    base = ["--world", str(world), "--world-cache", str(testing.cache_dir())]
    p = argparse.ArgumentParser()
    gnss.add_args(p)
    assert gnss.build(p.parse_args(base)).opt.trouble == {"multipath"}
    assert gnss.build(p.parse_args(base + ["--gnss-trouble", "float"])).opt.trouble == {"multipath", "float"}
    sim = build_sim(world_file=world, cache_dir=testing.cache_dir(), devices=("gnss", "imu"), trouble="gnss.dropout")
    assert sim.gnss.opt.trouble == {"multipath", "dropout"} and len(sim.imu.metal) == 1
    plain = build_sim(world=testing.tiny_world(), cache_dir=testing.cache_dir(), devices=("gnss", "imu"))
    assert plain.gnss.opt.trouble == frozenset() and plain.gnss.sky is None and plain.imu.metal is None


# -- off by default: the streams of before ----------------------------------------------------------------------------

# Digests of the decoded GNSS and IMU streams on the circle, as the mocks gave them before sensor trouble existed.
BEFORE = {"gnss.fix": "3a18e7bd496fd90c", "imu": "ce468e09d0eae1b9"}


def test_without_trouble_gnss_and_imu_give_the_streams_of_before():
    g = run([ScriptedPose(circling), MockGnss(ORIGIN, GnssOptions(), seed=4)], 20.0, {"gnss.fix"})
    i = run([ScriptedPose(circling), MockImu(FIELD, seed=4)], 5.0, {"imu.raw", "imu.heading"})
    assert {"gnss.fix": digest(g), "imu": digest(i)} == BEFORE


def test_camera_without_trouble_publishes_the_rendered_frame_as_it_is(tmp_path):
    world = tmp_path / "street.json"
    testing.tiny_world(objects=STREET[:2]).save(world)
    p = argparse.ArgumentParser()
    camera.add_args(p)
    base = ["--world", str(world), "--world-cache", str(testing.cache_dir())]
    assert camera.build(p.parse_args(base + ["--camera-trouble", "blur"])).trouble is not None
    cam = camera.build(p.parse_args(base + ["--sensor-trouble", "gnss,mag"]))  # other devices' trouble
    assert cam.trouble is None
    msgs = run([standing(0.0, 0.0), cam], 0.25, {"camera.rgbd"})
    assert len(msgs) >= 2
    for k, (_, _, m) in enumerate(msgs):
        np.testing.assert_array_equal(m.arrays["rgb"], cam.renderer.render(0.0, 0.0, 0.0, frame_index=k).bgr)


# -- GNSS ---------------------------------------------------------------------------------------------------------

def sky():
    return SkyView(testing.tiny_world(objects=STREET, extent=(-40.0, -40.0, 140.0, 40.0)))


def test_sky_is_blocked_between_buildings_and_open_beyond():
    s = sky()
    assert s.blocked(130.0, 0.0) == 0.0
    assert s.blocked(100.0, 0.0) < GnssOptions().open_sky  # low houses far off: below any multipath
    assert 0.15 < s.blocked(10.0, 0.0) < 0.5
    assert s.blocked(10.0, 15.0) == pytest.approx(1.0)  # inside one


def gnss_run(x, seconds, effects, seed=0):
    core = MockGnss(ORIGIN, GnssOptions(trouble=frozenset(effects)), seed=seed, sky=sky())
    return run([standing(x, 0.0), core], seconds, {"gnss.fix"}), core


def error_m(m, x, y=0.0):
    ex, ey = ORIGIN.to_xy(np.array([[m["lat_deg"], m["lon_deg"]]]))[0]
    return math.hypot(ex - x, ey - y)


def test_multipath_jumps_only_near_buildings_and_the_fix_says_so():
    street, street_core = gnss_run(10.0, 120.0, {"multipath"})
    open_, open_core = gnss_run(100.0, 120.0, {"multipath"})
    assert open_core.counters["multipath_jumps"] == 0
    assert max(error_m(m, 100.0) for _, _, m in open_) < 0.1 and {m["rtk"] for _, _, m in open_} == {"fixed"}
    assert street_core.counters["multipath_jumps"] >= 5
    big = [m for _, _, m in street if error_m(m, 10.0) > 1.0]
    assert len(big) >= 20
    for m in big:  # honest: a jumped fix is no RTK fix, and the receiver's accuracy estimate covers the jump
        assert m["rtk"] == "float" and m["fix_quality"] == 5 and m["h_acc_m"] >= 0.8 * error_m(m, 10.0)


def test_trouble_is_deterministic_for_a_seed():
    a, _ = gnss_run(10.0, 60.0, {"float", "dropout", "multipath"}, seed=3)
    b, _ = gnss_run(10.0, 60.0, {"float", "dropout", "multipath"}, seed=3)
    c, _ = gnss_run(10.0, 60.0, {"float", "dropout", "multipath"}, seed=4)
    assert digest(a) == digest(b) != digest(c)


def test_float_episodes_and_dropouts_with_and_without_a_message():
    msgs, core = gnss_run(10.0, 300.0, {"float", "dropout"})
    assert core.counters["float_episodes"] >= 3 and core.counters["dropouts"] >= 2
    rtk = [m["rtk"] for _, _, m in msgs]
    assert "float" in rtk and "fixed" in rtk and "none" in rtk  # no-fix messages
    for _, _, m in msgs:
        assert m["fix_quality"] == {"fixed": 4, "float": 5, "none": 0}[m["rtk"]]
        assert m.valid == (m["rtk"] != "none")
    gaps = np.diff([t for t, _, _ in msgs])
    assert gaps.max() >= 1.0  # and outages in silence
    assert len(msgs) < 10 * 300


# -- magnetometer ---------------------------------------------------------------------------------------------------


def heading_error_deg(metal, x, y, yaw=0.0):
    """The magnetic heading's error of a noiseless, level magnetometer at (x, y)."""
    b = FIELD.world_vector() + metal.field_at(x, y)
    c, s = math.cos(yaw), math.sin(yaw)
    bx, by = b[0] * c + b[1] * s, -b[0] * s + b[1] * c
    e0 = FIELD.world_vector()
    tx, ty = e0[0] * c + e0[1] * s, -e0[0] * s + e0[1] * c
    return abs(math.degrees(math.atan2(by, bx) - math.atan2(ty, tx)))


def test_magnetometer_bias_grows_near_a_parked_car():
    """Passing a car along its side at 8, 4 and 2 m from its middle: the worst heading error of the pass grows."""
    for seed in range(4):
        metal = MetalObjects([CAR, {"kind": "tree", "at": [5.0, 5.0]}], FIELD.world_vector(), seed)
        assert len(metal) == 1  # a tree is no metal
        strength = [float(np.linalg.norm(metal.field_at(1.0, d))) for d in (20.0, 8.0, 4.0, 2.0)]
        assert strength == sorted(strength) and strength[0] < 0.01, strength
        worst = [max(heading_error_deg(metal, x, d) for x in np.linspace(-10, 10, 81)) for d in (20.0, 8.0, 4.0, 2.0)]
        assert worst[0] < 0.05 and worst == sorted(worst) and worst[-1] > 3.0, worst


def test_the_kalman_heading_shows_the_disturbance_passing_a_car():
    """Driving east at 1 m/s along y = 1.8 past a car parked at x = 20: the filtered heading bends near it."""
    path = lambda t: (t, 1.8, 0.0, 1.0, 0.0)  # noqa: E731
    metal = MetalObjects([dict(CAR, center=[20.0, 0.0])], FIELD.world_vector(), 1)

    def bearing_errors(m):
        out = run([ScriptedPose(path), MockImu(FIELD, seed=2, metal=m)], 30.0, {"imu.heading"})
        true = math.pi / 2  # east
        return {round(t): abs(math.degrees(h["bearing_rad"] - true)) for t, _, h in out}

    calm, bent = bearing_errors(None), bearing_errors(metal)
    near = max(bent[t] - calm[t] for t in range(17, 24))
    far = max(abs(bent[t] - calm[t]) for t in range(3, 8))
    assert near > 2.0 and far < 0.2, (near, far)


def test_imu_process_builds_its_metal_from_the_run_only_when_asked():
    p = argparse.ArgumentParser()
    imu.add_args(p)
    base = ["--world-cache", str(testing.cache_dir()), "--route", "trainval_02"]
    assert imu.build(p.parse_args(base)).metal is None
    core = imu.build(p.parse_args(base + ["--mag-disturbance"]))
    assert len(core.metal) >= 1  # the town's parked vehicles


# -- camera ---------------------------------------------------------------------------------------------------------

def frames(effects, seed, n=300, omega=0.6):
    t = CameraTrouble(CameraTroubleOptions(effects=frozenset(effects)), fx=700.0, rate_hz=10.0, seed=seed)
    img = np.tile(np.linspace(40, 200, 64, dtype=np.uint8)[None, :, None], (16, 1, 3))
    img[:, ::8] = 255
    out = []
    for _ in range(n):
        out.append(None if t.drop() else t.apply(img, omega))
    return img, out, t


def test_camera_exposure_blur_and_drops():
    img, out, _ = frames({"exposure"}, 0)
    means = [f.mean() for f in out]
    assert np.std(means) > 5 and all(f is not None for f in out)
    img, out, t = frames({"blur"}, 0)
    assert t.blur_px == round(0.6 * 0.02 * 700)
    assert out[0][:, ::8].mean() < 200 and abs(out[0].mean() - img.mean()) < 3  # smeared, not darkened
    _, still, _ = frames({"blur"}, 0, n=1, omega=0.0)
    np.testing.assert_array_equal(still[0], img)
    _, out, _ = frames({"drops"}, 0, n=2000)
    dropped = sum(f is None for f in out)
    assert 20 <= dropped <= 90


def test_camera_trouble_is_deterministic_for_a_seed():
    a = [None if f is None else f.tobytes() for f in frames(["exposure", "blur", "drops"], 5, 200)[1]]
    b = [None if f is None else f.tobytes() for f in frames(["exposure", "blur", "drops"], 5, 200)[1]]
    c = [None if f is None else f.tobytes() for f in frames(["exposure", "blur", "drops"], 6, 200)[1]]
    assert a == b != c


# -- what the pipeline does about it --------------------------------------------------------------------------------

class FakePlan(Core):
    """DeepIPC reduced to its output: drive straight on, from a fresh frame."""

    name = "plan"
    inputs: dict = {}
    outputs = ("plan.prediction",)
    rate_hz = 4.0

    def step(self, inp, now_ns):
        f, a = example("Prediction")
        f.update(steering=0.0, throttle=0.6, camera_stamp_ns=inp.wall_ns)
        return [Out("plan.prediction", f, a)]


class FakeWhill(Core):
    name = "whill"
    inputs: dict = {}
    outputs = ("whill.state",)
    rate_hz = 20.0

    def step(self, inp, now_ns):
        return [Out("whill.state", example("WhillState")[0])]


class Stage:
    """Localization and actuator behind a mock GNSS and IMU of a standing vehicle; throttle per time."""

    def __init__(self, min_fix: str):
        self.gnss = MockGnss(ORIGIN, GnssOptions(), seed=1)
        route = GeoRoute("ahead", ORIGIN.to_latlon(np.array([[0.0, 30.0], [0.0, 42.0]])).tolist())
        self.ls = Lockstep()
        self.throttle: list[tuple[float, float]] = []
        self.ls.tap(lambda m, t: self.throttle.append((t / NS, decoded(m)["throttle"]))
                    if m.name == "control.cmd" else None)
        self.actuator = ActuatorCore(ActuatorConfig(engage_at_start=True, grace_s=0.5))
        self.localization = LocalizationCore(route, min_fix=min_fix)
        for c in (standing(0.0, 0.0, math.pi / 2), self.gnss, MockImu(FIELD, seed=1), self.localization,
                  FakePlan(), FakeWhill(), self.actuator):
            self.ls.add(c)

    def until(self, t_s: float) -> list[float]:
        """The throttle commanded from now until t_s."""
        n = len(self.throttle)
        self.ls.run_until(int(t_s * NS))
        return [th for _, th in self.throttle[n:]]


def test_a_float_fix_below_min_fix_stops_the_vehicle_and_a_fixed_one_drives_it_again():
    s = Stage(min_fix="fixed")
    assert s.until(4.0)[-20:] == [0.6] * 20
    s.gnss.opt = dataclasses.replace(s.gnss.opt, float_fix=True)
    held = s.until(8.0)
    assert held[-60:] == [0.0] * 60 and "route: invalid" in s.actuator.reason
    assert "fix float below the required fixed" in s.localization.note
    first_stop = next(i for i, th in enumerate(held) if th == 0.0)
    assert first_stop <= 4  # within the fix's period and one actuator cycle
    s.gnss.opt = dataclasses.replace(s.gnss.opt, float_fix=False)
    assert s.until(12.0)[-20:] == [0.6] * 20


def test_the_default_min_fix_drives_on_a_float_fix():
    s = Stage(min_fix="float")
    s.until(3.0)
    s.gnss.opt = dataclasses.replace(s.gnss.opt, float_fix=True)
    assert s.until(6.0)[-40:] == [0.6] * 40


@pytest.mark.parametrize("silent", [True, False])
def test_a_gnss_outage_longer_than_its_budget_stops_the_vehicle_and_recovery_resumes(silent):
    s = Stage(min_fix="float")
    assert s.until(3.0)[-10:] == [0.6] * 10
    s.gnss.opt = dataclasses.replace(s.gnss.opt, dropout_silent=silent)
    s.gnss.outage_until_ns = int(5.0 * NS)  # a 2 s outage from now: four times the fix's 0.5 s budget
    held = s.until(5.0)
    assert held[-20:] == [0.0] * 20
    assert ("route" in s.actuator.reason), s.actuator.reason
    assert s.until(8.0)[-20:] == [0.6] * 20


def test_the_study_commands_take_sensor_trouble_and_keep_their_recordings_apart(tmp_path):
    from drivers_mock.trouble import tag
    from study import collect, compare, eval_online

    assert tag(ALL) == "all" and tag(parse_spec("gnss")) == "gnss" and tag(()) == ""
    assert tag(parse_spec("gnss.float,camera.blur")) == "camera.blur+gnss.float"
    spec = collect.RunSpec("test_01", "test", "noon", 1, trouble=tuple(sorted(parse_spec("gnss"))))
    assert spec.stem == "test_01_noon_r1_trouble-gnss"
    assert collect.RunSpec("test_01", "test", "noon", 1).stem == "test_01_noon_r1"  # today's names unchanged
    for module in (collect, eval_online, compare):
        p = argparse.ArgumentParser()
        module.add_arguments(p)
        assert p.parse_args(["--sensor-trouble", "camera,gnss.float"]).sensor_trouble == parse_spec(
            "camera.exposure,camera.blur,camera.drops,gnss.float")
        assert p.parse_args([]).sensor_trouble == frozenset()
        with pytest.raises(SystemExit):
            p.parse_args(["--sensor-trouble", "gps"])
    p = argparse.ArgumentParser()
    eval_online.add_arguments(p)
    args = p.parse_args(["--untrained", "tiny", "--backend", "eager", "--routes", "test_01", "--conditions", "noon",
                         "--runs", "1", "--max-s", "2", "--out", str(tmp_path / "res"), "--threads", "1",
                         "--no-plots", "--sensor-trouble", "gnss.float,camera.drops"])
    args.world_cache = str(testing.cache_dir())
    assert eval_online.run(args) == 0
    result = json.loads((tmp_path / "res" / "online.json").read_text())
    assert result["runs"][0]["sensor_trouble"] == ["camera.drops", "gnss.float"]
    assert compare.scenarios_of(result) == {("moving", ("camera.drops", "gnss.float"))}  # (the default agents)
    assert compare.scenarios_of({"runs": [{"route": "test_01"}]}) == {("static", ())}  # records of before
    assert "sensor trouble camera.drops, gnss.float" in (tmp_path / "res" / "online.md").read_text()
