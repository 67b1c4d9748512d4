"""The BEV grid's cell arithmetic in NumPy, without torch: which cell a 3-D point falls in, and the multi-hot
class map those cells give (the formula and grid of :mod:`deepipc.bev`, whose :class:`~deepipc.bev.BEVProjection`
is the torch reference these twins are bit-identical to).

Kept apart from :mod:`deepipc.bev` so a process that only runs a compiled model (the inference node on a fast
backend) and draws BEV pictures (the monitor) never imports torch: that import alone takes 2-6 s on a small CPU,
and it was most of the time a restarted inference node stood still.
"""

from __future__ import annotations

import numpy as np

from .geometry import sanitize_invalid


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


def bev_occupancy(class_map: np.ndarray, cells: np.ndarray, num_classes: int, height: int,
                  width: int) -> np.ndarray:
    """(C, H, W) bool: class c seen in cell (row, col), from a (H', W') class map and the :func:`bev_cell_index`
    of the same pixels (-1 = outside the grid): :meth:`deepipc.bev.BEVProjection.forward` for one frame, in
    NumPy."""
    cls = np.asarray(class_map).astype(np.int64).reshape(-1)
    flat = np.asarray(cells).astype(np.int64).reshape(-1)
    if cls.shape != flat.shape:
        raise ValueError(f"class map ({np.shape(class_map)}) and cells ({np.shape(cells)}) must cover the same "
                         f"pixels")
    keep = (flat >= 0) & (cls >= 0) & (cls < num_classes)
    out = np.zeros(num_classes * height * width, dtype=bool)
    out[cls[keep] * (height * width) + flat[keep]] = True
    return out.reshape(num_classes, height, width)
