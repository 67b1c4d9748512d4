"""What makes a restarted node fast, and what keeps that safe: the prepared model entry (inference without torch),
the export's file record, and the mock camera's fixed-image cache. A cut, altered or mismatched cache file is
detected and rebuilt; it never changes a result and never fails a start."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import REPO
from deepipc import prepared
from deepipc.checkpoint import TrainingMetadata, save_checkpoint
from deepipc.config import TINY
from deepipc.inference import Predictor
from deepipc.model import DeepIPC
from deepipc.runtime import CacheEntryError, ExportedGraphs
from deepipc.synthetic import synthetic_observation

pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(3)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, DeepIPC(TINY), TrainingMetadata(epoch=7, policy_weights={
        "mlp_steering": 0.7, "pid_steering": 0.3, "mlp_throttle": 0.6, "pid_throttle": 0.4}))
    return path


@pytest.fixture(scope="module")
def warm(checkpoint, tmp_path_factory):
    """A cache that has seen the checkpoint once (export, compiled blobs, prepared entry), and its predictor."""
    cache = tmp_path_factory.mktemp("warm-cache")
    return cache, Predictor.load(checkpoint, backend="fast", cache_dir=cache, warmup_runs=0)


def _copy(warm, tmp_path):
    shutil.copytree(warm[0], tmp_path / "cache")
    return tmp_path / "cache"


def _same_prediction(a: Predictor, b: Predictor, seed: int = 5) -> None:
    pa, pb = a(synthetic_observation(seed)), b(synthetic_observation(seed))
    np.testing.assert_array_equal(pa.waypoints, pb.waypoints)
    np.testing.assert_array_equal(pa.seg_class_map, pb.seg_class_map)
    assert (pa.steering, pa.throttle) == (pb.steering, pb.throttle)
    np.testing.assert_array_equal(pa.bev_class_map, pb.bev_class_map)


def test_second_load_comes_from_the_prepared_entry_and_predicts_the_same(checkpoint, warm):
    tmp_path, first = warm
    entries = list((tmp_path / "prepared").glob("*.json"))
    assert len(entries) == 1
    entry = json.loads(entries[0].read_text())
    assert entry["checkpoint_sha256"] == prepared.file_sha256(checkpoint) and entry["metadata"]["epoch"] == 7
    second = Predictor.load(checkpoint, backend="fast", cache_dir=tmp_path, warmup_runs=1)
    assert second._model is None  # no torch model was built: the runtime runs the cached graphs
    assert second.policy_weights == first.policy_weights and second.policy_weights.mlp_steering == 0.7
    assert second.policy_weights_origin == first.policy_weights_origin and second.metadata.epoch == 7
    _same_prediction(first, second)
    assert second.model.config == TINY  # the network, loaded from the checkpoint on first use


def test_the_fast_path_imports_no_torch(checkpoint, warm):
    tmp_path = warm[0]
    code = ("import sys; from deepipc.inference import Predictor; "
            f"p = Predictor.load({str(checkpoint)!r}, backend='fast', cache_dir={str(tmp_path)!r}, warmup_runs=1); "
            "print('torch' in sys.modules, p._model is None)")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-2:] == ["False", "True"], out.stdout + out.stderr


def test_a_changed_checkpoint_does_not_reuse_the_entry(checkpoint, warm, tmp_path):
    cache = _copy(warm, tmp_path)
    torch.manual_seed(4)
    other = tmp_path / "other.pt"
    save_checkpoint(other, DeepIPC(TINY))
    assert prepared.lookup(other, cache) is None  # its bytes differ: another key, no entry (the slow path runs)
    assert prepared.entry_path(prepared.file_sha256(other), cache) != prepared.entry_path(
        prepared.file_sha256(checkpoint), cache)


@pytest.mark.parametrize("damage", ["truncate_graph", "alter_graph", "garbage_entry", "other_bytes"])
def test_a_damaged_cache_is_detected_and_rebuilt(checkpoint, warm, tmp_path, damage, caplog):
    reference = warm[1]
    cache = _copy(warm, tmp_path)
    entry_file = next((cache / "prepared").glob("*.json"))
    graphs = ExportedGraphs.at(cache / "onnx" / reference.backend.graphs.directory.name)
    if damage == "truncate_graph":
        data = graphs.perception.read_bytes()
        graphs.perception.write_bytes(data[: len(data) // 2])
    elif damage == "alter_graph":
        data = bytearray(graphs.driving.read_bytes())
        data[-10] ^= 0xFF
        graphs.driving.write_bytes(bytes(data))
    elif damage == "garbage_entry":
        entry_file.write_text('{"format": "deepipc-prepared-1", "checkp')
    else:
        e = json.loads(entry_file.read_text())
        e["checkpoint_sha256"] = "0" * 64
        entry_file.write_text(json.dumps(e))
    if damage.endswith("graph"):
        with pytest.raises(CacheEntryError):
            ExportedGraphs.at(graphs.directory).check()
    assert prepared.lookup(checkpoint, cache) is None
    assert "not usable" in caplog.text
    if damage == "alter_graph":
        return  # rebuilt exactly as a cut graph is (one export is enough for this module)
    rebuilt = Predictor.load(checkpoint, backend="fast", cache_dir=cache, warmup_runs=0)
    assert rebuilt._model is not None  # the slow path ran, and wrote a good entry again
    ExportedGraphs.at(rebuilt.backend.graphs.directory).check()
    assert prepared.lookup(checkpoint, cache) is not None
    _same_prediction(reference, rebuilt)


def test_an_unloadable_openvino_blob_is_compiled_again(checkpoint, warm, tmp_path):
    pytest.importorskip("openvino")
    cache = _copy(warm, tmp_path)
    first = Predictor.load(checkpoint, backend="openvino", precision="fp32", cache_dir=cache, warmup_runs=0)
    blobs = list((first.backend.graphs.directory / "openvino-cache").glob("*.blob"))
    assert blobs
    for b in blobs:
        b.write_bytes(b.read_bytes()[:100])
    again = Predictor.load(checkpoint, backend="openvino", precision="fp32", cache_dir=cache, warmup_runs=0)
    assert again._model is None  # still the prepared entry: only the compiled blob was made again
    _same_prediction(first, again)


def test_mock_camera_fixed_images_are_cached_exactly_and_rebuilt_when_cut(tmp_path):
    from drivers_mock import testing
    from drivers_mock.lighting import lighting
    from drivers_mock.render import ZED_HD720, Renderer, _fixed_path, _load_fixed, _save_fixed
    from drivers_mock.scene import Scene

    scene = Scene(testing.tiny_world(), cache_dir=tmp_path)
    light = lighting("evening", 2)
    cold = Renderer(scene, light, seed=2)
    path = _fixed_path(tmp_path, 2, light, ZED_HD720)
    assert path.is_file()
    warm = Renderer(scene, light, seed=2)
    a, b = cold.render(1.0, 0.0, 0.1, 4), warm.render(1.0, 0.0, 0.1, 4)
    np.testing.assert_array_equal(a.bgr, b.bgr)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.depth, b.depth)
    shapes = warm._fixed_shapes()
    assert _load_fixed(path, shapes) is not None
    path.write_bytes(path.read_bytes()[:5000])  # cut short (killed while writing without the rename)
    assert _load_fixed(path, shapes) is None  # -> made again, as on a cold start
    bad = {k: v[..., :1] if v.ndim == 3 else v for k, v in cold._make_fixed(2).items()}
    _save_fixed(path, bad)
    assert _load_fixed(path, shapes) is None  # other shapes: made again
    assert _fixed_path(tmp_path, 3, light, ZED_HD720) != path  # another seed, another file
