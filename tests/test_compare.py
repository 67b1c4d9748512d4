"""``deepipc compare`` (study.compare): tiny checkpoints of the three models on the same tiny test drives give
Tables 2-4 as markdown, CSV and JSON and one PNG; bad checkpoints, mismatched folders and drives are refused."""

from __future__ import annotations

import argparse
import csv
import json
import re

import pytest
import torch

from deepipc.checkpoint import CheckpointError, save_checkpoint
from deepipc.models import MODEL_NAMES, get_spec
from drivers_mock import testing
from study import compare
from study.compare import CompareError
from test_collect_train_eval import SIM_S, recording  # noqa: F401  (the tiny test drive, made once per module)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    compare.add_arguments(p)
    args = p.parse_args(argv)
    args.world_cache = str(testing.cache_dir())
    return args


def _common(recording_path, tmp) -> list[str]:
    return ["--test-recordings", str(recording_path), "--cache", str(tmp / "cache"), "--routes", "test_01",
            "--conditions", "noon", "--runs", "1", "--limit", "4", "--max-s", "2", "--threads", "1",
            "--latency-repeats", "2"]


def _checkpoints(folder) -> list[str]:
    paths = []
    for i, name in enumerate(MODEL_NAMES):
        torch.manual_seed(i)
        paths.append(str(save_checkpoint(folder / f"{name.replace('-', '_')}_tiny.pt", get_spec(name).build("tiny"))))
    return paths


@pytest.fixture(scope="module")
def compared(recording, tmp_path_factory):  # noqa: F811
    tmp = tmp_path_factory.mktemp("compare")
    ckpts = _checkpoints(tmp)
    out = tmp / "out"
    argv = [a for c in ckpts for a in ("--checkpoint", c)] + _common(recording[0], tmp) + ["--out", str(out)]
    assert compare.run(_args(argv)) == 0
    return tmp, ckpts, out


def test_compare_writes_every_file_with_every_field(compared):
    _, ckpts, out = compared
    report = json.loads((out / "comparison.json").read_text())
    assert [m["model"] for m in report["models"]] == list(MODEL_NAMES)
    for m, ck in zip(report["models"], ckpts):
        assert m["checkpoint"] == ck and m["config"] == "tiny"
        assert m["params"] == sum(p.numel() for p in get_spec(m["model"]).build("tiny").parameters())
        lat = m["latency_ms"]
        assert lat["median"] > 0 and lat["backend"] == "eager-fp32" and lat["cpu"] == compare.cpu_model()
        assert set(m["offline"]) == {"noon"} and set(m["online"]) == {"noon"}
        assert {"tm_mean", "iou_mean", "mae_st_mean", "mae_th_mean", "latency_ms_mean"} <= set(m["offline"]["noon"])
        assert {"interventions_mean", "intervention_s_mean", "completed_mean"} <= set(m["online"]["noon"])
    assert report["test_drives"] == {"offline": [["test_01", "noon", 1]], "online": [["test_01", "noon", 1]]}
    with open(out / "comparison.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["architecture"], r["condition"]) for r in rows] == [(n, "noon") for n in MODEL_NAMES]
    assert all(r["offline_tm_mean"] and r["online_interventions_mean"] for r in rows)


def test_each_table_has_one_row_per_model_and_condition(compared):
    _, ckpts, out = compared
    md = (out / "comparison.md").read_text()
    tables = {}
    for block in md.split("### ")[1:]:
        title, _, body = block.partition("\n")
        tables[title.split(":")[0]] = [line for line in body.splitlines() if line.startswith("| ")][1:]
    assert set(tables) == {"Table 2", "Table 3", "Table 4"}
    labels = [f"{n.replace('-', '_')}_tiny" for n in MODEL_NAMES]
    assert [r.split(" | ")[0].strip("| ") for r in tables["Table 2"]] == labels
    for t in ("Table 3", "Table 4"):
        assert [tuple(c.strip() for c in r.strip("|").split("|")[:2]) for r in tables[t]] == \
            [(lb, "noon") for lb in labels]
    assert "huang_tiny | huang | tiny" in md and " - |" in md  # Huang predicts no waypoints: no MAE_wp


def test_the_figure_is_a_png(compared):
    import matplotlib.image

    _, _, out = compared
    data = (out / "comparison.png").read_bytes()
    assert data[:8] == PNG_MAGIC
    img = matplotlib.image.imread(out / "comparison.png")
    assert img.shape[0] > 100 and img.shape[1] > 300


def test_every_model_was_tested_on_the_same_drives(compared):
    _, _, out = compared
    seen = {}
    for label in [f"{n.replace('-', '_')}_tiny" for n in MODEL_NAMES]:
        off = json.loads((out / label / "offline.json").read_text())
        on = json.loads((out / label / "online.json").read_text())
        seen[label] = ([(r["route"], r["condition"], r["run_seed"], r["recording"], r["samples"]) for r in off["runs"]],
                       [(r["route"], r["condition"], r["run_seed"], r["route_length_m"]) for r in on["runs"]])
    first = next(iter(seen.values()))
    assert first[0] and first[1] and all(v == first for v in seen.values())


def test_earlier_evaluations_are_reused_not_rerun(compared, tmp_path):
    tmp, ckpts, out = compared
    argv = [a for c in ckpts for a in ("--checkpoint", c)] + ["--from", str(out), "--out", str(tmp_path / "again"),
                                                               "--latency-repeats", "1", "--routes", "test_01",
                                                               "--conditions", "noon", "--runs", "1"]
    assert compare.run(_args(argv)) == 0
    assert sorted(p.name for p in (tmp_path / "again").iterdir()) == [
        "comparison.csv", "comparison.json", "comparison.md", "comparison.png"]  # no evaluation folder
    a = json.loads((out / "comparison.json").read_text())
    b = json.loads((tmp_path / "again" / "comparison.json").read_text())
    assert [m["offline"] for m in a["models"]] == [m["offline"] for m in b["models"]]
    assert [m["online_from"] for m in b["models"]] == [str(out / m["label"]) for m in b["models"]]


def test_folders_of_the_wrong_model_or_other_drives_are_refused(compared, tmp_path):
    tmp, ckpts, out = compared
    swapped = [str(out / "huang_tiny"), str(out / "aim_mt_tiny"), str(out / "deepipc_tiny")]
    argv = [a for c in ckpts for a in ("--checkpoint", c)] + [a for d in swapped for a in ("--offline-dir", d)]
    argv += ["--from", str(out), "--out", str(tmp_path / "x"), "--routes", "test_01", "--conditions", "noon",
             "--runs", "1"]
    with pytest.raises(CompareError, match="deepipc_tiny: its offline results are of model 'huang', the checkpoint "
                                           "holds 'deepipc'"):
        compare.run(_args(argv))
    with pytest.raises(CompareError, match="--offline-dir: given 1 times for 3 checkpoints"):
        compare.run(_args([a for c in ckpts for a in ("--checkpoint", c)] + ["--offline-dir", str(out / "x"),
                                                                              "--out", str(tmp_path / "y")]))
    a = {"label": "a", "online": {"runs": [{"route": "test_01", "condition": "noon", "run_seed": 1}]}}
    b = {"label": "b", "online": {"runs": [{"route": "test_02", "condition": "noon", "run_seed": 1}]}}
    with pytest.raises(CompareError, match=r"online: b and a were not tested on the same drives \(differing: "
                                           r"\[\('test_01', 'noon', 1\), \('test_02', 'noon', 1\)\]\)"):
        compare.check_same_drives([a, b], "online")


def test_an_unknown_model_or_a_missing_checkpoint_is_refused_by_name(tmp_path):
    good = save_checkpoint(tmp_path / "good.pt", get_spec("huang").build("tiny"))
    bad = save_checkpoint(tmp_path / "bad.pt", get_spec("huang").build("tiny"))
    payload = torch.load(bad, weights_only=True)
    payload["model"] = "transfuser"
    torch.save(payload, bad)
    out = tmp_path / "out"
    with pytest.raises(CheckpointError, match="bad.pt.*holds model 'transfuser', which this code does not know"):
        compare.run(_args(["--checkpoint", str(good), "--checkpoint", str(bad), "--out", str(out)]))
    with pytest.raises(CompareError, match=f"--checkpoint {tmp_path / 'nope.pt'}: no such file"):
        compare.run(_args(["--checkpoint", str(good), "--checkpoint", str(tmp_path / "nope.pt"), "--out", str(out)]))
    with pytest.raises(CompareError, match="two checkpoints have the label 'good'"):
        compare.run(_args(["--checkpoint", str(good), "--checkpoint", str(good), "--out", str(out)]))
    with pytest.raises(CompareError, match="--train-first needs --steps N"):
        compare.run(_args(["--train-first", "tiny", "--out", str(out)]))
    assert not list(out.glob("comparison.*"))  # nothing written for a refused comparison


def test_train_first_trains_each_model_on_the_same_budget_and_resumes(recording, tmp_path, monkeypatch):  # noqa: F811
    from deepipc.checkpoint import load_checkpoint
    from study.collect import RunSpec, collect_run

    rec = tmp_path / "rec" / "trainval" / "trainval_01_noon_r1.mcap"
    collect_run(testing.default_world(), RunSpec("trainval_01", "trainval", "noon", 1), rec, store=(64, 128),
                max_s=SIM_S, cache_dir=testing.cache_dir())
    out = tmp_path / "out"
    argv = ["--train-first", "tiny", "--model", "huang", "--model", "aim-mt", "--recordings", str(rec.parent),
            "--steps", "3", "--steps-per-epoch", "2", "--seed", "3", "--val-every", "2", "--out", str(out)]
    argv += _common(recording[0], tmp_path)
    monkeypatch.setattr("sys.argv", ["deepipc", "compare"])
    assert compare.run(_args(argv)) == 0
    report = json.loads((out / "comparison.json").read_text())
    assert [m["model"] for m in report["models"]] == ["huang", "aim-mt"]
    for name in ("huang", "aim-mt"):
        ck = load_checkpoint(out / f"train-{name}" / "best.pt")
        assert ck.model_name == name and ck.metadata.extra["options"]["seed"] == 3
        done = json.loads((out / f"train-{name}" / compare.TRAIN_DONE).read_text())
        assert done["steps"] == 3 and done["steps_done"] == 4  # 2 epochs of 2 steps (16 samples, batch 8)
        assert done["val_every"] == 2 and ck.metadata.extra["options"]["val_every"] == 2
        assert len((out / f"train-{name}" / "log.csv").read_text().splitlines()) == 3  # validated each epoch
    # run again into the same folder: trainings and evaluations are found there, nothing is trained or driven again
    before = {n: (out / f"train-{n}" / "best.pt").stat().st_mtime_ns for n in ("huang", "aim-mt")}
    assert compare.run(_args(argv)) == 0
    assert before == {n: (out / f"train-{n}" / "best.pt").stat().st_mtime_ns for n in ("huang", "aim-mt")}


def test_reused_results_of_other_drives_than_asked_are_refused(compared, tmp_path):
    _, ckpts, out = compared
    argv = [a for c in ckpts for a in ("--checkpoint", c)] + ["--from", str(out), "--out", str(tmp_path / "x"),
                                                               "--conditions", "noon"]
    with pytest.raises(CompareError, match=r"deepipc_tiny: its offline results include drives outside routes "
                                           r"\['test_02'\]"):
        compare.run(_args(argv + ["--routes", "test_02"]))
    with pytest.raises(CompareError, match=r"deepipc_tiny: its online results drove 1 runs, not the 2 asked for"):
        compare.run(_args(argv + ["--routes", "test_01", "--runs", "2"]))


def test_results_from_another_town_are_refused(compared, tmp_path):
    _, ckpts, out = compared
    argv = [a for c in ckpts for a in ("--checkpoint", c)] + ["--from", str(out), "--world-seed", "7",
                                                               "--out", str(tmp_path / "x")]
    with pytest.raises(CompareError, match=r"deepipc_tiny: its offline results are from world seed 0 \(.*\), "
                                           r"this comparison's is world seed 7 \(--world-seed\)"):
        compare.run(_args(argv))


def test_a_world_file_is_the_same_world_as_its_seed_until_it_is_edited(compared, tmp_path):
    """Results name the world by its content hash: the world file of the town they drove is that world (the
    comparison goes on), an edited copy of it is another (refused)."""
    from drivers_mock.world import world_for_seed

    _, ckpts, out = compared
    world = world_for_seed(0, testing.cache_dir())
    same, edited = tmp_path / "same.json", tmp_path / "edited.json"
    world.save(same)
    raw = json.loads(json.dumps(world.to_dict()))
    raw["variation"]["parked_cars"]["probability"] = 0.0  # a scenario without parked cars
    edited.write_text(json.dumps(raw))
    argv = [a for c in ckpts for a in ("--checkpoint", c)] + ["--from", str(out), "--routes", "test_01",
                                                               "--conditions", "noon", "--runs", "1",
                                                               "--latency-repeats", "1"]
    assert compare.run(_args(argv + ["--world", str(same), "--out", str(tmp_path / "a")])) == 0
    report = json.loads((tmp_path / "a" / "comparison.json").read_text())
    assert report["world"] == f"world file {same}" and report["world_hash"] == world.content_hash
    with pytest.raises(CompareError, match=r"deepipc_tiny: its offline results are from world seed 0 \(.*\), "
                                           rf"this comparison's is world file {re.escape(str(edited))} \(--world\)"):
        compare.run(_args(argv + ["--world", str(edited), "--out", str(tmp_path / "b")]))


def test_results_of_another_scenario_are_refused(compared, tmp_path):
    _, ckpts, out = compared
    argv = [a for c in ckpts for a in ("--checkpoint", c)] + ["--from", str(out), "--out", str(tmp_path / "x")]
    with pytest.raises(CompareError, match=r"deepipc_tiny: its online results drove with \(agents, sensor trouble\) "
                                           r"\[\('moving', \(\)\)\], this comparison's are \('static', \(\)\)"):
        compare.run(_args(argv + ["--agents", "static"]))
    with pytest.raises(CompareError, match=r"this comparison's are \('moving', \('gnss.float',\)\)"):
        compare.run(_args(argv + ["--sensor-trouble", "gnss.float"]))


def test_the_command_line_names_a_refused_checkpoint_in_one_line(tmp_path, capsys):
    from nodes.cli import main

    assert main(["compare", "--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: deepipc compare: --checkpoint {tmp_path / 'nope.pt'}: no such file"
