"""The four mocks together in lockstep: deterministic bytes per seed, the key table's keys and rates, and the
process builders (``build(args)`` of each ``python -m drivers_mock.<device>``)."""

from __future__ import annotations

import argparse
import hashlib

import numpy as np
import pytest

from drivers_mock import camera, gnss, imu, testing, whill
from drivers_mock.render import RenderOptions
from drivers_mock.sim import build_mocks, build_sim
from bus import keys as K
from bus.core import Core, Out
from bus.lockstep import Lockstep, decoded
from units import NS

SECONDS = 1.5


class Driver(Core):
    """Drives forward and weaves a little, so that every sensor sees motion."""

    name = "driver"
    inputs: dict = {}
    outputs = ("control.cmd",)
    rate_hz = 20.0

    def step(self, inp, now_ns):
        t = now_ns / NS
        return [Out("control.cmd", {"steering": 0.3 * np.sin(t), "throttle": 0.7, "plan_seq": -1})]


def run(run_seed: int, condition: str = "noon", seconds: float = SECONDS):
    """Digest of every message's bytes in publication order, and the messages decoded."""
    cores = build_mocks(testing.default_world(), "trainval_02", condition, run_seed, cache_dir=testing.cache_dir())
    ls = Lockstep()
    h = hashlib.sha256()
    msgs: list[tuple[int, str, object]] = []

    def tap(m, t):
        h.update(m.key.encode())
        h.update(bytes(m.payload))
        h.update(m.attachment or b"")
        msgs.append((t, m.name, decoded(m)))

    ls.tap(tap)
    for c in cores:
        ls.add(c)
    ls.add(Driver())
    ls.run_for(seconds)
    return h.hexdigest(), msgs


@pytest.fixture(scope="module")
def seed0():
    return run(0)


def test_same_seed_same_bytes_another_seed_other_bytes(seed0):
    again = run(0)
    assert again[0] == seed0[0]
    other = run(1, seconds=0.3)  # noise and obstacles differ from the first frame on
    assert other[0] != run(0, seconds=0.3)[0]


def test_mocks_publish_the_key_table_keys_at_their_rates(seed0):
    _, msgs = seed0
    counts: dict[str, int] = {}
    for _, name, _ in msgs:
        counts[name] = counts.get(name, 0) + 1
    expected = {"sim.pose", "whill.state", "camera.rgbd", "sim.labels", "gnss.fix", "imu.raw", "imu.heading",
                "control.cmd"}
    assert set(counts) == expected
    for name in expected - {"control.cmd"}:
        spec = K.spec(name)
        assert counts[name] == pytest.approx(spec.rate_hz * SECONDS, abs=2), name


def test_camera_frames_carry_their_labels_and_intrinsics(seed0):
    _, msgs = seed0
    frames = [m for _, n, m in msgs if n == "camera.rgbd"]
    labels = [m for _, n, m in msgs if n == "sim.labels"]
    assert len(frames) == len(labels)
    for f, lab in zip(frames, labels):
        assert lab["camera_seq"] == f.seq and lab.stamp_ns == f.stamp_ns
        assert f["rgb"].shape == (720, 1280, 3) and f["depth"].dtype == np.float32
        assert (f["fx"], f["fy"], f["cx"], f["cy"]) == (700.0, 700.0, 640.0, 360.0)
        assert f["color_order"] == "bgr" and f["depth_unit"] == "m"
    assert labels[-1]["labels"].max() < 20


def test_the_vehicle_moves_and_every_sensor_sees_it(seed0):
    _, msgs = seed0
    poses = [m for _, n, m in msgs if n == "sim.pose"]
    assert poses[-1]["x_m"] != poses[0]["x_m"] or poses[-1]["y_m"] != poses[0]["y_m"]
    assert not any(p["collision"] or p["off_road"] for p in poses)
    state = [m for _, n, m in msgs if n == "whill.state"][-1]
    assert state["left_radps"] > 0 and state["applied_source"] == "cmd"
    fix = [m for _, n, m in msgs if n == "gnss.fix"][-1]
    assert fix.valid and fix["rtk"] == "fixed"
    assert [m for _, n, m in msgs if n == "imu.heading"][-1]["mag_ok"]


@pytest.mark.parametrize("module, cls, extra", [
    (whill, whill.MockWhill, ["--route", "test_01"]),
    (camera, camera.MockCamera, ["--condition", "noon", "--no-sensor-noise"]),
    (gnss, gnss.MockGnss, ["--float-fix", "--dropout-per-min", "2"]),
    (imu, imu.MockImu, ["--gyro-bias", "0.001"]),
])
def test_each_process_builds_its_core_from_its_options(module, cls, extra):
    p = argparse.ArgumentParser()
    module.add_args(p)
    args = p.parse_args(["--world-cache", str(testing.cache_dir()), "--run-seed", "2"] + extra)
    core = module.build(args)
    assert isinstance(core, cls)
    assert all(k in K.BY_NAME for k in core.outputs) and all(v in K.BY_NAME for v in core.inputs.values())
    assert callable(module.main)


def test_process_options_choose_what_they_say():
    p = argparse.ArgumentParser()
    whill.add_args(p)
    args = p.parse_args(["--world-cache", str(testing.cache_dir()), "--start-pose", "100,80,90"])
    w = whill.build(args)
    assert (w.drive.x, w.drive.y) == (100.0, 80.0) and w.drive.yaw == pytest.approx(np.pi / 2)
    p = argparse.ArgumentParser()
    gnss.add_args(p)
    g = gnss.build(p.parse_args(["--world-cache", str(testing.cache_dir()), "--float-fix"]))
    assert g.opt.float_fix
    p = argparse.ArgumentParser()
    camera.add_args(p)
    c = camera.build(p.parse_args(["--world-cache", str(testing.cache_dir()), "--no-depth-artifacts"]))
    assert c.renderer.opt == RenderOptions(sensor_noise=True, depth_artifacts=False)


def test_an_unknown_route_is_an_error_naming_it():
    from drivers_mock.world import WorldError

    with pytest.raises(WorldError, match="unknown route 'nowhere'"):
        build_sim(testing.default_world(), "nowhere", cache_dir=testing.cache_dir())
    p = argparse.ArgumentParser()
    whill.add_args(p)
    with pytest.raises(WorldError, match="does not exist"):
        whill.build(p.parse_args(["--world", "/no/such/world.json"]))
    with pytest.raises(SystemExit):
        p.parse_args(["--start-pose", "1,2"])
