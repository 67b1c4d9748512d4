"""``deepipc eval-online``: the paper's online test (Table 4), closed loop in the simulated town.

    deepipc eval-online --checkpoint checkpoints/deepipc_lite.pt            # 6 test routes x 2 conditions x 3 runs

Each run is the live pipeline in lockstep (``bus.lockstep``, the real codec on every message): the four mock
devices (camera at its real 10 Hz), localization, the inference node with the model, the actuator (engaged at
start) and the safety driver (``drivers_mock.safety``), which takes over before a collision or leaving the route
and counts its interventions and their time. A run ends when localization reports the goal reached (completed),
after ``--max-s`` simulated seconds, or when the vehicle has made no progress for ``--stall-s`` seconds.

Per run: interventions (count, seconds), collisions (rising edges of the true pose's collision flag), route
completion and progress, a trajectory plot (``OUT/online/<route>_<condition>_r<seed>.png``: lane centre line,
route points, the run's parked vehicles and people near the route, driven path, intervention points). Per
condition: mean +- std over the runs in a markdown table, JSON and CSV (``OUT/online.*``). ``OUT`` is ``--out``, by
default a new ``runs/eval-online-<time>/`` (the committed ``results/`` change only with ``--out results/...``);
``--json`` prints one line with, per condition, ``interventions_mean``, ``intervention_s_mean``,
``completed_fraction``, ``collisions``.

Steering convention: the model and its controller steer positive = **left** (``deepipc.control``) while the bus and
the WHILL (mock and real) take positive = right (``vehicle.whill``). The inference node converts, with the one
conversion there is (``deepipc.control.model_to_bus_steering``); a checkpoint is always in the model's convention
(the data set converts the recorded bus steering with the inverse, ``bus_to_model_steering``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from drivers_mock.agents import add_agents_arg
from drivers_mock.trouble import add_trouble_arg
from study.eval_offline import add_common, command_line, out_dir
from units import NS
from vehicle.whill import SPEED_SETTING_MPS


def drive_run(world, route: str, condition: str, run_seed: int, predictor, *, model_name: str = "deepipc",
              max_s: float | None = None, stall_s: float = 60.0, camera_hz: float | None = None,
              cache_dir=None, log=None, agents: str = "static", trouble=(), yield_guard: str = "on") -> dict:
    """One closed-loop drive with the safety driver (``agents``: ``moving`` or ``static``, as ``--agents``;
    ``trouble``: sensor trouble, a ``drivers_mock.trouble`` spec, as ``--sensor-trouble``; ``yield_guard``: ``on``
    or ``off``, as ``--yield-guard``). Returns the run's record (with the driven path)."""
    from drivers_mock.safety import SafetyDriverCore
    from drivers_mock.sim import build_sim
    from nodes.actuator import ActuatorConfig, ActuatorCore
    from nodes.inference import InferenceCore, make_yield_guard
    from deepipc.route import GeoRoute
    from nodes.localization import LocalizationCore
    from bus.lockstep import Lockstep, decoded

    t0 = time.perf_counter()
    sim = build_sim(world, route=route, condition=condition, run_seed=run_seed, cache_dir=cache_dir, agents=agents,
                    trouble=trouble)
    if camera_hz:
        sim.camera.rate_hz = float(camera_hz)
    ls = Lockstep()
    for core in sim.cores:
        ls.add(core)
    ls.add(LocalizationCore(GeoRoute(route, sim.route.latlon)))
    predictor.reset()
    inf = InferenceCore(predictor, model_name=model_name, publish_images=False,
                        yield_guard=make_yield_guard(yield_guard))
    ls.add(inf)
    ls.add(ActuatorCore(ActuatorConfig(engage_at_start=True)))
    safety = SafetyDriverCore(sim.route, sim.scene)
    ls.add(safety)
    st = {"arrived": False, "progress": 0.0, "collisions": 0, "in_collision": False, "path": [], "safety": None,
          "best_progress": 0.0, "best_t": 0.0, "t": 0.0, "plans": 0, "autonomy_s": 0.0, "off_road": 0,
          "was_off": False, "compute_ms": []}

    def tap(m, t_ns):
        n = m.name
        if n == "sim.pose":
            d = decoded(m)
            st["t"] = t_ns / NS
            if int(t_ns // (NS // 50)) % 10 == 0:
                st["path"].append((round(d["x_m"], 3), round(d["y_m"], 3)))
            if d["collision"] and not st["in_collision"]:
                st["collisions"] += 1
            st["in_collision"] = bool(d["collision"])
            if d["off_road"] and not st["was_off"]:
                st["off_road"] += 1
            st["was_off"] = bool(d["off_road"])
        elif n == "route.local":
            d = decoded(m)
            st["arrived"] = st["arrived"] or bool(d["arrived"])
            st["progress"] = float(d["progress"])
            if st["progress"] > st["best_progress"] + 0.002:
                st["best_progress"], st["best_t"] = st["progress"], t_ns / NS
        elif n == "sim.safety":
            d = decoded(m)
            st["safety"] = (int(d["interventions"]), float(d["intervention_s"]))
        elif n == "plan.prediction":
            st["plans"] += 1
            st["compute_ms"].append(float(decoded(m)["compute_ms"]))

    ls.tap(tap)
    length = sim.route.length_m
    limit = max_s if max_s is not None else max(120.0, 3.0 * length / SPEED_SETTING_MPS)

    def stop():
        return st["arrived"] or (st["t"] - st["best_t"] > stall_s and st["t"] > 30.0)

    ls.run_until(int(limit * NS), stop=stop)
    if st["arrived"]:
        ls.run_for(0.2)  # let the safety driver publish its final counts
    interventions, inter_s = st["safety"] if st["safety"] else (0, 0.0)
    interventions, inter_s = max(interventions, safety.interventions), max(inter_s, safety.total_ns / NS)
    rec = {"route": route, "condition": condition, "run_seed": run_seed, "agents": agents,
           "sensor_trouble": sorted(sim.sensor_trouble),
           "completed": bool(st["arrived"]),
           "progress": 1.0 if st["arrived"] else st["progress"], "interventions": interventions,
           "intervention_s": inter_s, "collisions": st["collisions"], "off_road_events": st["off_road"],
           "drive_s": st["t"], "plans": st["plans"], "route_length_m": length,
           "end": "arrived" if st["arrived"] else ("stalled" if st["t"] < limit - 1 else "time limit"),
           "compute_ms_mean": float(np.mean(st["compute_ms"])) if st["compute_ms"] else math.nan,
           "safety_stuck_cycles": int(safety.counters.get("stuck_cycles", 0)),
           "yield_guard": yield_guard, "yield_stops": int(inf.counters.get("yield_stops", 0)),
           "yield_plans": int(inf.counters.get("yield_plans", 0)),
           "wall_s": time.perf_counter() - t0, "events": list(safety.events), "path": st["path"]}
    return rec, sim


def plot_run(rec: dict, sim, path: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, ax = plt.subplots(figsize=(7, 7))
    lane = np.asarray(sim.route.path_xy)
    ax.plot(lane[:, 0], lane[:, 1], "-", color="0.6", lw=3, label="route (lane centre)")
    pts = np.asarray(sim.route.xy)
    ax.plot(pts[:, 0], pts[:, 1], "o", mfc="none", color="tab:blue", label="route points")
    # This run's parked cars and people beside the route: most interventions are about one of them.
    placed = getattr(getattr(sim, "scene", None), "placed", None) or []
    for people, marker, color, label in ((True, "^", "tab:purple", "people"),
                                         (False, "s", "tab:orange", "parked vehicles")):
        xy = np.asarray([o.get("center", o.get("at")) for o in placed
                         if (o["kind"] in ("person", "rider")) == people], dtype=float)
        if len(xy):
            near = np.min(np.hypot(xy[:, None, 0] - lane[None, :, 0], xy[:, None, 1] - lane[None, :, 1]), axis=1) < 6
            if near.any():
                ax.plot(xy[near, 0], xy[near, 1], marker, color=color, ms=7, ls="none", label=label)
    if rec["path"]:
        p = np.asarray(rec["path"])
        ax.plot(p[:, 0], p[:, 1], "-", color="tab:green", lw=1.5, label="driven")
    if rec["events"]:
        e = np.asarray([(ev["x_m"], ev["y_m"]) for ev in rec["events"]])
        ax.plot(e[:, 0], e[:, 1], "x", color="tab:red", ms=12, mew=3, label="interventions")
    ax.set_aspect("equal")
    ax.set_title(f"{rec['route']} {rec['condition']} run {rec['run_seed']}: "
                 f"{'completed' if rec['completed'] else 'NOT completed'}, {rec['interventions']} interventions "
                 f"({rec['intervention_s']:.1f} s), {rec['collisions']} collisions", fontsize=9)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(fontsize=8, loc="best")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80, bbox_inches="tight")
    plt.close(fig)
    return path


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common(p)
    p.add_argument("--backend", default="eager", help="inference backend: eager | onnxruntime | openvino | fast")
    # The precisions the inference node runs (nodes/inference.py), so the closed loop can judge them: int8's or
    # bf16's interventions against fp32's on the same drives. Default: the backend's own (eager and ONNX Runtime
    # fp32; OpenVINO bf16 where the CPU has it natively).
    p.add_argument("--precision", choices=("auto", "fp32", "bf16", "int8"), default=None,
                   help="with --backend openvino or fast: OpenVINO's precision (auto: deepipc.precision's choice for "
                        "this CPU; int8 needs --calibration); default the backend's own")
    p.add_argument("--calibration", default=None,
                   help="int8: data-set caches of trainval recordings to calibrate on (quantized once, then cached)")
    p.add_argument("--untrained", default=None, metavar="CONFIG", help="drive an untrained model (smoke tests)")
    p.add_argument("--model", default="deepipc", help="registry model of --untrained (a checkpoint names its own)")
    p.add_argument("--max-s", type=float, default=None,
                   help=f"simulated seconds per run at most (default 3x the route's length at {SPEED_SETTING_MPS:g} "
                        "m/s)")
    p.add_argument("--stall-s", type=float, default=60.0, help="end a run after this long without progress")
    p.add_argument("--camera-hz", type=float, default=None, help="camera rate (default the real 10 Hz)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--yield-guard", choices=("on", "off"), default="on",
                   help="the inference node's yield guard (deepipc.yield_guard): on (default, as the pipeline "
                        "drives) or off (the model's own throttle, as the paper's online test)")
    add_agents_arg(p)
    add_trouble_arg(p, "every drive")
    g = p.add_argument_group("unseen towns (study.towns)")
    g.add_argument("--towns", type=int, default=None, metavar="N",
                   help="drive the test routes of towns 1..N (world seeds no training data came from) and write one "
                        "table over them (OUT/towns.*), each town's Table 4 in OUT/town_<seed>/")
    g.add_argument("--world-seeds", default=None, metavar="A,B,C", help="the same for these world seeds")
    g.add_argument("--expert-check", action=argparse.BooleanOptionalAction, default=None,
                   help="drive the expert on each drive first (no camera: seconds); a drive it cannot complete "
                        "either (a run's parked cars block the route) is reported as blocked and kept out of the "
                        "towns table's scores (default: on with --towns / --world-seeds, off otherwise)")


def run(args: argparse.Namespace) -> int:
    from deepipc.inference import Predictor
    from study.towns import town_seeds

    if args.world and (args.towns is not None or args.world_seeds):
        raise SystemExit("eval-online: --world FILE drives that one world; --towns and --world-seeds pick towns by "
                         "seed: give one or the other")
    seeds = town_seeds(args.towns, args.world_seeds, args.world_seed)  # refused before anything is loaded
    if args.expert_check is None:
        args.expert_check = len(seeds) > 1 or bool(args.towns)
    conds = [c for c in args.conditions.split(",") if c]
    if args.calibration and args.precision not in ("int8", "auto"):
        raise SystemExit("eval-online: --calibration is for --precision int8 (or auto, where int8 is a candidate)")
    kw = {"num_threads": args.threads, "precision": args.precision, "calibration": args.calibration}
    if args.untrained:
        predictor, name = Predictor.untrained(args.untrained, backend=args.backend, model=args.model, **kw), \
            f"untrained-{args.model}-{args.untrained}"
    else:
        predictor, name = Predictor.load(args.checkpoint, backend=args.backend, **kw), Path(args.checkpoint).stem
    print(f"model {name} on {predictor.backend.name}, precision {predictor.backend.precision}", file=sys.stderr)
    out = out_dir(args, "eval-online")
    print(f"tables and plots will go to {out}/", file=sys.stderr)
    several = len(seeds) > 1
    records, summaries = [], {}
    for ws in seeds:
        # one town: its Table 4 in OUT as always; several: each town's in OUT/town_<seed>/, the benchmark in OUT
        recs, summary = evaluate_town(args, ws, conds, predictor, name, out / f"town_{ws}" if several else out)
        records += recs
        summaries[ws] = summary
    if several:
        write_towns(out, records, name, predictor.model_name)
    if args.json:
        if several:
            line = {str(ws): {c: {"interventions_mean": d["interventions_mean"],
                                  "completed_fraction": d["completed_fraction"], "collisions": d["collisions_total"]}
                              for c, d in summ.items()} for ws, summ in summaries.items()}
        else:
            line = {c: {"interventions_mean": d["interventions_mean"], "intervention_s_mean": d["intervention_s_mean"],
                        "completed_fraction": d["completed_fraction"], "collisions": d["collisions_total"],
                        "runs": d["runs"], "interventions_per_route_drive": d["interventions_per_route_drive"]}
                    for c, d in summaries[seeds[0]].items()}
        print(json.dumps(line))
    return 0


def evaluate_town(args, world_seed: int, conds: list[str], predictor, name: str, out: Path) -> tuple[list, dict]:
    """Table 4 of one town: every selected test route, condition and run seed driven; written to ``out``."""
    from deepipc.evaluate import ONLINE_COLUMNS, markdown_table, summarize, write_results
    from drivers_mock.world import resolve_world
    from study.collect import RunSpec, expert_drive, select_routes
    from study.eval_offline import world_fields

    world = resolve_world(args.world, world_seed, args.world_cache)  # the file when one is named (one town)
    world_seed = world.seed if args.world else world_seed
    names = world.route_names("test")
    routes = select_routes(names, args.routes) if args.routes else names
    records = []
    for cond in conds:
        for route in routes:
            for seed in range(1, args.runs + 1):
                rec, sim = drive_run(world, route, cond, seed, predictor, model_name=name, max_s=args.max_s,
                                     stall_s=args.stall_s, camera_hz=args.camera_hz, cache_dir=args.world_cache,
                                     agents=args.agents, trouble=args.sensor_trouble,
                                     yield_guard=args.yield_guard)
                rec["world_seed"], rec["world_hash"] = world_seed, world.content_hash
                if args.expert_check:
                    limit = args.max_s if args.max_s is not None else \
                        max(120.0, 3.0 * world.route(route).length_m / SPEED_SETTING_MPS)
                    spec = RunSpec(route, "test", cond, seed, agents=args.agents,
                                   trouble=tuple(sorted(args.sensor_trouble)))
                    ex = expert_drive(world, spec, max_s=limit,
                                      cache_dir=args.world_cache)
                    rec["expert_completed"] = ex["completed"]
                    if not ex["completed"]:
                        print(f"town {world_seed} {route} {cond} r{seed}: the expert does not complete this drive "
                              f"in {limit:.0f} s either: blocked, kept out of the towns table's scores",
                              file=sys.stderr, flush=True)
                if not args.no_plots:
                    png = plot_run(rec, sim, out / "online" / f"{route}_{cond}_r{seed}.png")
                    rec["plot"] = str(png) if png else None
                records.append(rec)
                print(f"town {world_seed} {route} {cond} r{seed}: {rec['end']}, progress {rec['progress']:.2f}, "
                      f"{rec['interventions']} interventions ({rec['intervention_s']:.1f} s), "
                      f"{rec['collisions']} collisions, {rec['yield_stops']} yield stops, {rec['drive_s']:.0f} s "
                      f"simulated in {rec['wall_s']:.0f} s",
                      file=sys.stderr, flush=True)
    # Table 4 is per run: a run = the drive of every selected route with one run seed.
    by_run: dict = {}
    for r in records:
        by_run.setdefault((r["condition"], r["run_seed"]), []).append(r)
    run_rows = []
    for (cond, seed), rs in by_run.items():
        run_rows.append({"condition": cond, "run_seed": seed, "routes": len(rs),
                         "interventions": sum(x["interventions"] for x in rs),
                         "intervention_s": sum(x["intervention_s"] for x in rs),
                         "collisions": sum(x["collisions"] for x in rs),
                         "completed": sum(x["completed"] for x in rs) / len(rs),
                         "progress": float(np.mean([x["progress"] for x in rs])),
                         "drive_s": sum(x["drive_s"] for x in rs)})
    summary = summarize(run_rows, [c for c, _ in ONLINE_COLUMNS])
    for cond, d in summary.items():
        rs = [r for r in records if r["condition"] == cond]
        d["route_drives"] = len(rs)
        d["completed_fraction"] = sum(r["completed"] for r in rs) / len(rs)
        d["interventions_per_route_drive"] = sum(r["interventions"] for r in rs) / len(rs)
        d["collisions_total"] = sum(r["collisions"] for r in rs)
    town = f"town {world_seed}" if not args.world else f"world {args.world}"
    md = markdown_table(summary, ONLINE_COLUMNS, f"Online test (paper Table 4), {town}", name)
    trouble = sorted({e for r in records for e in r["sensor_trouble"]})
    where = f"World file {args.world} (seed {world_seed})" if args.world else f"World seed {world_seed}"
    note = (f"{where}; agents {args.agents}; sensor trouble {', '.join(trouble) or 'none'}; yield guard "
            f"{args.yield_guard}. "
            f"A run = one drive of each selected route ({', '.join(routes)}) with one run "
            f"seed; interventions and their time are summed over the run's routes (the paper's per-run score), then "
            f"mean +- std over the runs. Per route drive: " + "; ".join(
                f"{c}: {d['interventions_per_route_drive']:.2f} interventions, "
                f"{100 * d['completed_fraction']:.0f} % completed, {d['collisions_total']} collisions"
                for c, d in summary.items()) + f".\n\nCommand: `{command_line()}`")
    print(md)
    slim = [{k: v for k, v in r.items() if k != "path"} for r in records]
    paths = write_results(out, "online", slim, summary, md, {"note": note, "per_run": run_rows, "model": name,
                                                            "architecture": predictor.model_name,
                                                            "backend": predictor.backend.name,
                                                            "precision": predictor.backend.precision,
                                                            **world_fields(world), "command": command_line()})
    print(f"wrote {', '.join(str(p) for p in paths.values())}", file=sys.stderr)
    return records, summary


def write_towns(out: Path, records: list[dict], name: str, architecture: str) -> None:
    """The benchmark over the towns driven: ``OUT/towns.md``, ``.csv``, ``.json`` (each written whole, atomically)."""
    import csv
    import io

    from atomic_file import write_text_atomic
    from bus.files import write_json_atomic
    from study.towns import TRAINING_WORLD_SEEDS, towns_markdown, towns_table

    rows = towns_table(records)
    seen = sorted({r["world_seed"] for r in records} & set(TRAINING_WORLD_SEEDS))
    md = towns_markdown(rows, name) + (
        f"\nInterventions per run: mean +- std over the runs (a run = one drive of every selected test route with one "
        f"run seed); per km: over the km driven (route progress x length). "
        + (f"Town(s) {seen} gave the training data: not unseen. " if seen else "")
        + f"Each town's own Table 4: `town_<seed>/online.md`.\n\nCommand: `{command_line()}`\n")
    print(md)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(out / "towns.csv", buf.getvalue())
    write_text_atomic(out / "towns.md", md)
    write_json_atomic(out / "towns.json", {"model": name, "architecture": architecture, "rows": rows,
                                           "training_world_seeds": list(TRAINING_WORLD_SEEDS),
                                           "command": command_line()})
    print(f"wrote {out / 'towns.md'}, towns.csv, towns.json", file=sys.stderr)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="deepipc eval-online", description=__doc__.split("\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
