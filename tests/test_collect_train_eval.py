"""collect -> dataset -> train -> eval-offline -> eval-online, end to end on a few seconds of driving and the tiny
config; plus the data set's errors and training resume after an interruption."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from drivers_mock import testing
from study.collect import RunSpec, collect_run

SIM_S = 7.0  # the expert drives ~8 m; frames whose +3 s is beyond the end are dropped


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("collect")
    world = testing.default_world()
    path = d / "test" / "test_01_noon_r1.mcap"
    summary = collect_run(world, RunSpec("test_01", "test", "noon", 1), path, store=(64, 128), max_s=SIM_S,
                          cache_dir=testing.cache_dir())
    return path, summary


@pytest.fixture(scope="module")
def cached(recording, tmp_path_factory):
    from study.dataset_build import build_cache

    runs = build_cache([recording[0]], tmp_path_factory.mktemp("cache"), log=lambda s: None)
    return runs


def test_collect_records_the_live_keys_and_a_4hz_camera(recording):
    from bus.mcap_io import ReadResult, iter_file, metadata_dict

    path, summary = recording
    res = ReadResult()
    counts: dict[str, int] = {}
    for rec in iter_file(path, res):
        counts[rec.channel.metadata["name"]] = counts.get(rec.channel.metadata["name"], 0) + 1
    assert res.complete
    for key in ("camera.rgbd", "sim.labels", "route.local", "whill.state", "control.manual", "sim.pose", "gnss.fix",
                "imu.raw", "imu.heading"):
        assert counts.get(key, 0) > 0, key
    assert counts["camera.rgbd"] == pytest.approx(4 * SIM_S, abs=2)
    meta = metadata_dict(res.metadata, "deepipc.collect")
    assert meta["route"] == "test_01" and meta["condition"] == "noon" and meta["store"] == "64x128"


def test_dataset_samples(cached):
    from deepipc.config import get_config
    from deepipc.dataset import DrivingDataset

    (run,) = cached
    n = run.samples
    assert n == pytest.approx(4 * (SIM_S - 3.0), abs=2)  # the last 3 s have no +3 s target
    ds = DrivingDataset(cached, get_config("tiny"))
    s = ds[n // 2]
    assert s["rgb"].shape == (3, 64, 128) and s["point_cloud"].shape == (3, 64, 128) and s["seg"].shape == (64, 128)
    assert s["rgb"].dtype == torch.float32 and 0 <= float(s["rgb"].min()) and float(s["rgb"].max()) <= 255
    assert int(s["seg"].max()) < 20
    # driving forward: waypoints ahead, increasing, wheel speeds positive; route point ahead
    wp = s["waypoints"].numpy()
    assert np.all(np.diff(wp[:, 1]) > 0) and wp[0, 1] > 0.3
    assert float(s["wheel_speeds"].min()) > 0
    assert float(s["route_points"][0, 1]) > 0
    # the localization node's placeholder before its first fix and heading (zeros, marked invalid) makes no sample
    assert run.meta["dropped"]["invalid_route"] >= 1
    assert not np.any(np.all(np.asarray(run.arrays["route"]) == 0, axis=(1, 2)))
    # the point cloud matches the full-frame preprocessing: Z is the depth, X grows to the right
    pc = s["point_cloud"].numpy()
    z = pc[2]
    ok = (z > 1) & (z < 30)
    assert ok.mean() > 0.3
    xs = pc[0][ok] / z[ok]
    cols = np.nonzero(ok)[1]
    assert np.corrcoef(xs, cols)[0, 1] > 0.99
    # a second read is served from the memory-mapped cache
    assert isinstance(run.arrays["rgb"], np.memmap)


def test_recording_without_labels_is_refused(recording, tmp_path):
    from deepipc.dataset import DatasetError
    from study.dataset_build import extract
    from bus.mcap_io import McapWriter, RecordingWriter, iter_file

    src, _ = recording
    dst = tmp_path / "nolabels.mcap"
    w = McapWriter(dst)
    rw = RecordingWriter(w)
    for rec in iter_file(src):
        if rec.channel.metadata.get("name") == "sim.labels":
            continue
        rw.write(rec.channel.topic, *rec.sample(), rec.log_time)
    w.close()
    with pytest.raises(DatasetError, match="sim.labels"):
        extract(dst)


def _trainer(cached, out, **kw):
    from deepipc.config import get_config
    from deepipc.dataset import DrivingDataset
    from deepipc.train import TrainOptions, Trainer

    ds = DrivingDataset(cached, get_config("tiny"))
    opt = TrainOptions(config="tiny", out=str(out), epochs=kw.pop("epochs", 1), seed=3, save_every_s=1e9,
                       log_every=1, threads=1, **kw)
    return Trainer(opt, ds, ds)


def test_train_resume_after_interruption_matches_an_uninterrupted_run(cached, tmp_path):
    full = _trainer(cached, tmp_path / "full")
    r_full = full.fit()
    assert r_full["stop_reason"] == "done" and r_full["epochs"] == 1
    steps = r_full["step"]
    assert steps >= 2
    for f in ("best.pt", "last.pt", "state.pt", "log.csv", "steps.csv"):
        assert (tmp_path / "full" / f).is_file(), f

    part = _trainer(cached, tmp_path / "part", stop_after_steps=1)
    r_part = part.fit()
    assert r_part["stop_reason"] == "stop_after_steps" and r_part["step"] == 1
    assert not (tmp_path / "part" / "best.pt").exists()
    resumed = _trainer(cached, tmp_path / "part", resume=True)
    r_res = resumed.fit()
    assert r_res["step"] == steps and r_res["epochs"] == 1
    a, b = full.model.state_dict(), resumed.model.state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert full.mgn.loss_weights == resumed.mgn.loss_weights
    assert r_res["best_val"] == pytest.approx(r_full["best_val"])


def test_resume_on_another_validation_set_restarts_the_best_checkpoint(cached, tmp_path):
    from deepipc.config import get_config
    from deepipc.dataset import DrivingDataset
    from deepipc.train import TrainOptions, Trainer

    first = _trainer(cached, tmp_path)
    first.fit()
    assert math.isfinite(first.best_val)
    same = _trainer(cached, tmp_path, resume=True)
    assert same.load_state() and same.best_val == first.best_val  # same data: the best stands
    ds = DrivingDataset(cached, get_config("tiny"))
    fewer = DrivingDataset(cached, get_config("tiny"), every=2)  # e.g. recordings added or removed
    assert len(fewer) != len(ds)
    opt = TrainOptions(config="tiny", out=str(tmp_path), epochs=2, seed=3, save_every_s=1e9, threads=1, resume=True)
    other = Trainer(opt, ds, fewer)
    assert other.load_state()
    assert other.best_val == math.inf and other.bad_epochs == 0 and other.sched.num_bad_epochs == 0
    assert other.step == first.step  # the weights and the optimiser carry on


def test_checkpoint_carries_mgn_weights_and_loads_in_the_predictor(cached, tmp_path):
    from deepipc.inference import Predictor

    tr = _trainer(cached, tmp_path / "t")
    tr.fit()
    p = Predictor.load(tmp_path / "t" / "best.pt")
    assert p.policy_weights_origin == "checkpoint policy_weights"
    assert p.metadata.loss_weights is not None and sum(p.metadata.loss_weights.values()) == pytest.approx(4.0)
    assert p.metadata.extra["train_samples"] == len(tr.train_set)


@pytest.fixture(scope="module")
def checkpoint(cached, tmp_path_factory):
    out = tmp_path_factory.mktemp("train")
    _trainer(cached, out).fit()
    return out / "best.pt"


def test_fine_tune_starts_from_a_checkpoints_weights_and_loss_weights(cached, checkpoint, tmp_path):
    from deepipc.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from deepipc.config import get_config
    from deepipc.model import DeepIPC

    ck = load_checkpoint(checkpoint)
    tuned = _trainer(cached, tmp_path / "ft", init=str(checkpoint))
    for k, v in ck.model.state_dict().items():
        assert torch.equal(tuned.model.state_dict()[k], v), k
    assert tuned.mgn.loss_weights == pytest.approx(ck.metadata.loss_weights)
    assert tuned.step == 0 and tuned.optim.state_dict()["state"] == {}  # a fresh optimiser
    r = tuned.fit()
    assert r["step"] > 0 and (tmp_path / "ft" / "best.pt").is_file()
    # a checkpoint of another config is refused by name, and so is --imagenet beside --init
    other = save_checkpoint(tmp_path / "lite.pt", DeepIPC(get_config("lite")))
    with pytest.raises(CheckpointError, match="lite"):
        _trainer(cached, tmp_path / "bad", init=str(other))
    with pytest.raises(ValueError, match="imagenet"):
        _trainer(cached, tmp_path / "bad", init=str(checkpoint), imagenet="x.pth")


def test_eval_offline_end_to_end(recording, checkpoint, tmp_path, capsys):
    from study import eval_offline

    p = argparse.ArgumentParser()
    eval_offline.add_arguments(p)
    args = p.parse_args(["--checkpoint", str(checkpoint), "--recordings", str(recording[0]), "--cache",
                         str(tmp_path / "cache"), "--routes", "0", "--conditions", "noon", "--runs", "1",
                         "--out", str(tmp_path / "res"), "--json", "--threads", "1"])
    args.world_cache = str(testing.cache_dir())
    assert eval_offline.run(args) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    d = json.loads(last)["noon"]
    for k in ("tm_mean", "iou_mean", "mae_wp", "mae_st", "mae_th", "latency_ms"):
        assert np.isfinite(d[k]), k
    assert 0 <= d["iou_mean"] <= 1
    assert d["tm_mean"] == pytest.approx(1 - d["iou_mean"] + d["mae_st"] + d["mae_th"])
    assert "| best | noon | 1 |" in (tmp_path / "res" / "offline.md").read_text()
    assert json.loads((tmp_path / "res" / "offline.json").read_text())["summary"]["noon"]["runs"] == 1


def test_eval_online_end_to_end(checkpoint, tmp_path, capsys):
    from study import eval_online

    p = argparse.ArgumentParser()
    eval_online.add_arguments(p)
    args = p.parse_args(["--checkpoint", str(checkpoint), "--routes", "test_02", "--conditions", "evening",
                         "--runs", "1", "--max-s", "3", "--out", str(tmp_path / "res"), "--json", "--threads", "1"])
    args.world_cache = str(testing.cache_dir())
    assert eval_online.run(args) == 0
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["evening"]
    assert set(d) >= {"interventions_mean", "intervention_s_mean", "completed_fraction", "collisions"}
    assert d["completed_fraction"] == 0.0  # 3 s is not enough to finish a route
    res = json.loads((tmp_path / "res" / "online.json").read_text())
    assert (res["backend"], res["precision"]) == ("eager", "fp32")  # the table says what ran it
    rec = res["runs"][0]
    assert rec["plans"] >= 4  # the model drove (4 Hz) after its startup grace
    assert (tmp_path / "res" / "online" / "test_02_evening_r1.png").is_file()


def test_eval_online_refuses_calibration_without_int8(checkpoint, tmp_path):
    from study import eval_online

    p = argparse.ArgumentParser()
    eval_online.add_arguments(p)
    args = p.parse_args(["--checkpoint", str(checkpoint), "--backend", "openvino", "--precision", "fp32",
                         "--calibration", str(tmp_path), "--out", str(tmp_path / "res")])
    with pytest.raises(SystemExit, match="--calibration is for --precision int8"):
        eval_online.run(args)
    assert not (tmp_path / "res").exists()  # refused before a model or a run folder was made


def test_eval_online_over_two_towns_writes_each_towns_table_and_one_over_both(checkpoint, tmp_path, capsys):
    from study import eval_online

    p = argparse.ArgumentParser()
    eval_online.add_arguments(p)
    out = tmp_path / "res"
    args = p.parse_args(["--checkpoint", str(checkpoint), "--world-seeds", "1,2", "--routes", "0",
                         "--conditions", "noon", "--runs", "1", "--max-s", "2", "--out", str(out), "--json",
                         "--threads", "1", "--no-plots"])
    args.world_cache = str(testing.cache_dir())
    assert eval_online.run(args) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(line) == {"1", "2"} and set(line["1"]["noon"]) >= {"interventions_mean", "completed_fraction"}
    for ws in (1, 2):
        town = json.loads((out / f"town_{ws}" / "online.json").read_text())
        assert town["world_seed"] == ws and [r["world_seed"] for r in town["runs"]] == [ws]
        assert town["runs"][0]["expert_completed"] is False  # checked by default with several towns; 2 s is short
    towns = json.loads((out / "towns.json").read_text())
    assert [(r["town"], r["condition"]) for r in towns["rows"]] == [(1, "noon"), (2, "noon"), ("all", "noon")]
    assert towns["rows"][-1]["blocked"] == 2  # the expert does not finish a route in 2 s either: nothing scored
    assert (out / "towns.csv").read_text().count("\n") == 4 and "| **all** | noon |" in (out / "towns.md").read_text()


@pytest.mark.parametrize("command", ["eval-offline", "eval-online"])
def test_an_evaluation_without_out_gets_a_new_run_folder_never_results(command, tmp_path, monkeypatch):
    """The committed results/ are the shipped checkpoint's: an evaluation writes there only when told to."""
    from nodes.cli import build_parser
    from study.eval_offline import out_dir

    monkeypatch.chdir(tmp_path)
    args = build_parser(command).parse_args([command])
    first, second = out_dir(args, command), out_dir(args, command)
    for d in (first, second):
        assert d.is_dir() and d.parent == Path("runs") and d.name.startswith(f"{command}-"), d
    assert first != second  # two in the same second get a folder each
    assert not (tmp_path / "results").exists()
    told = build_parser(command).parse_args([command, "--out", "results/online_noon"])
    assert out_dir(told, command) == Path("results/online_noon")


def test_dead_steering_unit_is_revived(cached, tmp_path):
    tr = _trainer(cached, tmp_path / "r")
    from deepipc.train import _collate

    batch = _collate([tr.train_set[i] for i in range(8)])
    inputs, targets = tr._batch(batch)
    with torch.no_grad():
        tr.model.control_head.fc2.bias[0] = -100.0  # steering unit dead for every input
    assert "steering" in tr.revive_control_head(inputs, targets)
    tr.model.eval()
    with torch.no_grad():
        out = tr.model(*inputs)
    st = out.mlp_steering
    assert float((st > -1).float().mean()) > 0.5  # alive again: steering no longer pinned at -1
    assert tr.revive_control_head(inputs, targets) == []  # healthy: no-op


def test_protocol_runs_and_extra_seeds():
    from study.collect import parse_seeds, protocol

    world = testing.default_world()
    n_tv, n_test = len(world.route_names("trainval")), len(world.route_names("test"))
    paper = protocol(world)
    assert len(paper) == 2 * (n_tv + 3 * n_test)
    assert {s.run_seed for s in paper if s.split == "trainval"} == {0}
    assert {s.run_seed for s in paper if s.split == "test"} == {1, 2, 3}
    # a second day of the train-val routes: other seeds, the same routes and conditions
    extra = protocol(world, ("trainval",), conditions=("noon",), seeds=parse_seeds("10, 12"))
    assert [(s.run_seed, s.condition) for s in extra[:2]] == [(10, "noon"), (12, "noon")]
    assert len(extra) == 2 * n_tv and {s.split for s in extra} == {"trainval"}
    assert extra[0].stem == f"{world.route_names('trainval')[0]}_noon_r10"
    for bad in ("", "a", "1,-2", "3,3"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_seeds(bad)


def test_interrupted_collection_leaves_no_half_written_run(tmp_path, monkeypatch, capsys):
    import study.collect as C
    from bus.lockstep import Lockstep

    world = testing.default_world()
    path = tmp_path / "test" / "test_01_noon_r1.mcap"

    def interrupted(self, *a, **k):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(Lockstep, "run_until", interrupted)
        with pytest.raises(KeyboardInterrupt):
            collect_run(world, RunSpec("test_01", "test", "noon", 1), path, store=(64, 128), max_s=SIM_S,
                        cache_dir=testing.cache_dir())
    assert list(tmp_path.rglob("*")) == [path.parent]  # neither the .mcap nor its .part

    # the CLI stops at the interruption, says so, and exits 130 (the runs before it stay)
    done = []

    def fake_run(world, spec, path, **kw):
        if done:
            raise KeyboardInterrupt
        done.append(spec)
        return {"completed": True, "sim_s": 1.0, "wall_s": 1.0, "frames": 1, "bytes": 1}

    monkeypatch.setattr(C, "collect_run", fake_run)
    p = argparse.ArgumentParser()
    C.add_arguments(p)
    args = p.parse_args(["--out", str(tmp_path), "--split", "test", "--conditions", "noon",
                         "--world-cache", str(testing.cache_dir())])
    assert C.run(args) == 130
    assert len(done) == 1 and "interrupted: 1 runs recorded" in capsys.readouterr().err


def test_route_section_and_obstacle_starts(tmp_path):
    from drivers_mock.world import WorldError
    from study.collect import obstacle_starts, protocol
    from study.dataset_build import build_cache

    world = testing.default_world()
    r = world.route("trainval_05")
    sec = r.section(1, 3)
    assert np.array_equal(sec.xy, r.xy[1:4]) and np.array_equal(sec.latlon, r.latlon[1:4])
    assert np.linalg.norm(sec.path_xy[0] - r.xy[1]) < 1.0 and np.linalg.norm(sec.path_xy[-1] - r.xy[3]) < 1.0
    assert 20.0 < sec.length_m < 30.0
    for bad in ((3, 3), (-1, 2), (2, len(r.xy))):
        with pytest.raises(WorldError):
            r.section(*bad)

    starts = obstacle_starts(world, "trainval_05", 0)
    assert (1, 3) in starts and all(0 < a < b < len(r.xy) for a, b in starts)
    specs = protocol(world, ("trainval",), routes="trainval_05", conditions=("noon",), starts="obstacles")
    assert [s.section for s in specs] == starts and specs[0].stem == "trainval_05_noon_r0_p01-03"

    # the expert starts at standstill at route point 1 and goes round what stands in the lane
    path = tmp_path / "trainval" / f"{specs[0].stem}.mcap"
    summary = collect_run(world, specs[0], path, store=(64, 128), max_s=60.0, cache_dir=testing.cache_dir())
    assert summary["completed"] and summary["section"] == [1, 3]
    run = build_cache([path], tmp_path / "cache", log=lambda s: None)[0]
    steering = np.asarray(run.arrays["steering"])
    assert np.abs(steering[:16]).max() > 0.3  # a swerve in the first 4 s
    assert run.meta["route"] == "trainval_05"


def test_a_rebuilt_cache_replaces_the_stale_one(recording, tmp_path, monkeypatch):
    """A new extraction rule rebuilds every cache; the old folders go, or a full data set's cache doubles on disk.
    A cache of another recording with the same file name stays."""
    import shutil

    from study import dataset_build

    src, _ = recording
    root = tmp_path / "cache"
    (old,) = dataset_build.build_cache([src], root, log=lambda s: None)
    other_dir = tmp_path / "elsewhere"
    other_dir.mkdir()
    other = other_dir / src.name
    shutil.copy(src, other)
    (kept,) = dataset_build.build_cache([other], root, log=lambda s: None)
    assert old.folder != kept.folder and old.folder.parent == kept.folder.parent == root
    half = root / f"{src.stem}-0000beef"  # an unfinished folder (no meta.json): not ours to judge
    half.mkdir()
    monkeypatch.setattr(dataset_build, "EXTRACT_VERSION", dataset_build.EXTRACT_VERSION + 1)
    said = []
    (new,) = dataset_build.build_cache([src], root, log=said.append)
    assert new.folder != old.folder and (new.folder / "meta.json").is_file()
    assert not old.folder.exists() and kept.folder.exists() and half.exists()
    assert any("removed the stale cache" in s and str(old.folder) in s for s in said)


def test_a_world_file_drives_collect_and_both_evaluations(checkpoint, tmp_path, capsys):
    """``--world FILE`` (a scenario a person wrote: here a straight test road with a pedestrian crossing it) on
    collect, eval-offline and eval-online; the recordings and results name the file's content hash, and the
    offline test takes only the recordings of that world."""
    from drivers_mock.geo import GeoOrigin
    from study import collect as C, eval_offline, eval_online

    route = {"name": "test_straight", "region": "test",
             "points": GeoOrigin(**testing.ORIGIN).to_latlon([[0.0, 0.0], [12.0, 0.0], [24.0, 0.0]]).tolist()}
    person = {"kind": "person", "path": [[10.0, 4.0], [10.0, -4.0]], "speed_mps": 1.0, "start_s": 0.5}
    world = testing.tiny_world(routes=[route], agents=[person])
    path = world.save(tmp_path / "scenario.json")
    cache = str(testing.cache_dir())

    def parse(module, argv):
        p = argparse.ArgumentParser()
        module.add_arguments(p)
        return p.parse_args(argv)

    rec = tmp_path / "rec"
    assert C.run(parse(C, ["--out", str(rec), "--world", str(path), "--split", "test", "--conditions", "noon",
                           "--runs", "1", "--max-s", "40", "--store", "64x128", "--agents", "moving",
                           "--world-cache", cache])) == 0
    mcap = rec / "test" / "test_straight_noon_r1_moving.mcap"
    assert mcap.is_file()
    base = ["--checkpoint", str(checkpoint), "--world", str(path), "--conditions", "noon", "--runs", "1",
            "--threads", "1", "--world-cache", cache]
    assert eval_offline.run(parse(eval_offline, base + ["--recordings", str(rec / "test"), "--cache",
                                                        str(tmp_path / "cache"), "--out", str(tmp_path / "off")])) == 0
    off = json.loads((tmp_path / "off" / "offline.json").read_text())
    assert off["world_hash"] == world.content_hash and off["world_source"] == str(path)
    assert [r["route"] for r in off["runs"]] == ["test_straight"]
    assert eval_online.run(parse(eval_online, base + ["--max-s", "3", "--agents", "moving", "--no-plots",
                                                      "--out", str(tmp_path / "on")])) == 0
    on = json.loads((tmp_path / "on" / "online.json").read_text())
    assert on["world_hash"] == world.content_hash and on["runs"][0]["world_hash"] == world.content_hash
    assert on["runs"][0]["route"] == "test_straight"
    # an edited copy is another world: the recording is not its drive, and the offline test finds none
    edited = testing.tiny_world(routes=[route], agents=[{**person, "speed_mps": 0.8}]).save(tmp_path / "edited.json")
    assert eval_offline.run(parse(eval_offline, [*base[:2], "--world", str(edited), *base[4:], "--recordings",
                                                 str(rec / "test"), "--cache", str(tmp_path / "cache"),
                                                 "--out", str(tmp_path / "off2")])) == 2
    assert "no test recordings" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--world FILE drives that one world"):
        eval_online.run(parse(eval_online, base + ["--towns", "2", "--out", str(tmp_path / "on2")]))


def test_eval_offline_replays_the_training_routes_with_split_trainval():
    """``--split trainval`` replays the drives a model was taught on (did it learn the expert's stops there?)."""
    from study import eval_offline

    p = argparse.ArgumentParser()
    eval_offline.add_arguments(p)
    train = eval_offline.test_routes(p.parse_args(["--split", "trainval"]))
    test = eval_offline.test_routes(p.parse_args([]))
    assert train and all(n.startswith("trainval_") for n in train)
    assert test and all(n.startswith("test_") for n in test)
    with pytest.raises(SystemExit):
        p.parse_args(["--split", "val"])
