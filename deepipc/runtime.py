"""Running an exported DeepIPC on a CPU runtime (ONNX Runtime, OpenVINO) with NumPy only: no torch here.

:mod:`deepipc.backends` exports the model's two graphs to ONNX (that needs torch) and caches them; this module
only runs such an export. A process that finds its export in the cache (:mod:`deepipc.prepared`) therefore
starts without importing torch, which alone takes 2-6 s on a small loaded CPU: most of the time a restarted
inference node used to stand still.

An export directory holds ``perception.onnx``, ``driving.onnx``, ``config.json`` and ``files.json`` (size and
SHA-256 of each graph, written before the directory is moved into place): :meth:`ExportedGraphs.check` finds a
truncated or altered graph before a runtime tries to parse it. OpenVINO keeps its compiled blobs in the export's
``openvino-cache/`` (``CACHE_DIR``): a blob it cannot load makes the cache be cleared and the graphs compiled
again, never a failed start. That compile path, with the precision checks, is :class:`OpenVinoCompiled`, which the
baselines' single-graph backend (:mod:`deepipc.single_graph`) shares.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .bev_cells import bev_cell_index
from .config import DeepIPCConfig
from .observation import NetworkInputs

log = logging.getLogger(__name__)
# Bump EXPORT_VERSION when the exported graph modules (deepipc.backends) or the export layout change
# (4: files.json; 5: the exact (x - mean) / std input normalisation); it is part of every cache key.
EXPORT_VERSION = "deepipc-export-5"
ONNX_OPSET = 17
BACKENDS = ("eager", "onnxruntime", "openvino")
FAST_BACKEND_PREFERENCE = ("openvino", "onnxruntime")
GRAPH_FILES = ("perception.onnx", "driving.onnx")
FILES_RECORD = "files.json"


def default_cache_dir() -> Path:
    """Where exports and prepared entries are cached: ``$DEEPIPC_CACHE_DIR`` or ``~/.cache/deepipc``."""
    env = os.environ.get("DEEPIPC_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "deepipc"


class CacheEntryError(ValueError):
    """A cached export is incomplete, truncated or altered (the message says which file and how)."""


@dataclass
class RawOutputs:
    """What a backend returns for one frame (owned copies, safe to keep)."""

    seg_class: np.ndarray  # (H, W) uint8
    waypoints: np.ndarray  # (N, 2) float32
    mlp_steering: float
    mlp_throttle: float


class InferenceBackend(ABC):
    name: str
    precision: str

    @abstractmethod
    def run(self, inputs: NetworkInputs) -> RawOutputs:
        ...

    def bev_cells(self, inputs: NetworkInputs) -> np.ndarray:
        """(1, H, W) int32 BEV cell of each pixel, the exported perception graph's second input (the config's grid,
        as the model's :class:`~deepipc.bev.BEVProjection` uses it)."""
        c = self.config
        return bev_cell_index(inputs.point_cloud, c.bev_height, c.bev_width, c.bev_lateral_range_m,
                              c.bev_forward_range_m)

    def warmup(self, runs: int = 3) -> None:
        """Run on blank inputs so lazy initialisation and first-run slowness happen before serving."""
        c = self.config
        blank = NetworkInputs(
            rgb=np.zeros((1, c.input_height, c.input_width, 3), np.uint8),
            point_cloud=np.zeros((1, c.input_height, c.input_width, 3), np.float32),
            route_points=np.zeros((1, 2, 2), np.float32),
            wheel_speeds=np.zeros((1, 2), np.float32),
        )
        for _ in range(runs):
            self.run(blank)


def _raw_outputs(seg_class: np.ndarray, waypoints: np.ndarray, controls: np.ndarray) -> RawOutputs:
    return RawOutputs(
        seg_class=np.array(seg_class[0], dtype=np.uint8, copy=True),
        waypoints=np.array(waypoints[0], dtype=np.float32, copy=True),
        mlp_steering=float(controls[0, 0]),
        mlp_throttle=float(controls[0, 1]),
    )


@dataclass(frozen=True)
class ExportedGraphs:
    directory: Path
    perception: Path
    driving: Path

    @classmethod
    def at(cls, directory: Path) -> "ExportedGraphs":
        d = Path(directory)
        return cls(d, d / "perception.onnx", d / "driving.onnx")

    def complete(self) -> bool:
        return self.perception.is_file() and self.driving.is_file()

    def check(self) -> None:
        """Raises :class:`CacheEntryError` unless both graphs are there with the size and SHA-256 recorded when
        they were written."""
        record = self.directory / FILES_RECORD
        try:
            expected = json.loads(record.read_text())
        except FileNotFoundError:
            raise CacheEntryError(f"{record} is missing (an export from before files were recorded, or cut "
                                  f"short)") from None
        except (OSError, ValueError) as e:
            raise CacheEntryError(f"{record} is unreadable: {e}") from None
        for name in GRAPH_FILES:
            path, want = self.directory / name, expected.get(name) if isinstance(expected, dict) else None
            if not isinstance(want, dict) or "size" not in want or "sha256" not in want:
                raise CacheEntryError(f"{record} has no entry for {name}")
            if not path.is_file():
                raise CacheEntryError(f"{path} is missing")
            size = path.stat().st_size
            if size != want["size"]:
                raise CacheEntryError(f"{path} has {size} bytes, {want['size']} were written (truncated?)")
            if file_sha256(path) != want["sha256"]:
                raise CacheEntryError(f"{path} does not match the SHA-256 recorded when it was written")


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                return h.hexdigest()
            h.update(b)


def record_files(directory: Path) -> None:
    """Writes ``files.json`` (size, SHA-256) for the graphs of an export directory still being assembled."""
    d = Path(directory)
    (d / FILES_RECORD).write_text(json.dumps(
        {n: {"size": (d / n).stat().st_size, "sha256": file_sha256(d / n)} for n in GRAPH_FILES}, indent=1))


class OnnxRuntimeBackend(InferenceBackend):
    """ONNX Runtime CPU, fp32 (~2x eager on the paper model)."""

    name = "onnxruntime"
    precision = "fp32"

    def __init__(self, graphs: ExportedGraphs, config: DeepIPCConfig, num_threads: int | None = None) -> None:
        import onnxruntime as ort

        self.config = config
        self.graphs = graphs
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # No busy-waiting between ops: on a machine with other busy processes (a vehicle computer) spinning
        # threads fight them for the cores; measured here with one core taken, lite's perception graph ran in
        # 31 ms without spinning and 77 ms with it.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if num_threads:
            options.intra_op_num_threads = int(num_threads)
        providers = ["CPUExecutionProvider"]
        self.perception = ort.InferenceSession(str(self.graphs.perception), options, providers=providers)
        self.driving = ort.InferenceSession(str(self.graphs.driving), options, providers=providers)

    def run(self, inputs: NetworkInputs) -> RawOutputs:
        seg_class, rgb_f, bev_f = self.perception.run(None, {"rgb": inputs.rgb,
                                                             "bev_cells": self.bev_cells(inputs)})
        waypoints, controls = self.driving.run(None, {"rgb_features": rgb_f, "bev_features": bev_f,
                                                      "route_points": inputs.route_points,
                                                      "wheel_speeds": inputs.wheel_speeds})
        return _raw_outputs(seg_class, waypoints, controls)


def openvino_available() -> bool:
    try:
        _import_openvino()
    except ImportError:
        return False
    return True


def _import_openvino():
    """``import openvino``, without its model conversion tools: the package imports ``openvino.tools.ovc`` (for
    ``convert_model``, which nothing here uses) inside a ``try: ... except ImportError``, and that alone took 0.5-2 s
    of a restarted inference node's start on this loaded 2-core machine. A ``None`` in ``sys.modules`` makes that
    optional import skip itself (Python's documented way to block one); it is removed afterwards, so a later
    explicit ``import openvino.tools.ovc`` still works."""
    if "openvino" in sys.modules and sys.modules["openvino"] is not None:
        return sys.modules["openvino"]
    block = "openvino.tools.ovc" not in sys.modules
    if block:
        sys.modules["openvino.tools.ovc"] = None
    try:
        import openvino as ov
    except ImportError as exc:
        raise ImportError(
            "backend 'openvino' needs the optional openvino package (pip install openvino==2026.4.1); "
            "use backend='onnxruntime' or 'eager' without it"
        ) from exc
    finally:
        if block and sys.modules.get("openvino.tools.ovc", 0) is None:
            del sys.modules["openvino.tools.ovc"]
    return ov


class OpenVinoCompiled(InferenceBackend):
    """What every OpenVINO backend shares, DeepIPC's two graphs (:class:`OpenVinoBackend`) and the baselines' one
    (:class:`deepipc.single_graph.SingleGraphOpenVinoBackend`): the CPU read once (:mod:`deepipc.cpu`), a precision
    this CPU runs natively (default bf16 where it has it, else fp32), and compiling into the export directory's
    ``openvino-cache/`` (``CACHE_DIR``), where a blob OpenVINO cannot load is cleared and compiled again, never a
    failed start. A subclass compiles its graphs in :meth:`_compile` and runs a precision check frame
    (:class:`deepipc.precision.CheckFrame`) in :meth:`run_check`."""

    name = "openvino"

    def _start(self, precision: str | None, allowed: tuple[str, ...], what: str):
        """The OpenVINO core, with ``self.cpu``, ``self.precision`` and ``self.auto`` set; ValueError naming a
        precision outside ``allowed`` or one this CPU has no native kernels for."""
        ov = _import_openvino()
        from .cpu import detect

        core = ov.Core()
        self.cpu = detect(core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
        if precision is None:
            precision = "bf16" if self.cpu.native_bf16 else "fp32"
        if precision not in allowed:
            names = ", ".join(repr(p) for p in allowed)
            raise ValueError(f"openvino precision {what}must be one of {names}, got {precision!r} ('auto' is "
                             f"chosen by deepipc.precision)")
        if precision != "fp32" and precision not in self.cpu.native_precisions():
            raise ValueError(f"this CPU ({self.cpu.model}) has no native {precision} (OpenVINO capabilities "
                             f"{list(self.cpu.openvino)}); use 'fp32'")
        self.precision = precision
        self.auto = None  # the verdict of deepipc.precision when 'auto' chose this precision
        return core

    def _compile_cached(self, core, directory: Path, num_threads: int | None, ov_precision: str) -> None:
        cache = Path(directory) / "openvino-cache"
        common = {"PERFORMANCE_HINT": "LATENCY", "CACHE_DIR": str(cache)}
        if num_threads:
            common["INFERENCE_NUM_THREADS"] = int(num_threads)
        try:
            self._compile(core, common, ov_precision)
        except RuntimeError as e:
            # A compiled blob OpenVINO cannot load (cut short by a kill while it was written, another OpenVINO
            # version's): compile from the graphs again, into a fresh cache.
            log.warning("openvino: the compiled-model cache %s could not be used (%s); compiling again", cache,
                        str(e).splitlines()[0] if str(e) else type(e).__name__)
            shutil.rmtree(cache, ignore_errors=True)
            self._compile(core, common, ov_precision)

    @abstractmethod
    def _compile(self, core, common: dict, ov_precision: str) -> None:
        ...

    @abstractmethod
    def run_check(self, frame) -> RawOutputs:
        """One :class:`deepipc.precision.CheckFrame` through the network."""


class OpenVinoBackend(OpenVinoCompiled):
    """OpenVINO CPU. Perception in bf16 where the CPU has native bf16 (AMX / AVX-512 BF16), else fp32; the driving
    graph always fp32. ``precision='fp32'`` forces fp32 everywhere.

    Accuracy, max |openvino - eager| for the shipped ``lite`` checkpoint (``bench/inference.py --checkpoint
    checkpoints/deepipc_lite.pt --frames runs/cache``, 40 recorded test frames and 4 synthetic ones): fp32 1.4e-6 m
    on waypoints, no pixel changes class. bf16: waypoints 0.9 mm median and 1.5 cm worst on the recorded frames
    (3 mm on the synthetic ones), MLP commands 5e-3, up to 0.2-0.4 % of the pixels change class. That comes from
    the segmentation argmax flipping at class boundaries, which moves a few BEV cells: with bf16 up to the logits
    and fp32 after them, as many pixels flip, so a precise segmentation head alone would not help. (On 40 frames of
    test_02 and test_05, moving the BEV cells to NumPy took bf16 from 2.6 cm worst / 5.3 mm median to 5.8 / 0.9 mm:
    most of the old deviation was OpenVINO's cell rounding, see :func:`deepipc.bev.bev_cell_index`.) Check your
    own checkpoint with ``Predictor.compare_with_eager`` or ``bench/inference.py --checkpoint``.

    int8 (:mod:`deepipc.int8`; shipped ``lite``, 300 calibration frames of 3 trainval drives, measured on a 2-core
    Xeon with AVX-512 VNNI and AMX): the offline total metric on 336 test frames of 2 test drives moved by +0.0005
    against fp32 (``bench/int8_offline.py``); on 60 of those frames the waypoints moved 9.5 mm median and 7.1 cm
    worst, the MLP commands up to 0.062, 2.6 % of the pixels changed class. Speed: 29.0 vs 34.7 ms end to end
    (1.19x fp32), perception 25.1 vs 30.6 ms: the int8 convolutions are ~2.5x faster, but the depthwise
    convolutions and the fused element-wise subgraphs (activations, squeeze-excite, the quantize steps between
    them) stay in f32 and take 8.3 ms of the 25 (``bench/inference.py --precision int8 --perf-counts``)."""

    def __init__(self, graphs: ExportedGraphs, config: DeepIPCConfig, num_threads: int | None = None,
                 precision: str | None = None, calibration=None, calibration_samples: int | None = None) -> None:
        """``precision='int8'`` runs the perception graph quantized by NNCF (:mod:`deepipc.int8`, calibrated on
        the data-set caches of trainval recordings named by ``calibration``, cached in the export); the driving
        graph stays fp32."""
        self.config = config
        self.graphs = graphs
        core = self._start(precision, ("bf16", "fp32", "int8"), "")
        self.perception_graph = self.graphs.perception
        self.int8 = None
        if self.precision == "int8":
            from .int8 import CALIBRATION_SAMPLES, quantized_perception

            self.int8 = quantized_perception(graphs, config, calibration, calibration_samples or CALIBRATION_SAMPLES)
            self.perception_graph = self.int8.graph
        # int8: the quantized layers run in int8 whatever the hint; what stays in floating point runs in f32.
        self._compile_cached(core, self.graphs.directory, num_threads,
                             {"bf16": "bf16", "fp32": "f32", "int8": "f32"}[self.precision])
        self._perception_request = self.perception.create_infer_request()
        self._driving_request = self.driving.create_infer_request()

    def _compile(self, core, common: dict, ov_precision: str) -> None:
        self.perception = core.compile_model(str(self.perception_graph), "CPU",
                                             {**common, "INFERENCE_PRECISION_HINT": ov_precision})
        self.driving = core.compile_model(str(self.graphs.driving), "CPU",
                                          {**common, "INFERENCE_PRECISION_HINT": "f32"})

    def run(self, inputs: NetworkInputs) -> RawOutputs:
        return self.run_cells(inputs.rgb, self.bev_cells(inputs), inputs.route_points, inputs.wheel_speeds)

    def run_check(self, frame) -> RawOutputs:
        return self.run_cells(frame.rgb, frame.bev_cells, frame.route_points, frame.wheel_speeds)

    def run_cells(self, rgb: np.ndarray, bev_cells: np.ndarray, route_points: np.ndarray,
                  wheel_speeds: np.ndarray) -> RawOutputs:
        """:meth:`run` on BEV cells already computed (the int8 calibration set stores them, not point clouds)."""
        p = self._perception_request
        p.infer({"rgb": rgb, "bev_cells": bev_cells}, share_inputs=True)
        d = self._driving_request
        d.infer({"rgb_features": p.get_tensor("rgb_features").data, "bev_features": p.get_tensor("bev_features").data,
                 "route_points": route_points, "wheel_speeds": wheel_speeds}, share_inputs=True)
        return _raw_outputs(p.get_tensor("seg_class").data, d.get_tensor("waypoints").data,
                            d.get_tensor("mlp_controls").data)


def resolve_backend_name(name: str) -> str:
    """'fast' picks OpenVINO if installed, else ONNX Runtime; 'onnx' is an alias of 'onnxruntime'."""
    if name == "fast":
        return "openvino" if openvino_available() else "onnxruntime"
    if name == "onnx":
        return "onnxruntime"
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; choose one of {BACKENDS + ('fast', 'onnx')}")
    return name
