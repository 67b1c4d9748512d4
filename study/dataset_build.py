"""Recordings (MCAP, live or lockstep: the same format) -> the DeepIPC sample cache (``deepipc.dataset``).

One sample per ``camera.rgbd`` frame (collection records the camera at the data set's 4 Hz; a 10 Hz live recording
is decimated to 4 Hz with ``--every``-free rule: the first frame at or after each 250 ms tick). For each frame:

- ``sim.labels`` with the same stamp (``camera_seq`` = the frame's seq) -> segmentation labels;
- the newest ``route.local`` and ``whill.state`` received up to the frame's receive time (what the inference node
  would have used) -> route points and wheel speeds;
- the first ``control.manual`` received at or after the frame (the driver's reaction to that instant; the expert
  ticks with the camera) -> steering (converted to the model's + = left convention,
  ``deepipc.control.bus_to_model_steering``) and throttle;
- ``sim.pose`` (the true pose, 50 Hz) -> waypoint targets at +1/+2/+3 s in the frame's local frame; frames whose
  +3 s lies beyond the recording are dropped.

A frame recorded full size (720x1280) is cut to the 512x1024 centre crop and strided to ``full_store`` (default
256x512, the ``paper`` input); a frame recorded already cropped (``deepipc collect --store``) is kept as is.
A recording that lacks a needed key raises :class:`deepipc.dataset.DatasetError` naming the key.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from glob import escape as glob_escape
from pathlib import Path
from typing import Iterable

import numpy as np

from deepipc.config import CROP_HW
from deepipc.control import bus_to_model_steering
from deepipc.dataset import DatasetError, CachedRun, waypoint_targets, write_cache, HORIZONS_S, SAMPLE_HZ
from units import NS
from vehicle.whill import SPEED_SETTING_MPS, WHEEL_RADIUS_M

NEEDED = ("camera.rgbd", "sim.labels", "route.local", "whill.state", "control.manual", "sim.pose")
EXTRACT_VERSION = 3  # part of the cache folder name: a new extraction rule re-extracts


def _name_of(ch) -> str | None:
    name = ch.metadata.get("name")
    if name:
        return name
    from bus.mcap_io import match_key

    spec, _, _ = match_key(ch.topic)
    return spec.name if spec is not None else None


def _throttle_scale(arrays: dict, speed_setting_mps: float) -> float:
    """Factor that turns this recording's throttle into "fraction of the speed setting".

    The mock WHILL's throttle contract changed while this project was being built (throttle 1 = 1.7 m/s, the
    hardware's top speed, before; = the 1.25 m/s speed setting now). A recording does not say which one it was
    made with, but its steady driving does: speed / throttle while cruising. A recording whose ratio is off the
    current contract by more than 8 % gets its throttle rescaled (and says so in its cache's meta.json)."""
    th = arrays["throttle"].astype(np.float64)
    v = arrays["wheels"].astype(np.float64).mean(axis=1) * WHEEL_RADIUS_M
    cruise = (th > 0.3) & (v > 0.5)
    if cruise.sum() < 20:
        return 1.0
    k = float(np.median(v[cruise] / th[cruise]))  # m/s per unit throttle
    ratio = k / speed_setting_mps
    return round(ratio, 4) if abs(ratio - 1.0) > 0.08 else 1.0


def extract(path: str | Path, *, full_store: tuple[int, int] = (256, 512), sample_hz: float = SAMPLE_HZ,
            speed_setting_mps: float = SPEED_SETTING_MPS) -> tuple[dict, dict]:
    """(arrays, meta) of the samples of one recording."""
    from bus.codec import decode
    from bus.mcap_io import ReadResult, iter_file, metadata_dict

    path = Path(path)
    res = ReadResult()
    frames = []  # (log_ns, stamp_ns, seq, rgb, depth, fields)
    labels: dict[int, np.ndarray] = {}
    route_t, route_v, route_ok = [], [], []
    whill_t, whill_v = [], []
    man_t, man_v = [], []
    pose_t, pose_v = [], []
    seen: set[str] = set()
    last_frame_tick = None
    period_ns = int(NS / sample_hz)
    window = None
    for rec in iter_file(path, res):
        name = _name_of(rec.channel)
        if name not in NEEDED:
            continue
        seen.add(name)
        msg = decode(*rec.sample())
        t = rec.log_time
        if name == "camera.rgbd":
            tick = msg.stamp_ns // period_ns
            if last_frame_tick is not None and tick == last_frame_tick:
                continue  # a faster camera: keep the first frame of each 4 Hz tick
            last_frame_tick = tick
            rgb, depth = msg["rgb"], msg["depth"]
            f = dict(msg.fields)
            h, w = rgb.shape[:2]
            if (h, w) != (f["height"], f["width"]):
                raise DatasetError(f"{path}: camera frame {h}x{w} but header says {f['height']}x{f['width']}")
            if h > CROP_HW[0]:  # a full frame: crop + stride like the model's preprocessing
                s = CROP_HW[0] // full_store[0]
                top, left = (h - CROP_HW[0]) // 2, (w - CROP_HW[1]) // 2
                window = (slice(top, top + CROP_HW[0], s), slice(left, left + CROP_HW[1], s))
                rgb, depth = rgb[window], depth[window]
                f.update(fx=f["fx"] / s, fy=f["fy"] / s, cx=(f["cx"] - left) / s, cy=(f["cy"] - top) / s,
                         height=rgb.shape[0], width=rgb.shape[1])
            frames.append((t, msg.stamp_ns, msg.seq, np.ascontiguousarray(rgb),
                           np.ascontiguousarray(depth).astype(np.float16), f))
        elif name == "sim.labels":
            lab = msg["labels"]
            if lab.shape[0] > CROP_HW[0] and window is not None:
                lab = lab[window]
            labels[msg.stamp_ns] = np.ascontiguousarray(lab)
        elif name == "route.local":
            route_t.append(t)
            route_v.append((msg["rp1"], msg["rp2"]))
            # Before its first usable GNSS fix and heading the localization node publishes placeholder zeros marked
            # invalid; the inference node does not drive on them, so no sample may be made of them.
            route_ok.append(bool(msg.valid))
        elif name == "whill.state":
            whill_t.append(t)
            whill_v.append((msg["left_radps"], msg["right_radps"]))
        elif name == "control.manual":
            man_t.append(t)
            man_v.append((msg["steering"], msg["throttle"]))
        elif name == "sim.pose":
            pose_t.append(msg.stamp_ns)
            pose_v.append((msg["x_m"], msg["y_m"], msg["yaw_rad"]))
    missing = [k for k in NEEDED if k not in seen]
    if missing:
        hint = ""
        if "sim.labels" in missing:
            hint += " (segmentation labels: a real recording needs pseudo-labels first)"
        if "sim.pose" in missing:
            hint += " (waypoint targets come from the true pose: only simulated recordings carry it)"
        raise DatasetError(f"{path}: recording lacks key(s) {', '.join(missing)}{hint}")
    collect_meta = metadata_dict(res.metadata, "deepipc.collect") or {}
    route_t, whill_t, man_t = np.array(route_t), np.array(whill_t), np.array(man_t)
    pose_ts = np.array(pose_t, dtype=np.float64) / NS
    poses = np.array(pose_v, dtype=np.float64)
    out = {k: [] for k in ("rgb", "depth", "labels", "route", "wheels", "waypoints", "steering", "throttle",
                           "stamp_ns", "pose")}
    dropped = {"no_labels": 0, "no_route": 0, "invalid_route": 0, "no_wheels": 0, "no_command": 0, "no_future": 0}
    fields0 = None
    for (t, stamp, seq, rgb, depth, f) in frames:
        lab = labels.get(stamp)
        if lab is None or lab.shape != rgb.shape[:2]:
            dropped["no_labels"] += 1
            continue
        i_r = np.searchsorted(route_t, t, side="right") - 1
        i_w = np.searchsorted(whill_t, t, side="right") - 1
        i_m = np.searchsorted(man_t, t, side="left")
        if i_r < 0:
            dropped["no_route"] += 1
            continue
        if not route_ok[i_r]:
            dropped["invalid_route"] += 1
            continue
        if i_w < 0:
            dropped["no_wheels"] += 1
            continue
        if i_m >= len(man_t) or man_t[i_m] - t > NS // 5:
            i_m = np.searchsorted(man_t, t, side="right") - 1
            if i_m < 0:
                dropped["no_command"] += 1
                continue
        wp = waypoint_targets(pose_ts, poses, stamp / NS)
        if wp is None:
            dropped["no_future"] += 1
            continue
        fields0 = fields0 or f
        out["rgb"].append(rgb)
        out["depth"].append(depth)
        out["labels"].append(lab)
        out["route"].append(np.asarray(route_v[i_r], dtype=np.float32))
        out["wheels"].append(np.asarray(whill_v[i_w], dtype=np.float32))
        out["waypoints"].append(wp.astype(np.float32))
        st, th = man_v[i_m]
        out["steering"].append(np.float32(bus_to_model_steering(st)))
        out["throttle"].append(np.float32(th))
        out["stamp_ns"].append(np.int64(stamp))
        from deepipc.dataset import interpolate_pose

        out["pose"].append(interpolate_pose(pose_ts, poses, stamp / NS).astype(np.float64))
    if not out["rgb"]:
        raise DatasetError(f"{path}: no usable samples ({len(frames)} frames; dropped {dropped})")
    arrays = {k: np.stack(v) for k, v in out.items()}
    throttle_scale = _throttle_scale(arrays, speed_setting_mps)
    if throttle_scale != 1.0:
        arrays["throttle"] = np.clip(arrays["throttle"] * throttle_scale, 0.0, 1.0).astype(np.float32)
    meta = {
        "name": path.stem, "source": str(path), "route": collect_meta.get("route", path.stem),
        "condition": collect_meta.get("condition", "unknown"), "split": collect_meta.get("split", "unknown"),
        "run_seed": collect_meta.get("run_seed"), "world_seed": collect_meta.get("world_seed"),
        "world_hash": collect_meta.get("world_hash"),
        "completed": collect_meta.get("completed"),
        "height": int(arrays["rgb"].shape[1]), "width": int(arrays["rgb"].shape[2]),
        "crop_height": CROP_HW[0], "crop_width": CROP_HW[1],
        "intrinsics": {k: float(fields0[k]) for k in ("fx", "fy", "cx", "cy")},
        "color_order": fields0["color_order"], "frames": len(frames), "dropped": dropped,
        "horizons_s": list(HORIZONS_S), "steering_convention": "+ = left (recorded control.manual negated)",
        "recording_truncated": res.truncated,
        "throttle_scale": throttle_scale,
        "throttle_convention": f"fraction of the {speed_setting_mps:g} m/s speed setting",
    }
    return arrays, meta


def cache_folder(cache_root: Path, recording: Path) -> Path:
    st = recording.stat()
    h = hashlib.sha1(f"{recording.resolve()}|{st.st_size}|{int(st.st_mtime)}|v{EXTRACT_VERSION}".encode()).hexdigest()[:8]
    return cache_root / f"{recording.stem}-{h}"


def stale_caches(cache_root: Path, recording: Path, keep: Path) -> list[Path]:
    """The other cache folders of this same recording: made from an older version of the file or by an older
    extraction rule (``EXTRACT_VERSION``), so nothing reads them any more. Only folders whose ``meta.json`` names this
    recording as its source count (a recording of the same name elsewhere keeps its cache)."""
    out = []
    target = recording.resolve()
    for folder in cache_root.glob(f"{glob_escape(recording.stem)}-*"):
        suffix = folder.name[len(recording.stem) + 1:]
        if folder == keep or len(suffix) != 8 or any(c not in "0123456789abcdef" for c in suffix):
            continue
        try:
            source = json.loads((folder / "meta.json").read_text()).get("source")
        except (OSError, ValueError):
            continue  # not a finished cache (or not ours): leave it alone
        if source and Path(source).resolve() == target:
            out.append(folder)
    return out


def build_cache(recordings: Iterable[str | Path], cache_root: str | Path, *, full_store=(256, 512),
                log=print) -> list[CachedRun]:
    """Extract every recording not yet cached (a changed file gets a new folder); returns the cached runs. Once a
    recording's new cache is written, its stale ones are deleted: a full data set's cache is ~23 GB, and a new
    extraction rule would otherwise double it on disk."""
    cache_root = Path(cache_root)
    runs = []
    paths = []
    for r in recordings:
        r = Path(r)
        paths.extend(sorted(r.rglob("*.mcap")) if r.is_dir() else [r])
    if not paths:
        raise DatasetError(f"no .mcap recordings found in {', '.join(map(str, recordings))}")
    for p in paths:
        folder = cache_folder(cache_root, p)
        if not (folder / "meta.json").is_file():
            t0 = time.perf_counter()
            arrays, meta = extract(p, full_store=full_store)
            write_cache(folder, arrays, meta)
            log(f"cached {p.name}: {meta['frames']} frames -> {len(arrays['rgb'])} samples "
                f"(dropped {json.dumps(meta['dropped'])}) in {time.perf_counter() - t0:.0f} s -> {folder}")
            for old in stale_caches(cache_root, p, folder):
                shutil.rmtree(old, ignore_errors=True)
                log(f"removed the stale cache {old}")
        runs.append(CachedRun.open(folder))
    return runs
