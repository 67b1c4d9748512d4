"""ONNX Runtime and OpenVINO for the models without DeepIPC's two-graph export: the whole network as one graph.

DeepIPC's fast path (:mod:`deepipc.backends`) splits perception and driving and rewrites the BEV scatter; the
baselines (AIM-MT, Huang et al.) have no BEV and nothing to split, so their network is exported as it is, once per
set of weights, with the registry's ``forward`` (:mod:`deepipc.models`):

    (rgb (1,H,W,3) uint8, point_cloud (1,H,W,3) float32, route_points (1,2,2), wheel_speeds (1,2), command (1,) int64)
        -> seg_class (1,H,W) uint8 [, waypoints (1,N,2)] [, controls (1,2)]

Inputs the model does not read are dropped by the exporter; Huang's command (Algorithm 2) is computed from the route
points in NumPy before the graph runs (it is a branch choice, not arithmetic). The file is cached under
``cache_dir/onnx/<model>-<config>-<key>/graph.onnx`` (the key hashes model, config, weights, export code and torch
versions, as :func:`deepipc.backends.model_cache_key` does for DeepIPC) and written atomically (a temporary directory
renamed into place).

ONNX Runtime runs it in fp32. OpenVINO (:class:`SingleGraphOpenVinoBackend`) runs it in fp32 or, where the CPU has
native bf16 (AVX-512 BF16 or AMX), in bf16, compiled by the same code as DeepIPC's graphs
(:class:`deepipc.runtime.OpenVinoCompiled`: the precision checks, the compiled blobs in the export directory's
``openvino-cache/``, a blob it cannot load cleared and compiled again); ``precision='auto'`` is chosen by
:func:`deepipc.precision.auto_single_graph` with DeepIPC's rule. The whole graph runs in the one precision: unlike
DeepIPC there is no separate driving graph to keep in fp32, so AIM-MT's GRU runs in bf16 too, and ``auto`` judges
its waypoints. int8 quantizes DeepIPC's perception graph only (:mod:`deepipc.int8`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from .bev import class_map_from_logits
from .models import spec_of
from .runtime import ONNX_OPSET, OpenVinoCompiled, RawOutputs, default_cache_dir

SINGLE_GRAPH_VERSION = "single-graph-1"
INPUT_NAMES = ("rgb", "point_cloud", "route_points", "wheel_speeds", "command")


class SingleGraph(nn.Module):
    """The exported form: HWC inputs as preprocessing leaves them -> class map and the model's outputs."""

    def __init__(self, network: nn.Module) -> None:
        super().__init__()
        self.network = network
        self.spec = spec_of(network)

    def forward(self, rgb: Tensor, point_cloud: Tensor, route_points: Tensor, wheel_speeds: Tensor,
                command: Tensor) -> tuple[Tensor, ...]:
        batch = {"rgb": rgb.permute(0, 3, 1, 2).to(torch.float32), "point_cloud": point_cloud.permute(0, 3, 1, 2),
                 "route_points": route_points, "wheel_speeds": wheel_speeds, "command": command}
        out = self.spec.outputs(self.spec.forward(self.network, batch))
        result = [class_map_from_logits(out.seg_logits).to(torch.uint8)]
        if out.waypoints is not None:
            result.append(out.waypoints)
        if out.steering is not None:
            result.append(torch.stack([out.steering, out.throttle], dim=1))
        return tuple(result)


def output_names(network: nn.Module) -> list[str]:
    provides = spec_of(network).outputs_provided
    return ["seg_class"] + (["waypoints"] if "waypoints" in provides else []) + \
        (["controls"] if "controls" in provides else [])


def cache_key(network: nn.Module) -> str:
    h = hashlib.sha256()
    h.update(spec_of(network).name.encode())
    h.update(json.dumps(network.config.to_dict(), sort_keys=True, default=str).encode())
    h.update(f"{SINGLE_GRAPH_VERSION}|torch {torch.__version__}|opset {ONNX_OPSET}".encode())
    for name, tensor in sorted(network.state_dict().items()):
        h.update(name.encode())
        h.update(str(tensor.dtype).encode())
        h.update(str(tuple(tensor.shape)).encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:32]


def example_inputs(config) -> tuple[Tensor, ...]:
    h, w = config.input_height, config.input_width
    return (torch.zeros(1, h, w, 3, dtype=torch.uint8), torch.ones(1, h, w, 3),
            torch.tensor([[[0.0, 4.0], [0.0, 8.0]]]), torch.zeros(1, 2), torch.zeros(1, dtype=torch.int64))


def export_single_graph(network: nn.Module, cache_dir: str | os.PathLike | None = None) -> Path:
    """The ONNX file of ``network`` (exported now, or reused from the cache)."""
    network = network.eval()
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    directory = root / "onnx" / f"{spec_of(network).name}-{network.config.name}-{cache_key(network)}"
    path = directory / "graph.onnx"
    if path.is_file():
        return path
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=directory.name + ".", dir=directory.parent))
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the tracer's notes on shape checks that are constant here
            torch.onnx.export(SingleGraph(network).eval(), example_inputs(network.config), tmp / "graph.onnx",
                              dynamo=False, opset_version=ONNX_OPSET, input_names=list(INPUT_NAMES),
                              output_names=output_names(network))
        try:
            os.replace(tmp, directory)
        except OSError:
            if not path.is_file():  # not another process's identical export either
                raise
    finally:
        network.eval()
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def graph_feeds(inputs, names: list[str]) -> dict[str, np.ndarray]:
    """The graph's inputs ``names`` from preprocessed inputs; Huang's command by Algorithm 2 when the graph takes
    it (in NumPy, as :func:`deepipc.huang.commands_from_route_points` does)."""
    feeds = {"rgb": inputs.rgb, "point_cloud": inputs.point_cloud, "route_points": inputs.route_points,
             "wheel_speeds": inputs.wheel_speeds}
    if "command" in names:
        from .control import route_command
        from .huang import COMMAND_INDEX

        feeds["command"] = np.array([COMMAND_INDEX[route_command(inputs.route_points[0].astype(np.float64))]],
                                    np.int64)
    return {k: feeds[k] for k in names}


def raw_outputs(out: dict[str, np.ndarray]) -> RawOutputs:
    """The graph's named outputs as owned copies; NaN commands and no waypoints for a model without them."""
    controls = out.get("controls")
    return RawOutputs(seg_class=np.array(out["seg_class"][0], dtype=np.uint8, copy=True),
                      waypoints=np.array(out["waypoints"][0], dtype=np.float32, copy=True)
                      if "waypoints" in out else np.zeros((0, 2), np.float32),
                      mlp_steering=float(controls[0, 0]) if controls is not None else float("nan"),
                      mlp_throttle=float(controls[0, 1]) if controls is not None else float("nan"))


class SingleGraphOnnxBackend:
    """ONNX Runtime CPU, fp32, on :func:`export_single_graph`'s file."""

    name = "onnxruntime"
    precision = "fp32"

    def __init__(self, network: nn.Module, cache_dir: str | os.PathLike | None = None,
                 num_threads: int | None = None) -> None:
        import onnxruntime as ort

        self.config = network.config
        self.path = export_single_graph(network, cache_dir)
        self._outputs = output_names(network)
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # see deepipc.runtime
        if num_threads:
            options.intra_op_num_threads = int(num_threads)
        self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        self._inputs = [i.name for i in self.session.get_inputs()]

    def run(self, inputs) -> RawOutputs:
        return raw_outputs(dict(zip(self._outputs, self.session.run(None, graph_feeds(inputs, self._inputs)))))

    def warmup(self, runs: int = 3) -> None:
        from .models import EagerModelBackend

        EagerModelBackend.warmup(self, runs)  # its blank inputs, through this backend's run


class SingleGraphOpenVinoBackend(OpenVinoCompiled):
    """OpenVINO CPU on :func:`export_single_graph`'s file, fp32 or bf16 (default: bf16 where the CPU has it), the
    whole graph in that precision. Measured deviations from eager: ``bench/inference.py --model aim-mt|huang``."""

    def __init__(self, network: nn.Module, cache_dir: str | os.PathLike | None = None,
                 num_threads: int | None = None, precision: str | None = None) -> None:
        self.config = network.config
        self.model_name = spec_of(network).name
        core = self._start(precision, ("bf16", "fp32"),
                           f"of {self.model_name} (int8 quantizes DeepIPC's perception graph only) ")
        self.path = export_single_graph(network, cache_dir)
        self._compile_cached(core, self.path.parent, num_threads, {"bf16": "bf16", "fp32": "f32"}[self.precision])
        self._request = self.compiled.create_infer_request()
        # A port can carry several tensor names (OpenVINO merges an input's with the first node's): take ours.
        self._inputs = [_our_name(p.get_names(), INPUT_NAMES) for p in self.compiled.inputs]
        self._outputs = [_our_name(p.get_names(), output_names(network)) for p in self.compiled.outputs]

    def _compile(self, core, common: dict, ov_precision: str) -> None:
        self.compiled = core.compile_model(str(self.path), "CPU", {**common, "INFERENCE_PRECISION_HINT": ov_precision})

    def run(self, inputs) -> RawOutputs:
        r = self._request
        r.infer(graph_feeds(inputs, self._inputs), share_inputs=True)
        return raw_outputs({n: r.get_tensor(n).data for n in self._outputs})

    def run_check(self, frame) -> RawOutputs:
        from .observation import NetworkInputs

        return self.run(NetworkInputs(frame.rgb, frame.point_cloud, frame.route_points, frame.wheel_speeds))

    def warmup(self, runs: int = 3) -> None:
        from .models import EagerModelBackend

        EagerModelBackend.warmup(self, runs)  # its blank inputs, through this backend's run


def _our_name(names, ours) -> str:
    found = [n for n in ours if n in names]
    if len(found) != 1:
        raise ValueError(f"the compiled graph has a port named {sorted(names)}, not one of {list(ours)}")
    return found[0]
