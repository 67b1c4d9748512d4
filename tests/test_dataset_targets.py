"""Waypoint targets against hand-computed trajectories, and the local frame convention (x right, y forward)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepipc.dataset import waypoint_targets, world_to_local


def test_world_to_local_axes():
    # Facing east: east is forward, north is to the left (x < 0).
    assert np.allclose(world_to_local(1.0, 0.0, 0.0), [0.0, 1.0])
    assert np.allclose(world_to_local(0.0, 1.0, 0.0), [-1.0, 0.0])
    # Facing north: east is to the right.
    assert np.allclose(world_to_local(1.0, 0.0, math.pi / 2), [1.0, 0.0])
    assert np.allclose(world_to_local(0.0, 2.0, math.pi / 2), [0.0, 2.0])


def test_straight_line_north():
    t = np.arange(0, 6.01, 0.02)
    poses = np.stack([np.full_like(t, 5.0), 10.0 + 1.25 * t, np.full_like(t, math.pi / 2)], axis=1)
    wp = waypoint_targets(t, poses, 1.0)
    assert np.allclose(wp, [[0, 1.25], [0, 2.5], [0, 3.75]], atol=1e-9)


def test_left_turn_on_a_circle():
    """Constant speed v and yaw rate w (a left turn): after h seconds the vehicle is R sin(wh) ahead and
    R (1 - cos(wh)) to the left (x = -that), R = v / w."""
    v, w, yaw0 = 1.2, 0.3, 0.7
    R = v / w
    t = np.arange(0, 8.0, 0.005)
    yaw = yaw0 + w * t
    cx, cy = -R * math.sin(yaw0), R * math.cos(yaw0)  # centre of the circle, start at the origin
    poses = np.stack([cx + R * np.sin(yaw), cy - R * np.cos(yaw), yaw], axis=1)
    t0 = 2.0
    wp = waypoint_targets(t, poses, t0)
    expected = [[-R * (1 - math.cos(w * h)), R * math.sin(w * h)] for h in (1.0, 2.0, 3.0)]
    assert np.allclose(wp, expected, atol=2e-4)
    assert np.all(wp[:, 0] < 0)  # a left turn has negative x


def test_no_target_beyond_the_recording():
    t = np.arange(0, 4.0, 0.1)
    poses = np.zeros((len(t), 3))
    assert waypoint_targets(t, poses, 0.5) is not None
    assert waypoint_targets(t, poses, 1.5) is None  # 1.5 + 3 > 3.9
    assert waypoint_targets(t, poses, -0.1) is None


def test_yaw_wraps():
    # Heading through +-pi (west): interpolation must not spin the frame.
    t = np.arange(0, 5.0, 0.1)
    yaw = np.where(t < 2.0, math.pi - 0.01, -math.pi + 0.01)
    poses = np.stack([-t, np.zeros_like(t), yaw], axis=1)
    wp = waypoint_targets(t, poses, 0.5)
    assert wp[0, 1] == pytest.approx(1.0, abs=0.02)
    assert abs(wp[0, 0]) < 0.05


def _fake_run(route_points, steering):
    """A CachedRun-like object with only the small per-sample arrays manoeuvre_mask reads."""
    from types import SimpleNamespace

    n = len(steering)
    return SimpleNamespace(arrays={"route": np.asarray(route_points, np.float32),
                                   "steering": np.asarray(steering, np.float32)},
                           meta={"samples": n})


def _mask_of(run, every=1):
    from deepipc.dataset import DrivingDataset

    ds = DrivingDataset.__new__(DrivingDataset)  # no images needed: index over the fake run only
    ds.runs = [run]
    ds.index = [(0, j) for j in range(0, run.meta["samples"], every)]
    return ds.manoeuvre_mask()


def test_manoeuvre_mask_marks_turns_and_swerves_not_cruising():
    ahead = [[0.0, 6.0], [0.0, 18.0]]  # route straight ahead, vehicle on its line
    beside = [[-1.0, 6.0], [-1.0, 18.0]]  # route straight ahead, vehicle 1 m to its right (going round a car)
    far_beside = [[-5.0, 6.0], [-5.0, 18.0]]  # 5 m off: a route point switch, not a swerve
    turning = [[4.0, 4.0], [14.0, 6.0]]  # the route turns right: only steering can mark it
    run = _fake_run([ahead, beside, far_beside, turning, turning, ahead],
                    [0.0, 0.05, 0.0, -0.4, 0.1, 0.2])
    assert _mask_of(run).tolist() == [False, True, False, True, False, True]
    assert _mask_of(run, every=2).tolist() == [False, False, False]  # samples 0, 2, 4


def test_start_mask_marks_the_first_seconds_of_each_recording():
    from types import SimpleNamespace

    from deepipc.dataset import DrivingDataset

    # Two recordings at 4 Hz; the second one's clock starts late (a recording keeps the bus's time stamps).
    runs = [SimpleNamespace(arrays={"stamp_ns": (np.arange(12) * 0.25e9 + t0).astype(np.int64)}, meta={"samples": 12})
            for t0 in (0, 7e9)]
    ds = DrivingDataset.__new__(DrivingDataset)
    ds.runs = runs
    ds.index = [(0, j) for j in range(12)] + [(1, j) for j in range(0, 12, 2)]
    mask = ds.start_mask(1.0)  # samples at 0, 0.25, 0.5, 0.75 s of each recording
    assert mask[:12].tolist() == [True] * 4 + [False] * 8
    assert mask[12:].tolist() == [True, True, False, False, False, False]  # its samples 0, 2, 4, ...
    with pytest.raises(ValueError, match="start_s"):
        ds.start_mask(0.0)


def _recording(reach_m, route_m=20.0, hz=4.0, t0_ns=0):
    """A cached run's small arrays at ``hz``: the last waypoint ``reach_m[i]`` ahead, the route ``route_m``."""
    from types import SimpleNamespace

    reach = np.asarray(reach_m, dtype=np.float32)
    n = len(reach)
    wp = np.zeros((n, 3, 2), np.float32)
    wp[:, -1, 1] = reach
    route = np.zeros((n, 2, 2), np.float32)
    route[:, 1, 1] = np.broadcast_to(np.asarray(route_m, np.float32), (n,))
    stamps = (np.arange(n) * (1e9 / hz) + t0_ns).astype(np.int64)
    return SimpleNamespace(arrays={"stamp_ns": stamps, "waypoints": wp, "route": route}, meta={"samples": n})


def test_stop_mask_marks_a_mid_drive_stop_with_its_onset_and_pulling_away():
    from deepipc.dataset import DrivingDataset

    # 30 s at 4 Hz cruising with a 3.75 m plan; it brakes to a stand for a person at 12-14 s; the start (plan
    # still short, 0-2 s) and the stop at the goal (route 2 m ahead, last 2 s) are not stops
    reach = np.full(120, 3.75)
    reach[:8] = np.linspace(0.2, 3.5, 8)
    reach[48:56] = 0.3
    route = np.full(120, 20.0)
    route[-8:] = 2.0
    reach[-8:] = 0.1
    ds = DrivingDataset.__new__(DrivingDataset)
    ds.runs = [_recording(reach, route), _recording(np.full(40, 3.75), t0_ns=int(9e9))]  # the second never stops
    ds.index = [(0, j) for j in range(120)] + [(1, j) for j in range(0, 40, 2)]
    mask = ds.stop_mask(margin_s=1.0)
    on = np.nonzero(mask[:120])[0]
    assert on.tolist() == list(range(44, 60))  # 12-14 s and 1 s (4 samples) either side
    assert not mask[120:].any()
    assert not ds.stop_mask(margin_s=0.0)[:44].any() and ds.stop_mask(margin_s=0.0).sum() == 8
    for bad in ({"fraction": 0.0}, {"fraction": 1.5}, {"margin_s": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ds.stop_mask(**bad)


def test_stop_sets_split_the_drive_into_the_experts_stops_and_its_driving_on():
    from deepipc.dataset import DrivingDataset

    reach = np.full(120, 3.75)  # as above: a stop at 12-14 s, the start and the goal excluded
    reach[:8] = np.linspace(0.2, 3.5, 8)
    reach[48:56] = 0.3
    route = np.full(120, 20.0)
    route[-8:] = 2.0
    ds = DrivingDataset.__new__(DrivingDataset)
    ds.runs = [_recording(reach, route), _recording(np.full(40, 2.0), t0_ns=int(9e9))]
    ds.index = [(0, j) for j in range(120)] + [(1, j) for j in range(0, 40, 2)]
    sets = ds.stop_sets(margin_s=1.0)
    assert np.nonzero(sets.stopped)[0].tolist() == list(range(48, 56))
    assert (sets.near == ds.stop_mask(margin_s=1.0)).all()
    # driving on: after the 5 s start, not within 1 s of the stop, the route going on
    assert np.nonzero(sets.going[:120])[0].tolist() == list(range(21, 44)) + list(range(60, 112))
    assert not (sets.going & sets.near).any() and not (sets.going & sets.stopped).any()
    assert sets.threshold_m[:120] == pytest.approx(0.5 * 3.75) and sets.threshold_m[120:] == pytest.approx(1.0)
    assert sets.going[120:].tolist() == [False] * 11 + [True] * 9  # every second sample, later than 5 s of 10


def test_stop_figures_hold_the_models_plan_to_the_experts_rule():
    from types import SimpleNamespace

    from deepipc.evaluate import stop_figures, stops_table

    stopped = np.array([0, 0, 1, 1, 1, 1, 0, 0], bool)
    going = np.array([1, 1, 0, 0, 0, 0, 1, 1], bool)
    sets = SimpleNamespace(stopped=stopped, going=going, threshold_m=np.full(8, 1.5))
    plan = np.array([3.7, 1.0, 3.7, 1.2, 0.1, 1.6, 3.7, 3.7])  # stops in 2 of the expert's 4, once while it goes
    f = stop_figures(plan, sets, 8, np.full(8, 0.25))
    assert (f["stop_samples"], f["stop_short"], f["go_samples"], f["go_short"]) == (4, 2, 4, 1)
    assert f["stop_plan_m_sum"] == pytest.approx(6.6) and f["stop_expert_plan_m_sum"] == 1.0
    assert f["stop_recall"] == 0.5 and f["false_stops"] == 0.25
    assert f["stop_samples"] == 4 and stop_figures(plan, sets, 2)["stop_samples"] == 0  # the first n samples only
    assert np.isnan(stop_figures(plan, sets, 2)["stop_recall"])
    no_plan = stop_figures(np.full(8, np.nan), sets, 8)  # a model without waypoints (Huang) is not judged
    assert no_plan["stop_short"] is None and np.isnan(no_plan["stop_recall"])
    runs = [{"condition": "noon", **f}, {"condition": "noon", **f}, {"condition": "evening", **no_plan}]
    md = stops_table(runs, "m")
    assert "| m | noon | 2 | 50.0 % of 8 | 1.65 / 0.25 | 25.0 % of 8 |" in md
    assert "| m | evening | 1 | - | - | - |" in md
    assert stops_table([{"condition": "noon", "stop_samples": 0}]) == ""  # a static test: no table


def test_stop_oversample_multiplies_the_other_weights():
    from deepipc.train import Trainer, TrainOptions

    class Data:
        def __len__(self):
            return 4

        def manoeuvre_mask(self):
            return np.array([True, True, False, False])

        def stop_mask(self):
            return np.array([True, False, True, False])

    t = Trainer.__new__(Trainer)
    t.train_set, t.main = Data(), False
    t.opt = TrainOptions(manoeuvre_oversample=3.0, stop_oversample=10.0)
    assert t.sample_weights().tolist() == [30.0, 3.0, 10.0, 1.0]
    t._weights = None
    t.opt = TrainOptions(stop_oversample=0.0)
    with pytest.raises(ValueError, match="stop_oversample"):
        t.sample_weights()


def test_start_oversample_multiplies_the_manoeuvre_weights():
    from deepipc.train import Trainer, TrainOptions

    class Data:
        def __len__(self):
            return 4

        def manoeuvre_mask(self):
            return np.array([True, True, False, False])

        def start_mask(self, start_s):
            assert start_s == 2.5
            return np.array([True, False, True, False])

    t = Trainer.__new__(Trainer)
    t.train_set, t.main = Data(), False
    t.opt = TrainOptions(manoeuvre_oversample=3.0, start_oversample=2.0, start_s=2.5)
    assert t.sample_weights().tolist() == [6.0, 3.0, 2.0, 1.0]
    t._weights = None
    t.opt = TrainOptions(start_oversample=2.0, start_s=2.5)
    assert t.sample_weights().tolist() == [2.0, 1.0, 2.0, 1.0]
    t._weights = None
    t.opt = TrainOptions(start_oversample=float("nan"))
    with pytest.raises(ValueError, match="start_oversample"):
        t.sample_weights()


def test_oversampled_epoch_order_draws_manoeuvres_more_often_and_each_sample_once(tmp_path):
    from deepipc.train import Trainer

    class Data:
        def __init__(self, mask):
            self.mask = np.asarray(mask)

        def __len__(self):
            return len(self.mask)

        def manoeuvre_mask(self):
            return self.mask

    mask = np.zeros(400, bool)
    mask[:40] = True  # 10 % manoeuvres
    t = Trainer.__new__(Trainer)
    t.train_set, t.rank, t.world = Data(mask), 0, 1
    t.main = False
    from deepipc.train import TrainOptions

    t.opt = TrainOptions(batch_size=8, epoch_samples=80, manoeuvre_oversample=5.0)
    order = t.epoch_order(0)
    assert len(order) == len(set(order)) == 80
    share = mask[order].mean()
    assert share > 0.25  # uniform would give ~0.10; 5x weights give ~0.36 expected
    t.opt = TrainOptions(batch_size=8, manoeuvre_oversample=5.0)  # a full epoch: still every sample exactly once
    assert sorted(t.epoch_order(1)) == list(range(400))
    t.opt = TrainOptions(batch_size=8, epoch_samples=80)  # default: uniform
    assert mask[t.epoch_order(0)].mean() < 0.25
    with pytest.raises(ValueError, match="manoeuvre_oversample"):
        t.opt = TrainOptions(batch_size=8, manoeuvre_oversample=-1.0)
        t.epoch_order(0)
