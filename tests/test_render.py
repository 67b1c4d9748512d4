"""The mock camera's renderer: geometry (depth along the optical axis, where things appear), classes, ZED invalid
codes, lighting, determinism."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from drivers_mock import classes as C
from drivers_mock import testing
from drivers_mock.lighting import lighting
from drivers_mock.render import ZED_HD720, Renderer, RenderOptions
from drivers_mock.scene import Scene

CAM = ZED_HD720
EXACT = RenderOptions(sensor_noise=False, depth_artifacts=False)
WALL_X = 20.0  # wall centre line; 0.2 m thick, so its face is at 19.9 m
POLE = (10.0, 2.0)  # a 0.1 m radius pole left of the road


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Scene:
    w = testing.tiny_world(objects=[
        {"kind": "wall", "from": [WALL_X, -8.0], "to": [WALL_X, 8.0], "height": 3.0, "thickness": 0.2},
        {"kind": "pole", "at": list(POLE), "radius": 0.1, "height": 4.0, "style": 2},
    ])
    return Scene(w, cache_dir=tmp_path_factory.mktemp("cache"))


def row_of_height(z_m: float, depth: float) -> float:
    """Image row of a point at height z and forward depth ``depth``."""
    return CAM.cy - CAM.fy * (z_m - CAM.mount_height_m) / depth


def test_frame_shapes_and_types(scene):
    f = Renderer(scene, "noon").render(0.0, 0.0, 0.0)
    assert f.bgr.shape == (720, 1280, 3) and f.bgr.dtype == np.uint8
    assert f.depth.shape == (720, 1280) and f.depth.dtype == np.float32
    assert f.labels.shape == (720, 1280) and f.labels.dtype == np.uint8
    assert f.labels.max() < C.NUM_CLASSES


def test_a_wall_at_known_distance_renders_at_that_depth(scene):
    f = Renderer(scene, "noon", options=EXACT).render(0.0, 0.0, 0.0)
    z = WALL_X - 0.1 - CAM.mount_forward_m  # face of the wall minus where the camera sits on the vehicle
    top, foot = row_of_height(3.0, z), row_of_height(0.0, z)
    rows = np.arange(int(top) + 2, int(foot) - 2)
    cols = np.arange(600, 700)
    assert np.all(f.labels[np.ix_(rows, cols)] == C.ID["wall"])
    np.testing.assert_allclose(f.depth[np.ix_(rows, cols)], z, rtol=1e-5)
    # the wall's edges sit where projection puts them (objects are drawn at half resolution: 2 px)
    col = f.labels[:, 640]
    wall_rows = np.nonzero(col == C.ID["wall"])[0]
    assert abs(wall_rows.min() - top) <= 2 and abs(wall_rows.max() + 1 - foot) <= 2
    assert col[int(top) - 4] == C.ID["sky"] and np.isposinf(f.depth[int(top) - 4, 640])
    wall_cols = np.nonzero(f.labels[int(top) + 10] == C.ID["wall"])[0]
    half_width = CAM.fx * 8.0 / z
    assert abs(wall_cols.min() - (CAM.cx - half_width)) <= 2 and abs(wall_cols.max() - (CAM.cx + half_width)) <= 2


def test_the_ground_is_a_plane_seen_at_the_mount_height(scene):
    f = Renderer(scene, "noon", options=EXACT).render(0.0, 0.0, 0.0)
    for v in (450, 550, 700):
        expected = CAM.mount_height_m * CAM.fy / (v - CAM.cy)
        np.testing.assert_allclose(f.depth[v, 560:720], expected, rtol=1e-5)
        assert np.all(f.labels[v, 560:720] == C.ID["road"])  # the road is 6 m wide, straight ahead


def test_a_pole_appears_at_its_projected_column_and_depth(scene):
    f = Renderer(scene, "noon", options=EXACT).render(0.0, 0.0, 0.0)
    zc = POLE[0] - CAM.mount_forward_m
    x_cam = -POLE[1]  # north is to the left of a camera facing east
    u = CAM.cx + CAM.fx * x_cam / zc
    row = int(row_of_height(2.0, zc))
    cols = np.nonzero(f.labels[row] == C.ID["pole"])[0]
    assert len(cols) > 0 and abs(cols.mean() - u) <= 2
    assert f.depth[row, cols].min() == pytest.approx(zc - 0.1, abs=0.02)
    # the pole stands on the ground: its foot is at the ground row of its distance
    foot = np.nonzero(f.labels[:, int(round(u))] == C.ID["pole"])[0].max()
    assert abs(foot + 1 - row_of_height(0.0, zc - 0.1)) <= 2


def test_yaw_turns_the_view(scene):
    """Facing north from south of the pole: the pole is in the middle, and the wall (to the east) only at the
    right, from the column of its north end on."""
    f = Renderer(scene, "noon", options=EXACT).render(POLE[0], -6.0, math.pi / 2)
    zc = 2.0 + 6.0 - CAM.mount_forward_m
    row = int(row_of_height(2.0, zc))
    cols = np.nonzero(f.labels[row] == C.ID["pole"])[0]
    assert abs(cols.mean() - CAM.cx) <= 2
    wall_cols = np.nonzero((f.labels == C.ID["wall"]).any(axis=0))[0]
    corner = CAM.cx + CAM.fx * (WALL_X - 0.1 - POLE[0]) / (8.0 + 6.0 - CAM.mount_forward_m)
    assert abs(wall_cols.min() - corner) <= 2 and wall_cols.max() == CAM.width - 1


def test_zed_invalid_codes(scene):
    no_dropouts = replace(lighting("noon"), depth_dropout=0.0)  # geometry only: random drop-outs are tested below
    r = Renderer(scene, no_dropouts, options=RenderOptions(sensor_noise=False, depth_artifacts=True))
    f = r.render(0.0, 0.0, 0.0)
    sky = f.labels[:140] == C.ID["sky"]  # above the pole's top: no object to hide anything
    assert sky.mean() > 0.99 and np.all(np.isposinf(f.depth[:140][sky])), "sky is beyond range: +inf"
    # left of the pole the right camera sees behind it: a band of NaN as wide as the disparity difference
    zc = POLE[0] - CAM.mount_forward_m - 0.1
    row = int(row_of_height(2.0, zc))
    cols = np.nonzero(f.labels[row] == C.ID["pole"])[0]
    left, right = cols.min(), cols.max()
    z_wall = WALL_X - 0.1 - CAM.mount_forward_m
    band = CAM.baseline_m * CAM.fx * (1 / zc - 1 / z_wall)
    run = 0
    while np.isnan(f.depth[row, left - 1 - run]):
        run += 1
    assert band > 3 and band - 3 <= run <= band + 3, (run, band)  # (at half resolution: within 2 px)
    assert np.all(np.isfinite(f.depth[row, right + 1:right + 12])), "no occlusion on the right side"
    # the left border: the right camera's view does not reach there (ground at 2 m: ~40 px)
    assert np.isnan(f.depth[719, :30]).all() and np.isfinite(f.depth[719, 80:200]).all()
    # nearer than the minimum range: -inf
    g = r.render(WALL_X - 0.1 - CAM.mount_forward_m - 0.12, 0.0, 0.0)
    assert np.isneginf(g.depth[300:400, 600:680]).mean() > 0.9


def test_depth_drop_outs_scatter_at_the_conditions_rate(scene):
    for cond in ("noon", "evening"):
        r = Renderer(scene, cond, options=RenderOptions(sensor_noise=False, depth_artifacts=True))
        d = r.render(0.0, 0.0, 0.0).depth[400:700, 300:1000]  # ground ahead: nothing occludes it
        rate = lighting(cond).depth_dropout
        assert np.isnan(d).mean() == pytest.approx(rate, rel=0.4, abs=5e-4), cond


def test_depth_noise_grows_with_distance_but_stays_unbiased(scene):
    r = Renderer(scene, "noon", options=RenderOptions(sensor_noise=True, depth_artifacts=False))
    f = r.render(0.0, 0.0, 0.0)
    z = WALL_X - 0.1 - CAM.mount_forward_m
    patch = f.depth[300:390, 560:860]  # wall only (the pole stands in front further left)
    sigma = z * z * lighting("noon").depth_noise_px / (CAM.baseline_m * CAM.fx)
    assert abs(float(patch.mean()) - z) < 0.25 * sigma
    assert 0.5 * sigma < float(patch.std()) < 1.5 * sigma
    near = f.depth[690:720, 600:680]  # ground at ~2.2 m: errors of a few millimetres
    expected = CAM.mount_height_m * CAM.fy / (np.arange(690, 720) - CAM.cy)
    assert np.abs(near - expected[:, None]).max() < 0.03


def test_evening_is_darker_flatter_and_noisier_than_noon(scene):
    noon, evening = Renderer(scene, "noon"), Renderer(scene, "evening")
    a = noon.render(0.0, 0.0, 0.0).bgr.astype(np.float32)
    b = evening.render(0.0, 0.0, 0.0).bgr.astype(np.float32)
    assert b.mean() < 0.75 * a.mean()
    assert b.std() < a.std()
    # sensor noise: two frames of the same view differ only by it
    a2 = noon.render(0.0, 0.0, 0.0).bgr.astype(np.float32)
    b2 = evening.render(0.0, 0.0, 0.0).bgr.astype(np.float32)
    assert (b - b2).std() > 2 * (a - a2).std() > 0


def test_frames_are_deterministic_per_seed(scene):
    a = Renderer(scene, "evening", seed=3).render(1.0, 0.5, 0.1, frame_index=7)
    b = Renderer(scene, "evening", seed=3).render(1.0, 0.5, 0.1, frame_index=7)
    c = Renderer(scene, "evening", seed=4).render(1.0, 0.5, 0.1, frame_index=7)
    assert a.bgr.tobytes() == b.bgr.tobytes() and a.depth.tobytes() == b.depth.tobytes()
    assert a.bgr.tobytes() != c.bgr.tobytes()
    np.testing.assert_array_equal(a.labels, c.labels)  # ground truth does not depend on the noise


def test_town_frame_sees_the_classes_of_a_campus_street():
    w = testing.default_world()
    r = w.route("trainval_01")
    s = Scene(w, 0, keep_clear=[r.start_pose[:2]], cache_dir=testing.cache_dir())
    f = Renderer(s, "noon", options=EXACT).render(*r.start_pose)
    seen = set(np.unique(f.labels).tolist())
    for name in ("road", "sidewalk", "vegetation", "terrain", "sky", "pole"):
        assert C.ID[name] in seen, name
    assert np.all(f.labels[700, 600:680] == C.ID["road"]), "the route starts on the road"
    # ground pixels carry the class of the ground grid cell they look at
    cam = CAM
    rng = np.random.default_rng(0)
    vs, us = rng.integers(420, 720, 400), rng.integers(0, 1280, 400)
    x, y, yaw = r.start_pose
    cx, cy = cam.position(x, y, yaw)
    z = cam.mount_height_m * cam.fy / (vs - cam.cy)
    lat = (us - cam.cx) * z / cam.fx
    wx = cx + z * math.cos(yaw) + lat * math.sin(yaw)
    wy = cy + z * math.sin(yaw) - lat * math.cos(yaw)
    ground = np.isclose(f.depth[vs, us], z, rtol=1e-5)
    agree = f.labels[vs, us][ground] == s.grid.class_at(np.stack([wx, wy], 1))[ground]
    assert ground.sum() > 100 and agree.mean() > 0.97


def test_visible_pieces_never_overlap_within_a_layer():
    """Over many views of the town (among them one where a parked car's edge projects exactly onto a pixel
    boundary, which once made two pieces share a row), each column's pieces of one layer are disjoint."""
    from drivers_mock.raycast import View, visible_pieces

    w = testing.default_world()
    s = Scene(w, 1, cache_dir=testing.cache_dir())
    r = Renderer(s, "noon", options=EXACT)
    from drivers_mock.world_cmd import pose_along

    rng = np.random.default_rng(7)
    poses = [pose_along(w.route("trainval_07").path_xy, 100.0)]  # the view with the car edge on a boundary
    for name in list(w.routes)[::3]:
        path = w.route(name).path_xy
        for k in rng.integers(0, len(path) - 2, 12):
            d = path[k + 1] - path[k]
            poses.append((path[k, 0], path[k, 1], math.atan2(d[1], d[0]) + rng.normal(0, 0.3)))
    checked = 0
    for pose in poses:
        v = r.view(*pose)
        vh = View(v.cx_w, v.cy_w, v.h, v.fwd, v.right, 640, 360, v.fx / 2, v.fy / 2, v.cx / 2, v.cy / 2)
        p = visible_pieces(s.prims, vh)
        for layer in np.unique(p.layer):
            i = np.nonzero(p.layer == layer)[0]
            i = i[np.lexsort((p.r0[i], p.col[i]))]
            same = p.col[i][1:] == p.col[i][:-1]
            assert not np.any(same & (p.r0[i][1:] < p.r1[i][:-1])), (pose, layer)
        checked += 1
    assert checked >= 60


def test_a_camera_of_odd_size_is_refused_with_its_size(scene):
    with pytest.raises(ValueError, match="even.*got 1281x720"):
        Renderer(scene, "noon", camera=replace(CAM, width=1281))
