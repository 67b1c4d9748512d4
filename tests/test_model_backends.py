"""Fast backends against the eager reference, the ONNX export and its cache."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import onnx
import pytest
import torch

from deepipc import backends
from deepipc.backends import (EagerBackend, PerceptionGraph, create_backend, export_onnx, model_cache_key,
                              resolve_backend_name)
from deepipc.config import TINY
from deepipc.inference import Predictor
from deepipc.model import DeepIPC, RGBNormalization
from deepipc.observation import FramePreprocessor, NetworkInputs
from deepipc.synthetic import calibrate_batchnorm, synthetic_observation


pytestmark = pytest.mark.usefixtures("single_torch_thread")

# fp32 backends run the same graph as eager: only summation order differs.
FP32_WAYPOINT_TOL_M = 1e-4
FP32_CONTROL_TOL = 1e-4
# bf16 on a fresh random model (whose driving outputs hardly depend on the image, so this checks the graph wiring
# and that the driving graph stays fp32, not bf16 accuracy on trained weights; see bench/inference.py).
BF16_SEG_PIXEL_FRACTION = 0.03
BF16_WAYPOINT_TOL_M = 1e-4


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("onnx-cache")


@pytest.fixture(scope="module")
def sensitive_model() -> DeepIPC:
    """Tiny model with calibrated BatchNorm, so its outputs depend on the input (a real test of equivalence)."""
    torch.manual_seed(0)
    return calibrate_batchnorm(DeepIPC(TINY), num_frames=4)


@pytest.fixture(scope="module")
def frames():
    prep = FramePreprocessor(TINY)
    return [prep(synthetic_observation(seed)) for seed in range(3)]


def _worst(backend, reference, frames):
    seg = wp = ctl = 0.0
    for inputs in frames:
        a, b = backend.run(inputs), reference.run(inputs)
        seg = max(seg, float(np.mean(a.seg_class != b.seg_class)))
        wp = max(wp, float(np.abs(a.waypoints - b.waypoints).max()))
        ctl = max(ctl, abs(a.mlp_steering - b.mlp_steering), abs(a.mlp_throttle - b.mlp_throttle))
    return seg, wp, ctl


@pytest.mark.filterwarnings("ignore")
def test_onnxruntime_equals_eager(sensitive_model, frames, cache):
    backend = create_backend("onnxruntime", sensitive_model, cache_dir=cache, warmup_runs=1)
    seg, wp, ctl = _worst(backend, EagerBackend(sensitive_model), frames)
    assert seg == 0.0
    assert wp < FP32_WAYPOINT_TOL_M and ctl < FP32_CONTROL_TOL


def test_export_leaves_the_model_in_eval_mode_with_unchanged_outputs(frames, tmp_path):
    torch.manual_seed(1)
    model = calibrate_batchnorm(DeepIPC(TINY), num_frames=2)
    reference = EagerBackend(model)
    before = reference.run(frames[0])
    export_onnx(model, tmp_path)
    assert not any(m.training for m in model.modules())
    after = reference.run(frames[0])
    np.testing.assert_array_equal(before.waypoints, after.waypoints)


def test_onnx_graphs_hold_argmax_and_scatter_without_loops(sensitive_model, cache):
    graphs = export_onnx(sensitive_model, cache)
    perception = onnx.load(graphs.perception).graph
    ops = {n.op_type for n in perception.node}
    assert "ScatterElements" in ops and ops & {"ArgMax", "TopK"}
    assert not ops & {"Loop", "Unique", "If", "Scan"}
    # The BEV cells are an int32 input computed by NumPy, not arithmetic a runtime may rewrite.
    assert [(i.name, i.type.tensor_type.elem_type) for i in perception.input] == [
        ("rgb", onnx.TensorProto.UINT8), ("bev_cells", onnx.TensorProto.INT32)]
    assert "Round" not in ops
    names = [i.name for i in onnx.load(graphs.driving).graph.input]
    assert names == ["rgb_features", "bev_features", "route_points", "wheel_speeds"]


def test_export_cache_reuses_files_and_keys_on_the_weights(sensitive_model, cache):
    first = export_onnx(sensitive_model, cache)
    mtime = first.perception.stat().st_mtime_ns
    again = export_onnx(sensitive_model, cache)
    assert again == first and again.perception.stat().st_mtime_ns == mtime
    changed = DeepIPC(TINY)
    changed.load_state_dict(sensitive_model.state_dict())
    with torch.no_grad():
        changed.fusion.linear.bias.add_(1e-3)
    assert model_cache_key(changed) != model_cache_key(sensitive_model)
    assert export_onnx(changed, cache).directory != first.directory


def test_openvino_fp32_equals_eager(sensitive_model, frames, cache):
    pytest.importorskip("openvino")
    backend = create_backend("openvino", sensitive_model, cache_dir=cache, precision="fp32", warmup_runs=1)
    seg, wp, ctl = _worst(backend, EagerBackend(sensitive_model), frames)
    assert seg == 0.0
    assert wp < FP32_WAYPOINT_TOL_M and ctl < FP32_CONTROL_TOL


def test_openvino_bf16_runs_the_same_graph(frames, cache):
    ov = pytest.importorskip("openvino")
    if "BF16" not in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        pytest.skip("this CPU has no native bf16")
    torch.manual_seed(0)
    fresh = DeepIPC(TINY).eval()
    backend = create_backend("openvino", fresh, cache_dir=cache, precision="bf16", warmup_runs=1)
    assert backend.precision == "bf16"
    seg, wp, ctl = _worst(backend, EagerBackend(fresh), frames)
    assert 0.0 < seg < BF16_SEG_PIXEL_FRACTION  # bf16 did run (some near-tie pixels flip), and only those
    assert wp < BF16_WAYPOINT_TOL_M and ctl < BF16_WAYPOINT_TOL_M


def test_predictor_with_fast_backend_and_compare(sensitive_model, cache):
    predictor = Predictor(sensitive_model, "fast", cache_dir=cache, warmup_runs=1)
    expected = "openvino" if backends.openvino_available() else "onnxruntime"
    assert predictor.backend.name == expected
    pred = predictor(synthetic_observation(11))
    assert pred.backend == expected and pred.waypoints.shape == (3, 2)
    dev = predictor.compare_with_eager([synthetic_observation(12)])
    assert dev.backend == expected and dev.frames == 1 and np.isfinite(dev.waypoints_m)


def test_backend_names_and_missing_openvino(monkeypatch, sensitive_model, cache):
    assert resolve_backend_name("onnx") == "onnxruntime"
    with pytest.raises(ValueError, match="unknown backend 'tensorrt'"):
        resolve_backend_name("tensorrt")
    with pytest.raises(ValueError, match="fp32 only"):
        create_backend("onnxruntime", sensitive_model, cache_dir=cache, precision="bf16")
    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino now raises ImportError
    assert not backends.openvino_available()
    assert resolve_backend_name("fast") == "onnxruntime"
    with pytest.raises(ImportError, match="pip install openvino"):
        create_backend("openvino", sensitive_model, cache_dir=cache)


# An 11 m forward range puts Z = 5.5 m on the boundary between two BEV rows: (64 - 1) * 5.5 / 11 = 31.5, a tie
# that torch.round sends to the even row 32.
BOUNDARY_CONFIG = dataclasses.replace(TINY, bev_forward_range_m=11.0)
BOUNDARY_Z_M = 5.5


def _frame_on_cell_boundaries(seed: int) -> NetworkInputs:
    """A frame of :data:`BOUNDARY_CONFIG` whose ground from 4.5 to 6.5 m ahead lies at exactly Z = 5.5 m."""
    inputs = FramePreprocessor(BOUNDARY_CONFIG)(synthetic_observation(seed))
    pc = inputs.point_cloud.copy()
    band = np.abs(pc[..., 2] - BOUNDARY_Z_M) < 1.0
    pc[..., 2][band] = BOUNDARY_Z_M
    assert band.sum() > 50
    return NetworkInputs(inputs.rgb, pc, inputs.route_points, inputs.wheel_speeds)


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("name", ["onnxruntime", "openvino"])
def test_fast_backends_put_points_on_cell_boundaries_where_eager_does(cache, name):
    """Regression: the fp32 OpenVINO graph used to compute the BEV cells itself, rewriting Z / 11 as Z * (1 / 11),
    so the Z = 5.5 m points went to row 31 instead of 32 and the BEV encoder's output was off by ~40 % of its scale
    (here; a trained lite model's waypoints moved by up to 5.6 mm on test frames). The cells now come from NumPy."""
    if name == "openvino":
        pytest.importorskip("openvino")
    torch.manual_seed(0)
    model = DeepIPC(BOUNDARY_CONFIG).eval()
    backend = create_backend(name, model, cache_dir=cache, precision="fp32", warmup_runs=1)
    eager = PerceptionGraph(model).eval()
    for seed in (0, 1):
        inputs = _frame_on_cell_boundaries(seed)
        feed = {"rgb": inputs.rgb, "bev_cells": backend.bev_cells(inputs)}
        if name == "openvino":
            bev_features = backend.perception(feed)[backend.perception.output("bev_features")]
        else:
            bev_features = backend.perception.run(["bev_features"], feed)[0]
        with torch.no_grad():
            _, _, expected = eager(torch.from_numpy(inputs.rgb), torch.from_numpy(inputs.point_cloud))
        expected = expected.numpy()
        assert np.abs(bev_features - expected).max() < 1e-4 * np.abs(expected).max()


class _Normalization(torch.nn.Module):
    """The perception graphs' first step alone: HWC uint8 -> the model's RGB normalisation."""

    def __init__(self, mode: str) -> None:
        super().__init__()
        self.normalization = RGBNormalization(mode)

    def forward(self, rgb):
        return self.normalization(rgb.permute(0, 3, 1, 2).to(torch.float32))


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("mode", ["imagenet_rgb", "deepipc_code_bgr255"])
def test_exported_normalization_is_the_eager_one(tmp_path, mode):
    """The exporter keeps (x - mean) / std as Sub and Div (no fold into a multiply-add) and ONNX Runtime computes the
    eager floats bit for bit. OpenVINO's CPU plugin folds the constants into a multiply-add by itself (as it turned
    Z / 24 into Z * (1 / 24)): two float32 ulps of the largest value at most (2.4e-4 at the 0..255 scale), far
    inside the fp32 tolerances above."""
    import onnxruntime as ort

    from deepipc.runtime import ONNX_OPSET

    module = _Normalization(mode).eval()
    rgb = torch.arange(256, dtype=torch.uint8).view(1, 1, 256, 1).expand(1, 2, 256, 3).contiguous()
    with torch.no_grad():
        eager = module(rgb).numpy()
    path = tmp_path / "normalization.onnx"
    torch.onnx.export(module, (rgb,), path, dynamo=False, opset_version=ONNX_OPSET, input_names=["rgb"])
    ops = [n.op_type for n in onnx.load(path).graph.node]
    assert "Div" in ops and "Mul" not in ops
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    np.testing.assert_array_equal(session.run(None, {"rgb": rgb.numpy()})[0], eager)
    ov = pytest.importorskip("openvino")
    compiled = ov.Core().compile_model(str(path), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    assert np.abs(compiled({"rgb": rgb.numpy()})[0] - eager).max() <= 2 * np.spacing(np.abs(eager).max())


def test_pooled_fusion_equals_the_fusion_block():
    from deepipc.export_rewrites import PooledFusion

    torch.manual_seed(0)
    model = DeepIPC(TINY).eval()
    rgb_f = torch.randn(2, model.rgb_encoder.stage_channels[8], 2, 4)
    bev_f = torch.randn(2, model.bev_encoder.stage_channels[8], 2, 4)
    with torch.no_grad():
        model.fusion.conv.bias.normal_()
        expected = model.fusion(rgb_f, bev_f)
        torch.testing.assert_close(PooledFusion(model.fusion)(rgb_f, bev_f), expected, rtol=1e-5, atol=1e-6)


def test_low_resolution_tap_rewrite_equals_the_u_net_block():
    from deepipc.export_rewrites import FastSegDecoder, LowResTapUpBlock
    from deepipc.unet import UpBlock

    torch.manual_seed(0)
    block = UpBlock(in_channels=24, skip_channels=8, out_channels=16).eval()
    with torch.no_grad():
        block.convs[0][0].bias.normal_()
        x, skip = torch.randn(2, 24, 4, 8), torch.randn(2, 8, 8, 16)
        expected = block(x, skip)
        torch.testing.assert_close(LowResTapUpBlock(block, 24)(x, skip), expected, rtol=1e-5, atol=1e-5)
        model = DeepIPC(TINY).eval()
        feats = model.rgb_encoder(torch.rand(1, 3, 64, 128) * 255)
        skips = [feats[i] for i in (5, 3, 2, 1)]
        fast = FastSegDecoder(model.seg_decoder, model.rgb_encoder.stage_channels[8])
        reference = model.seg_decoder(feats[8], skips)
        scale = float(reference.abs().max())
        torch.testing.assert_close(fast(feats[8], skips), reference, rtol=0, atol=1e-5 * scale)
