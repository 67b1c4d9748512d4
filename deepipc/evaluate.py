"""The paper's evaluations as math: the offline test of one recorded run (Table 3) and the tables of both tests.

Offline (per test run, in time order, batch 1, as the vehicle would see it): the network's segmentation (IoU),
waypoints (MAE, metres) and the **final policy** steering and throttle (Algorithm 1: the PID agents on the predicted
waypoints mixed with the MLP; the PID histories persist along the run and are reset at its start); latency = network
forward + control per sample. Total metric (paper eq. 9) = (1 - IoU) + MAE_st + MAE_th; the authors' code's variant
adds MAE_wp (``tm_with_wp``). Any registered model (:mod:`deepipc.models`) is evaluated the same way with its own
controller; a model without waypoints (Huang) has no MAE_wp (NaN, "-" in the tables). Runs are then summarised per
condition as mean +- std (population std over the runs, ``ddof=0``; with one run the std is 0).

Online: per run, interventions, their total time, collisions and route completion come from the closed-loop drive
(``study.eval_online``); :func:`summarize` and :func:`markdown_table` make the same kind of table.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .control import ControlConfig, PolicyWeights
from .metrics import OfflineMetrics
from .models import spec_of

SAMPLE_INPUTS = ("rgb", "point_cloud", "route_points", "wheel_speeds")

OFFLINE_COLUMNS = (("tm", "total metric"), ("iou", "IoU"), ("mae_wp", "MAE wp (m)"), ("mae_st", "MAE steering"),
                   ("mae_th", "MAE throttle"), ("latency_ms", "latency (ms)"), ("tm_with_wp", "TM + MAE wp"))
ONLINE_COLUMNS = (("interventions", "interventions"), ("intervention_s", "intervention time (s)"),
                  ("collisions", "collisions"), ("completed", "route completed"), ("progress", "route progress"),
                  ("drive_s", "drive time (s)"))


@torch.no_grad()
def evaluate_offline_run(model: torch.nn.Module, dataset, *, policy_weights: PolicyWeights | None = None,
                         control_config: ControlConfig | None = None, limit: int | None = None,
                         stops=None) -> dict:
    """Table 3's numbers for one run (``dataset``: a ``DrivingDataset`` over that run's samples, in time order).
    ``model``: any registered network; ``policy_weights`` apply to DeepIPC's policy only. With ``stops``
    (``dataset.stop_sets()``) it also judges the model's stops, see :func:`stop_figures`."""
    model.eval()
    spec = spec_of(model)
    ctrl = spec.controller(control_config, policy_weights)
    metrics = OfflineMetrics(model.config.num_classes)
    n = len(dataset) if limit is None else min(limit, len(dataset))
    reach = np.full(n, np.nan)  # the model's plan length per sample (its last waypoint's distance)
    expert_reach = np.full(n, np.nan)  # the expert's
    for i in range(n):
        s = dataset[i]
        t0 = time.perf_counter()
        out = spec.outputs(spec.forward(model, {k: s[k][None] for k in SAMPLE_INPUTS}))
        wp = out.waypoints[0].numpy() if out.waypoints is not None else None
        if wp is not None:
            reach[i] = float(np.hypot(*wp[-1]))
        expert_reach[i] = float(np.hypot(*s["waypoints"][-1].numpy()))
        dec = ctrl.step(wp, float(out.steering[0]) if out.steering is not None else math.nan,
                        float(out.throttle[0]) if out.throttle is not None else math.nan, s["wheel_speeds"].numpy())
        metrics.latency.add((time.perf_counter() - t0) * 1e3)
        metrics.update(out.seg_probs, s["seg"][None], out.waypoints,
                       s["waypoints"][None] if out.waypoints is not None else None,
                       [dec.steering], [float(s["steering"])], [dec.throttle], [float(s["throttle"])])
    r = metrics.result()
    return {"tm": r.total_metric, "iou": r.iou, "mae_wp": r.mae_waypoints, "mae_st": r.mae_steering,
            "mae_th": r.mae_throttle, "latency_ms": float(np.mean(metrics.latency.samples_ms)),
            "latency_ms_median": r.latency_ms_median, "tm_with_wp": r.total_metric_with_wp, "samples": n,
            **(stop_figures(reach, stops, n, expert_reach) if stops is not None else {})}


def stop_figures(reach_m: np.ndarray, stops, n: int, expert_reach_m: np.ndarray | None = None) -> dict:
    """Does the model stop where the expert stops? Over the first ``n`` samples: ``stop_recall``, the fraction of
    the expert's mid-drive stops (``stops.stopped``) where the model's plan is under the same threshold as the
    expert's (``stops.threshold_m``: half the run's cruise), and ``false_stops``, the same fraction where the expert
    drives on (``stops.going``); NaN where the run has no such sample or the model plans no waypoints (Huang).
    Among moving agents these say offline, in seconds, what the online test's take-overs say in hours: a model that
    keeps its cruise plan while the expert stands for a person stepping out has a low ``stop_recall``.
    ``stop_plan_m_sum`` and ``stop_expert_plan_m_sum`` (with ``expert_reach_m``): the sums of the model's and the
    expert's plan lengths over the expert's stops (divide by ``stop_samples``), the graded view of the same."""
    short = reach_m[:n] < stops.threshold_m[:n]  # NaN reach (no waypoints) is never short
    has_plan = bool(np.isfinite(reach_m[:n]).any())
    out = {}
    for name, sel in (("stop", stops.stopped[:n]), ("go", stops.going[:n])):
        k = int(sel.sum())
        out[f"{name}_samples"] = k
        out[f"{name}_short"] = int(short[sel].sum()) if has_plan else None
    sel = stops.stopped[:n]
    out["stop_plan_m_sum"] = float(reach_m[:n][sel].sum()) if has_plan else None
    out["stop_expert_plan_m_sum"] = float(expert_reach_m[:n][sel].sum()) if expert_reach_m is not None else None
    out["stop_recall"] = out["stop_short"] / out["stop_samples"] if has_plan and out["stop_samples"] else math.nan
    out["false_stops"] = out["go_short"] / out["go_samples"] if has_plan and out["go_samples"] else math.nan
    return out


def summarize(runs: Sequence[dict], columns: Sequence[str], group: str = "condition") -> dict[str, dict]:
    """{condition: {col_mean, col_std, ..., runs}} over the runs (dicts with ``group`` and the columns)."""
    out: dict[str, dict] = {}
    for g in dict.fromkeys(r[group] for r in runs):
        rs = [r for r in runs if r[group] == g]
        d: dict = {"runs": len(rs)}
        for c in columns:
            v = np.array([float(r[c]) for r in rs if r.get(c) is not None], dtype=np.float64)
            d[f"{c}_mean"] = float(v.mean()) if len(v) else math.nan
            d[f"{c}_std"] = float(v.std()) if len(v) else math.nan
            d[f"{c}_sum"] = float(v.sum()) if len(v) else math.nan
        out[g] = d
    return out


STOP_COUNTS = ("stop_samples", "stop_short", "go_samples", "go_short", "stop_plan_m_sum", "stop_expert_plan_m_sum")


def sum_stop_counts(rows: Sequence[dict]) -> dict:
    """:data:`STOP_COUNTS` summed over ``rows`` (routes of a run, or runs of a condition); None where any is None."""
    return {k: (None if any(r.get(k) is None for r in rows) else sum(r[k] for r in rows)) for k in STOP_COUNTS}


def stops_table(runs: Sequence[dict], model: str = "") -> str:
    """The offline test's stops per condition, over its runs' samples (``stop_samples``, ``stop_short``,
    ``go_samples``, ``go_short`` of :func:`stop_figures`, summed over each run's routes); "" when no run has an
    expert's mid-drive stop (every drive among standing objects), so Table 3 of a static test is unchanged."""
    if not any(r.get("stop_samples") for r in runs):
        return ""

    def pct(k, n):
        return "-" if k is None or not n else f"{100.0 * k / n:.1f} % of {n}"

    lines = ["### Stops: where the expert stops mid-drive for something ahead", "",
             "| model | condition | runs | plan stopped with the expert | plan there, model / expert (m) "
             "| plan stopped while the expert drives on |",
             "|---|---|---|---|---|---|"]
    for cond in dict.fromkeys(r["condition"] for r in runs):
        rs = [r for r in runs if r["condition"] == cond]
        total = sum_stop_counts(rs)
        k = total["stop_samples"]
        plans = ("-" if not k or total["stop_plan_m_sum"] is None or total["stop_expert_plan_m_sum"] is None else
                 f"{total['stop_plan_m_sum'] / k:.2f} / {total['stop_expert_plan_m_sum'] / k:.2f}")
        lines.append(f"| {model} | {cond} | {len(rs)} | {pct(total['stop_short'], k)} | {plans} | "
                     f"{pct(total['go_short'], total['go_samples'])} |")
    lines += ["", "A plan is stopped when its last waypoint is nearer than half the run's cruise, the rule that marks "
              "the expert's own stops (`deepipc.dataset.DrivingDataset.stop_sets`): the first column is the share of "
              "the expert's stops (mid-drive, the route going on) where the model's plan stopped too, the second the "
              "mean plan length of each there, the third the share of the samples where the expert drives on (1 s or "
              "more from a stop) where it stopped anyway."]
    return "\n".join(lines) + "\n"


def _fmt(v: float) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    a = abs(v)
    return f"{v:.2f}" if a >= 10 else f"{v:.4f}" if a < 1 else f"{v:.3f}"


def markdown_table(summary: dict[str, dict], columns: Sequence[tuple[str, str]], title: str = "",
                   model: str = "") -> str:
    head = ["model", "condition", "runs", *[label for _, label in columns]]
    lines = [f"### {title}" if title else "", "", "| " + " | ".join(head) + " |",
             "|" + "|".join("---" for _ in head) + "|"]
    for cond, d in summary.items():
        cells = [model, cond, str(d["runs"])]
        for c, _ in columns:
            cells.append(f"{_fmt(d[f'{c}_mean'])} +- {_fmt(d[f'{c}_std'])}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines).strip() + "\n"


def write_results(out_dir: str | Path, stem: str, runs: list[dict], summary: dict, table_md: str,
                  extra: dict | None = None) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / f"{stem}.md", "json": out / f"{stem}.json", "csv": out / f"{stem}.csv",
             "runs_csv": out / f"{stem}_runs.csv"}
    paths["md"].write_text(table_md + ("\n" + extra["note"] + "\n" if extra and extra.get("note") else ""))
    paths["json"].write_text(json.dumps({"summary": summary, "runs": runs, **(extra or {})}, indent=1, default=str))
    with open(paths["csv"], "w", newline="") as f:
        cols = sorted({k for d in summary.values() for k in d})
        w = csv.writer(f)
        w.writerow(["condition", *cols])
        for cond, d in summary.items():
            w.writerow([cond, *[d.get(c) for c in cols]])
    with open(paths["runs_csv"], "w", newline="") as f:
        keys = list(dict.fromkeys(k for r in runs for k in r if not isinstance(r[k], (list, dict))))
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(runs)
    return paths
