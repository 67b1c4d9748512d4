"""``deepipc compare``: the paper's comparative study, any registered models side by side (Tables 2, 3 and 4).

    deepipc compare --checkpoint checkpoints/deepipc_lite.pt --checkpoint A.pt --checkpoint B.pt
    deepipc compare --train-first lite --recordings runs/recordings/trainval --steps 20000   # deepipc, aim-mt, huang
    deepipc compare --checkpoint A.pt --checkpoint B.pt --from runs/compare-20260101-120000  # reuse its evaluations

Every checkpoint (any model of :mod:`deepipc.models`; the checkpoint names it) runs the same offline test
(``deepipc eval-offline``'s function, on ``--test-recordings``) and the same online test (``deepipc eval-online``'s:
same routes, conditions, run seeds, ``--world-seed``, ``--agents`` and ``--sensor-trouble``, so the comparison can be
rerun in a town none of them was trained in, or among moving agents). The records of every model are then checked
to cover the same test drives. Table 2 gives the
parameters and the latency: median of ``--latency-repeats`` predictor calls on a synthetic 720x1280 observation (as
``bench/inference.py`` times them), the same ``--backend`` for every model (``fast``: OpenVINO for all three, each
in the default precision, bf16 where the CPU has it), the CPU named.

``--train-first CONFIG`` trains each ``--model`` (default all three) first through ``deepipc train``'s function, on
the same ``--recordings`` with the same ``--steps`` budget (whole epochs of ``--steps-per-epoch`` steps, each
validated; fewer steps where the data set is smaller), seed and schedule, into ``OUT/train-<model>/``; run
again with ``--out`` the same folder, it resumes an interrupted training and skips a finished one. Evaluations
already made are reused instead of run again: ``--offline-dir``/``--online-dir`` once per checkpoint (in order;
``-`` for none) or ``--from DIR`` (a compare folder whose ``DIR/<label>/offline.json``/``online.json`` exist).

Writes ``OUT/comparison.md`` (the three tables), ``comparison.csv`` (one row per model and condition),
``comparison.json`` (per model ``params``, ``latency_ms`` with ``backend`` and ``cpu``, ``offline`` and ``online``
per condition) and ``comparison.png`` (interventions per test route, grouped bars per model, beside the offline
total metric per condition). ``OUT`` is ``--out``, by default a new ``runs/compare-<time>/``.
"""

from __future__ import annotations

import argparse
import csv
import functools
import io
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

# Table 2 times torch as bench/inference.py does: OpenMP threads that busy-wait would take the cores from the next
# model's calls on a shared machine. Must be set before torch is imported (the command line imports this first).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from study.eval_offline import RUNS, command_line, out_dir, test_routes, world_named  # noqa: E402

TRAIN_DONE = "compare_train.json"  # written when a --train-first training has used its budget


class CompareError(ValueError):
    """A comparison that cannot be made as asked; the message names the checkpoint, folder or option."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from deepipc.models import MODEL_NAMES
    from drivers_mock.agents import add_agents_arg
    from drivers_mock.cli_args import add_world_source
    from drivers_mock.trouble import add_trouble_arg

    p.add_argument("--checkpoint", action="append", default=[], help="a checkpoint to compare (repeat the option)")
    p.add_argument("--offline-dir", action="append", default=[],
                   help="an eval-offline folder per checkpoint, in order ('-': evaluate); reused, not rerun")
    p.add_argument("--online-dir", action="append", default=[],
                   help="an eval-online folder per checkpoint, in order ('-': evaluate); reused, not rerun")
    p.add_argument("--from", dest="from_dirs", action="append", default=[], metavar="DIR",
                   help="an earlier compare folder: its per-model evaluations are reused")
    p.add_argument("--train-first", default=None, metavar="CONFIG", choices=("paper", "lite", "tiny"),
                   help="train each --model with this preset first (same recordings, steps and schedule)")
    p.add_argument("--model", action="append", default=None, choices=MODEL_NAMES,
                   help=f"models --train-first trains (repeat; default {', '.join(MODEL_NAMES)})")
    p.add_argument("--recordings", nargs="*", default=["runs/recordings/trainval"],
                   help="train-val recordings for --train-first")
    p.add_argument("--steps", type=int, default=None, help="--train-first: optimiser steps per model")
    p.add_argument("--steps-per-epoch", type=int, default=500,
                   help="--train-first: steps between validations (default 500; fewer where the data set is smaller)")
    p.add_argument("--seed", type=int, default=None, help="--train-first: the one seed of every training")
    p.add_argument("--val-every", type=int, default=1,
                   help="--train-first: validate on every k-th validation sample (default 1, all)")
    p.add_argument("--test-recordings", nargs="*", default=["runs/recordings/test"],
                   help="test MCAP files or folders of the offline test")
    p.add_argument("--cache", default="runs/cache")
    add_world_source(p)
    p.add_argument("--routes", default=None, help="test-route names or 0-based indices, comma-separated (default all)")
    p.add_argument("--conditions", default="noon,evening")
    p.add_argument("--runs", type=int, default=3, help="runs per route and condition (default 3)")
    p.add_argument("--limit", type=int, default=None, help="offline: samples per run at most (quick checks)")
    p.add_argument("--every", type=int, default=1, help="offline: every k-th sample")
    p.add_argument("--max-s", type=float, default=None, help="online: simulated seconds per run at most")
    p.add_argument("--stall-s", type=float, default=60.0)
    add_agents_arg(p, "the online drives")
    add_trouble_arg(p, "every online drive")
    p.add_argument("--camera-hz", type=float, default=None)
    p.add_argument("--plots", action="store_true", help="online: also each run's trajectory plot")
    p.add_argument("--backend", default="eager", help="backend of every model, online and in Table 2")
    p.add_argument("--latency-repeats", type=int, default=30, help="timed calls per model for Table 2")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default=None, help=f"output folder (default a new {RUNS}/compare-<time>/)")
    p.add_argument("--json", action="store_true", help="print comparison.json's per-model summary as one line, last")


# --- what is compared ----------------------------------------------------------------------------------------------

def _per_checkpoint(values: list[str], n: int, option: str) -> list[str | None]:
    if not values:
        return [None] * n
    if len(values) != n:
        raise CompareError(f"{option}: given {len(values)} times for {n} checkpoints; give it once per --checkpoint "
                           f"('-' for none)")
    return [None if v == "-" else v for v in values]


def _labels(checkpoints: list[str]) -> list[str]:
    labels = [Path(c).stem if Path(c).stem != "best" else Path(c).parent.name for c in checkpoints]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise CompareError(f"--checkpoint: two checkpoints have the label {dup[0]!r} (file or folder name); "
                           "rename one so the tables can tell them apart")
    return labels


def _read_eval(folder: str | Path, stem: str, option: str) -> dict:
    path = Path(folder) / f"{stem}.json"
    if not path.is_file():
        raise CompareError(f"{option} {folder}: no {stem}.json there")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CompareError(f"{path}: not readable as JSON ({e})") from None
    if not (isinstance(data, dict) and isinstance(data.get("summary"), dict) and isinstance(data.get("runs"), list)):
        raise CompareError(f"{path}: not an evaluation's {stem}.json (no summary and runs)")
    return data


def _train_first(args, out: Path) -> list[str]:
    """Train each model with the same data, budget and schedule (resumable) and return their best checkpoints."""
    from deepipc.models import MODEL_NAMES
    from deepipc.train import TrainOptions
    from study import train_cmd

    if args.steps is None or args.steps < 1:
        raise CompareError("--train-first needs --steps N (N >= 1), the step budget every model gets")
    if args.steps_per_epoch < 1:
        raise CompareError(f"--steps-per-epoch must be >= 1, got {args.steps_per_epoch}")
    models = args.model or list(MODEL_NAMES)
    done = []
    for name in models:
        folder = out / f"train-{name}"
        budget = {"model": name, "config": args.train_first, "steps": args.steps, "seed": args.seed,
                  "steps_per_epoch": args.steps_per_epoch, "recordings": [str(r) for r in args.recordings]}
        budget |= {"val_every": args.val_every} if args.val_every != 1 else {}  # earlier markers stay valid
        marker = folder / TRAIN_DONE
        if marker.is_file() and _budget_of(marker) == budget and (folder / "best.pt").is_file():
            print(f"{name}: trained already in {folder}", file=sys.stderr)
            done.append(str(folder / "best.pt"))
            continue
        # The budget in the trainer's own terms, so every epoch ends validated (best.pt) as in any training:
        # ceil(steps / steps-per-epoch) epochs of steps-per-epoch batches each (fewer where the data set is smaller).
        per_epoch = min(args.steps, args.steps_per_epoch)
        argv = ["--model", name, "--config", args.train_first, "--recordings", *args.recordings, "--cache", args.cache,
                "--out", str(folder), "--epochs", str(math.ceil(args.steps / per_epoch)),
                "--epoch-samples", str(per_epoch * TrainOptions().batch_size), "--val-every", str(args.val_every)]
        argv += ["--seed", str(args.seed)] if args.seed is not None else []
        argv += ["--threads", str(args.threads)] if args.threads else []
        argv += ["--resume"] if (folder / "state.pt").is_file() else []  # an interrupted training goes on
        p = argparse.ArgumentParser()
        train_cmd.add_arguments(p)
        if train_cmd.run(p.parse_args(argv)) != 0:
            raise CompareError(f"--train-first: training {name} into {folder} failed")
        if not (folder / "best.pt").is_file():
            raise CompareError(f"--train-first: training {name} left no {folder / 'best.pt'}")
        from bus.files import write_json_atomic

        write_json_atomic(marker, {**budget, "steps_done": _steps_done(folder / "state.pt")})
        done.append(str(folder / "best.pt"))
    return done


def _budget_of(marker: Path) -> dict:
    return {k: v for k, v in json.loads(marker.read_text()).items() if k != "steps_done"}


def _steps_done(state: Path) -> int:
    if not state.is_file():
        return 0
    import torch

    return int(torch.load(state, map_location="cpu", weights_only=False).get("step", 0))


# --- Table 2 -------------------------------------------------------------------------------------------------------

def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows (:mod:`deepipc.cpu`)."""
    from deepipc.cpu import detect

    return detect().model


def measure_latency(checkpoint: str, backend: str, repeats: int, threads: int | None) -> dict:
    """Median wall clock of ``Predictor.__call__`` on a raw synthetic observation, batch 1, as
    bench/inference.py times it (preprocessing, network and control)."""
    from deepipc.inference import Predictor
    from deepipc.synthetic import synthetic_observation

    if repeats < 1:
        raise CompareError(f"--latency-repeats must be >= 1, got {repeats}")
    predictor = Predictor.load(checkpoint, backend=backend, num_threads=threads)
    observations = [synthetic_observation(seed=100 + i) for i in range(min(repeats, 5))]
    predictor.reset()
    predictor(observations[0])  # one untimed call: first-call allocations are no part of the latency
    ms = []
    for i in range(repeats):
        t0 = time.perf_counter()
        predictor(observations[i % len(observations)])
        ms.append((time.perf_counter() - t0) * 1e3)
    return {"median": round(statistics.median(ms), 3), "min": round(min(ms), 3), "repeats": repeats,
            "backend": f"{predictor.backend.name}-{predictor.backend.precision}", "cpu": cpu_model(),
            "threads": threads}


# --- the evaluations -----------------------------------------------------------------------------------------------

def _eval_args(module, argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    module.add_arguments(p)
    return p.parse_args(argv)


def _common_argv(args, checkpoint: str, out: Path) -> list[str]:
    argv = ["--checkpoint", checkpoint, "--world-seed", str(args.world_seed), "--conditions", args.conditions,
            "--runs", str(args.runs), "--out", str(out)]
    argv += ["--world-cache", args.world_cache] if args.world_cache else []
    argv += ["--world", args.world] if args.world else []
    argv += ["--routes", args.routes] if args.routes else []
    argv += ["--threads", str(args.threads)] if args.threads else []
    return argv


def run_offline(args, checkpoint: str, out: Path) -> dict:
    from study import eval_offline

    argv = _common_argv(args, checkpoint, out) + ["--recordings", *args.test_recordings, "--cache", args.cache,
                                                  "--every", str(args.every)]
    argv += ["--limit", str(args.limit)] if args.limit else []
    if eval_offline.run(_eval_args(eval_offline, argv)) != 0:
        raise CompareError(f"{checkpoint}: the offline test found no test recordings in {args.test_recordings}")
    return _read_eval(out, "offline", "offline test")


def run_online(args, checkpoint: str, out: Path) -> dict:
    from study import eval_online

    argv = _common_argv(args, checkpoint, out) + ["--backend", args.backend, "--stall-s", str(args.stall_s),
                                                  "--agents", args.agents]
    argv += ["--sensor-trouble", ",".join(sorted(args.sensor_trouble))] if args.sensor_trouble else []
    argv += ["--max-s", str(args.max_s)] if args.max_s is not None else []
    argv += ["--camera-hz", str(args.camera_hz)] if args.camera_hz else []
    argv += [] if args.plots else ["--no-plots"]
    if eval_online.run(_eval_args(eval_online, argv)) != 0:
        raise CompareError(f"{checkpoint}: the online test failed")
    return _read_eval(out, "online", "online test")


def other_world(result: dict, args, world) -> str | None:
    """None when an evaluation ran in this comparison's world (``--world`` or ``--world-seed``), else what it ran
    in. ``world``: a callable giving this comparison's world (generated only when a result records a hash)."""
    recorded = result.get("world_hash")
    if recorded:
        w = world()
        if recorded == w.content_hash:
            return None
        seed = result.get("world_seed")
        return f"world seed {seed} ({result.get('world_source')})" if seed is not None else \
            f"world file {result.get('world_source')}"
    if args.world:  # an older result names only a seed: it cannot show that it drove this file
        return f"world seed {world_seed_of(result)} (it records no world hash)"
    seed = world_seed_of(result)
    return None if seed == args.world_seed else f"world seed {seed}"


def _world_of(report: dict) -> str:
    """The world a comparison report names (one from before ``--world`` names only its seed)."""
    return report.get("world") or f"world seed {report['world_seed']}"


def world_seed_of(result: dict) -> int:
    """The world seed an evaluation ran in, read from the command it records (the default when it names none)."""
    import shlex

    from drivers_mock.world import DEFAULT_WORLD_SEED

    words = shlex.split(str(result.get("command", "")))
    for i, w in enumerate(words):
        if w == "--world-seed" and i + 1 < len(words):
            return int(words[i + 1])
        if w.startswith("--world-seed="):
            return int(w.split("=", 1)[1])
    return DEFAULT_WORLD_SEED


def scenarios_of(result: dict) -> set[tuple[str, tuple[str, ...]]]:
    """The (agents, sensor trouble) of an online evaluation's drives; records from before either existed were
    static and without trouble."""
    return {(r.get("agents", "static"), tuple(sorted(r.get("sensor_trouble", ())))) for r in result["runs"]}


def drives(result: dict) -> list[tuple]:
    """The test drives an evaluation's records cover: (route, condition, run seed), sorted."""
    return sorted((r.get("route"), r.get("condition"), r.get("run_seed")) for r in result["runs"])


def check_asked_drives(result: dict, kind: str, label: str, routes: list[str], conds: list[str], runs: int) -> None:
    """A reused evaluation must be of the drives this comparison asks for: online exactly every route, condition and
    run seed; offline (which has the test recordings there are) nothing outside them."""
    got = drives(result)
    if kind == "online":
        asked = sorted((r, c, s) for c in conds for r in routes for s in range(1, runs + 1))
        if got != asked:
            raise CompareError(f"{label}: its online results drove {len(got)} runs, not the {len(asked)} asked for "
                               f"(routes {routes}, conditions {conds}, --runs {runs})")
        return
    outside = [d for d in got if d[0] not in routes or d[1] not in conds or (d[2] or 0) > runs]
    if outside:
        raise CompareError(f"{label}: its offline results include drives outside routes {routes}, conditions "
                           f"{conds}, --runs {runs}: {outside[:3]}")


def check_same_drives(models: list[dict], kind: str) -> None:
    first = models[0]
    for m in models[1:]:
        a, b = drives(first[kind]), drives(m[kind])
        if a != b:
            only = sorted(set(a) ^ set(b))
            raise CompareError(f"{kind}: {m['label']} and {first['label']} were not tested on the same drives "
                               f"(differing: {only[:4]}{' ...' if len(only) > 4 else ''}); evaluate them with the "
                               "same routes, conditions, runs and recordings")


# --- the tables ----------------------------------------------------------------------------------------------------

def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _pm(d: dict, col: str) -> str:
    mean, std = d.get(f"{col}_mean"), d.get(f"{col}_std")
    if mean is None or (isinstance(mean, float) and not math.isfinite(mean)):
        return "-"
    return f"{_fmt(mean)} +- {_fmt(std)}" if std is not None else _fmt(mean)


def _table(title: str, header: list[str], rows: list[list[str]]) -> str:
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def markdown(report: dict) -> str:
    from deepipc.evaluate import OFFLINE_COLUMNS, ONLINE_COLUMNS

    models = report["models"]
    cpu = models[0]["latency_ms"]["cpu"]
    t2 = _table(f"Table 2: parameters and latency (median of {models[0]['latency_ms']['repeats']} calls, batch 1, "
                f"{cpu})", ["model", "architecture", "config", "parameters", "latency (ms)", "backend"],
                [[m["label"], m["model"], m["config"], f"{m['params']:,}", _fmt(m["latency_ms"]["median"]),
                  m["latency_ms"]["backend"]] for m in models])
    t3 = _table("Table 3: offline test, mean +- std over runs",
                ["model", "condition", *[h for _, h in OFFLINE_COLUMNS]],
                [[m["label"], c, *[_pm(d, k) for k, _ in OFFLINE_COLUMNS]]
                 for m in models for c, d in m["offline"].items()])
    t4 = _table("Table 4: online test, mean +- std over runs", ["model", "condition", *[h for _, h in ONLINE_COLUMNS]],
                [[m["label"], c, *[_pm(d, k) for k, _ in ONLINE_COLUMNS]]
                 for m in models for c, d in m["online"].items()])
    return (f"## Model comparison\n\n{t2}\n{t3}\n{t4}\nSame test drives for every model: {_world_of(report)}, "
            f"{report['drives']['online']} online and {report['drives']['offline']} offline drives each; online with "
            f"{report.get('agents', 'static')} agents and sensor trouble "
            f"{', '.join(report.get('sensor_trouble', [])) or 'none'}.\n\nCommand: `{report['command']}`\n")


def csv_text(report: dict) -> str:
    rows = []
    for m in report["models"]:
        for cond in sorted(set(m["offline"]) | set(m["online"])):
            row = {"model": m["label"], "architecture": m["model"], "condition": cond, "params": m["params"],
                   "latency_ms": m["latency_ms"]["median"], "backend": m["latency_ms"]["backend"],
                   "cpu": m["latency_ms"]["cpu"]}
            row.update({f"offline_{k}": v for k, v in m["offline"].get(cond, {}).items()})
            row.update({f"online_{k}": v for k, v in m["online"].get(cond, {}).items()})
            rows.append(row)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def plot(report: dict, online_runs: dict[str, list[dict]], path: Path) -> Path:
    """Interventions per test route (mean over conditions and runs), grouped bars per model, beside each model's
    offline total metric per condition: one figure for the whole comparison."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = [m["label"] for m in report["models"]]
    routes = sorted({r["route"] for rs in online_runs.values() for r in rs})
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [2, 1]})
    width, top = 0.8 / len(labels), 0.0
    for i, label in enumerate(labels):
        per = [float(np.mean([r["interventions"] for r in online_runs[label] if r["route"] == rt])) for rt in routes]
        bars = ax1.bar(np.arange(len(routes)) + (i - (len(labels) - 1) / 2) * width, per, width, label=label)
        ax1.bar_label(bars, fmt="%.2g", fontsize=7)  # so a model with none shows a 0, not a missing bar
        top = max(top, *per)
    ax1.set_ylim(0, max(1.0, top * 1.15))
    ax1.set_xticks(np.arange(len(routes)), routes)
    ax1.set_ylabel("interventions per drive")
    ax1.set_title("online: interventions per test route (fewer is better)")
    ax1.legend(fontsize=8)
    conds = list(dict.fromkeys(c for m in report["models"] for c in m["offline"]))
    for i, m in enumerate(report["models"]):
        ax2.bar(np.arange(len(conds)) + (i - (len(labels) - 1) / 2) * width,
                [m["offline"].get(c, {}).get("tm_mean", math.nan) for c in conds], width, label=m["label"])
        ax2.bar_label(ax2.containers[-1], fmt="%.3g", fontsize=7)
    ax2.set_xticks(np.arange(len(conds)), conds)
    ax2.set_ylabel("total metric")
    ax2.set_title("offline: total metric (lower is better)")
    fig.suptitle(f"model comparison, {_world_of(report)}", fontsize=10)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=80, bbox_inches="tight")
    plt.close(fig)
    tmp.replace(path)
    return path


# --- the command ---------------------------------------------------------------------------------------------------

def run(args: argparse.Namespace) -> int:
    from atomic_file import write_text_atomic
    from bus.files import write_json_atomic
    from deepipc.checkpoint import load_checkpoint
    from deepipc.model import count_parameters
    from drivers_mock.cli_args import world_from_args

    out = out_dir(args, "compare")
    out.mkdir(parents=True, exist_ok=True)
    checkpoints = list(args.checkpoint)
    if args.train_first:
        checkpoints += _train_first(args, out)
    elif args.model or args.steps is not None:
        raise CompareError("--model and --steps choose what --train-first trains; give --train-first CONFIG too")
    if len(checkpoints) < 1:
        raise CompareError("nothing to compare: give --checkpoint (once per model) or --train-first")
    for c in checkpoints:
        if not Path(c).is_file():
            raise CompareError(f"--checkpoint {c}: no such file")
    offline_dirs = _per_checkpoint(args.offline_dir, len(checkpoints), "--offline-dir")
    online_dirs = _per_checkpoint(args.online_dir, len(checkpoints), "--online-dir")
    labels = _labels(checkpoints)
    loaded = [load_checkpoint(c) for c in checkpoints]  # every checkpoint refused (unknown model ...) before any test
    print(f"comparing {', '.join(f'{lb} ({ck.model_name})' for lb, ck in zip(labels, loaded))} in {out}/",
          file=sys.stderr)
    routes, conds = None, [c for c in args.conditions.split(",") if c]
    # this comparison's world, made (or read from the cache) once, when first needed
    the_world = functools.cache(lambda: world_from_args(args))
    models, online_runs = [], {}
    for path, label, ck, off_dir, on_dir in zip(checkpoints, labels, loaded, offline_dirs, online_dirs):
        for d in [*args.from_dirs, out]:  # the output folder last: a comparison run again there goes on
            off_dir = off_dir or (str(Path(d) / label) if (Path(d) / label / "offline.json").is_file() else None)
            on_dir = on_dir or (str(Path(d) / label) if (Path(d) / label / "online.json").is_file() else None)
        offline = (_read_eval(off_dir, "offline", "--offline-dir") if off_dir
                   else run_offline(args, path, out / label))
        online = _read_eval(on_dir, "online", "--online-dir") if on_dir else run_online(args, path, out / label)
        for kind, res in (("offline", offline), ("online", online)):
            other = other_world(res, args, the_world)
            if other is not None:
                raise CompareError(f"{label}: its {kind} results are from {other}, this comparison's is "
                                   f"{world_named(args)} ({'--world' if args.world else '--world-seed'})")
            arch = res.get("architecture", res.get("model")) if kind == "online" else res.get("model")
            if arch is not None and arch != ck.model_name:
                raise CompareError(f"{label}: its {kind} results are of model {arch!r}, the checkpoint holds "
                                   f"{ck.model_name!r}")
            asked = (args.agents, tuple(sorted(args.sensor_trouble)))
            if kind == "online" and scenarios_of(res) != {asked}:
                raise CompareError(f"{label}: its online results drove with (agents, sensor trouble) "
                                   f"{sorted(scenarios_of(res))}, this comparison's are {asked} (--agents, "
                                   f"--sensor-trouble)")
            routes = routes if routes is not None else test_routes(args, the_world())
            check_asked_drives(res, kind, label, routes, conds, args.runs)
        online_runs[label] = online["runs"]
        models.append({"label": label, "checkpoint": str(path), "model": ck.model_name, "config": ck.config.name,
                       "params": count_parameters(ck.model),
                       "latency_ms": measure_latency(path, args.backend, args.latency_repeats, args.threads),
                       "offline": offline["summary"], "online": online["summary"],
                       "offline_from": off_dir or str(out / label), "online_from": on_dir or str(out / label)})
        models[-1]["offline_drives"], models[-1]["online_drives"] = offline["runs"], online["runs"]
    for kind in ("offline", "online"):
        check_same_drives([{"label": m["label"], kind: {"runs": m[f"{kind}_drives"]}} for m in models], kind)
    drives_used = {k: [list(d) for d in drives({"runs": models[0][f"{k}_drives"]})] for k in ("offline", "online")}
    for m in models:
        del m["offline_drives"], m["online_drives"]
    report = {"models": models, "world_seed": the_world().seed, "world_hash": the_world().content_hash,
              "world": world_named(args),
              "agents": args.agents,
              "sensor_trouble": sorted(args.sensor_trouble), "command": command_line(),
              "drives": {k: len(v) for k, v in drives_used.items()}, "test_drives": drives_used}
    md = markdown(report)
    print(md)
    write_text_atomic(out / "comparison.md", md)
    write_text_atomic(out / "comparison.csv", csv_text(report))
    write_json_atomic(out / "comparison.json", report)
    png = plot(report, online_runs, out / "comparison.png")
    print(f"wrote {out / 'comparison.md'}, .csv, .json, {png}", file=sys.stderr)
    if args.json:
        print(json.dumps({m["label"]: {"model": m["model"], "params": m["params"],
                                       "latency_ms": m["latency_ms"]["median"]} for m in models}))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="deepipc compare", description=__doc__.split("\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
