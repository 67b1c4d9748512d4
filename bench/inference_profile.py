"""Where the fast backend's time goes: OpenVINO's per-kernel profile of the perception graph, in one run.

    .venv/bin/python bench/inference_profile.py                       # paper, bf16
    .venv/bin/python bench/inference_profile.py --config lite --precision fp32 --json

Profiles the exported perception graph (everything heavy: encoders, U-Net, argmax, BEV scatter; see
``deepipc/backends.py``) of a seeded random model with OpenVINO's PERF_COUNT, on random inputs, and prints the median
per-call time of each kernel family (OpenVINO's exec type: AMX 1x1 and 3x3 convolutions, depthwise convolutions,
JIT element-wise kernels, reorders, ...) and of each part of the network, with the conv kernels' FLOPs and achieved
GFLOP/s.

It also times, interleaved with the real graph, a *diagnostic* copy in which every SiLU ``x * sigmoid(x)`` is
replaced by ReLU (not a model: its outputs mean nothing). The difference is what the SiLU activations cost: they
are fused into the convolutions as post-ops, so the profile books them under the convolutions, and only this
difference shows them. On this 2-core CPU that was about a third of the paper graph's time (bf16).

The per-kernel times add up to less than the wall time of a call (the gaps are OpenVINO's own dispatch). This
2-core machine is shared and noisy; the two graphs alternate in blocks so that both see the same load, and the
ratio is the figure to read. With ``--json`` the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import collections
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import onnx  # noqa: E402
import torch  # noqa: E402
from onnx import shape_inference  # noqa: E402

from deepipc.backends import _import_openvino, export_onnx  # noqa: E402
from deepipc.config import get_config  # noqa: E402
from deepipc.model import DeepIPC  # noqa: E402


def silu_as_relu(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """A copy of ``model`` with every ``Mul(x, Sigmoid(x))`` replaced by ``Relu(x)``; returns it and the count.
    The squeeze-excitation gates (``Mul(x, Sigmoid(y))``) stay."""
    model = onnx.ModelProto.FromString(model.SerializeToString())
    graph = model.graph
    consumers = collections.defaultdict(list)
    for node in graph.node:
        for name in node.input:
            consumers[name].append(node)
    drop = set()
    for node in graph.node:
        if node.op_type != "Sigmoid":
            continue
        users = consumers[node.output[0]]
        if len(users) == 1 and users[0].op_type == "Mul" and node.input[0] in users[0].input:
            mul = users[0]
            mul.op_type = "Relu"
            del mul.input[:]
            mul.input.append(node.input[0])
            drop.add(node.output[0])
    kept = [n for n in graph.node if not (n.op_type == "Sigmoid" and n.output[0] in drop)]
    del graph.node[:]
    graph.node.extend(kept)
    return model, len(drop)


def conv_flops(model: onnx.ModelProto) -> dict[str, int]:
    """FLOPs of each Conv node (2 x multiply-accumulates), by node name, from ONNX shape inference."""
    inferred = shape_inference.infer_shapes(model)
    g = inferred.graph
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in list(g.value_info) + list(g.output) + list(g.input)}
    weights = {w.name: list(w.dims) for w in g.initializer}
    out = {}
    for node in g.node:
        if node.op_type == "Conv" and node.input[1] in weights and node.output[0] in shapes:
            out[node.name] = 2 * int(np.prod(shapes[node.output[0]])) * int(np.prod(weights[node.input[1]][1:]))
    return out


def part_of(node_name: str) -> str:
    """'/rgb_encoder/features.2/...' -> 'rgb_encoder/features.2'; decoder blocks and the rest by first level."""
    parts = node_name.strip("/").split("/")
    if parts[0] in ("rgb_encoder", "bev_encoder", "seg_decoder") and len(parts) > 1:
        return "/".join(parts[:2])
    return parts[0] if parts[0] in ("bev_scatter", "rgb_normalization") else "other (argmax, casts, reorders)"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--config", default="paper", help="model preset (default paper)")
    parser.add_argument("--precision", default="bf16", choices=("bf16", "fp32"))
    parser.add_argument("--repeats", type=int, default=30, help="timed calls per graph (default 30)")
    parser.add_argument("--block", type=int, default=5, help="calls per graph before switching (default 5)")
    parser.add_argument("--top", type=int, default=12, help="kernel families and parts to list (default 12)")
    parser.add_argument("--cache-dir", default=None, help="ONNX cache (default $DEEPIPC_CACHE_DIR or ~/.cache/deepipc)")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = parser.parse_args(argv)

    ov = _import_openvino()
    core = ov.Core()
    if args.precision == "bf16" and "BF16" not in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        parser.error("this CPU has no native bf16; use --precision fp32")
    torch.manual_seed(0)
    model = DeepIPC(get_config(args.config)).eval()
    perception_path = export_onnx(model, args.cache_dir).perception
    graph = onnx.load(perception_path)
    relu_graph, replaced = silu_as_relu(graph)
    flops = conv_flops(graph)
    options = {"PERFORMANCE_HINT": "LATENCY", "PERF_COUNT": True,
               "INFERENCE_PRECISION_HINT": {"bf16": "bf16", "fp32": "f32"}[args.precision]}
    with tempfile.TemporaryDirectory() as tmp:
        relu_path = Path(tmp) / "silu_as_relu.onnx"
        onnx.save(relu_graph, relu_path)
        requests = {k: core.compile_model(str(p), "CPU", options).create_infer_request()
                    for k, p in (("model", perception_path), ("silu_as_relu", relu_path))}
    c = model.config
    rng = np.random.default_rng(0)
    feed = {"rgb": rng.integers(0, 256, (1, c.input_height, c.input_width, 3), dtype=np.uint8),
            "bev_cells": model.bev_projection.cell_index(
                (rng.random((1, c.input_height, c.input_width, 3), dtype=np.float32) * 30 - 10))}
    for request in requests.values():
        for _ in range(3):
            request.infer(feed)

    wall = {k: [] for k in requests}
    by_kernel: dict[str, list[float]] = collections.defaultdict(list)
    by_part: dict[str, list[float]] = collections.defaultdict(list)
    for start in range(0, args.repeats, args.block):
        for name, request in requests.items():
            for _ in range(min(args.block, args.repeats - start)):
                t0 = time.perf_counter()
                request.infer(feed)
                wall[name].append((time.perf_counter() - t0) * 1e3)
                if name != "model":
                    continue
                kernels: dict[str, float] = collections.defaultdict(float)
                parts: dict[str, float] = collections.defaultdict(float)
                for p in request.get_profiling_info():
                    ms = p.real_time.total_seconds() * 1e3
                    kernels[p.exec_type] += ms
                    parts[part_of(p.node_name)] += ms
                for k, v in kernels.items():
                    by_kernel[k].append(v)
                for k, v in parts.items():
                    by_part[k].append(v)

    kernel_flops: dict[str, int] = collections.defaultdict(int)  # the same in every call: from the last one
    for p in requests["model"].get_profiling_info():
        kernel_flops[p.exec_type] += flops.get(p.node_name.replace("/WithoutBiases", ""), 0)

    model_ms, relu_ms = statistics.median(wall["model"]), statistics.median(wall["silu_as_relu"])
    kernel_ms = {k: statistics.median(v) for k, v in by_kernel.items()}
    part_ms = {k: statistics.median(v) for k, v in by_part.items()}
    profiled = sum(kernel_ms.values())
    total_gflop = sum(flops.values()) / 1e9
    print(f"[{args.config}] perception graph, OpenVINO {args.precision}, {args.repeats} calls per graph, "
          f"{total_gflop:.2f} GFLOP in its convolutions")
    print(f"  wall median {model_ms:.2f} ms ({total_gflop / (model_ms / 1e3):.0f} GFLOP/s); kernels sum to "
          f"{profiled:.2f} ms")
    print(f"  with its {replaced} SiLU replaced by ReLU (diagnostic): {relu_ms:.2f} ms, "
          f"ratio {relu_ms / model_ms:.2f}; the SiLU activations cost ~{model_ms - relu_ms:.1f} ms "
          f"({100 * (model_ms - relu_ms) / model_ms:.0f} %)")
    print("  kernel family                       ms      %   GFLOP  GFLOP/s")
    for k, ms in sorted(kernel_ms.items(), key=lambda kv: -kv[1])[:args.top]:
        gf = kernel_flops.get(k, 0) / 1e9
        rate = f"{gf / (ms / 1e3):8.0f}" if gf >= 0.01 else ""
        print(f"  {k:32s} {ms:7.2f} {100 * ms / profiled:6.1f} {gf:7.2f} {rate}")
    print("  part of the network                 ms      %")
    for k, ms in sorted(part_ms.items(), key=lambda kv: -kv[1])[:args.top]:
        print(f"  {k:32s} {ms:7.2f} {100 * ms / profiled:6.1f}")
    if args.json:
        print(json.dumps({"config": args.config, "precision": args.precision, "wall_ms": round(model_ms, 2),
                          "silu_as_relu_ms": round(relu_ms, 2), "silu_ms": round(model_ms - relu_ms, 2),
                          "conv_gflop": round(total_gflop, 3), "profiled_ms": round(profiled, 2),
                          "kernels_ms": {k: round(v, 3) for k, v in kernel_ms.items()},
                          "parts_ms": {k: round(v, 3) for k, v in part_ms.items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
