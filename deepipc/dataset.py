"""The DeepIPC data set: 4 Hz samples on disk (a cache of numpy arrays) and a torch ``Dataset`` over them.

A sample is what the inference node sees at one camera frame plus its labels:

- ``rgb`` (3, H, W) float 0..255 in the config's channel order, ``point_cloud`` (3, H, W) float32 metres (X right,
  Y down, Z forward; the ZED invalid-depth codes still in place, the model's BEV projection handles them), both the
  model's centre crop + nearest resize of the camera frame, exactly as :class:`deepipc.observation.FramePreprocessor`
  makes them (same pixels; the point cloud is back-projected with the intrinsics of the kept pixel grid);
- ``seg`` (H, W) int64 class indices on the same pixels;
- ``route_points`` (2, 2): the two local route points the localization node had published at that time;
- ``wheel_speeds`` (2,): left, right wheel angular speed (rad/s) at that time;
- ``waypoints`` (3, 2): the vehicle's own positions 1, 2 and 3 s later, in the frame of the current pose
  (x right, y forward, metres): :func:`waypoint_targets`;
- ``steering`` (positive = **left**, the convention of :mod:`deepipc.control`) and ``throttle`` in [0, 1]: the
  driver's command at that time. Recordings carry ``control.manual`` in the WHILL convention (positive = right),
  so the extraction converts it (``deepipc.control.bus_to_model_steering``).

The cache (written by ``study.dataset_build`` from MCAP recordings) is one folder per recording holding ``.npy``
files (memory-mapped when read, so a second epoch decodes nothing): ``rgb`` (N, h, w, 3) uint8 (BGR or RGB as
``meta.json`` says), ``depth`` (N, h, w) float16 metres, ``labels`` (N, h, w) uint8, ``route`` (N, 2, 2),
``wheels`` (N, 2), ``waypoints`` (N, 3, 2), ``steering`` (N,), ``throttle`` (N,), ``stamp_ns`` (N,) and ``pose``
(N, 3), with ``meta.json`` (route, condition, split, run seed, the stored grid's intrinsics, the crop). The stored
grid is the model's 512x1024 centre crop strided by an integer factor; a config whose input is a coarser stride of
it (``lite`` 128x256 from a 128x256 or 256x512 cache, ``tiny`` 64x128) takes every k-th pixel.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .config import DeepIPCConfig
from .geometry import CameraIntrinsics, depth_to_point_cloud
from units import NS

HORIZONS_S = (1.0, 2.0, 3.0)
SAMPLE_HZ = 4.0
CACHE_FORMAT = "deepipc-samples"
CACHE_VERSION = 1
ARRAYS = ("rgb", "depth", "labels", "route", "wheels", "waypoints", "steering", "throttle", "stamp_ns", "pose")


# -- targets -----------------------------------------------------------------------------------------------------
def world_to_local(dx, dy, yaw: float) -> np.ndarray:
    """World offsets (east, north, metres) -> the vehicle frame of heading ``yaw`` (counter-clockwise from east):
    x right, y forward."""
    dx = np.asarray(dx, dtype=np.float64)
    dy = np.asarray(dy, dtype=np.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([dx * s - dy * c, dx * c + dy * s], axis=-1)


def interpolate_pose(times_s: np.ndarray, poses: np.ndarray, t: float) -> np.ndarray:
    """(x, y, yaw) at time ``t`` by linear interpolation (yaw unwrapped). ``poses`` (N, 3) sorted by time."""
    yaw = np.unwrap(poses[:, 2])
    return np.array([np.interp(t, times_s, poses[:, 0]), np.interp(t, times_s, poses[:, 1]),
                     np.interp(t, times_s, yaw)])


def waypoint_targets(times_s: Sequence[float], poses: np.ndarray, t: float,
                     horizons_s: Sequence[float] = HORIZONS_S) -> np.ndarray | None:
    """The vehicle's own positions ``horizons_s`` after ``t`` in the local frame of its pose at ``t``
    ((len(horizons), 2), x right, y forward), or None when the trajectory does not reach ``t + max(horizons)``
    (or start by ``t``)."""
    times_s = np.asarray(times_s, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    if len(times_s) < 2 or t < times_s[0] or t + max(horizons_s) > times_s[-1] + 1e-9:
        return None
    x0, y0, yaw0 = interpolate_pose(times_s, poses, t)
    out = np.empty((len(horizons_s), 2))
    for i, h in enumerate(horizons_s):
        x, y, _ = interpolate_pose(times_s, poses, t + h)
        out[i] = world_to_local(x - x0, y - y0, yaw0)
    return out


# -- the cache ---------------------------------------------------------------------------------------------------
# What counts as a manoeuvre sample (DrivingDataset.manoeuvre_mask): |steering| above this, or this far (m) beside
# the route's line while the route runs straight ahead.
MANOEUVRE_STEERING = 0.15
MANOEUVRE_OFFSET_M = (0.3, 3.0)
# What counts as a start sample (DrivingDataset.start_mask): this many seconds from the recording's first sample.
START_S = 5.0
# What counts as a stop sample (DrivingDataset.stop_mask): after the start, the expert's plan reaches less than this
# fraction of the recording's median plan length (it brakes for, or stands before, a person crossing, a cyclist, a
# car pulling out), while the route goes on at least STOP_ROUTE_M ahead; and STOP_MARGIN_S either side of such a
# sample (the braking's onset, the pulling away after it).
STOP_FRACTION = 0.5
STOP_ROUTE_M = 4.0
STOP_MARGIN_S = 1.0


@dataclass(frozen=True)
class StopSets:
    """:meth:`DrivingDataset.stop_sets`: bool per sample (index order) and each sample's threshold."""
    stopped: np.ndarray  # the expert's plan under the threshold, mid-drive, the route going on
    near: np.ndarray  # ``stopped`` dilated by the margin: the stop with its slowing and pulling away (stop_mask)
    going: np.ndarray  # the expert drives on: after the start, the route going on, no stop within the margin
    threshold_m: np.ndarray  # the plan length under which a plan counts as a stop (fraction of the run's cruise)


class DatasetError(ValueError):
    """A recording or cache cannot be used; the message says why."""


def write_cache(folder: str | Path, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Write one recording's samples (see the module docstring for the arrays); atomically (a ``.part`` folder
    renamed at the end), so an interrupted build never leaves a half cache under the final name."""
    folder = Path(folder)
    missing = [k for k in ARRAYS if k not in arrays]
    if missing:
        raise DatasetError(f"cache arrays missing: {missing}")
    n = len(arrays["rgb"])
    bad = [k for k in ARRAYS if len(arrays[k]) != n]
    if bad:
        raise DatasetError(f"cache arrays {bad} do not have {n} samples")
    tmp = folder.with_name(folder.name + ".part")
    tmp.mkdir(parents=True, exist_ok=True)
    for k in ARRAYS:
        np.save(tmp / f"{k}.npy", np.ascontiguousarray(arrays[k]))
    (tmp / "meta.json").write_text(json.dumps({"format": CACHE_FORMAT, "version": CACHE_VERSION, "samples": n,
                                               **meta}, indent=1, default=str))
    if folder.exists():
        import shutil

        shutil.rmtree(folder)
    tmp.rename(folder)
    return folder


@dataclass
class CachedRun:
    folder: Path
    meta: dict
    arrays: dict[str, np.ndarray]  # memory-mapped

    @property
    def samples(self) -> int:
        return int(self.meta["samples"])

    @classmethod
    def open(cls, folder: str | Path) -> "CachedRun":
        folder = Path(folder)
        mf = folder / "meta.json"
        if not mf.is_file():
            raise DatasetError(f"{folder} is not a sample cache (no meta.json)")
        meta = json.loads(mf.read_text())
        if meta.get("format") != CACHE_FORMAT or meta.get("version") != CACHE_VERSION:
            raise DatasetError(f"{folder}: cache format {meta.get('format')!r} v{meta.get('version')!r}, "
                               f"expected {CACHE_FORMAT!r} v{CACHE_VERSION}")
        arrays = {}
        for k in ARRAYS:
            p = folder / f"{k}.npy"
            if not p.is_file():
                raise DatasetError(f"{folder}: cache lacks {p.name}")
            arrays[k] = np.load(p, mmap_mode="r")
        return cls(folder, meta, arrays)


def find_caches(roots: Iterable[str | Path]) -> list[Path]:
    out = []
    for root in roots:
        root = Path(root)
        if (root / "meta.json").is_file():
            out.append(root)
        else:
            out.extend(sorted(p.parent for p in root.rglob("meta.json") if not p.parent.name.endswith(".part")))
    return out


def stride_for(meta: dict, config: DeepIPCConfig) -> int:
    """How many stored pixels per input pixel (the stored grid must be a finer stride of the same crop)."""
    h, w = int(meta["height"]), int(meta["width"])
    crop = (int(meta["crop_height"]), int(meta["crop_width"]))
    if crop != (config.crop_height, config.crop_width):
        raise DatasetError(f"cache {meta.get('name')} holds a {crop[0]}x{crop[1]} crop; config {config.name!r} "
                           f"uses {config.crop_height}x{config.crop_width}")
    if h % config.input_height or w % config.input_width or h // config.input_height != w // config.input_width:
        raise DatasetError(f"cache {meta.get('name')} stores {h}x{w}: config {config.name!r} needs "
                           f"{config.input_height}x{config.input_width}, not an integer stride of it")
    return h // config.input_height


class DrivingDataset:
    """A torch-style map dataset over cached runs for one config (``len`` / ``[i]`` -> dict of tensors)."""

    def __init__(self, runs: Sequence[CachedRun], config: DeepIPCConfig, every: int = 1):
        import torch  # noqa: F401  (fail early if torch is missing)

        self.runs = list(runs)
        self.config = config
        self.index: list[tuple[int, int]] = []
        self.strides = []
        self.intrinsics = []
        for ri, r in enumerate(self.runs):
            s = stride_for(r.meta, config)
            self.strides.append(s)
            k = r.meta["intrinsics"]
            self.intrinsics.append(CameraIntrinsics(k["fx"] / s, k["fy"] / s, k["cx"] / s, k["cy"] / s))
            self.index.extend((ri, j) for j in range(0, r.samples, max(1, int(every))))

    def __len__(self) -> int:
        return len(self.index)

    def describe(self) -> str:
        routes = sorted({(r.meta["route"], r.meta["condition"], r.meta["run_seed"]) for r in self.runs})
        return f"{len(self)} samples from {len(self.runs)} runs ({', '.join(f'{a}/{b}/r{c}' for a, b, c in routes)})"

    def manoeuvre_mask(self, steering_min: float = MANOEUVRE_STEERING,
                       offset_m: tuple[float, float] = MANOEUVRE_OFFSET_M, straight_deg: float = 15.0) -> np.ndarray:
        """Which samples show a manoeuvre rather than cruising (bool per sample, in index order): the expert steers
        by more than ``steering_min`` (turns, swerves), or the route runs straight ahead while the vehicle is
        ``offset_m`` to one side of the route's line (going round a parked car or a person). On the paper-like
        drives of the simulated town about 1 sample in 4 is one; the rest is driving straight down a lane, which a
        uniform sampler mostly shows the model (see ``TrainOptions.manoeuvre_oversample``). Reads only the small
        per-sample arrays (route points, steering), not the images."""
        idx = np.asarray(self.index, dtype=np.int64).reshape(-1, 2)  # (run, sample in run) per dataset sample
        out = np.zeros(len(idx), dtype=bool)
        for ri, run in enumerate(self.runs):
            sel = idx[:, 0] == ri
            js = idx[sel, 1]
            st = np.abs(np.asarray(run.arrays["steering"])[js].astype(np.float64))
            rp = np.asarray(run.arrays["route"])[js].astype(np.float64)  # (n, 2, 2): route points, x right, y fwd
            p1, d = rp[:, 0], rp[:, 1] - rp[:, 0]
            length = np.linalg.norm(d, axis=1)
            d = d / np.maximum(length, 1e-9)[:, None]
            lateral = np.abs(p1[:, 0] * d[:, 1] - p1[:, 1] * d[:, 0])  # the vehicle's distance from the route line
            straight = (np.abs(np.degrees(np.arctan2(d[:, 0], d[:, 1]))) < straight_deg) & (length > 5.0)
            out[sel] = (st > steering_min) | (straight & (lateral > offset_m[0]) & (lateral < offset_m[1]))
        return out

    def start_mask(self, start_s: float = START_S) -> np.ndarray:
        """Which samples lie in the first ``start_s`` seconds of their recording (bool per sample, in index order).
        Every recording starts at standstill; the obstacle sections (``deepipc collect --starts obstacles``) start
        right behind a parked car or a person, as some test drives do and as every drive does again after a
        safety-driver intervention. The model must steer round at once there, from a few frames of each drive
        only (see ``TrainOptions.start_oversample``)."""
        if start_s <= 0:
            raise ValueError(f"start_s must be > 0, got {start_s}")
        idx = np.asarray(self.index, dtype=np.int64).reshape(-1, 2)
        out = np.zeros(len(idx), dtype=bool)
        for ri, run in enumerate(self.runs):
            sel = idx[:, 0] == ri
            stamps = np.asarray(run.arrays["stamp_ns"]).astype(np.int64)
            if len(stamps) == 0:
                continue
            out[sel] = (stamps[idx[sel, 1]] - stamps.min()) < int(start_s * NS)
        return out

    def stop_mask(self, fraction: float = STOP_FRACTION, margin_s: float = STOP_MARGIN_S,
                  after_s: float = START_S, route_m: float = STOP_ROUTE_M) -> np.ndarray:
        """Which samples show the expert slowing for, standing before or pulling away from something that is not
        in its plan's way at the drive's start (bool per sample, in index order): later than ``after_s`` into the
        recording, the last waypoint is nearer than ``fraction`` of the recording's median last-waypoint distance
        (its cruise) while the farther route point is more than ``route_m`` away (the route goes on: not the
        goal), together with every sample within ``margin_s`` of one. Among moving agents these are the stops for
        a person stepping out, a few seconds in a drive of minutes (about 2 % of its samples); the model has to
        learn from them that a person in the lane means stop (see ``TrainOptions.stop_oversample``). Reads only
        the small per-sample arrays."""
        return self.stop_sets(fraction, margin_s, after_s, route_m).near

    def stop_sets(self, fraction: float = STOP_FRACTION, margin_s: float = STOP_MARGIN_S,
                  after_s: float = START_S, route_m: float = STOP_ROUTE_M) -> "StopSets":
        """The samples of :meth:`stop_mask` split the way the offline test judges a model's stops (per sample, in
        index order): ``stopped``, where the expert's own plan is under the threshold (the mask before dilating by
        ``margin_s``); ``going``, where the expert drives on: after the start, the route going on, and not within
        ``margin_s`` of a stop; and each sample's threshold in metres (``fraction`` of its recording's cruise), so a
        model's plan is held to the expert's own rule."""
        if not 0 < fraction < 1:
            raise ValueError(f"fraction must be in (0, 1), got {fraction}")
        if not margin_s >= 0:
            raise ValueError(f"margin_s must be >= 0, got {margin_s}")
        idx = np.asarray(self.index, dtype=np.int64).reshape(-1, 2)
        sets = StopSets(np.zeros(len(idx), bool), np.zeros(len(idx), bool), np.zeros(len(idx), bool),
                        np.zeros(len(idx), np.float64))
        for ri, run in enumerate(self.runs):
            stamps = np.asarray(run.arrays["stamp_ns"]).astype(np.int64)
            if len(stamps) == 0:
                continue
            reach = np.linalg.norm(np.asarray(run.arrays["waypoints"], dtype=np.float64)[:, -1], axis=1)
            route = np.linalg.norm(np.asarray(run.arrays["route"], dtype=np.float64)[:, -1], axis=1)
            t = stamps - stamps.min()
            threshold = fraction * np.median(reach)
            eligible = (t > int(after_s * NS)) & (route > route_m)
            slow = eligible & (reach < threshold)
            # dilate by margin_s on the run's own clock (every sample of the run, before striding by ``every``)
            ts = np.sort(t[slow])
            near = np.zeros(len(t), dtype=bool)
            if len(ts):
                lo = np.searchsorted(ts, t - int(margin_s * NS), side="left")
                hi = np.searchsorted(ts, t + int(margin_s * NS), side="right")
                near = hi > lo
            sel = idx[:, 0] == ri
            j = idx[sel, 1]
            sets.stopped[sel], sets.near[sel] = slow[j], near[j]
            sets.going[sel] = eligible[j] & ~near[j]
            sets.threshold_m[sel] = threshold
        return sets

    def __getitem__(self, i: int) -> dict:
        import torch

        ri, j = self.index[i]
        r = self.runs[ri]
        s = self.strides[ri]
        a = r.arrays
        rgb = np.asarray(a["rgb"][j, ::s, ::s])
        if r.meta.get("color_order", "bgr") != self.config.input_channel_order:
            rgb = rgb[..., ::-1]
        depth = np.asarray(a["depth"][j, ::s, ::s], dtype=np.float32)
        pc = depth_to_point_cloud(depth, self.intrinsics[ri])
        labels = np.asarray(a["labels"][j, ::s, ::s])
        return {
            "rgb": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float(),
            "point_cloud": torch.from_numpy(np.ascontiguousarray(pc.transpose(2, 0, 1))),
            "seg": torch.from_numpy(labels.astype(np.int64)),
            "route_points": torch.tensor(np.asarray(a["route"][j], dtype=np.float32)),
            "wheel_speeds": torch.tensor(np.asarray(a["wheels"][j], dtype=np.float32)),
            "waypoints": torch.tensor(np.asarray(a["waypoints"][j], dtype=np.float32)),
            "steering": torch.tensor(float(a["steering"][j]), dtype=torch.float32),
            "throttle": torch.tensor(float(a["throttle"][j]), dtype=torch.float32),
            "run": ri,
        }


def open_runs(roots: Iterable[str | Path]) -> list[CachedRun]:
    return [CachedRun.open(p) for p in find_caches(roots)]


def split_runs(runs: Sequence[CachedRun], *, split: str | None = None, routes: Sequence[str] | None = None,
               conditions: Sequence[str] | None = None, exclude_routes: Sequence[str] = ()) -> list[CachedRun]:
    out = []
    for r in runs:
        m = r.meta
        if split is not None and m.get("split") != split:
            continue
        if routes is not None and m.get("route") not in routes:
            continue
        if m.get("route") in exclude_routes:
            continue
        if conditions is not None and m.get("condition") not in conditions:
            continue
        out.append(r)
    return out


def cache_bytes(runs: Sequence[CachedRun]) -> int:
    return sum(sum(f.stat().st_size for f in r.folder.iterdir()) for r in runs)
