"""Inference backends: eager PyTorch (the reference), ONNX Runtime, and OpenVINO (optional, the fast path).

The network is run as two graphs with the same weights:

``perception``: (rgb (1,H,W,3) uint8, bev_cells (1,H,W) int32) -> (seg_class (1,H,W) uint8, rgb_features f8,
    bev_features f8). Normalisation, RGB encoder, U-Net decoder, argmax, BEV scatter and BEV encoder: everything
    heavy, and everything a fast backend may run in bf16. ``bev_cells`` is each pixel's BEV cell, computed from the
    point cloud in NumPy by :func:`deepipc.bev.bev_cell_index`, bit-identical to the eager projection. (When the graph
    computed them, OpenVINO rewrote ``z / 24`` as ``z * (1 / 24)`` and sent points lying exactly on a cell boundary,
    such as every Z = 12.0 m point of the float16 depth the data set stores, to the neighbouring row: a trained lite
    model's waypoints moved by up to 5.6 mm in fp32, and 2.6 cm in bf16.) The exported form also computes
    the first U-Net block with the exact low-resolution-tap rewrite (~1.4 of 18 GFLOP less for paper) and scatters
    the BEV channels last (:mod:`deepipc.export_rewrites`).
``driving``: (rgb_features, bev_features, route_points (1,2,2), wheel_speeds (1,2)) -> (waypoints (1,N,2),
    mlp_controls (1,2) = clipped steering, throttle). Fusion, GRU and MLP: tiny, always fp32, because bf16 there
    alone moved the waypoints by ~2e-3 m on a random model while costing <1 ms in fp32.

The argmax feeding the BEV projection is inside the perception graph (ONNX TopK/ArgMax), so no Python runs between
segmentation and the BEV encoder. The BEV map itself is not a graph output: :class:`~deepipc.inference.Prediction`
recomputes it from the class map and point cloud only when asked.

Exported ONNX files are cached under ``cache_dir/onnx/<config name>-<key>/`` (default ``$DEEPIPC_CACHE_DIR`` or
``~/.cache/deepipc``), where the key hashes the config, every weight, the export code version and the torch version,
so a changed checkpoint never reuses a stale graph. Backends warm up before they are returned (ONNX Runtime's first
runs are several times slower than steady state).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import warnings
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from .bev import bev_cell_index, class_map_from_logits
from .export_rewrites import CellBEVScatter, FastSegDecoder, PooledFusion
from .model import SKIP_STAGES, DeepIPC, mlp_controls
from .observation import NetworkInputs

EXPORT_VERSION = "deepipc-export-3"  # bump when the graph modules below change
ONNX_OPSET = 17
BACKENDS = ("eager", "onnxruntime", "openvino")
FAST_BACKEND_PREFERENCE = ("openvino", "onnxruntime")


class PerceptionGraph(nn.Module):
    """The eager reference: RGB + point cloud (HWC, as preprocessing leaves them) -> class map and both encoders'
    f8 features, with the model's own modules."""

    def __init__(self, model: DeepIPC) -> None:
        super().__init__()
        self.model = model

    def forward(self, rgb: Tensor, point_cloud: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        m = self.model
        feats = m.rgb_encoder(m.rgb_normalization(rgb.permute(0, 3, 1, 2).to(torch.float32)))
        rgb_features = feats[8]
        logits = m.seg_decoder(rgb_features, [feats[i] for i in SKIP_STAGES])
        class_map = class_map_from_logits(logits)
        bev = m.bev_projection(class_map, point_cloud.permute(0, 3, 1, 2))
        bev_features = m.bev_encoder(bev)[8]
        return class_map.to(torch.uint8), rgb_features, bev_features


class ExportPerceptionGraph(nn.Module):
    """What is exported: RGB + precomputed BEV cells -> the same outputs as :class:`PerceptionGraph`, with the exact
    rewrites of :mod:`deepipc.export_rewrites` (low-resolution taps in the first U-Net block, the BEV scattered
    channels last from NumPy's cells)."""

    def __init__(self, model: DeepIPC) -> None:
        super().__init__()
        self.model = model
        self.seg_decoder = FastSegDecoder(model.seg_decoder, model.rgb_encoder.stage_channels[8])
        p = model.bev_projection
        self.bev_scatter = CellBEVScatter(p.num_classes, p.height, p.width)

    def forward(self, rgb: Tensor, bev_cells: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        m = self.model
        feats = m.rgb_encoder(m.rgb_normalization(rgb.permute(0, 3, 1, 2).to(torch.float32)))
        rgb_features = feats[8]
        class_map = class_map_from_logits(self.seg_decoder(rgb_features, [feats[i] for i in SKIP_STAGES]))
        bev_features = m.bev_encoder(self.bev_scatter(class_map, bev_cells))[8]
        return class_map.to(torch.uint8), rgb_features, bev_features


class DrivingGraph(nn.Module):
    """f8 features + route points + wheel speeds -> waypoints and the MLP agent's clipped commands.

    ``rewrite=True`` (used for export) pools before the fusion conv (:class:`~deepipc.export_rewrites.PooledFusion`,
    exact); the eager reference runs the model's own modules."""

    def __init__(self, model: DeepIPC, rewrite: bool = False) -> None:
        super().__init__()
        self.model = model
        self.fusion = PooledFusion(model.fusion) if rewrite else model.fusion

    def forward(self, rgb_features: Tensor, bev_features: Tensor, route_points: Tensor,
                wheel_speeds: Tensor) -> tuple[Tensor, Tensor]:
        m = self.model
        h0 = self.fusion(rgb_features, bev_features)
        waypoints, h = m.waypoint_decoder(h0, route_points, wheel_speeds)
        steering, throttle = mlp_controls(m.control_head(h))
        return waypoints, torch.stack([steering, throttle], dim=1)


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


class EagerBackend(InferenceBackend):
    """The reference: the model's own modules in fp32 PyTorch."""

    name = "eager"
    precision = "fp32"

    def __init__(self, model: DeepIPC) -> None:
        self.model = model.eval()
        self.config = model.config
        self.perception = PerceptionGraph(self.model).eval()
        self.driving = DrivingGraph(self.model).eval()

    @torch.inference_mode()
    def run(self, inputs: NetworkInputs) -> RawOutputs:
        seg_class, rgb_f, bev_f = self.perception(torch.from_numpy(inputs.rgb), torch.from_numpy(inputs.point_cloud))
        waypoints, controls = self.driving(rgb_f, bev_f, torch.from_numpy(inputs.route_points),
                                           torch.from_numpy(inputs.wheel_speeds))
        return _raw_outputs(seg_class.numpy(), waypoints.numpy(), controls.numpy())


# --- ONNX export and cache ---------------------------------------------------------------------------------------


def default_cache_dir() -> Path:
    env = os.environ.get("DEEPIPC_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "deepipc"


def model_cache_key(model: DeepIPC) -> str:
    """Hash of the config, every weight and buffer, and the export code/torch versions."""
    h = hashlib.sha256()
    h.update(json.dumps(model.config.to_dict(), sort_keys=True).encode())
    h.update(f"{EXPORT_VERSION}|torch {torch.__version__}|opset {ONNX_OPSET}".encode())
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(str(tensor.dtype).encode())
        h.update(str(tuple(tensor.shape)).encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:32]


@dataclass(frozen=True)
class ExportedGraphs:
    directory: Path
    perception: Path
    driving: Path


def _example_inputs(model: DeepIPC) -> tuple[tuple[Tensor, Tensor], tuple[Tensor, Tensor, Tensor, Tensor]]:
    c = model.config
    rgb = torch.zeros(1, c.input_height, c.input_width, 3, dtype=torch.uint8)
    pc = torch.zeros(1, c.input_height, c.input_width, 3)
    cells = torch.from_numpy(model.bev_projection.cell_index(pc.numpy()))
    with torch.no_grad():
        _, rgb_f, bev_f = PerceptionGraph(model).eval()(rgb, pc)
    return (rgb, cells), (rgb_f, bev_f, torch.zeros(1, 2, 2), torch.zeros(1, 2))


def export_onnx(model: DeepIPC, cache_dir: str | os.PathLike | None = None) -> ExportedGraphs:
    """Export (or reuse from the cache) the perception and driving graphs of ``model``."""
    model = model.eval()
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    directory = root / "onnx" / f"{model.config.name}-{model_cache_key(model)}"
    graphs = ExportedGraphs(directory, directory / "perception.onnx", directory / "driving.onnx")
    if graphs.perception.is_file() and graphs.driving.is_file():
        return graphs
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=directory.name + ".", dir=directory.parent))
    try:
        perception_args, driving_args = _example_inputs(model)
        # torch.onnx.export restores the wrapper's training flag afterwards, and that flag propagates to the shared
        # model: a wrapper left in its default training mode would switch the model's BatchNorm to batch statistics
        # (and start updating its running stats) for every later eager call. Hence eval() wrappers, and the
        # finally below.
        with warnings.catch_warnings(), torch.no_grad():
            # The legacy (TorchScript) exporter: the dynamo one needs onnxscript, which is not a dependency.
            # Its tracer warns about our shape checks (constant for a fixed input size) and about its deprecation.
            warnings.simplefilter("ignore")
            torch.onnx.export(ExportPerceptionGraph(model).eval(), perception_args, tmp / "perception.onnx",
                              dynamo=False, opset_version=ONNX_OPSET, input_names=["rgb", "bev_cells"],
                              output_names=["seg_class", "rgb_features", "bev_features"])
            torch.onnx.export(DrivingGraph(model, rewrite=True).eval(), driving_args, tmp / "driving.onnx",
                              dynamo=False, opset_version=ONNX_OPSET,
                              input_names=["rgb_features", "bev_features", "route_points", "wheel_speeds"],
                              output_names=["waypoints", "mlp_controls"])
        (tmp / "config.json").write_text(json.dumps(model.config.to_dict(), indent=2, sort_keys=True))
        try:
            os.replace(tmp, directory)
        except OSError:
            # Another process exported the same model meanwhile: theirs is identical, keep it.
            if not (graphs.perception.is_file() and graphs.driving.is_file()):
                raise
    finally:
        model.eval()
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return graphs


# --- ONNX Runtime -------------------------------------------------------------------------------------------------


class OnnxRuntimeBackend(InferenceBackend):
    """ONNX Runtime CPU, fp32 (~2x eager on the paper model)."""

    name = "onnxruntime"
    precision = "fp32"

    def __init__(self, model: DeepIPC, cache_dir: str | os.PathLike | None = None,
                 num_threads: int | None = None) -> None:
        import onnxruntime as ort

        self.config = model.config
        self.graphs = export_onnx(model, cache_dir)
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


# --- OpenVINO -----------------------------------------------------------------------------------------------------


def openvino_available() -> bool:
    try:
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


def _import_openvino():
    try:
        import openvino as ov
    except ImportError as exc:
        raise ImportError(
            "backend 'openvino' needs the optional openvino package (pip install openvino==2026.4.1); "
            "use backend='onnxruntime' or 'eager' without it"
        ) from exc
    return ov


class OpenVinoBackend(InferenceBackend):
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
    own checkpoint with ``Predictor.compare_with_eager`` or ``bench/inference.py --checkpoint``."""

    name = "openvino"

    def __init__(self, model: DeepIPC, cache_dir: str | os.PathLike | None = None, num_threads: int | None = None,
                 precision: str | None = None) -> None:
        ov = _import_openvino()
        self.config = model.config
        self.graphs = export_onnx(model, cache_dir)
        core = ov.Core()
        capabilities = core.get_property("CPU", "OPTIMIZATION_CAPABILITIES")
        if precision is None:
            precision = "bf16" if "BF16" in capabilities else "fp32"
        if precision not in ("bf16", "fp32"):
            raise ValueError(f"openvino precision must be 'bf16' or 'fp32', got {precision!r}")
        if precision == "bf16" and "BF16" not in capabilities:
            raise ValueError(f"this CPU has no native bf16 (OpenVINO capabilities {capabilities}); use 'fp32'")
        self.precision = precision
        common = {"PERFORMANCE_HINT": "LATENCY", "CACHE_DIR": str(self.graphs.directory / "openvino-cache")}
        if num_threads:
            common["INFERENCE_NUM_THREADS"] = int(num_threads)
        ov_precision = {"bf16": "bf16", "fp32": "f32"}[precision]
        self.perception = core.compile_model(str(self.graphs.perception), "CPU",
                                             {**common, "INFERENCE_PRECISION_HINT": ov_precision})
        self.driving = core.compile_model(str(self.graphs.driving), "CPU",
                                          {**common, "INFERENCE_PRECISION_HINT": "f32"})
        self._perception_request = self.perception.create_infer_request()
        self._driving_request = self.driving.create_infer_request()

    def run(self, inputs: NetworkInputs) -> RawOutputs:
        p = self._perception_request
        p.infer({"rgb": inputs.rgb, "bev_cells": self.bev_cells(inputs)}, share_inputs=True)
        d = self._driving_request
        d.infer({"rgb_features": p.get_tensor("rgb_features").data, "bev_features": p.get_tensor("bev_features").data,
                 "route_points": inputs.route_points, "wheel_speeds": inputs.wheel_speeds}, share_inputs=True)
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


def create_backend(name: str, model: DeepIPC, *, cache_dir: str | os.PathLike | None = None,
                   num_threads: int | None = None, precision: str | None = None,
                   warmup_runs: int = 3) -> InferenceBackend:
    """Build and warm up a backend for ``model``."""
    name = resolve_backend_name(name)
    if name == "eager":
        if precision not in (None, "fp32"):
            raise ValueError("the eager backend runs fp32 only")
        backend: InferenceBackend = EagerBackend(model)
    elif name == "onnxruntime":
        if precision not in (None, "fp32"):
            raise ValueError("the onnxruntime backend runs fp32 only")
        backend = OnnxRuntimeBackend(model, cache_dir, num_threads)
    else:
        backend = OpenVinoBackend(model, cache_dir, num_threads, precision)
    backend.warmup(warmup_runs)
    return backend
