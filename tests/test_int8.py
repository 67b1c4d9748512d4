"""INT8 perception through NNCF: calibrated on a tiny trainval recording, cached, close to fp32, refused without
calibration data."""

from __future__ import annotations

import numpy as np
import pytest

from deepipc import int8
from deepipc.inference import Predictor
from deepipc.observation import NetworkInputs
from drivers_mock import testing
from study.collect import RunSpec, collect_run
from test_collect_train_eval import SIM_S

SAMPLES = 12
# Tolerance of int8 against fp32 on the calibration frames, for a random tiny model (BN identities, so its
# waypoints hardly depend on the image; a trained model's figures are in OpenVinoBackend's docstring).
WAYPOINT_TOL_M = 0.05
CONTROL_TOL = 0.05
SEG_FLIP_TOL = 0.10


def _cache(tmp_path_factory, split: str):
    from study.dataset_build import build_cache

    d = tmp_path_factory.mktemp(split)
    rec = d / "rec" / split / f"{split}_01_noon_r1.mcap"
    collect_run(testing.default_world(), RunSpec(f"{split}_01", split, "noon", 1), rec, store=(64, 128),
                max_s=SIM_S, cache_dir=testing.cache_dir())
    build_cache([rec], d / "cache", log=lambda s: None)
    return d / "cache"


@pytest.fixture(scope="module")
def trainval_cache(tmp_path_factory):
    return _cache(tmp_path_factory, "trainval")


@pytest.fixture(scope="module")
def quantized(trainval_cache, tmp_path_factory):
    cache_dir = tmp_path_factory.mktemp("models")
    fp32 = Predictor.untrained("tiny", "openvino", precision="fp32", cache_dir=cache_dir, warmup_runs=1)
    q = Predictor.untrained("tiny", "openvino", precision="int8", cache_dir=cache_dir, calibration=trainval_cache,
                            calibration_samples=SAMPLES, warmup_runs=1)
    return fp32, q, cache_dir


def test_int8_quantizes_once_and_runs_close_to_fp32_on_the_calibration_frames(quantized, trainval_cache,
                                                                              monkeypatch):
    fp32, q, cache_dir = quantized
    assert q.backend.precision == "int8" and q.backend.int8.built
    frames = np.load(q.backend.int8.calibration)
    assert frames["rgb"].dtype == np.uint8 and 1 < len(frames["rgb"]) <= SAMPLES
    # The graph really holds int8 layers (FakeQuantize nodes that OpenVINO folds into int8 kernels).
    assert "FakeQuantize" in q.backend.int8.graph.read_text()
    c = q.config
    for rgb in frames["rgb"]:
        inputs = NetworkInputs(rgb=rgb[None], point_cloud=np.zeros((1, c.input_height, c.input_width, 3), np.float32),
                               route_points=np.array([[[0.0, 5.0], [1.0, 10.0]]], np.float32),
                               wheel_speeds=np.array([[1.0, 1.0]], np.float32))
        a, b = fp32.backend.run(inputs), q.backend.run(inputs)
        assert np.abs(a.waypoints - b.waypoints).max() < WAYPOINT_TOL_M
        assert abs(a.mlp_steering - b.mlp_steering) < CONTROL_TOL and abs(a.mlp_throttle - b.mlp_throttle) < CONTROL_TOL
        assert np.mean(a.seg_class != b.seg_class) < SEG_FLIP_TOL

    # A second load reads the quantized graph back: NNCF must not run again.
    def no_quantize(*a, **k):
        raise AssertionError("quantized a second time")

    monkeypatch.setattr(int8, "_quantize", no_quantize)
    again = Predictor.untrained("tiny", "openvino", precision="int8", cache_dir=cache_dir, calibration=trainval_cache,
                                calibration_samples=SAMPLES, warmup_runs=1)
    assert not again.backend.int8.built and again.backend.int8.directory == q.backend.int8.directory


def test_a_cut_short_int8_entry_is_quantized_again(quantized, trainval_cache):
    _, q, cache_dir = quantized
    graph_bin = q.backend.int8.directory / "perception.bin"
    graph_bin.write_bytes(graph_bin.read_bytes()[:100])
    again = Predictor.untrained("tiny", "openvino", precision="int8", cache_dir=cache_dir, calibration=trainval_cache,
                                calibration_samples=SAMPLES, warmup_runs=1)
    assert again.backend.int8.built


def test_int8_without_calibration_data_is_refused_by_name(tmp_path, trainval_cache):
    with pytest.raises(int8.CalibrationMissingError, match="needs calibration data"):
        Predictor.untrained("tiny", "openvino", precision="int8", cache_dir=tmp_path, warmup_runs=0)
    with pytest.raises(int8.CalibrationMissingError, match="does not exist"):
        Predictor.untrained("tiny", "openvino", precision="int8", cache_dir=tmp_path,
                            calibration=tmp_path / "nowhere", warmup_runs=0)
    (tmp_path / "empty").mkdir()
    with pytest.raises(int8.CalibrationMissingError, match="no data-set cache"):
        Predictor.untrained("tiny", "openvino", precision="int8", cache_dir=tmp_path, calibration=tmp_path / "empty",
                            warmup_runs=0)
    with pytest.raises(ValueError, match="fp32 only"):
        Predictor.untrained("tiny", "onnxruntime", precision="int8", cache_dir=tmp_path, calibration=trainval_cache)


def test_test_split_recordings_are_refused_for_calibration(tmp_path_factory):
    with pytest.raises(int8.CalibrationMissingError, match="'trainval' recordings only, not .*'test'"):
        int8.calibration_runs([_cache(tmp_path_factory, "test")])


def test_the_inference_node_takes_int8_with_its_calibration(quantized, trainval_cache, tmp_path):
    import argparse

    from nodes.inference import add_args, build_predictor

    p = argparse.ArgumentParser()
    add_args(p)
    with pytest.raises(int8.CalibrationMissingError, match="needs calibration data"):
        build_predictor(p.parse_args(["--untrained", "tiny", "--backend", "openvino", "--precision", "int8"]))
    args = p.parse_args(["--untrained", "tiny", "--backend", "openvino", "--precision", "int8", "--calibration",
                         str(trainval_cache)])
    assert args.calibration == str(trainval_cache)


def test_auto_takes_int8_as_a_candidate_only_with_calibration_data(quantized, trainval_cache):
    from deepipc import precision

    _, q, cache_dir = quantized
    auto = Predictor.untrained("tiny", "openvino", precision="auto", cache_dir=cache_dir, calibration=trainval_cache,
                               calibration_samples=SAMPLES, warmup_runs=0)
    v = auto.backend.auto
    native = auto.backend.cpu.native_precisions()
    if "int8" not in native:
        pytest.skip(f"OpenVINO has no int8 kernels on this CPU ({auto.backend.cpu.describe()})")
    # The check frames are the calibration frames, and the int8 graph is the one already quantized (read back).
    assert "int8" in [m.precision for m in v.measured] and v.frames.endswith("int8 calibration frames")
    assert (v.precision, v.reason) == precision.choose(v.measured, native)
    if v.precision == "int8":
        assert not auto.backend.int8.built and auto.backend.int8.directory == q.backend.int8.directory
    without = Predictor.untrained("tiny", "openvino", precision="auto", cache_dir=cache_dir, warmup_runs=0)
    assert "int8" not in [m.precision for m in without.backend.auto.measured]
    assert without.backend.auto.key != v.key
