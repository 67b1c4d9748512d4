"""Global IoU, MAE accumulators, the total metric and the latency helper."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from deepipc.metrics import LatencyMeter, MeanAbsoluteError, OfflineMetrics, SegmentationIoU, time_call, total_metric


pytestmark = pytest.mark.usefixtures("single_torch_thread")


def _probs(class_map: torch.Tensor, num_classes: int) -> torch.Tensor:
    """Confident sigmoid outputs for a (B, H, W) class map."""
    return torch.nn.functional.one_hot(class_map, num_classes).permute(0, 3, 1, 2).float() * 0.9 + 0.05


def test_global_iou_hand_computed():
    iou = SegmentationIoU(num_classes=2)
    pred = torch.tensor([[[0, 0], [1, 1]]])
    target = torch.tensor([[[0, 1], [1, 1]]])
    iou.update(_probs(pred, 2), target)
    # class 0: pred {00, 01}, target {00}: I 1, U 2; class 1: pred {10, 11}, target {01, 10, 11}: I 2, U 3
    assert iou.global_iou == pytest.approx(3 / 5)
    assert iou.per_class_iou == pytest.approx([1 / 2, 2 / 3])


def test_iou_threshold_is_per_channel_at_half():
    iou = SegmentationIoU(num_classes=2)
    probs = torch.tensor([[[[0.6]], [[0.7]]]])  # both channels above 0.5: both predicted
    iou.update(probs, torch.tensor([[[1]]]))
    assert iou.global_iou == pytest.approx(1 / 2)  # class 0: I 0 U 1; class 1: I 1 U 1


def test_iou_accumulates_counts_not_batch_means():
    iou = SegmentationIoU(num_classes=2)
    # batch A: 1 pixel, perfect (IoU 1); batch B: 3 pixels, all wrong (IoU 0)
    iou.update(_probs(torch.tensor([[[0]]]), 2), torch.tensor([[[0]]]))
    iou.update(_probs(torch.tensor([[[0, 0, 0]]]), 2), torch.tensor([[[1, 1, 1]]]))
    # counts: I = 1, U = 1 + 3 + 3 = 7; a mean of per-batch IoUs would say 0.5
    assert iou.global_iou == pytest.approx(1 / 7)
    assert iou.per_class_iou == pytest.approx([1 / 4, 0.0])


def test_per_class_iou_is_nan_for_an_absent_class():
    iou = SegmentationIoU(num_classes=3)
    iou.update(_probs(torch.tensor([[[0, 1]]]), 3), torch.tensor([[[0, 1]]]))
    assert math.isnan(iou.per_class_iou[2])
    assert iou.global_iou == pytest.approx(1.0)


def test_iou_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="seg_probs"):
        SegmentationIoU(20).update(torch.zeros(1, 3, 2, 2), torch.zeros(1, 2, 2, dtype=torch.long))


def test_mae_accumulates_over_batches():
    mae = MeanAbsoluteError()
    mae.update(np.array([1.0, 2.0]), np.array([0.0, 0.0]))
    mae.update(torch.tensor([0.5]), torch.tensor([0.0]))
    assert mae.value == pytest.approx(3.5 / 3)
    with pytest.raises(ValueError, match="shapes differ"):
        mae.update(np.zeros(2), np.zeros(3))


def test_total_metric_reproduces_the_paper_table():
    # DeepIPC noon (Table 3): IoU 0.8899, MAE_st 0.1632, MAE_th 0.0074 -> TM 0.2807
    assert total_metric(0.8899, 0.1632, 0.0074) == pytest.approx(0.2807, abs=1e-4)
    # AIM-MT noon: 0.8863, 0.1734, 0.0061 -> 0.2932
    assert total_metric(0.8863, 0.1734, 0.0061) == pytest.approx(0.2932, abs=1e-4)
    # the code's variant adds the waypoint MAE
    assert total_metric(0.8899, 0.1632, 0.0074, 0.0683) == pytest.approx(0.2807 + 0.0683, abs=1e-4)


def test_offline_metrics_over_a_dataset():
    metrics = OfflineMetrics(num_classes=2)
    seg = torch.tensor([[[0, 1]], [[1, 1]]])
    metrics.update(_probs(seg, 2), seg, waypoints=np.zeros((2, 3, 2)), waypoints_target=np.ones((2, 3, 2)),
                   steering=[0.1, -0.1], steering_target=[0.0, 0.0], throttle=[0.5, 0.5], throttle_target=[0.5, 1.0])
    metrics.latency.add(10.0)
    metrics.latency.add(30.0)
    r = metrics.result()
    assert r.iou == pytest.approx(1.0)
    assert (r.mae_waypoints, r.mae_steering, r.mae_throttle) == pytest.approx((1.0, 0.1, 0.25))
    assert r.total_metric == pytest.approx(0.0 + 0.1 + 0.25)
    assert r.total_metric_with_wp == pytest.approx(1.35)
    assert r.num_samples == 2
    assert r.latency_ms_median == pytest.approx(20.0)


def test_latency_meter():
    meter = LatencyMeter()
    for ms in (5.0, 1.0, 3.0):
        meter.add(ms)
    assert meter.median_ms == 3.0
    assert meter.summary()["max_ms"] == 5.0
    calls = []
    timed = time_call(lambda: calls.append(1), repeats=4, warmup=2)
    assert len(calls) == 6 and len(timed.samples_ms) == 4
    assert all(ms >= 0 for ms in timed.samples_ms)
