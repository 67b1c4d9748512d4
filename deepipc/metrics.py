"""Offline metrics of the paper's Table 3, accumulated over a whole dataset.

- IoU (as the authors' code computes it): the sigmoid output thresholded at 0.5 per channel, compared with the
  one-hot label over all 20 channels and all pixels; one global IoU = sum(intersections) / sum(unions). The
  accumulator sums intersections and unions over every batch (a mean of per-batch IoUs would weight batches, not
  pixels). Per-class IoUs use the same counts per channel (NaN for a class absent from both).
- MAE of the waypoints (metres, mean over 3 x 2 coordinates and samples) and of steering and throttle, where
  steering/throttle are the **final policy output** (Algorithm 1), not the raw MLP.
- Total metric (eq. 9, which matches the paper's table): (1 - IoU) + MAE_st + MAE_th; the authors' code also adds
  MAE_wp (``total_metric_with_wp``). Both are reported.
- Latency: per sample, forward + control, batch 1 (:class:`LatencyMeter`).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from .losses import one_hot_target


class SegmentationIoU:
    """Accumulates per-channel intersection and union counts of thresholded predictions."""

    def __init__(self, num_classes: int, threshold: float = 0.5) -> None:
        self.num_classes = num_classes
        self.threshold = threshold
        self.intersection = torch.zeros(num_classes, dtype=torch.float64)
        self.union = torch.zeros(num_classes, dtype=torch.float64)

    @torch.no_grad()
    def update(self, seg_probs: Tensor, target: Tensor) -> None:
        """``seg_probs`` (B, C, H, W) sigmoid probabilities; ``target`` (B, H, W) indices or (B, C, H, W) one-hot."""
        if seg_probs.ndim != 4 or seg_probs.shape[1] != self.num_classes:
            raise ValueError(f"seg_probs must be (B, {self.num_classes}, H, W), got {tuple(seg_probs.shape)}")
        y = one_hot_target(target, self.num_classes) > 0.5
        if y.shape != seg_probs.shape:
            raise ValueError(f"target {tuple(y.shape)} does not match prediction {tuple(seg_probs.shape)}")
        p = seg_probs >= self.threshold
        self.intersection += (p & y).sum(dim=(0, 2, 3)).to(torch.float64)
        self.union += (p | y).sum(dim=(0, 2, 3)).to(torch.float64)

    @property
    def global_iou(self) -> float:
        union = float(self.union.sum())
        return float(self.intersection.sum()) / union if union > 0 else float("nan")

    @property
    def per_class_iou(self) -> list[float]:
        return [float(i / u) if u > 0 else float("nan") for i, u in zip(self.intersection, self.union)]


class MeanAbsoluteError:
    """Sum of |pred - target| and element count, over any number of batches."""

    def __init__(self) -> None:
        self.abs_sum = 0.0
        self.count = 0

    def update(self, pred, target) -> None:
        pred = _as_numpy(pred)
        target = _as_numpy(target)
        if pred.shape != target.shape:
            raise ValueError(f"prediction {pred.shape} and target {target.shape} shapes differ")
        self.abs_sum += float(np.abs(pred - target).sum())
        self.count += pred.size

    @property
    def value(self) -> float:
        return self.abs_sum / self.count if self.count else float("nan")


def _as_numpy(x) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def total_metric(iou: float, mae_steering: float, mae_throttle: float, mae_waypoints: float | None = None) -> float:
    """Paper eq. 9: (1 - IoU) + MAE_st + MAE_th; plus MAE_wp when given (the authors' code's variant)."""
    value = (1.0 - iou) + mae_steering + mae_throttle
    return value + mae_waypoints if mae_waypoints is not None else value


@dataclass
class OfflineResult:
    iou: float
    per_class_iou: list[float]
    mae_waypoints: float
    mae_steering: float
    mae_throttle: float
    total_metric: float  # eq. 9 (no waypoints), what the paper's table reports
    total_metric_with_wp: float  # the authors' code's variant
    num_samples: int
    latency_ms_median: float | None = None


class OfflineMetrics:
    """Everything of Table 3 over a dataset: feed batches of predictions and labels, then call :meth:`result`."""

    def __init__(self, num_classes: int) -> None:
        self.iou = SegmentationIoU(num_classes)
        self.waypoints = MeanAbsoluteError()
        self.steering = MeanAbsoluteError()
        self.throttle = MeanAbsoluteError()
        self.latency = LatencyMeter()
        self.num_samples = 0

    def update(self, seg_probs: Tensor, seg_target: Tensor, waypoints, waypoints_target, steering, steering_target,
               throttle, throttle_target) -> None:
        """``steering``/``throttle``: the final policy commands (after Algorithm 1), one per sample. ``waypoints``
        None: a model without waypoints (its MAE_wp stays NaN)."""
        self.iou.update(seg_probs, seg_target)
        if waypoints is not None:
            self.waypoints.update(waypoints, waypoints_target)
        self.steering.update(np.ravel(_as_numpy(steering)), np.ravel(_as_numpy(steering_target)))
        self.throttle.update(np.ravel(_as_numpy(throttle)), np.ravel(_as_numpy(throttle_target)))
        self.num_samples += int(seg_probs.shape[0])

    def result(self) -> OfflineResult:
        iou = self.iou.global_iou
        st, th, wp = self.steering.value, self.throttle.value, self.waypoints.value
        return OfflineResult(
            iou=iou,
            per_class_iou=self.iou.per_class_iou,
            mae_waypoints=wp,
            mae_steering=st,
            mae_throttle=th,
            total_metric=total_metric(iou, st, th),
            total_metric_with_wp=total_metric(iou, st, th, wp),
            num_samples=self.num_samples,
            latency_ms_median=self.latency.median_ms if self.latency.samples_ms else None,
        )


@dataclass
class LatencyMeter:
    """Collects per-call latencies; ``with meter.measure(): ...`` or ``meter.add(ms)``."""

    samples_ms: list[float] = field(default_factory=list)

    def add(self, ms: float) -> None:
        self.samples_ms.append(float(ms))

    def measure(self) -> "_Timer":
        return _Timer(self)

    @property
    def median_ms(self) -> float:
        return statistics.median(self.samples_ms)

    @property
    def mean_ms(self) -> float:
        return statistics.fmean(self.samples_ms)

    def percentile_ms(self, q: float) -> float:
        return float(np.percentile(self.samples_ms, q))

    def summary(self) -> dict[str, float]:
        return {"n": len(self.samples_ms), "median_ms": self.median_ms, "mean_ms": self.mean_ms,
                "p90_ms": self.percentile_ms(90), "max_ms": max(self.samples_ms)}


class _Timer:
    def __init__(self, meter: LatencyMeter) -> None:
        self.meter = meter

    def __enter__(self) -> "_Timer":
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        self.meter.add((time.perf_counter() - self.start) * 1000.0)


def time_call(fn, repeats: int, warmup: int = 1) -> LatencyMeter:
    """Call ``fn()`` ``warmup`` times untimed, then ``repeats`` times timed."""
    for _ in range(warmup):
        fn()
    meter = LatencyMeter()
    for _ in range(repeats):
        with meter.measure():
            fn()
    return meter
