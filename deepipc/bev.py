"""BEV semantic projection: predicted class per pixel + the pixel's 3-D point -> a multi-hot top-view grid.

Grid (paper): ``C x H x W`` = 20 x 256 x 512 over X (lateral, right +) in [-24, 24] m and Z (forward) in [0, 24] m,
ego at the bottom centre. A point lands in

    column u = round((X + L) * (W - 1) / (2 L)),   row v = round((H - 1) - (H - 1) * Z / F)

with L = 24 m (lateral half range) and F = 24 m (forward range); points whose (u, v) fall outside the grid are
dropped, and ``bev[class, v, u] = 1``. Height (Y) is not used and there is no height filter, as in the paper.
Invalid values are replaced first (NaN -> 0, +inf -> 39.99999, -inf -> 0.2). Rounding is half-to-even
(``torch.round``), like numpy's and ONNX's Round.

The projection is one vectorised ``scatter_`` into a flat buffer with a spare "dump" slot for dropped points, so it
has no Python loop and no data-dependent shapes, runs batched, and exports to ONNX (ScatterElements). It has no
parameters and no gradient: the BEV encoder sees a hard 0/1 map, as in the paper.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from .bev_cells import _round_to_cells, _sanitized_copy, bev_cell_index, metres_to_bev_cell  # noqa: F401
from .geometry import NAN_REPLACEMENT_M, NEGINF_REPLACEMENT_M, POSINF_REPLACEMENT_M


def sanitize_invalid_torch(t: Tensor) -> Tensor:
    """Torch twin of :func:`deepipc.geometry.sanitize_invalid`, written with ``where`` so it exports to ONNX."""
    t = torch.where(torch.isnan(t), torch.full_like(t, NAN_REPLACEMENT_M), t)
    t = torch.where(t == math.inf, torch.full_like(t, POSINF_REPLACEMENT_M), t)
    return torch.where(t == -math.inf, torch.full_like(t, NEGINF_REPLACEMENT_M), t)


def class_map_from_logits(seg_logits: Tensor) -> Tensor:
    """Per-pixel class (B, H, W) int64 from (B, C, H, W) logits.

    argmax of the logits equals argmax of the sigmoid probabilities, except where fp32 sigmoid saturates to exactly
    1.0 for several classes (logits above ~17), where the probabilities tie; the logits keep the true order.
    ``max(...).indices`` is used because it is several times faster than ``argmax`` on NCHW here."""
    return torch.max(seg_logits, dim=1).indices


class BEVProjection(nn.Module):
    """(class map, point cloud) -> multi-hot BEV grid. No parameters."""

    def __init__(self, num_classes: int, height: int, width: int, lateral_range_m: float = 24.0,
                 forward_range_m: float = 24.0) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.height = height
        self.width = width
        self.lateral_range_m = float(lateral_range_m)
        self.forward_range_m = float(forward_range_m)

    def cells(self, point_cloud: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(row v, column u, inside-grid mask) for each point of a (B, 3, H, W) point cloud; v/u are int64."""
        x = sanitize_invalid_torch(point_cloud[:, 0])
        z = sanitize_invalid_torch(point_cloud[:, 2])
        lat, fwd = self.lateral_range_m, self.forward_range_m
        # Same operation order as the paper's formula, so ties round identically.
        u = torch.round((x + lat) * (self.width - 1) / (2.0 * lat))
        v = torch.round((self.height - 1) - (self.height - 1) * z / fwd)
        inside = (u >= 0) & (u <= self.width - 1) & (v >= 0) & (v <= self.height - 1)
        # Clamp before the cast so far-away points cannot overflow int64 (their mask is False anyway).
        u = u.clamp(-1, self.width).long()
        v = v.clamp(-1, self.height).long()
        return v, u, inside

    def cell_index(self, point_cloud: np.ndarray) -> np.ndarray:
        """NumPy twin of :meth:`cells` for (..., H, W, 3) HWC point clouds: see :func:`bev_cell_index`."""
        return bev_cell_index(point_cloud, self.height, self.width, self.lateral_range_m, self.forward_range_m)

    def forward(self, class_map: Tensor, point_cloud: Tensor) -> Tensor:
        """``class_map`` (B, H, W) int64, ``point_cloud`` (B, 3, H, W) float X/Y/Z metres -> (B, C, Hb, Wb) float
        with 1 where at least one point of that class lands."""
        if class_map.ndim != 3 or point_cloud.ndim != 4 or point_cloud.shape[1] != 3:
            raise ValueError(f"BEVProjection expects class_map (B,H,W) and point_cloud (B,3,H,W), got "
                             f"{tuple(class_map.shape)} and {tuple(point_cloud.shape)}")
        if class_map.shape != (point_cloud.shape[0],) + tuple(point_cloud.shape[2:]):
            raise ValueError(f"class_map {tuple(class_map.shape)} and point_cloud {tuple(point_cloud.shape)} "
                             "must cover the same pixels")
        batch = class_map.shape[0]
        plane = self.height * self.width
        dump = self.num_classes * plane  # index of the spare slot that swallows dropped points
        v, u, inside = self.cells(point_cloud)
        flat = class_map * plane + v * self.width + u
        flat = torch.where(inside, flat, torch.full_like(flat, dump)).reshape(batch, -1)
        bev = torch.zeros(batch, dump + 1, dtype=point_cloud.dtype, device=point_cloud.device)
        bev.scatter_(1, flat, torch.ones_like(flat, dtype=bev.dtype))
        return bev[:, :dump].reshape(batch, self.num_classes, self.height, self.width)

    def extra_repr(self) -> str:
        return (f"classes={self.num_classes}, grid={self.height}x{self.width}, "
                f"X=[-{self.lateral_range_m}, {self.lateral_range_m}] m, Z=[0, {self.forward_range_m}] m")
