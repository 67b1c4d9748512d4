"""The baselines (AIM-MT, Huang et al.) on OpenVINO: their single graph against the eager reference in fp32 and bf16,
the export and compiled-model caches hit on a second load, and ``precision='auto'`` judging the outputs each has."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from deepipc import precision
from deepipc.control import RouteCommand, route_command
from deepipc.inference import Predictor
from deepipc.models import BackendUnavailableError, EagerModelBackend, get_spec
from deepipc.observation import FramePreprocessor, NetworkInputs
from deepipc.synthetic import calibrate_batchnorm, synthetic_observation

ov = pytest.importorskip("openvino")
from deepipc.single_graph import SingleGraphOpenVinoBackend  # noqa: E402

pytestmark = pytest.mark.usefixtures("single_torch_thread")

BASELINES = ("aim-mt", "huang")
# As tests/test_model_backends.py: fp32 runs the same graph as eager, only the summation order differs.
FP32_WAYPOINT_TOL_M = 1e-4
FP32_CONTROL_TOL = 1e-4
# bf16 on a fresh random model: the whole single graph runs in bf16 (AIM-MT's GRU too), so its outputs move more
# than DeepIPC's fp32 driving graph lets them; measured here 2.4 mm (AIM-MT waypoints) and 1.3e-3 (Huang's
# commands). The bound is deepipc.precision's rule, the one 'auto' applies.
BF16_SEG_PIXEL_FRACTION = 0.03


def _build(name: str, calibrated: bool) -> torch.nn.Module:
    torch.manual_seed(0)
    net = get_spec(name).build("tiny")
    # Calibrated BatchNorm makes the outputs depend on the input, so fp32 parity is a real test of equivalence.
    return calibrate_batchnorm(net, num_frames=4) if calibrated else net.eval()


def _frames(config) -> list[NetworkInputs]:
    """Three frames whose route points select Algorithm 2's straight, left and right branch (Huang's three heads)."""
    prep = FramePreprocessor(config)
    out = []
    for seed, (rp, ws) in enumerate(precision.BRANCH_INPUTS[:3]):
        x = prep(synthetic_observation(seed))
        out.append(NetworkInputs(x.rgb, x.point_cloud, np.array([rp], np.float32), np.array([ws], np.float32)))
    return out


def _worst(backend, reference, frames):
    seg = wp = ctl = 0.0
    for inputs in frames:
        a, b = backend.run(inputs), reference.run(inputs)
        assert a.waypoints.shape == b.waypoints.shape and np.isnan(a.mlp_steering) == np.isnan(b.mlp_steering)
        seg = max(seg, float(np.mean(a.seg_class != b.seg_class)))
        wp = max(wp, float(np.abs(a.waypoints - b.waypoints).max(initial=0.0)))
        if not np.isnan(b.mlp_steering):
            ctl = max(ctl, abs(a.mlp_steering - b.mlp_steering), abs(a.mlp_throttle - b.mlp_throttle))
    return seg, wp, ctl


def _has_bf16() -> bool:
    return "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


def test_the_check_frames_select_every_branch():
    commands = {route_command(f.route_points[0]) for f in precision.single_graph_check_frames(
        get_spec("huang").get_config("tiny"))}
    assert commands == set(RouteCommand)


@pytest.mark.parametrize("name", BASELINES)
def test_openvino_fp32_equals_eager(name, tmp_path):
    net = _build(name, calibrated=True)
    backend = SingleGraphOpenVinoBackend(net, tmp_path, num_threads=1, precision="fp32")
    assert (backend.name, backend.precision) == ("openvino", "fp32")
    seg, wp, ctl = _worst(backend, EagerModelBackend(net), _frames(net.config))
    assert seg == 0.0
    assert wp < FP32_WAYPOINT_TOL_M and ctl < FP32_CONTROL_TOL


@pytest.mark.parametrize("name", BASELINES)
def test_openvino_bf16_runs_the_same_graph(name, tmp_path):
    if not _has_bf16():
        pytest.skip(f"this CPU ({precision._this_cpu().model}) has no native bf16 (AVX-512 BF16 or AMX): "
                    f"OpenVINO would refuse bf16")
    net = _build(name, calibrated=False)
    backend = SingleGraphOpenVinoBackend(net, tmp_path, num_threads=1, precision="bf16")
    assert backend.precision == "bf16"
    seg, wp, ctl = _worst(backend, EagerModelBackend(net), _frames(net.config))
    assert 0.0 < seg < BF16_SEG_PIXEL_FRACTION  # bf16 did run (some near-tie pixels flip), and only those
    assert wp <= precision.RULE.waypoints_m and ctl <= precision.RULE.controls


@pytest.mark.parametrize("name", BASELINES)
def test_a_second_load_hits_the_export_and_the_compiled_model(name, tmp_path):
    first = Predictor.untrained("tiny", model=name, backend="openvino", precision="fp32", cache_dir=tmp_path,
                                num_threads=1, warmup_runs=0)
    graph = first.backend.path
    mtime = graph.stat().st_mtime_ns
    assert not first.backend.compiled.get_property("LOADED_FROM_CACHE")
    assert any((graph.parent / "openvino-cache").iterdir())
    again = Predictor.untrained("tiny", model=name, backend="openvino", precision="fp32", cache_dir=tmp_path,
                                num_threads=1, warmup_runs=0)
    assert again.backend.path == graph and graph.stat().st_mtime_ns == mtime
    assert again.backend.compiled.get_property("LOADED_FROM_CACHE")
    other = Predictor.untrained("tiny", model=name, backend="openvino", precision="fp32", cache_dir=tmp_path,
                                num_threads=1, warmup_runs=0, seed=1)
    assert other.backend.path != graph  # other weights, another export


@pytest.mark.parametrize("name", BASELINES)
def test_a_compiled_blob_openvino_cannot_load_is_cleared_and_compiled_again(name, tmp_path, monkeypatch, caplog):
    Predictor.untrained("tiny", model=name, backend="openvino", precision="fp32", cache_dir=tmp_path,
                        num_threads=1, warmup_runs=0)
    [cache] = tmp_path.glob("onnx/*/openvino-cache")
    stale = cache / "stale.blob"
    stale.write_bytes(b"another OpenVINO's blob")
    real, calls = SingleGraphOpenVinoBackend._compile, []

    def refuses_a_blob_once(self, core, common, ov_precision):
        calls.append(common["CACHE_DIR"])
        if len(calls) == 1:  # as OpenVINO raises on a blob of another version
            raise RuntimeError("Exception from src/inference/src/cache_manager.hpp: cannot read the blob")
        return real(self, core, common, ov_precision)

    monkeypatch.setattr(SingleGraphOpenVinoBackend, "_compile", refuses_a_blob_once)
    caplog.set_level(logging.WARNING, "deepipc.runtime")
    p = Predictor.untrained("tiny", model=name, backend="openvino", precision="fp32", cache_dir=tmp_path,
                            num_threads=1, warmup_runs=1)
    assert calls == [str(cache)] * 2 and not stale.exists()  # the shared path of deepipc.runtime cleared it
    assert "could not be used (Exception from src/inference" in caplog.text and "compiling again" in caplog.text
    assert p(synthetic_observation(0)).backend == "openvino"


@pytest.mark.parametrize("name", BASELINES)
def test_fast_is_openvino_and_the_precisions_a_baseline_lacks_are_refused(name, tmp_path):
    p = Predictor.untrained("tiny", model=name, backend="fast", cache_dir=tmp_path, num_threads=1, warmup_runs=0)
    assert p.backend.name == "openvino"
    assert p.backend.precision == ("bf16" if _has_bf16() else "fp32")  # DeepIPC's default
    with pytest.raises(BackendUnavailableError, match=f"model '{name}' has no int8"):
        Predictor.untrained("tiny", model=name, backend="openvino", precision="int8", warmup_runs=0)
    with pytest.raises(BackendUnavailableError, match="runs in fp32 only on onnxruntime, not 'bf16'"):
        Predictor.untrained("tiny", model=name, backend="onnxruntime", precision="bf16", warmup_runs=0)
    with pytest.raises(ValueError, match=f"openvino precision of {name} .* got 'fp16'"):
        SingleGraphOpenVinoBackend(_build(name, calibrated=False), tmp_path, precision="fp16")


@pytest.mark.parametrize("name, judged", [("aim-mt", "waypoints"), ("huang", "controls")])
def test_auto_judges_the_outputs_each_baseline_has_and_caches_its_verdict(name, judged, tmp_path, monkeypatch):
    first = Predictor.untrained("tiny", model=name, backend="openvino", precision="auto", cache_dir=tmp_path,
                                num_threads=1, warmup_runs=0)
    v = first.backend.auto
    native = first.backend.cpu.native_precisions()
    assert not v.cached and "Algorithm 2's three branches" in v.frames
    assert [m.precision for m in v.measured] == [p for p in native if p != "int8"]
    assert (v.precision, v.reason) == precision.choose(v.measured, native)
    for m in v.measured:  # the output a model lacks is no deviation; the one it has is measured
        assert (m.controls if judged == "waypoints" else m.waypoints_m) == 0.0
        if m.precision == "bf16":
            assert (m.waypoints_m if judged == "waypoints" else m.controls) > 0.0
    [path] = tmp_path.glob("onnx/*/precision/*.json")
    assert path.parent.parent == first.backend.path.parent  # beside the baseline's own export

    def no_measuring(*a, **k):
        raise AssertionError("measured again")

    monkeypatch.setattr(precision, "measure", no_measuring)
    again = Predictor.untrained("tiny", model=name, backend="openvino", precision="auto", cache_dir=tmp_path,
                                num_threads=1, warmup_runs=0)
    assert again.backend.auto.cached and again.backend.precision == v.precision


def test_table_2_times_all_three_models_on_the_same_fast_backend(tmp_path, monkeypatch):
    from deepipc.checkpoint import save_checkpoint
    from study.compare import measure_latency

    monkeypatch.setenv("DEEPIPC_CACHE_DIR", str(tmp_path / "cache"))
    backends = {}
    for name in ("deepipc", "aim-mt", "huang"):
        torch.manual_seed(0)
        path = save_checkpoint(tmp_path / f"{name}.pt", get_spec(name).build("tiny"))
        backends[name] = measure_latency(str(path), "fast", repeats=2, threads=1)["backend"]
    assert set(backends.values()) == {f"openvino-{'bf16' if _has_bf16() else 'fp32'}"}, backends
