"""``deepipc eval-offline``: the paper's offline test (Table 3) on the test recordings.

    deepipc eval-offline --checkpoint checkpoints/deepipc_lite.pt --recordings runs/recordings/test

Every selected test run (``deepipc collect --split test``: three run seeds per route and condition) is replayed
sample by sample, in time order, through the network and the control policy (``deepipc.evaluate``); per
condition the table gives mean +- std over the runs of the total metric, IoU, the waypoint / steering / throttle
MAE and the latency. Writes ``OUT/offline.md``, ``.json``, ``.csv`` and ``offline_runs.csv`` (``--out``; by default a
new ``runs/eval-offline-<time>/``, so the committed ``results/`` change only with ``--out results``); ``--json`` prints
one line with, per condition, ``tm_mean``, ``iou_mean``, ``mae_wp``, ``mae_st``, ``mae_th``, ``latency_ms``.
The checkpoint may hold any registered model (``deepipc``, ``aim-mt``, ``huang``: :mod:`deepipc.models`); a model
without waypoints (Huang) has no MAE_wp (NaN in the JSON, "-" in the table).

Where the test drives hold the expert's mid-drive stops (among moving agents: a person stepping out), a second
table says whether the model's plan stopped where the expert's did, and how often it stopped while the expert drove
on (``deepipc.evaluate.stop_figures``): the offline view of the online test's take-overs for moving agents. Each
run's counts are in ``offline_runs.csv`` and in ``per_run`` of the JSON.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "deepipc_lite.pt"
RUNS = "runs"  # where an evaluation without --out writes, as `deepipc launch` does its runs


def out_dir(args: argparse.Namespace, command: str) -> Path:
    """``--out`` when given, else a new run folder ``runs/<command>-<time>/`` (made now, so it is named at the
    start of a long evaluation)."""
    from bus.files import new_run_dir

    return Path(args.out) if args.out is not None else new_run_dir(RUNS, f"{command}-")


def add_common(p: argparse.ArgumentParser) -> None:
    from drivers_mock.cli_args import add_world_source

    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="model checkpoint (default the shipped one)")
    add_world_source(p)
    p.add_argument("--routes", default=None, help="test-route names or 0-based indices, comma-separated (default all)")
    p.add_argument("--conditions", default="noon,evening")
    p.add_argument("--runs", type=int, default=3, help="runs per route and condition (default 3)")
    p.add_argument("--out", default=None,
                   help=f"folder for the tables (default a new {RUNS}/<command>-<time>/; the committed tables of "
                        "the shipped checkpoint are updated only when told, e.g. --out results)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", action="store_true", help="print the per-condition summary as one JSON line, last")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common(p)
    p.add_argument("--recordings", nargs="*", default=["runs/recordings/test"], help="test MCAP files or folders")
    p.add_argument("--cache", default="runs/cache")
    p.add_argument("--limit", type=int, default=None, help="samples per run at most (quick checks)")
    p.add_argument("--every", type=int, default=1,
                   help="evaluate every k-th sample of each run (default 1 = all; the PID then steps at 4/k Hz)")
    p.add_argument("--split", default="test", choices=("test", "trainval"),
                   help="whose routes to replay (default test; trainval: the drives a model was trained on, e.g. "
                        "to see whether it learnt the expert's stops where it was taught them)")


def test_routes(args, world=None) -> list[str]:
    from drivers_mock.cli_args import world_from_args
    from study.collect import select_routes

    world = world or world_from_args(args)
    names = world.route_names(getattr(args, "split", "test"))
    return select_routes(names, args.routes) if args.routes else names


def world_fields(world) -> dict:
    """What an evaluation's JSON says of the world it ran in (``drivers_mock.world.recorded_in`` reads it back)."""
    return {"world_seed": world.seed, "world_hash": world.content_hash, "world_source": str(world.source)}


def world_named(args) -> str:
    """How tables and messages name the world of ``--world`` / ``--world-seed``."""
    return f"world file {args.world}" if args.world else f"world seed {args.world_seed}"


def command_line() -> str:
    argv = sys.argv
    if argv[1:2] and argv[1] in ("eval-offline", "eval-online", "train", "collect", "compare"):
        return "deepipc " + " ".join(shlex.quote(a) for a in argv[1:])
    return " ".join(shlex.quote(a) for a in argv)


def run(args: argparse.Namespace) -> int:
    import torch

    from deepipc.checkpoint import load_checkpoint
    from deepipc.dataset import DrivingDataset
    from deepipc.evaluate import (OFFLINE_COLUMNS, evaluate_offline_run, markdown_table, stops_table,
                                   sum_stop_counts, summarize, write_results)
    from drivers_mock.cli_args import world_from_args
    from drivers_mock.world import recorded_in
    from study.dataset_build import build_cache

    if args.threads:
        torch.set_num_threads(args.threads)
    ckpt = load_checkpoint(args.checkpoint)  # any registered model: the checkpoint names it
    if ckpt.model_name == "deepipc":
        weights, origin = ckpt.metadata.resolved_policy_weights()
        policy_note = f"policy betas from {origin}: {weights}"
    else:
        weights, policy_note = None, f"{ckpt.model_name} drives with its own controller (deepipc.models)"
    world = world_from_args(args)
    routes = test_routes(args, world)
    conds = [c for c in args.conditions.split(",") if c]
    runs = build_cache(args.recordings, args.cache, log=lambda s: print(s, file=sys.stderr))
    chosen = []
    for r in runs:
        m = r.meta
        if m.get("route") not in routes or m.get("condition") not in conds:
            continue
        if not recorded_in(m, world):  # another town's drive of a route of the same name
            continue
        chosen.append(r)
    # the first --runs run seeds of each route and condition
    chosen.sort(key=lambda r: (r.meta["condition"], r.meta["route"], r.meta.get("run_seed") or 0))
    per: dict = {}
    sel = []
    for r in chosen:
        k = (r.meta["route"], r.meta["condition"])
        per[k] = per.get(k, 0) + 1
        if per[k] <= args.runs:
            sel.append(r)
    if not sel:
        print(f"no test recordings for routes {routes} and conditions {conds} in {args.recordings}", file=sys.stderr)
        return 2
    out = out_dir(args, "eval-offline")
    print(f"tables will go to {out}/", file=sys.stderr)
    results = []
    for r in sel:
        t0 = time.perf_counter()
        ds = DrivingDataset([r], ckpt.config, every=args.every)
        res = evaluate_offline_run(ckpt.model, ds, policy_weights=weights, limit=args.limit, stops=ds.stop_sets())
        res.update(route=r.meta["route"], condition=r.meta["condition"], run_seed=r.meta.get("run_seed"),
                   recording=r.meta.get("source"))
        results.append(res)
        print(f"{r.meta['route']} {r.meta['condition']} r{r.meta.get('run_seed')}: TM {res['tm']:.4f} IoU "
              f"{res['iou']:.4f} wp {res['mae_wp']:.4f} st {res['mae_st']:.4f} th {res['mae_th']:.4f} "
              f"{res['latency_ms']:.1f} ms ({res['samples']} samples, {time.perf_counter() - t0:.0f} s)"
              + (f"; stopped with the expert {res['stop_short']}/{res['stop_samples']}" if res["stop_samples"] else ""),
              file=sys.stderr)
    # Table 3 is over the runs: each run's metrics first (all its routes), then mean +- std over the runs.
    by_run: dict = {}
    for res in results:
        by_run.setdefault((res["condition"], res["run_seed"]), []).append(res)
    run_rows = []
    for (cond, seed), rs in by_run.items():
        tot = sum(x["samples"] for x in rs)
        row = {"condition": cond, "run_seed": seed, "routes": len(rs), "samples": tot}
        for c, _ in OFFLINE_COLUMNS:
            row[c] = sum(x[c] * x["samples"] for x in rs) / tot
        row.update(sum_stop_counts(rs))
        run_rows.append(row)
    summary = summarize(run_rows, [c for c, _ in OFFLINE_COLUMNS])
    name = Path(args.checkpoint).stem
    md = markdown_table(summary, OFFLINE_COLUMNS, "Offline test (paper Table 3)", name)
    note = (f"Checkpoint `{args.checkpoint}` (model {ckpt.model_name}, config {ckpt.config.name}, epoch "
            f"{ckpt.metadata.epoch}); {policy_note}. Routes: {', '.join(routes)}; runs per condition: "
            f"{sorted({r['run_seed'] for r in run_rows})}. TM = (1 - IoU) + MAE_st + MAE_th (paper eq. 9); "
            f"steering/throttle errors on the final policy output; latency = eager CPU forward + control, batch 1 "
            f"(sample-weighted means over the routes of each run, then mean +- std over runs)"
            f"{f'; every {args.every}th sample' if args.every > 1 else ''}"
            f"{f'; first {args.limit} samples per run' if args.limit else ''}.\n\n"
            f"Command: `{command_line()}`")
    stops_md = stops_table(run_rows, name)
    if stops_md:
        md += "\n" + stops_md
    print(md)
    paths = write_results(out, "offline", results, summary, md,
                          {"note": note, "per_run": run_rows, "checkpoint": str(args.checkpoint),
                           "model": ckpt.model_name, **world_fields(world),
                           "command": command_line()})
    print(f"wrote {', '.join(str(p) for p in paths.values())}", file=sys.stderr)
    if args.json:
        print(json.dumps({c: {"tm_mean": d["tm_mean"], "iou_mean": d["iou_mean"], "mae_wp": d["mae_wp_mean"],
                              "mae_st": d["mae_st_mean"], "mae_th": d["mae_th_mean"],
                              "latency_ms": d["latency_ms_mean"], "runs": d["runs"]}
                          for c, d in summary.items()}))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="deepipc eval-offline", description=__doc__.split("\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
