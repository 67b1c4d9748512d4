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
import logging
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import torch
from torch import Tensor, nn

from .bev import class_map_from_logits
from .export_rewrites import CellBEVScatter, FastSegDecoder, PooledFusion
from .model import SKIP_STAGES, DeepIPC, mlp_controls
from .observation import NetworkInputs
# The runtimes themselves need no torch (deepipc.runtime); re-exported here, where they always were.
from .runtime import (BACKENDS, EXPORT_VERSION, FAST_BACKEND_PREFERENCE, ONNX_OPSET,  # noqa: F401
                      CacheEntryError, ExportedGraphs, InferenceBackend, OnnxRuntimeBackend, OpenVinoBackend,
                      RawOutputs, _import_openvino, _raw_outputs, default_cache_dir, openvino_available, record_files,
                      resolve_backend_name)

log = logging.getLogger(__name__)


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
    graphs = ExportedGraphs.at(directory)
    if graphs.complete():
        try:
            graphs.check()
            return graphs
        except CacheEntryError as e:  # truncated or altered: export again (the key says what it must hold)
            log.warning("cached export %s is not usable (%s); exporting again", directory, e)
            shutil.rmtree(directory, ignore_errors=True)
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
        record_files(tmp)  # sizes and hashes, so a later reader can tell a complete export from a cut one
        try:
            os.replace(tmp, directory)
        except OSError:
            # Another process exported the same model meanwhile: theirs is identical, keep it.
            if not graphs.complete():
                raise
    finally:
        model.eval()
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return graphs


# --- ONNX Runtime -------------------------------------------------------------------------------------------------


# --- OpenVINO -----------------------------------------------------------------------------------------------------


def create_backend(name: str, model: DeepIPC, *, cache_dir: str | os.PathLike | None = None,
                   num_threads: int | None = None, precision: str | None = None, calibration=None,
                   calibration_samples: int | None = None, warmup_runs: int = 3) -> InferenceBackend:
    """Build and warm up a backend for ``model``."""
    name = resolve_backend_name(name)
    if name == "eager":
        if precision not in (None, "fp32", "auto"):  # auto: fp32, the only precision there is
            raise ValueError("the eager backend runs fp32 only")
        backend: InferenceBackend = EagerBackend(model)
    elif name == "onnxruntime":
        if precision not in (None, "fp32", "auto"):
            raise ValueError("the onnxruntime backend runs fp32 only")
        backend = OnnxRuntimeBackend(export_onnx(model, cache_dir), model.config, num_threads)
    elif precision == "auto":
        from .precision import auto_backend

        backend = auto_backend(export_onnx(model, cache_dir), model.config, num_threads, calibration,
                               calibration_samples)
    else:
        backend = OpenVinoBackend(export_onnx(model, cache_dir), model.config, num_threads, precision, calibration,
                                  calibration_samples)
    backend.warmup(warmup_runs)
    return backend
