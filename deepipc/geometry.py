"""Camera-frame geometry: the centre crop + nearest resize, depth to point cloud, and the paper's invalid-depth codes.

Frames: the camera frame is X right, Y down, Z forward, metres (the ZED SDK's IMAGE coordinate system with
UNIT.METER). The BEV map uses only X and Z (see :mod:`deepipc.bev`).

Invalid depth. The ZED marks depth it could not measure with NaN (occlusion / no match), +inf (beyond range) and
-inf (too close). The paper replaces them with 0, 39.99999 and 0.2 m respectively (its range is 0.2-40 m), so
"too far" points fall outside the 24 m BEV grid and "unknown" points collapse onto the ego cell
(X = 0, Z = 0). We keep that behaviour for fidelity; a depth source that encodes "unknown" differently (0, a
negative number) must convert to NaN first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

# The paper's replacement values for the ZED's invalid-depth codes.
NAN_REPLACEMENT_M = 0.0
POSINF_REPLACEMENT_M = 39.99999
NEGINF_REPLACEMENT_M = 0.2


def sanitize_invalid(values: np.ndarray) -> np.ndarray:
    """Replace NaN -> 0, +inf -> 39.99999, -inf -> 0.2 (the paper's handling of ZED depth / point clouds).

    Works on depth maps and on point clouds alike (element-wise); returns a new float32 array."""
    values = np.asarray(values, dtype=np.float32)
    return np.nan_to_num(values, nan=NAN_REPLACEMENT_M, posinf=POSINF_REPLACEMENT_M, neginf=NEGINF_REPLACEMENT_M)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the full camera frame, in pixels (ZED HD720 left camera: fx ~ fy ~ 700,
    cx ~ 640, cy ~ 360)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.floating)) or not math.isfinite(value):
                raise ValueError(f"CameraIntrinsics.{name} must be a finite number, got {value!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"CameraIntrinsics focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")


def depth_to_point_cloud(depth: np.ndarray, intrinsics: CameraIntrinsics,
                         pixel_rows: np.ndarray | None = None,
                         pixel_cols: np.ndarray | None = None) -> np.ndarray:
    """Back-project a depth map (metres along the optical axis) to an HxWx3 float32 point cloud (X right,
    Y down, Z forward).

    The invalid-depth codes are replaced first (:func:`sanitize_invalid`), so a "too close" pixel becomes a point
    0.2 m along its ray, "too far" one 40 m along it, and an unknown one the camera origin, exactly as the paper
    treats the ZED's own point cloud.

    ``pixel_rows``/``pixel_cols`` give, for each row/column of ``depth``, its pixel coordinate in the frame the
    intrinsics belong to; pass them when ``depth`` was cropped or resized (see :class:`CropResize`). By default
    they are ``0..H-1`` and ``0..W-1``.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D (H, W) array of metres, got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth must be floating point metres, got dtype {depth.dtype}")
    h, w = depth.shape
    rows = np.arange(h, dtype=np.float32) if pixel_rows is None else np.asarray(pixel_rows, dtype=np.float32)
    cols = np.arange(w, dtype=np.float32) if pixel_cols is None else np.asarray(pixel_cols, dtype=np.float32)
    if rows.shape != (h,) or cols.shape != (w,):
        raise ValueError(f"pixel_rows/pixel_cols must have shapes ({h},) and ({w},), got {rows.shape}, {cols.shape}")
    z = sanitize_invalid(depth)
    out = np.empty((h, w, 3), dtype=np.float32)
    out[..., 0] = z * ((cols - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx))[None, :]
    out[..., 1] = z * ((rows - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy))[:, None]
    out[..., 2] = z
    return out


@dataclass(frozen=True)
class CropResize:
    """Centre crop of a frame followed by a nearest-neighbour resize, as index arrays.

    ``rows[i]``/``cols[j]`` are the full-frame pixel that lands at output pixel (i, j):
    ``top + floor(i * crop_h / out_h)``, which is what ``cv2.resize(..., interpolation=cv2.INTER_NEAREST)`` and
    ``torch.nn.functional.interpolate(mode="nearest")`` pick. The same indices apply to RGB, depth, point clouds and
    label maps, so their pixels stay aligned (and depth back-projection can use the true pixel coordinates).
    """

    frame_height: int
    frame_width: int
    crop_height: int
    crop_width: int
    out_height: int
    out_width: int

    def __post_init__(self) -> None:
        if self.crop_height > self.frame_height or self.crop_width > self.frame_width:
            raise ValueError(
                f"frame {self.frame_height}x{self.frame_width} is smaller than the centre crop "
                f"{self.crop_height}x{self.crop_width}"
            )
        if self.out_height > self.crop_height or self.out_width > self.crop_width or min(
                self.out_height, self.out_width) <= 0:
            raise ValueError(f"output {self.out_height}x{self.out_width} must be positive and not larger than "
                             f"the crop {self.crop_height}x{self.crop_width}")

    @property
    def top(self) -> int:
        return (self.frame_height - self.crop_height) // 2

    @property
    def left(self) -> int:
        return (self.frame_width - self.crop_width) // 2

    @cached_property
    def rows(self) -> np.ndarray:
        return self.top + (np.arange(self.out_height) * self.crop_height) // self.out_height

    @cached_property
    def cols(self) -> np.ndarray:
        return self.left + (np.arange(self.out_width) * self.crop_width) // self.out_width

    @cached_property
    def _strides(self) -> tuple[int, int] | None:
        # Integer factors (the paper's /2) reduce to a strided slice: same pixels, no gather.
        if self.crop_height % self.out_height == 0 and self.crop_width % self.out_width == 0:
            return self.crop_height // self.out_height, self.crop_width // self.out_width
        return None

    def apply(self, image: np.ndarray) -> np.ndarray:
        """Crop and resize an HxW or HxWxC array (any dtype); returns a C-contiguous copy."""
        if image.shape[:2] != (self.frame_height, self.frame_width):
            raise ValueError(f"expected a {self.frame_height}x{self.frame_width} frame, got shape {image.shape}")
        if self._strides is not None:
            sy, sx = self._strides
            view = image[self.top:self.top + self.crop_height:sy, self.left:self.left + self.crop_width:sx]
            return np.ascontiguousarray(view)
        return np.ascontiguousarray(image[np.ix_(self.rows, self.cols)])
