"""The drive monitor: Fig. 1-style frames, the summary and its files."""

from __future__ import annotations

import json

import cv2
import numpy as np

from bus.codec import encode
from bus.core import CoreRunner
from bus.messages import example
from nodes.monitor import DriveMonitorCore, VideoSink, compose_frame, finish
from units import NS as S


def test_compose_frame_draws_waypoints_and_route_points_on_the_bev():
    bev = np.zeros((128, 256), np.uint8)
    bev[100:, :] = 1  # road near the ego
    f = compose_frame(np.zeros((720, 1280, 3), np.uint8), np.ones((64, 128), np.uint8), bev,
                      np.array([[0, 1.25], [0, 2.5], [0, 3.75]]), np.array([[0, 12.0], [6, 20.0]]), "hi")
    assert f.shape[0] == 180 and f.dtype == np.uint8
    # a white waypoint dot lies on the BEV panel's centre column, near the bottom
    bev_panel = f[:, -360:]
    col = bev_panel.shape[1] // 2
    assert (bev_panel[150:178, col - 3:col + 4] == 255).all(axis=2).any()
    # a yellow route-point ring (BGR 0,255,255) is drawn
    assert ((bev_panel[..., 0] == 0) & (bev_panel[..., 1] == 255) & (bev_panel[..., 2] == 255)).any()


def _pose(x, y, collision=False):
    f, _ = example("SimPose")
    f.update(x_m=x, y_m=y, collision=collision, off_road=False)
    return f


def test_summary_counts_distance_and_collision_events_and_writes_files(tmp_path):
    core = DriveMonitorCore(driver="expert", condition="noon")
    r = CoreRunner(core, start_ns=0)
    sink = VideoSink(tmp_path / "drive.mp4")
    core.writer = sink
    cam, arrays = example("RGBD", height=72, width=128)
    arrays["rgb"][:] = 200
    route, _ = example("LocalRoute")
    route.update(route="test_00", arrived=True, progress=1.0, distance_to_go_m=0.0)
    safety, _ = example("SafetyState")
    safety.update(interventions=2, intervention_s=3.5)
    for i in range(12):
        t = i * S // 4
        r.receive("pose", *encode("SimPose", _pose(i * 1.0, 0.0, collision=i in (3, 4, 9)), seq=i, stamp_ns=t,
                                  source="t", gen=1), t)
        r.receive("camera", *encode("RGBD", cam, arrays, seq=i, stamp_ns=t, source="t", gen=1), t)
        r.step(t)
    r.receive("route", *encode("LocalRoute", route, seq=0, stamp_ns=1, source="t", gen=1), 3 * S)
    r.receive("safety", *encode("SafetyState", safety, seq=0, stamp_ns=1, source="t", gen=1), 3 * S)
    r.step(3 * S)
    s = finish(core, tmp_path, sink)
    assert s["collisions"] == 2  # two separate events (3-4, then 9)
    assert s["distance_m"] == 11.0 and s["completed"] and s["interventions"] == 2 and s["intervention_s"] == 3.5
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["route"] == "test_00" and on_disk["driver"] == "expert"
    strip = cv2.imread(str(tmp_path / "strip.png"))
    assert strip is not None and strip.shape[0] == 6 * 180
    cap = cv2.VideoCapture(str(tmp_path / "drive.mp4"))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 13


def test_strip_frames_spread_over_the_whole_drive():
    core = DriveMonitorCore(video=False)
    r = CoreRunner(core, start_ns=0)
    cam, arrays = example("RGBD", height=36, width=64)
    for i in range(500):
        t = i * S // 4
        r.receive("camera", *encode("RGBD", cam, arrays, seq=i, stamp_ns=t, source="t", gen=1), t)
        r.step(t)
    ticks = [tick for tick, _ in core.strip_pool]
    assert len(ticks) <= 48 and ticks[0] == 1 and ticks[-1] > 400  # the first frame and late ones are kept
    assert max(np.diff(ticks)) <= 2 * min(np.diff(ticks))  # evenly spread


def _drive(core, r, t0_ns, poses, collide=()):
    for i, x in enumerate(poses):
        t = t0_ns + i * S // 4
        r.receive("pose", *encode("SimPose", _pose(x, 0.0, collision=i in collide), seq=i, stamp_ns=t, source="t",
                                  gen=1), t)
        r.step(t)


def test_a_killed_monitor_resumes_its_counts_and_a_clean_stop_clears_them(tmp_path):
    from bus.files import write_json_atomic
    from nodes.monitor import STATE_FILE, load_state

    first = DriveMonitorCore(driver="deepipc", condition="noon", video=False)
    first.persist = lambda st: write_json_atomic(tmp_path / STATE_FILE, st)
    _drive(first, CoreRunner(first, start_ns=0), 0, [float(x) for x in range(9)], collide=(2,))
    # kill -9 here: nothing but the state file is left (it was last written on tick 8)
    second = DriveMonitorCore(driver="deepipc", condition="noon", video=False)
    assert load_state(second, tmp_path)
    assert second.distance_m == 7.0 and second.collisions == 1 and second.earlier_s == 1.75
    second.persist = lambda st: write_json_atomic(tmp_path / STATE_FILE, st)
    _drive(second, CoreRunner(second, start_ns=0), 10 * S, [20.0, 21.0, 22.0])
    s = finish(second, tmp_path)
    assert s["distance_m"] == 9.0 and s["collisions"] == 1 and s["duration_s"] == 2.25
    assert not (tmp_path / STATE_FILE).exists()  # stopped cleanly: a new drive starts from zero
    assert not load_state(DriveMonitorCore(driver="deepipc", condition="noon", video=False), tmp_path)


def test_a_saved_state_of_another_run_or_a_bad_file_is_not_resumed(tmp_path):
    from nodes.monitor import STATE_FILE, load_state

    (tmp_path / STATE_FILE).write_text(json.dumps({"distance_m": 5.0, "collisions": 0, "off_road_events": 0,
                                                   "drive_s": 3.0, "driver": "expert", "condition": "noon"}))
    core = DriveMonitorCore(driver="deepipc", condition="noon", video=False)
    assert not load_state(core, tmp_path) and core.distance_m == 0.0
    (tmp_path / STATE_FILE).write_text('{"distance_m": 5.0, "colli')
    assert not load_state(core, tmp_path)
    (tmp_path / STATE_FILE).write_text(json.dumps({"distance_m": float("nan"), "collisions": 0, "off_road_events": 0,
                                                   "drive_s": 3.0, "driver": "deepipc", "condition": "noon"}))
    assert not load_state(core, tmp_path) and core.distance_m == 0.0
