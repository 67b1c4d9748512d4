"""INT8 perception for the OpenVINO backend: NNCF post-training quantization calibrated on recorded training frames.

Only the perception graph is quantized (the encoders and the U-Net hold all the FLOPs); the driving graph stays
fp32, as it does under bf16 (it is tiny and its GRU is what the waypoints are most sensitive to). Calibration
frames come from data-set caches (``deepipc train --cache``, built from the recordings by
``study.dataset_build``) of the ``trainval`` split only: calibrating on test drives would tune the quantization
ranges on the frames the model is judged on. A cache of another split is refused, and so is asking for int8
without calibration data (:class:`CalibrationMissingError`).

Both the calibration set and the quantized graph are cached inside the export directory (whose name already keys
the checkpoint's weights, the export version and torch), under ``int8/<key>/``, where the key hashes the
calibration caches (folder name and ``meta.json``), the sample count, the NNCF and OpenVINO versions and
:data:`INT8_VERSION`. The folder is assembled under a temporary name and renamed into place, with the size and
SHA-256 of each file recorded, so a second load reads the quantized graph back and never quantizes again, and a
cut-short entry is found and rebuilt. Nothing here needs torch: the frames are read from the memory-mapped caches
with NumPy, as :class:`deepipc.dataset.DrivingDataset` reads them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Iterable

import numpy as np

from .bev_cells import bev_cell_index
from .config import DeepIPCConfig
from .dataset import CachedRun, DatasetError, open_runs, stride_for
from .geometry import CameraIntrinsics, depth_to_point_cloud
from .runtime import CacheEntryError, ExportedGraphs, file_sha256

log = logging.getLogger(__name__)
# Bump when the calibration sampling or the quantization settings change; part of every int8 cache key.
INT8_VERSION = "deepipc-int8-1"
CALIBRATION_SAMPLES = 300
CALIBRATION_SPLIT = "trainval"
INT8_FILES = ("perception.xml", "perception.bin", "calibration.npz")


class CalibrationMissingError(ValueError):
    """int8 was asked for without calibration data, or the data given holds no usable training frames."""


@dataclass(frozen=True)
class QuantizedPerception:
    directory: Path
    graph: Path  # perception.xml (its weights in perception.bin beside it)
    calibration: Path  # calibration.npz: the network inputs NNCF saw (rgb, bev_cells)
    built: bool  # False when it was read back from the cache


def calibration_runs(roots: Iterable[str | os.PathLike]) -> list[CachedRun]:
    """The data-set caches of the training split under ``roots``; refuses none or other splits by name."""
    roots = [Path(r) for r in roots]
    missing = [str(r) for r in roots if not r.exists()]
    if missing:
        raise CalibrationMissingError(f"calibration data {', '.join(missing)} does not exist")
    try:
        runs = open_runs(roots)
    except DatasetError as e:
        raise CalibrationMissingError(f"calibration data: {e}") from e
    if not runs:
        raise CalibrationMissingError(f"no data-set cache (meta.json) under {', '.join(map(str, roots))}: build one "
                                      f"from training recordings with deepipc train --cache")
    other = [f"{r.folder.name} ({r.meta.get('split')!r})" for r in runs if r.meta.get("split") != CALIBRATION_SPLIT]
    if other:
        raise CalibrationMissingError(f"calibration must use {CALIBRATION_SPLIT!r} recordings only, not "
                                      f"{', '.join(other)}")
    if sum(r.samples for r in runs) == 0:
        raise CalibrationMissingError(f"the calibration caches under {', '.join(map(str, roots))} hold no samples")
    return runs


def calibration_frames(runs: list[CachedRun], config: DeepIPCConfig, count: int) -> dict[str, np.ndarray]:
    """``count`` perception-graph inputs spread evenly over all samples of ``runs`` (fewer if there are fewer):
    rgb (N, H, W, 3) uint8 and bev_cells (N, H, W) int32, as the inference path computes them."""
    if count < 1:
        raise ValueError(f"calibration sample count must be >= 1, got {count}")
    index = [(ri, j) for ri, r in enumerate(runs) for j in range(r.samples)]
    picks = np.unique(np.linspace(0, len(index) - 1, min(count, len(index))).astype(int))
    rgbs, cells = [], []
    for k in picks:
        ri, j = index[int(k)]
        r = runs[ri]
        s = stride_for(r.meta, config)
        a = r.arrays
        rgb = np.asarray(a["rgb"][j, ::s, ::s])
        if r.meta.get("color_order", "bgr") != config.input_channel_order:
            rgb = rgb[..., ::-1]
        if rgb.shape[:2] != (config.input_height, config.input_width):
            raise CalibrationMissingError(f"{r.folder}: frames are {rgb.shape[1]}x{rgb.shape[0]} after stride {s}, "
                                          f"config {config.name!r} needs {config.input_width}x{config.input_height}")
        k_ = r.meta["intrinsics"]
        intrinsics = CameraIntrinsics(k_["fx"] / s, k_["fy"] / s, k_["cx"] / s, k_["cy"] / s)
        pc = depth_to_point_cloud(np.asarray(a["depth"][j, ::s, ::s], dtype=np.float32), intrinsics)
        rgbs.append(np.ascontiguousarray(rgb, dtype=np.uint8))
        cells.append(bev_cell_index(pc[None].astype(np.float32), config.bev_height, config.bev_width,
                                    config.bev_lateral_range_m, config.bev_forward_range_m)[0])
    return {"rgb": np.stack(rgbs), "bev_cells": np.stack(cells).astype(np.int32)}


def _versions() -> str:
    out = []
    for pkg in ("nncf", "openvino"):
        try:
            out.append(f"{pkg} {importlib_metadata.version(pkg)}")
        except importlib_metadata.PackageNotFoundError:
            out.append(f"{pkg} none")
    return ", ".join(out)


def int8_key(runs: list[CachedRun], count: int) -> str:
    h = hashlib.sha256(f"{INT8_VERSION}|{_versions()}|samples {count}".encode())
    for r in sorted(runs, key=lambda r: r.folder.name):
        h.update(r.folder.name.encode())
        h.update((r.folder / "meta.json").read_bytes())
    return h.hexdigest()[:24]


def _check(directory: Path) -> None:
    record = directory / "files.json"
    try:
        expected = json.loads(record.read_text())
    except (OSError, ValueError) as e:
        raise CacheEntryError(f"{record} is missing or unreadable ({e})") from None
    for name in INT8_FILES:
        path, want = directory / name, expected.get(name) if isinstance(expected, dict) else None
        if not isinstance(want, dict) or not path.is_file() or path.stat().st_size != want.get("size") \
                or file_sha256(path) != want.get("sha256"):
            raise CacheEntryError(f"{path} is missing or differs from what was written")


def _quantize(perception_onnx: Path, frames: dict[str, np.ndarray], out_xml: Path) -> None:
    """NNCF's default post-training quantization (symmetric int8 weights and activations, the mixed preset's
    per-tensor activations; fast bias correction) over the calibration frames, saved as OpenVINO IR."""
    import nncf
    import openvino as ov

    model = ov.Core().read_model(str(perception_onnx))
    samples = [{"rgb": frames["rgb"][i:i + 1], "bev_cells": frames["bev_cells"][i:i + 1]}
               for i in range(len(frames["rgb"]))]
    quantized = nncf.quantize(model, nncf.Dataset(samples), subset_size=len(samples))
    ov.save_model(quantized, str(out_xml), compress_to_fp16=False)


def quantized_perception(graphs: ExportedGraphs, config: DeepIPCConfig,
                         calibration: Iterable[str | os.PathLike] | str | os.PathLike | None,
                         count: int = CALIBRATION_SAMPLES) -> QuantizedPerception:
    """The int8 perception graph of this export for these calibration caches: read from the cache or built."""
    if calibration is None or (not isinstance(calibration, (str, os.PathLike)) and not list(calibration)):
        raise CalibrationMissingError("precision 'int8' needs calibration data: pass calibration= (--calibration DIR) "
                                      "with data-set caches of trainval recordings")
    roots = [calibration] if isinstance(calibration, (str, os.PathLike)) else list(calibration)
    runs = calibration_runs(roots)
    directory = graphs.directory / "int8" / int8_key(runs, count)
    entry = QuantizedPerception(directory, directory / "perception.xml", directory / "calibration.npz", False)
    if directory.is_dir():
        try:
            _check(directory)
            return entry
        except CacheEntryError as e:
            log.warning("cached int8 graph %s is not usable (%s); quantizing again", directory, e)
            shutil.rmtree(directory, ignore_errors=True)
    frames = calibration_frames(runs, config, count)
    log.info("int8: quantizing %s on %d trainval frames from %d recordings", graphs.perception, len(frames["rgb"]),
             len(runs))
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=directory.name + ".", dir=directory.parent))
    try:
        np.savez(tmp / "calibration.npz", **frames)
        _quantize(graphs.perception, frames, tmp / "perception.xml")
        (tmp / "files.json").write_text(json.dumps(
            {n: {"size": (tmp / n).stat().st_size, "sha256": file_sha256(tmp / n)} for n in INT8_FILES}, indent=1))
        try:
            os.replace(tmp, directory)
        except OSError:
            _check(directory)  # another process quantized the same meanwhile: keep theirs if it is whole
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return QuantizedPerception(entry.directory, entry.graph, entry.calibration, True)
