"""Lighting conditions of the simulated world: noon and evening, as the paper recorded, and per-run variation.

A condition fixes the sun (which side of a building is lit, where shadows fall on the ground) and how the camera
sees the scene: exposure, white balance, contrast, sensor noise, vignetting, how clouded the sky is. The evening
is darker, warmer, flatter and noisier than noon, with long soft shadows from a low sun. A ``run_seed`` varies
exposure, white balance and clouds a little, as one day's light differs from another's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

CONDITIONS = ("noon", "evening")


@dataclass(frozen=True)
class Lighting:
    name: str
    sun_bearing_deg: float  # where the sun is, clockwise from north
    sun_elevation_deg: float
    sun_bgr: tuple[float, float, float]  # colour of direct light (multiplier)
    ambient: float  # light on a face that the sun does not reach
    diffuse: float  # extra light on a face turned to the sun
    shadow_strength: float  # how much a cast shadow darkens the ground (0..1)
    exposure: float  # overall gain of the camera
    white_balance_bgr: tuple[float, float, float]
    contrast: float  # 1 = as rendered; < 1 flattens toward mid grey
    noise_sigma: float  # 8-bit levels of sensor noise
    vignetting: float  # relative darkening at the image corners
    zenith_bgr: tuple[int, int, int]
    horizon_bgr: tuple[int, int, int]
    cloud_bgr: tuple[int, int, int]
    cloudiness: float  # 0 clear .. 1 overcast
    depth_noise_px: float  # stereo matching error (disparity, pixels) of the depth camera
    depth_dropout: float  # fraction of low-texture pixels where the depth camera gives up (NaN)

    @property
    def sun_dir(self) -> np.ndarray:
        """Unit vector toward the sun, horizontal part in the world frame (x east, y north)."""
        b = math.radians(self.sun_bearing_deg)
        return np.array([math.sin(b), math.cos(b)])

    def face_shade(self, nx: np.ndarray, ny: np.ndarray) -> np.ndarray:
        """Brightness (BGR multipliers, (N, 3)) of vertical faces with horizontal unit normals (nx, ny)."""
        s = self.sun_dir
        lambert = np.clip(nx * s[0] + ny * s[1], 0.0, None) * math.cos(math.radians(self.sun_elevation_deg))
        sun = np.asarray(self.sun_bgr, np.float64)
        return self.ambient + self.diffuse * lambert[:, None] * sun[None, :]


NOON = Lighting(
    name="noon", sun_bearing_deg=165.0, sun_elevation_deg=58.0, sun_bgr=(1.0, 1.0, 1.0), ambient=0.62,
    diffuse=0.75, shadow_strength=0.42, exposure=1.0, white_balance_bgr=(1.0, 1.0, 1.0), contrast=1.0,
    noise_sigma=2.0, vignetting=0.12, zenith_bgr=(205, 150, 95), horizon_bgr=(235, 215, 190),
    cloud_bgr=(245, 245, 245), cloudiness=0.35, depth_noise_px=0.12, depth_dropout=0.002)

EVENING = Lighting(
    name="evening", sun_bearing_deg=255.0, sun_elevation_deg=7.0, sun_bgr=(0.55, 0.85, 1.25), ambient=0.55,
    diffuse=0.55, shadow_strength=0.22, exposure=0.5, white_balance_bgr=(0.86, 0.95, 1.12), contrast=0.72,
    noise_sigma=7.0, vignetting=0.3, zenith_bgr=(130, 90, 70), horizon_bgr=(120, 165, 225),
    cloud_bgr=(150, 160, 190), cloudiness=0.5, depth_noise_px=0.22, depth_dropout=0.02)

BY_NAME = {"noon": NOON, "evening": EVENING}


def lighting(condition: str, run_seed: int | None = None) -> Lighting:
    """The lighting of a condition; with a ``run_seed``, that run's exposure, white balance and clouds."""
    try:
        base = BY_NAME[condition]
    except KeyError:
        raise ValueError(f"unknown condition {condition!r}; known: {', '.join(CONDITIONS)}") from None
    if run_seed is None:
        return base
    rng = np.random.default_rng(np.random.SeedSequence([run_seed, 0x11647]))
    wb = tuple(float(c * rng.uniform(0.96, 1.04)) for c in base.white_balance_bgr)
    return replace(base, exposure=base.exposure * float(rng.uniform(0.9, 1.1)), white_balance_bgr=wb,
                   cloudiness=float(np.clip(base.cloudiness + rng.uniform(-0.25, 0.35), 0.0, 1.0)))
