"""The model registry (deepipc.models): every model trains, is saved and loaded by name, predicts through the
Predictor and runs through both evaluations on the tiny data set; a broken registry entry is refused."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch

from deepipc.checkpoint import CheckpointError, load_checkpoint, read_checkpoint_file, save_checkpoint
from deepipc.models import (MODEL_NAMES, REQUIRED, TABLE, BackendUnavailableError, RegistryError, UnknownModelError,
                            build_registry, get_spec)
from drivers_mock import testing
from test_collect_train_eval import cached, recording  # noqa: F401  (the tiny data set, made once per module)

SHIPPED = "checkpoints/deepipc_lite.pt"


def test_the_registry_has_the_three_models():
    assert MODEL_NAMES == ("deepipc", "aim-mt", "huang")
    assert get_spec("huang").tasks == ("seg", "st", "th") and get_spec("huang").loss_weights["st"] == 10.0
    assert get_spec("aim-mt").tasks == ("seg", "depth", "wp")
    assert get_spec("deepipc").adaptive_loss_weights and not get_spec("aim-mt").adaptive_loss_weights
    with pytest.raises(UnknownModelError, match="unknown model 'transfuser'"):
        get_spec("transfuser")


@pytest.mark.parametrize("piece", REQUIRED)
def test_an_entry_missing_a_piece_is_refused_naming_it(piece):
    entry = {k: v for k, v in TABLE["aim-mt"].items() if k != piece}
    with pytest.raises(RegistryError, match=f"model 'mine': the registry entry lacks {piece}"):
        build_registry({"mine": entry})


@pytest.mark.parametrize("change, message", [
    ({"inputs": ("rgb", "lidar")}, "inputs must be a non-empty subset"),
    ({"losses": "l1"}, "losses must be callable"),
    ({"backends": ("openvino",)}, "backends must include 'eager'"),
    ({"loss_weights": {"seg": 0.0}}, "loss_weights must map task names to positive numbers"),
    ({"presets": {"tiny": object()}}, "presets must be non-empty and all AIMMTConfig"),
    ({"speed": 3}, "unknown registry fields"),
])
def test_a_malformed_entry_is_refused_naming_the_piece(change, message):
    with pytest.raises(RegistryError, match=f"model 'mine': {message}"):
        build_registry({"mine": {**TABLE["aim-mt"], **change}})


# --- checkpoints ---------------------------------------------------------------------------------------------------

def _batch(spec, config, seed=0):
    g = torch.Generator().manual_seed(seed)
    h, w = config.input_height, config.input_width
    return {"rgb": torch.rand(2, 3, h, w, generator=g) * 255,
            "point_cloud": torch.rand(2, 3, h, w, generator=g) * 20,
            "route_points": torch.tensor([[[0.5, 5.0], [1.0, 10.0]], [[-4.0, 3.0], [-8.0, 4.0]]]),
            "wheel_speeds": torch.tensor([[1.0, 1.2], [0.5, 0.4]])}


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_checkpoint_round_trip_names_the_model(name, tmp_path):
    spec = get_spec(name)
    torch.manual_seed(0)
    net = spec.build("tiny").eval()
    path = save_checkpoint(tmp_path / "m.pt", net)
    assert read_checkpoint_file(path)["model"] == name
    ck = load_checkpoint(path)
    assert ck.model_name == name and type(ck.model) is spec.network and ck.config == spec.get_config("tiny")
    b = _batch(spec, ck.config)
    with torch.no_grad():
        a, c = spec.outputs(spec.forward(net, b)), spec.outputs(spec.forward(ck.model, b))
    assert torch.equal(a.seg_logits, c.seg_logits)
    other = "huang" if name != "huang" else "deepipc"
    with pytest.raises(CheckpointError, match=f"holds model {name!r}, expected {other!r}"):
        load_checkpoint(path, expected_model=other)


def test_a_checkpoint_naming_an_unknown_model_is_refused(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", get_spec("huang").build("tiny"))
    payload = torch.load(path, weights_only=True)
    payload["model"] = "transfuser"
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="holds model 'transfuser', which this code does not know"):
        load_checkpoint(path)


def test_the_shipped_checkpoint_has_no_model_name_and_loads_as_deepipc_unchanged():
    from deepipc.config import DeepIPCConfig
    from deepipc.model import DeepIPC

    payload = read_checkpoint_file(SHIPPED)
    assert "model" not in payload  # written before the registry
    ck = load_checkpoint(SHIPPED)
    assert ck.model_name == "deepipc" and type(ck.model) is DeepIPC
    reference = DeepIPC(DeepIPCConfig.from_dict(payload["config"]))
    reference.load_state_dict(payload["state_dict"], strict=True)
    reference.eval()
    b = _batch(get_spec("deepipc"), ck.config)
    args = (b["rgb"], b["point_cloud"], b["route_points"], b["wheel_speeds"])
    with torch.no_grad():
        mine, ref = ck.model(*args), reference(*args)
    assert torch.equal(mine.waypoints, ref.waypoints) and torch.equal(mine.control_raw, ref.control_raw)


# --- predictor -----------------------------------------------------------------------------------------------------

def _observation(seed=0):
    from deepipc.geometry import CameraIntrinsics
    from deepipc.observation import Observation

    rng = np.random.default_rng(seed)
    return Observation(rgb=rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8),
                       depth=rng.uniform(1, 30, (720, 1280)).astype(np.float32),
                       intrinsics=CameraIntrinsics(700, 700, 640, 360),
                       route_points=np.array([[-3.0, 4.0], [-6.0, 5.0]], np.float32),
                       wheel_speeds=np.array([1.0, 1.0], np.float32))


@pytest.mark.parametrize("name, waypoints, bev", [("deepipc", 3, True), ("aim-mt", 3, False), ("huang", 0, False)])
def test_the_predictor_runs_every_model_from_its_checkpoint(name, waypoints, bev, tmp_path):
    from deepipc.inference import Predictor
    from nodes.inference import plan_waypoints

    torch.manual_seed(1)
    path = save_checkpoint(tmp_path / "m.pt", get_spec(name).build("tiny"))
    p = Predictor.load(path, num_threads=1, warmup_runs=0)
    pred = p(_observation())
    assert pred.model_name == name and pred.has_bev is bev and pred.waypoints.shape == (waypoints, 2)
    assert -1 <= pred.steering <= 1 and 0 <= pred.throttle <= 1
    assert plan_waypoints(pred.waypoints).shape == (3, 2)
    if name == "huang":  # its commands are the chosen branch's, clipped; no PID
        assert pred.steering == pred.mlp_steering == pred.pid_steering and pred.control.agents == ("mlp",)
    if name == "aim-mt":
        assert pred.steering == pred.pid_steering and pred.control.agents == ("pid",)
    if not bev:
        with pytest.raises(ValueError, match=f"prediction \\({name}\\) carries no BEV"):
            pred.bev_class_map


@pytest.mark.parametrize("name", ["aim-mt", "huang"])
def test_a_baseline_runs_on_onnxruntime_as_eager_does(name, tmp_path):
    from deepipc.inference import Predictor
    from deepipc.runtime import openvino_available

    with pytest.raises(BackendUnavailableError, match="runs in fp32 only on onnxruntime, not 'bf16'"):
        Predictor.untrained("tiny", model=name, backend="onnxruntime", precision="bf16", warmup_runs=0)
    fast = Predictor.untrained("tiny", model=name, backend="fast", cache_dir=tmp_path, num_threads=1, warmup_runs=0)
    assert fast.backend.name == ("openvino" if openvino_available() else "onnxruntime")  # tests/test_baseline_backends
    p = Predictor.untrained("tiny", model=name, backend="onnxruntime", cache_dir=tmp_path, num_threads=1,
                            warmup_runs=1)
    assert p.backend.name == "onnxruntime" and p.backend.path.is_file()
    observations = [_observation(seed) for seed in range(3)]
    dev = p.compare_with_eager(observations)
    assert dev.frames == 3 and dev.within(waypoints_m=1e-4, controls=1e-4, seg_pixel_fraction=1e-3), dev
    eager = Predictor.untrained("tiny", model=name, backend="eager", warmup_runs=0)
    a, b = p(observations[0]), eager(observations[0])
    assert abs(a.steering - b.steering) < 1e-4 and abs(a.throttle - b.throttle) < 1e-4


def test_plan_waypoints_refuses_too_few():
    from nodes.inference import plan_waypoints

    assert plan_waypoints(np.arange(8.0).reshape(4, 2)).tolist() == [[0, 1], [2, 3], [4, 5]]
    with pytest.raises(ValueError, match="a plan needs 3 waypoints, the model gave 2"):
        plan_waypoints(np.zeros((2, 2)))


# --- training and both evaluations on the tiny data set -------------------------------------------------------------

@pytest.fixture(scope="module", params=MODEL_NAMES)
def trained(request, cached, tmp_path_factory):  # noqa: F811
    from deepipc.dataset import DrivingDataset
    from deepipc.train import TrainOptions, Trainer

    name = request.param
    ds = DrivingDataset(cached, get_spec(name).get_config("tiny"))
    out = tmp_path_factory.mktemp(f"train-{name}")
    trainer = Trainer(TrainOptions(model=name, config="tiny", out=str(out), epochs=1, seed=3, save_every_s=1e9,
                                   log_every=1, threads=1), ds, ds)
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    result = trainer.fit()
    return name, out, before, result


def test_each_model_trains_with_its_own_losses(trained):
    name, out, before, result = trained
    spec = get_spec(name)
    assert result["step"] >= 1 and math.isfinite(result["best_val"])
    ck = load_checkpoint(out / "best.pt")
    assert ck.model_name == name
    changed = [k for k, v in ck.model.state_dict().items() if v.is_floating_point() and not torch.equal(v, before[k])]
    assert changed, "no weight moved"
    assert set(ck.metadata.loss_weights) == set(spec.tasks)
    if not spec.adaptive_loss_weights:
        assert ck.metadata.loss_weights == dict(spec.loss_weights) and ck.metadata.policy_weights is None
    header = (out / "log.csv").read_text().splitlines()[0]
    assert all(f"val_{t}" in header for t in spec.tasks)


def test_a_training_state_of_another_model_is_refused(trained, cached):  # noqa: F811
    from deepipc.dataset import DrivingDataset
    from deepipc.train import TrainOptions, Trainer

    name, out, _, _ = trained
    other = "huang" if name != "huang" else "aim-mt"
    ds = DrivingDataset(cached, get_spec(other).get_config("tiny"))
    tr = Trainer(TrainOptions(model=other, config="tiny", out=str(out), epochs=2, threads=1, resume=True), ds, ds)
    with pytest.raises(ValueError, match=f"written for model {name!r}, not {other!r}"):
        tr.fit()


def test_each_model_runs_the_offline_evaluation(trained, recording, tmp_path, capsys):  # noqa: F811
    from study import eval_offline

    name, out, _, _ = trained
    p = argparse.ArgumentParser()
    eval_offline.add_arguments(p)
    args = p.parse_args(["--checkpoint", str(out / "best.pt"), "--recordings", str(recording[0]), "--cache",
                         str(tmp_path / "cache"), "--routes", "0", "--conditions", "noon", "--runs", "1",
                         "--out", str(tmp_path / "res"), "--json", "--threads", "1", "--limit", "6"])
    args.world_cache = str(testing.cache_dir())
    assert eval_offline.run(args) == 0
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["noon"]
    for k in ("tm_mean", "iou_mean", "mae_st", "mae_th", "latency_ms"):
        assert np.isfinite(d[k]), k
    assert bool(np.isfinite(d["mae_wp"])) is (name != "huang")  # Huang et al. predict no waypoints
    assert d["tm_mean"] == pytest.approx(1 - d["iou_mean"] + d["mae_st"] + d["mae_th"])
    assert json.loads((tmp_path / "res" / "offline.json").read_text())["model"] == name


def test_each_model_runs_the_online_evaluation(trained, tmp_path, capsys):
    from study import eval_online

    name, out, _, _ = trained
    p = argparse.ArgumentParser()
    eval_online.add_arguments(p)
    args = p.parse_args(["--checkpoint", str(out / "best.pt"), "--routes", "test_02", "--conditions", "evening",
                         "--runs", "1", "--max-s", "3", "--out", str(tmp_path / "res"), "--json", "--threads", "1",
                         "--no-plots"])
    args.world_cache = str(testing.cache_dir())
    assert eval_online.run(args) == 0
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["evening"]
    assert set(d) >= {"interventions_mean", "intervention_s_mean", "completed_fraction", "collisions"}
    res = json.loads((tmp_path / "res" / "online.json").read_text())
    assert res["architecture"] == name and res["runs"][0]["plans"] >= 4  # the model drove, at 4 Hz


def test_deepipc_train_model_trains_the_named_model(tmp_path, capsys, monkeypatch):
    from study import train_cmd
    from study.collect import RunSpec, collect_run
    from test_collect_train_eval import SIM_S

    rec = tmp_path / "rec" / "trainval" / "trainval_01_noon_r1.mcap"  # deepipc train reads train-val recordings
    collect_run(testing.default_world(), RunSpec("trainval_01", "trainval", "noon", 1), rec, store=(64, 128),
                max_s=SIM_S, cache_dir=testing.cache_dir())

    p = argparse.ArgumentParser()
    train_cmd.add_arguments(p)
    with pytest.raises(SystemExit):
        p.parse_args(["--model", "transfuser"])
    assert "invalid choice: 'transfuser'" in capsys.readouterr().err
    args = p.parse_args(["--model", "huang", "--config", "tiny", "--recordings", str(rec.parent),
                         "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out"), "--epochs", "1",
                         "--threads", "1", "--json"])
    monkeypatch.setattr("sys.argv", ["deepipc", "train", "--model", "huang"])
    assert train_cmd.run(args) == 0
    ck = load_checkpoint(tmp_path / "out" / "best.pt")
    assert ck.model_name == "huang" and ck.metadata.extra["options"]["model"] == "huang"
    assert ck.metadata.extra["command"] == "deepipc train --model huang"
