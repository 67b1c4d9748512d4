"""DeepIPC's task losses (paper eqs. 5-8).

- L_seg = BCE + (1 - Dice) over all pixels and all 20 channels of the sigmoid output (computed from the logits,
  which is the same value but numerically stable). Dice is global over the batch: 2 sum(p y) / (sum p + sum y).
- L_wp = mean |wp_pred - wp_target| over the 3 x 2 coordinates (and the batch).
- L_st, L_th = |pred - target| on the MLP agent's outputs, batch mean. Steering is compared as 2*out0 - 1, i.e. in
  the same [-1, 1] units as the target and as the evaluation's MAE (the paper does not say which space its code
  used; the two differ by a factor 2 in L_st, which MGN's adaptive weight absorbs). No clipping inside the loss, so
  out-of-range predictions still get a gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from .model import DeepIPCOutput

TASKS = ("seg", "wp", "st", "th")
DICE_EPS = 1e-6  # only guards an empty prediction and empty target; negligible otherwise


def one_hot_target(target: Tensor, num_classes: int) -> Tensor:
    """(B, H, W) class indices -> (B, C, H, W) float one-hot; a (B, C, H, W) float target is returned as is."""
    if target.ndim == 3:
        if target.dtype.is_floating_point:
            raise ValueError("a (B, H, W) segmentation target must hold integer class indices")
        if target.numel() and (int(target.min()) < 0 or int(target.max()) >= num_classes):
            raise ValueError(f"segmentation target classes must be in [0, {num_classes}), "
                             f"got [{int(target.min())}, {int(target.max())}]")
        return F.one_hot(target.long(), num_classes).permute(0, 3, 1, 2).to(torch.float32)
    if target.ndim == 4 and target.shape[1] == num_classes:
        return target.to(torch.float32)
    raise ValueError(f"segmentation target must be (B, H, W) indices or (B, {num_classes}, H, W), "
                     f"got {tuple(target.shape)}")


def bce_dice_loss(seg_logits: Tensor, target: Tensor) -> Tensor:
    """BCE + (1 - Dice) between sigmoid(seg_logits) (B, C, H, W) and a class-index or one-hot target."""
    y = one_hot_target(target, seg_logits.shape[1])
    if y.shape != seg_logits.shape:
        raise ValueError(f"segmentation target {tuple(y.shape)} does not match prediction {tuple(seg_logits.shape)}")
    bce = F.binary_cross_entropy_with_logits(seg_logits, y)
    p = torch.sigmoid(seg_logits)
    dice = 2.0 * (p * y).sum() / (p.sum() + y.sum() + DICE_EPS)
    return bce + (1.0 - dice)


def l1_loss(pred: Tensor, target: Tensor) -> Tensor:
    if pred.shape != target.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and target {tuple(target.shape)} shapes differ")
    return (pred - target.to(pred.dtype)).abs().mean()


@dataclass
class DrivingTargets:
    """Ground truth for one batch."""

    seg: Tensor  # (B, H, W) class indices or (B, C, H, W) one-hot
    waypoints: Tensor  # (B, N, 2) metres, local frame
    steering: Tensor  # (B,) in [-1, 1]
    throttle: Tensor  # (B,) in [0, 1]


def task_losses(output: DeepIPCOutput, targets: DrivingTargets) -> dict[str, Tensor]:
    """The four unweighted losses, keyed 'seg', 'wp', 'st', 'th' (combine them with :class:`deepipc.mgn.MGN`)."""
    return {
        "seg": bce_dice_loss(output.seg_logits, targets.seg),
        "wp": l1_loss(output.waypoints, targets.waypoints),
        "st": l1_loss(output.mlp_steering, targets.steering),
        "th": l1_loss(output.mlp_throttle, targets.throttle),
    }
