"""Synthetic observations and BatchNorm calibration, for smoke runs, tests and benchmarks (never for training).

:func:`synthetic_observation` draws a plausible ZED HD720 frame: sky and a building facade above the horizon,
road and sidewalk below, a box-shaped obstacle, a flat-ground depth map with the ZED's invalid codes sprinkled in
(NaN holes, +inf sky, -inf at the bottom edge).

:func:`calibrate_batchnorm` sets the BatchNorm running statistics of a randomly initialised model from a few such
frames. A fresh model's BN layers in eval mode are identities (mean 0, var 1), so activations drift in scale
through ~100 layers and its GRU saturates, which makes its outputs insensitive to the input. With calibrated
statistics the activations have unit scale as in a trained network, so comparisons between backends
(bf16 vs fp32) measure something meaningful. The weights are not changed.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .geometry import CameraIntrinsics, depth_to_point_cloud
from .observation import FramePreprocessor, Observation

if TYPE_CHECKING:  # torch only where BatchNorm is calibrated: synthetic frames alone need NumPy (deepipc.precision)
    from .model import DeepIPC

# Nominal ZED HD720 left-camera intrinsics, for synthetic data only (real ones come from the camera's calibration).
NOMINAL_ZED_HD720 = CameraIntrinsics(fx=700.0, fy=700.0, cx=640.0, cy=360.0)


def synthetic_observation(seed: int = 0, height: int = 720, width: int = 1280,
                          intrinsics: CameraIntrinsics = NOMINAL_ZED_HD720, camera_height_m: float = 1.0,
                          use_depth: bool = True, color_order: str = "rgb") -> Observation:
    """A random but structured observation; ``use_depth=False`` gives a point cloud instead of depth."""
    rng = np.random.default_rng(seed)
    rows = np.arange(height, dtype=np.float64)[:, None]
    cols = np.arange(width, dtype=np.float64)[None, :]
    horizon = intrinsics.cy + rng.uniform(-20, 20)
    below = rows > horizon + 1

    # Depth: ground plane below the horizon, a facade at 15-25 m above it, and an obstacle box.
    ground = np.where(below, intrinsics.fy * camera_height_m / np.maximum(rows - horizon, 1e-3), np.inf)
    facade_depth = rng.uniform(15, 25)
    facade = (rows > horizon - rng.uniform(80, 160)) & ~below
    depth = np.where(facade, facade_depth, ground)
    depth = np.broadcast_to(depth, (height, width)).copy()
    box_l, box_r = sorted(rng.integers(0, width, size=2))
    box_t = int(horizon - rng.uniform(20, 80))
    box_depth = rng.uniform(3, 10)
    box_b = int(min(height - 1, horizon + intrinsics.fy * camera_height_m / box_depth))
    depth[box_t:box_b, box_l:box_r] = box_depth

    # Colours by region, plus texture.
    rgb = np.empty((height, width, 3), dtype=np.float64)
    rgb[:] = (135, 180, 235)  # sky
    rgb[np.broadcast_to(facade, (height, width))] = (110, 100, 95)
    road = below & (np.abs(cols - width / 2 + (rows - horizon) * rng.uniform(-0.5, 0.5)) < (rows - horizon) * 1.2)
    rgb[np.broadcast_to(below, (height, width))] = (150, 160, 140)  # sidewalk / terrain
    rgb[np.broadcast_to(road, (height, width))] = (90, 90, 95)
    rgb[box_t:box_b, box_l:box_r] = rng.uniform(0, 255, size=3)
    rgb += rng.normal(0, 12, size=rgb.shape) + 25 * np.sin(cols / rng.uniform(15, 40))[..., None]
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)

    # The ZED's invalid codes.
    holes = rng.random((height, width)) < 0.02
    depth[holes] = np.nan
    depth[-4:, :] = -np.inf
    depth = depth.astype(np.float32)
    if color_order == "bgr":
        rgb = rgb[..., ::-1].copy()

    route_points = np.array([[rng.uniform(-3, 3), rng.uniform(4, 12)], [rng.uniform(-8, 8), rng.uniform(12, 24)]])
    wheel_speeds = np.full(2, rng.uniform(0, 9)) + rng.normal(0, 0.3, size=2)
    if use_depth:
        return Observation(rgb=rgb, depth=depth, intrinsics=intrinsics, route_points=route_points,
                           wheel_speeds=wheel_speeds, color_order=color_order)
    cloud = depth_to_point_cloud(depth, intrinsics)
    # A real ZED cloud keeps its codes in every channel; put them back where depth was invalid.
    cloud[np.isnan(depth)] = np.nan
    cloud[np.isposinf(depth)] = np.inf
    cloud[np.isneginf(depth)] = -np.inf
    return Observation(rgb=rgb, point_cloud=cloud, route_points=route_points, wheel_speeds=wheel_speeds,
                       color_order=color_order)


def calibrate_batchnorm(model: DeepIPC, num_frames: int = 8, batch_size: int = 2, seed: int = 0) -> DeepIPC:
    """Recompute every BatchNorm's running mean/var from synthetic frames (cumulative average); weights unchanged.
    Only the BN layers run in training mode, so stochastic depth stays off. Any model of the registry
    (:mod:`deepipc.models`). Returns the model in eval mode."""
    import torch
    from torch import nn

    from .models import spec_of

    spec = spec_of(model)  # any registered model, through its own forward
    prep = FramePreprocessor(model.config)
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    saved_momentum = [bn.momentum for bn in bns]
    model.eval()
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative moving average over all calibration batches
        bn.train()
    try:
        with torch.no_grad():
            for start in range(0, num_frames, batch_size):
                batch = [prep(synthetic_observation(seed=seed + start + i))
                         for i in range(min(batch_size, num_frames - start))]
                rgb = torch.from_numpy(np.concatenate([b.rgb for b in batch])).permute(0, 3, 1, 2).float()
                pc = torch.from_numpy(np.concatenate([b.point_cloud for b in batch])).permute(0, 3, 1, 2)
                rp = torch.from_numpy(np.concatenate([b.route_points for b in batch]))
                ws = torch.from_numpy(np.concatenate([b.wheel_speeds for b in batch]))
                spec.forward(model, {"rgb": rgb, "point_cloud": pc, "route_points": rp, "wheel_speeds": ws})
    finally:
        for bn, momentum in zip(bns, saved_momentum):
            bn.momentum = momentum
        model.eval()
    return model
