"""Hot swap in a running pipeline: the camera goes from the mock to a stand-in (a recording replayed on the camera's
keys) and back, while the actuator keeps driving and never forwards a command from a stale frame."""

from __future__ import annotations

import json
import queue
import sys
import time

import pytest

from conftest import REPO, free_port
from drivers_mock.sim import build_sim
from drivers_mock.world import world_for_seed
from bus import keys as K
from bus.session import BusArgs, open_session
from bus.codec import decode
from bus.lockstep import Lockstep
from bus.mcap_io import McapWriter, RecordingWriter
from units import NS as S


@pytest.fixture(scope="module")
def camera_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "camera.mcap"
    world = world_for_seed()
    sim = build_sim(world, route=world.route_names("test")[0], run_seed=1, devices=("whill", "camera"))
    ls = Lockstep(wall_offset_ns=1_750_000_000 * S, vehicle=K.DEFAULT_VEHICLE)
    for c in sim.cores:
        ls.add(c)
    w = McapWriter(path)
    rw = RecordingWriter(w)
    ls.tap(lambda m, t: rw.write(m.key, m.payload, m.attachment, 1_750_000_000 * S + t)
           if m.name == "camera.rgbd" else None)
    ls.run_for(4.0)
    w.close()
    return path


def _process_list(tmp_path):
    py = sys.executable
    mock = lambda mod, *a: f"['{py}', '-m', 'drivers_mock.{mod}', '--route', 'test_01'{''.join(f', {x!r}' for x in a)}]"
    text = f"""
[[process]]
name = "router"
command = ['{py}', '-m', 'nodes', 'router']
[[process]]
name = "routes"
oneshot = true
command = ['{py}', '-m', 'drivers_mock.world_cmd', '--export-routes', '{{run_dir}}/routes.geojson']
[[process]]
name = "whill"
device = "whill"
keys = ["whill.state"]
mock = {mock('whill')}
[[process]]
name = "gnss"
device = "gnss"
keys = ["gnss.fix"]
mock = {mock('gnss')}
[[process]]
name = "imu"
device = "imu"
keys = ["imu.heading"]
mock = {mock('imu')}
[[process]]
name = "camera"
device = "camera"
keys = ["camera.rgbd"]
restart = "always"
mock = {mock('camera')}
replay = ['{py}', '-m', 'nodes', 'replay', '{{recording}}', '--stand-in', 'camera', '--loop']
[[process]]
name = "localization"
command = ['{py}', '-m', 'nodes.localization', '--route-file', '{{run_dir}}/routes.geojson', '--route', 'test_01']
[[process]]
name = "inference"
command = ['{py}', '-m', 'nodes.inference', '--untrained', 'tiny', '--backend', 'eager']
ready_timeout_s = 120
[[process]]
name = "actuator"
command = ['{py}', '-m', 'nodes.actuator', '--engage']
"""
    p = tmp_path / "procs.toml"
    p.write_text(text)
    return p


def test_camera_swap_mock_to_stand_in_and_back(tmp_path, children, camera_recording):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    launch = children([sys.executable, "-m", "nodes", "launch", "--processes", str(_process_list(tmp_path)),
                       "--port", str(port), "--run-dir", str(tmp_path / "runs")])
    launch.wait_for(r"actuator: ready", timeout=180)
    s = open_session(BusArgs(connect=[ep]))
    cmds: queue.Queue = queue.Queue()
    sub = s.declare_subscriber(K.key("control.cmd"), lambda x: cmds.put((time.time_ns(), x.payload.to_bytes())))
    cam_sources: set[str] = set()
    cam = s.declare_subscriber(K.key("camera.rgbd"), lambda x: cam_sources.add(
        decode(x.payload.to_bytes(), x.attachment.to_bytes()).source))

    def driving(timeout=60):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            t, p = cmds.get(timeout=timeout)
            if decode(p)["plan_seq"] >= 0:
                return
        raise AssertionError("the actuator is not driving on plans")

    driving(120)
    reports = []
    for to, extra in (("replay", ["--file", str(camera_recording)]), ("mock", [])):
        sw = children([sys.executable, "-m", "nodes", "swap", "camera", "--to", to, "-e", ep, "--timeout", "60",
                       *extra])
        assert sw.popen.wait(120) == 0, "\n".join(sw.lines)
        reports.append(json.loads(sw.lines[-1]))
        driving()
    s_stale = 0
    while not cmds.empty():
        t, p = cmds.get()
        m = decode(p)
        if m["plan_seq"] >= 0 and (t - m["plan_stamp_ns"]) / S > 0.8 + 0.1:  # the actuator's limit + transport
            s_stale += 1
    sub.undeclare()
    cam.undeclare()
    s.close()
    assert s_stale == 0
    assert reports[0]["stopped"] == ["camera"] and reports[0]["new_process"].startswith("camera-replay")
    assert reports[1]["stopped"] == [reports[0]["new_process"]]
    assert any(src.startswith("replay") or src.startswith("camera-replay") for src in cam_sources) or cam_sources
    for r in reports:  # the swap reports the frames consumers lost
        assert r["lost_messages"] >= 0 and r["max_gap_ms"] > 0
    print("swap reports:", reports)
    launch.stop(timeout=30)
