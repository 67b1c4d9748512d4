"""The inference API: raw observation in, prediction out, with PID state, validation and checkpoints."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from deepipc.checkpoint import CheckpointError, TrainingMetadata, save_checkpoint
from deepipc.config import LITE, TINY
from deepipc.control import DeepIPCController, PolicyWeights
from deepipc.geometry import CameraIntrinsics
from deepipc.inference import UNTRAINED_WARNING, Predictor
from deepipc.model import DeepIPC
from deepipc.observation import FramePreprocessor, Observation
from deepipc.synthetic import synthetic_observation


pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return Predictor.untrained("tiny", backend="eager", seed=0, warmup_runs=1)


def test_untrained_prediction_is_flagged_and_complete(predictor):
    pred = predictor(synthetic_observation(0))
    assert pred.untrained is True and pred.warning == UNTRAINED_WARNING
    assert pred.seg_class_map.shape == (64, 128) and pred.seg_class_map.dtype == np.uint8
    assert pred.waypoints.shape == (3, 2) and np.all(np.isfinite(pred.waypoints))
    assert -1.0 <= pred.steering <= 1.0 and 0.0 <= pred.throttle <= 1.0
    assert pred.backend == "eager" and pred.precision == "fp32" and pred.config_name == "tiny"
    t = pred.timing
    assert 0 < t.preprocess_ms and 0 < t.network_ms and 0 < t.control_ms
    assert t.total_ms == pytest.approx(t.preprocess_ms + t.network_ms + t.control_ms, rel=1e-6)
    assert pred.control.branch.value in {"blend", "mlp_steers", "pid_steers", "mlp_only", "pid_only", "stop"}


def test_prediction_equals_the_model_forward(predictor):
    obs = synthetic_observation(1)
    pred = predictor(obs)
    inputs = FramePreprocessor(TINY)(obs)
    with torch.no_grad():
        out = predictor.model(torch.from_numpy(inputs.rgb).permute(0, 3, 1, 2).float().contiguous(),
                              torch.from_numpy(inputs.point_cloud).permute(0, 3, 1, 2).contiguous(),
                              torch.from_numpy(inputs.route_points), torch.from_numpy(inputs.wheel_speeds))
    np.testing.assert_array_equal(pred.seg_class_map, out.seg_class_map[0].numpy())
    np.testing.assert_allclose(pred.waypoints, out.waypoints[0].numpy(), atol=1e-5)
    assert pred.mlp_steering == pytest.approx(float(np.clip(2 * float(out.control_raw[0, 0]) - 1, -1, 1)), abs=1e-5)
    np.testing.assert_array_equal(pred.bev_occupancy, out.bev[0].numpy() > 0.5)
    classes = pred.bev_class_map
    assert classes.shape == (64, 128)
    filled = classes >= 0
    assert np.array_equal(filled, pred.bev_occupancy.any(axis=0))
    rows, cols = np.nonzero(filled)
    assert all(pred.bev_occupancy[classes[r, c], r, c] for r, c in zip(rows, cols))
    assert not pred.bev_occupancy[classes[rows[0], cols[0]] + 1:, rows[0], cols[0]].any()  # highest class shown


def test_final_commands_follow_algorithm_1_with_persistent_pid_state():
    predictor = Predictor.untrained("tiny", seed=3, warmup_runs=0)
    reference = DeepIPCController()
    obs = synthetic_observation(2)
    for _ in range(3):
        pred = predictor(obs)
        d = reference.step(pred.waypoints, pred.mlp_steering, pred.mlp_throttle, obs.wheel_speeds)
        assert (pred.steering, pred.throttle, pred.control.branch) == (d.steering, d.throttle, d.branch)
    history = predictor.controller.lateral_pid.history
    assert history[-3:] == (pred.control.lateral_error,) * 3  # three calls accumulated
    predictor.reset()
    assert predictor.controller.lateral_pid.history == (0.0,) * 15


def test_bgr_input_gives_the_same_prediction(predictor):
    rgb_obs = synthetic_observation(4)
    bgr_obs = dataclasses.replace(rgb_obs, rgb=np.ascontiguousarray(rgb_obs.rgb[..., ::-1]), color_order="bgr")
    a, b = predictor(rgb_obs), predictor(bgr_obs)
    np.testing.assert_array_equal(a.seg_class_map, b.seg_class_map)
    np.testing.assert_array_equal(a.waypoints, b.waypoints)


def test_point_cloud_input_equals_depth_input(predictor):
    with_depth = synthetic_observation(5, use_depth=True)
    with_cloud = synthetic_observation(5, use_depth=False)
    assert with_cloud.depth is None and np.isnan(with_cloud.point_cloud).any()
    a, b = predictor(with_depth), predictor(with_cloud)
    np.testing.assert_array_equal(a.seg_class_map, b.seg_class_map)
    np.testing.assert_allclose(a.waypoints, b.waypoints, atol=1e-6)
    np.testing.assert_array_equal(a.bev_occupancy, b.bev_occupancy)
    # A ZED XYZRGBA cloud (4 channels) is accepted too.
    rgba = np.concatenate([with_cloud.point_cloud, np.zeros((720, 1280, 1), np.float32)], axis=2)
    c = predictor(dataclasses.replace(with_cloud, point_cloud=rgba))
    np.testing.assert_array_equal(b.seg_class_map, c.seg_class_map)


def _bad(obs: Observation, **change) -> Observation:
    return dataclasses.replace(obs, **change)


@pytest.mark.parametrize("change, message", [
    (dict(rgb=np.zeros((720, 1280, 3), np.float32)), "rgb must be uint8"),
    (dict(rgb=np.zeros((720, 1280), np.uint8)), r"rgb must be an \(H, W, 3\)"),
    (dict(rgb=np.zeros((480, 640, 3), np.uint8), depth=np.zeros((480, 640), np.float32)), "smaller than the centre"),
    (dict(depth=np.zeros((720, 1200), np.float32)), "depth must be"),
    (dict(depth=np.zeros((720, 1280), np.uint16)), "float metres"),
    (dict(intrinsics=None), "intrinsics"),
    (dict(point_cloud=np.zeros((720, 1280, 3), np.float32)), "exactly one of depth or point_cloud"),
    (dict(route_points=np.array([[0.0, np.nan], [1.0, 2.0]])), "route_points must be finite"),
    (dict(route_points=np.zeros(4)), r"route_points must have shape \(2, 2\)"),
    (dict(wheel_speeds=np.array([1.0, np.inf])), "wheel_speeds must be finite"),
    (dict(wheel_speeds=np.zeros(3)), r"wheel_speeds must have shape \(2,\)"),
    (dict(color_order="rgba"), "color_order"),
])
def test_bad_observations_raise_clear_errors(predictor, change, message):
    with pytest.raises(ValueError, match=message):
        predictor(_bad(synthetic_observation(6), **change))


def test_load_from_checkpoint_uses_stored_betas_and_is_not_flagged(tmp_path):
    torch.manual_seed(0)
    model = DeepIPC(TINY)
    path = save_checkpoint(tmp_path / "m.pt", model,
                           TrainingMetadata(epoch=3, loss_weights={"seg": 1.0, "wp": 3.0, "st": 1.0, "th": 1.0}))
    predictor = Predictor.load(path, warmup_runs=0)
    assert predictor.policy_weights == PolicyWeights.from_loss_weights(3.0, 1.0, 1.0)
    assert predictor.policy_weights_origin == "checkpoint MGN loss_weights"
    assert predictor.metadata.epoch == 3
    pred = predictor(synthetic_observation(0))
    assert pred.untrained is False and pred.warning is None
    override = Predictor.load(path, policy_weights=PolicyWeights(), warmup_runs=0)
    assert override.policy_weights == PolicyWeights() and override.policy_weights_origin == "caller"
    with pytest.raises(CheckpointError, match="expected 'lite'"):
        Predictor.load(path, expected_config=LITE)


def test_frames_of_other_sizes_are_cropped_at_their_centre():
    predictor = Predictor.untrained("tiny", seed=0, warmup_runs=0)
    obs = synthetic_observation(7, height=600, width=1100,
                                intrinsics=CameraIntrinsics(600.0, 600.0, 550.0, 300.0))
    pred = predictor(obs)
    assert pred.seg_class_map.shape == (64, 128)
    crop = predictor.preprocessor.crop_for(600, 1100)
    assert (crop.top, crop.left) == (44, 38)


def test_compare_with_eager_of_the_eager_backend_is_zero(predictor):
    dev = predictor.compare_with_eager([synthetic_observation(8), synthetic_observation(9)])
    assert dev.frames == 2 and dev.waypoints_m == 0.0 and dev.seg_pixel_fraction == 0.0
    assert dev.within(waypoints_m=0.0, controls=0.0, seg_pixel_fraction=0.0)
    with pytest.raises(ValueError, match="at least one"):
        predictor.compare_with_eager([])
