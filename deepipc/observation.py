"""A raw observation as a node receives it, its validation, and its preprocessing into network inputs.

Preprocessing (paper): the centre 512x1024 region of the 720x1280 frame, resized to the config's input size with
nearest neighbour (/2 for ``paper``), identically for RGB and depth / point cloud so their pixels stay aligned.
Depth is back-projected with the full-frame intrinsics at each kept pixel's true coordinates. The result keeps the
HWC layout (uint8 RGB, float32 XYZ); the exported graphs do the transpose, cast and normalisation themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import DeepIPCConfig
from .geometry import CameraIntrinsics, CropResize, depth_to_point_cloud

COLOR_ORDERS = ("rgb", "bgr")


@dataclass
class Observation:
    """One synchronised sample.

    - ``rgb``: (H, W, 3) uint8 colour frame (720x1280 from a ZED at HD720); ``color_order`` says whether its
      channels are 'rgb' or 'bgr' (OpenCV's order).
    - exactly one of ``depth`` ((H, W) float metres, NaN / +inf / -inf codes allowed; needs ``intrinsics``) or
      ``point_cloud`` ((H, W, 3) or (H, W, 4) float metres, X right / Y down / Z forward, as the ZED SDK's XYZ or
      XYZRGBA in IMAGE coordinates with UNIT.METER; only the first three channels are read).
    - ``route_points``: (2, 2) the next two route points in the local frame, x right / y forward, metres.
    - ``wheel_speeds``: (left, right) wheel angular speeds, rad/s, positive forward.
    """

    rgb: np.ndarray
    route_points: np.ndarray
    wheel_speeds: np.ndarray
    depth: np.ndarray | None = None
    point_cloud: np.ndarray | None = None
    intrinsics: CameraIntrinsics | None = None
    color_order: str = "rgb"

    def validate(self) -> None:
        """Raise ValueError naming the first thing wrong."""
        rgb = self.rgb
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"rgb must be an (H, W, 3) numpy array, got {getattr(rgb, 'shape', type(rgb))}")
        if rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8, got {rgb.dtype}")
        if self.color_order not in COLOR_ORDERS:
            raise ValueError(f"color_order must be one of {COLOR_ORDERS}, got {self.color_order!r}")
        frame = rgb.shape[:2]
        if (self.depth is None) == (self.point_cloud is None):
            raise ValueError("give exactly one of depth or point_cloud")
        if self.depth is not None:
            depth = self.depth
            if not isinstance(depth, np.ndarray) or depth.shape != frame:
                raise ValueError(f"depth must be an {frame} array matching rgb, got {getattr(depth, 'shape', None)}")
            if not np.issubdtype(depth.dtype, np.floating):
                raise ValueError(f"depth must be float metres, got {depth.dtype}")
            if not isinstance(self.intrinsics, CameraIntrinsics):
                raise ValueError("depth needs camera intrinsics (CameraIntrinsics fx, fy, cx, cy)")
        else:
            pc = self.point_cloud
            if not isinstance(pc, np.ndarray) or pc.ndim != 3 or pc.shape[:2] != frame or pc.shape[2] not in (3, 4):
                raise ValueError(f"point_cloud must be an {frame + (3,)} (or 4-channel) array matching rgb, "
                                 f"got {getattr(pc, 'shape', None)}")
            if not np.issubdtype(pc.dtype, np.floating):
                raise ValueError(f"point_cloud must be float metres, got {pc.dtype}")
        rp = np.asarray(self.route_points)
        if rp.shape != (2, 2):
            raise ValueError(f"route_points must have shape (2, 2) (two local x, y points), got {rp.shape}")
        if not np.issubdtype(rp.dtype, np.number) or not np.all(np.isfinite(rp)):
            raise ValueError(f"route_points must be finite numbers, got {rp.tolist()}")
        ws = np.asarray(self.wheel_speeds)
        if ws.shape != (2,):
            raise ValueError(f"wheel_speeds must have shape (2,) (left, right rad/s), got {ws.shape}")
        if not np.issubdtype(ws.dtype, np.number) or not np.all(np.isfinite(ws)):
            raise ValueError(f"wheel_speeds must be finite numbers, got {ws.tolist()}")


@dataclass
class NetworkInputs:
    """Preprocessed batch-of-one inputs, HWC layout."""

    rgb: np.ndarray  # (1, H, W, 3) uint8, in the config's channel order
    point_cloud: np.ndarray  # (1, H, W, 3) float32 metres, codes still in place
    route_points: np.ndarray  # (1, 2, 2) float32
    wheel_speeds: np.ndarray  # (1, 2) float32


class FramePreprocessor:
    """Observation -> :class:`NetworkInputs` for one config. Caches the crop indices per frame size."""

    def __init__(self, config: DeepIPCConfig) -> None:
        self.config = config
        self._crops: dict[tuple[int, int], CropResize] = {}

    def crop_for(self, frame_height: int, frame_width: int) -> CropResize:
        key = (frame_height, frame_width)
        if key not in self._crops:
            c = self.config
            try:
                self._crops[key] = CropResize(frame_height, frame_width, c.crop_height, c.crop_width,
                                              c.input_height, c.input_width)
            except ValueError as exc:
                raise ValueError(f"frame {frame_height}x{frame_width} cannot be preprocessed for config "
                                 f"{c.name!r}: {exc}") from exc
        return self._crops[key]

    def __call__(self, obs: Observation) -> NetworkInputs:
        obs.validate()
        crop = self.crop_for(*obs.rgb.shape[:2])
        rgb = obs.rgb
        if obs.color_order != self.config.input_channel_order:
            rgb = rgb[..., ::-1]  # a view; the crop below makes the contiguous copy
        rgb = crop.apply(rgb)
        if obs.depth is not None:
            depth = crop.apply(obs.depth)
            pc = depth_to_point_cloud(depth, obs.intrinsics, crop.rows, crop.cols)
        else:
            pc = crop.apply(obs.point_cloud[..., :3]).astype(np.float32, copy=False)
        return NetworkInputs(
            rgb=rgb[None],
            point_cloud=pc[None],
            route_points=np.asarray(obs.route_points, dtype=np.float32).reshape(1, 2, 2),
            wheel_speeds=np.asarray(obs.wheel_speeds, dtype=np.float32).reshape(1, 2),
        )
