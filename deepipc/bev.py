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

from .geometry import NAN_REPLACEMENT_M, NEGINF_REPLACEMENT_M, POSINF_REPLACEMENT_M, sanitize_invalid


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


def metres_to_bev_cell(x_m: np.ndarray | float, z_m: np.ndarray | float, height: int, width: int,
                       lateral_range_m: float = 24.0, forward_range_m: float = 24.0) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of local points (x right, forward z or y) in the BEV grid, for drawing waypoints/route points.

    Uses the projection's formula in float32 (so it agrees with :class:`BEVProjection` cell for cell); the result
    may lie outside the grid."""
    x = np.array(x_m, dtype=np.float32)
    z = np.array(z_m, dtype=np.float32)
    v, u = _round_to_cells(x, z, height, width, lateral_range_m, forward_range_m)
    return v.astype(np.int64), u.astype(np.int64)


def _round_to_cells(x: np.ndarray, z: np.ndarray, height: int, width: int, lateral_range_m: float,
                    forward_range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The projection's cell formula in float32, in place on ``x`` and ``z`` (owned float32 arrays), in the
    operation order of :meth:`BEVProjection.cells`: returns (row v, column u), rounded half to even, as floats."""
    x += np.float32(lateral_range_m)
    x *= np.float32(width - 1)
    x /= np.float32(2.0 * lateral_range_m)
    np.round(x, out=x)
    z *= np.float32(height - 1)
    z /= np.float32(forward_range_m)
    np.subtract(np.float32(height - 1), z, out=z)
    np.round(z, out=z)
    return z, x


def bev_cell_index(point_cloud: np.ndarray, height: int, width: int, lateral_range_m: float = 24.0,
                   forward_range_m: float = 24.0) -> np.ndarray:
    """Flat BEV cell ``v * width + u`` of each point of a (..., H, W, 3) float point cloud (HWC, X right / Z
    forward), as (..., H, W) int32, -1 where the point falls outside the grid.

    The same float32 operations in the same order as :meth:`BEVProjection.cells` (the invalid-value replacement,
    then ``round((x + L) * (W - 1) / (2 L))`` and ``round((H - 1) - (H - 1) * z / F)``, half to even), so the cells
    are bit-identical to the eager model's, ties included. The fast backends feed these indices to their graphs
    instead of computing them inside: a runtime is free to rewrite that arithmetic (OpenVINO turns ``x / 48`` into
    ``x * (1 / 48)``, which differs in the last bit for a third of all inputs), and a point exactly on a cell
    boundary then lands in the neighbouring cell. Quantised depth (float16 in the data set, mm in many sensors) puts
    whole bands of points on such boundaries (Z = 12.0 m is one for the paper and lite grids)."""
    pc = np.asarray(point_cloud)
    if pc.ndim < 3 or pc.shape[-1] < 3:
        raise ValueError(f"point cloud must be (..., H, W, 3), got shape {pc.shape}")
    vf, uf = _round_to_cells(_sanitized_copy(pc[..., 0]), _sanitized_copy(pc[..., 2]), height, width,
                             lateral_range_m, forward_range_m)
    # Clamp to [-1, size] before the cast (far points cannot overflow); -1 then wraps to a huge unsigned value, so
    # one unsigned comparison per axis tests 0 <= u <= W - 1.
    u = np.clip(uf, np.float32(-1), np.float32(width), out=uf).astype(np.int32)
    v = np.clip(vf, np.float32(-1), np.float32(height), out=vf).astype(np.int32)
    outside = (u.view(np.uint32) >= width) | (v.view(np.uint32) >= height)
    v *= width
    v += u
    # -1 where outside: OR with an all-ones mask (a masked copy or np.where is ~10x slower here).
    v |= -outside.astype(np.int32)
    return v


def _sanitized_copy(plane: np.ndarray) -> np.ndarray:
    """Contiguous float32 copy of a (strided) plane with the invalid codes replaced (:func:`sanitize_invalid`);
    the replacement pass is skipped when every value is finite."""
    out = np.array(plane, dtype=np.float32, order="C")  # always a copy: the cell formula works in place
    if not np.isfinite(out).all():
        out = sanitize_invalid(out)
    return out
