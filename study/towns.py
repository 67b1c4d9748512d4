"""The benchmark over unseen towns: ``deepipc eval-online --towns N`` (or ``--world-seeds A,B,C``) drives the test
routes of several towns and sums them up in one table, beside each town's own Table 4.

The shipped checkpoints were trained on recordings of world seed 0 only (``checkpoints/README.md``), so ``--towns
N`` takes world seeds 1..N: towns whose parked cars, people, buildings and objects no training sample came from,
and whose streets are laid out otherwise (``drivers_mock.town_varied``: curves, tilted and offset crossings,
T-junctions, other widths, a plaza).
Per town and condition, and over all towns per condition: runs, interventions per run (mean +- std over the runs, a
run being one drive of every selected route, as in Table 4) and per km driven, their causes, collisions, route
completion.

Causes come from the safety driver's own words for each take-over (``drivers_mock.safety``), sorted into:

* ``collided``: it took over after a collision;
* ``imminent collision``: the command would have hit a standing object within its horizon ("collision in
  1.2 s");
* ``imminent collision with a moving agent``: it would have hit a pedestrian, cyclist or car of
  ``drivers_mock.agents`` where that agent will be ("collision with a pedestrian in 1.2 s");
* ``leaving the drivable area``: the command would have left the road ("leaving the drivable area in 0.8 s");
* ``off the route``: the vehicle was already too far from the lane centre;
* ``other``: anything it said that is none of these (counted, never dropped).

A take-over in which the safety driver, boxed in, had to push the vehicle back onto the lane is counted once, by its
cause; the push-backs are their own column (``repositioned``).

A drive the expert cannot complete either (``eval-online --expert-check``, on by default for several towns: a
run's parked cars can block a test route for everyone, the safety driver included, since it follows the expert's
path) says nothing of the model: it is counted as ``blocked`` and kept out of every other column.

Pure functions over the evaluation's per-route-drive records; ``study.eval_online`` drives and writes.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Iterable, Sequence

import numpy as np

CAUSES = ("collided", "imminent collision", "imminent collision with a moving agent", "leaving the drivable area",
          "off the route", "stood still", "other")
TRAINING_WORLD_SEEDS = (0,)  # the shipped checkpoints' recordings (checkpoints/README.md, "Data")


def town_seeds(towns: int | None, world_seeds: str | None, default_seed: int) -> list[int]:
    """The world seeds to drive: ``--world-seeds`` as given, ``--towns N`` as 1..N, else the one ``--world-seed``."""
    if towns is not None and world_seeds:
        raise ValueError("give --towns N or --world-seeds A,B,C, not both")
    if towns is not None:
        if towns < 1:
            raise ValueError(f"--towns must be >= 1, got {towns}")
        return [s for s in range(1, towns + 1)]
    if world_seeds:
        out = []
        for item in filter(None, (t.strip() for t in world_seeds.split(","))):
            try:
                seed = int(item)
            except ValueError:
                raise ValueError(f"--world-seeds {world_seeds!r}: {item!r} is not an integer seed") from None
            if seed < 0:
                raise ValueError(f"--world-seeds {world_seeds!r}: {seed} is negative")
            if seed in out:
                raise ValueError(f"--world-seeds {world_seeds!r}: {seed} is given twice")
            out.append(seed)
        if not out:
            raise ValueError("--world-seeds is empty")
        return out
    return [default_seed]


def cause_of(reason: str) -> str:
    r = reason.strip().lower()
    if r == "collided":
        return "collided"
    if r.startswith("collision in"):
        return "imminent collision"
    if r.startswith("collision with a"):
        return "imminent collision with a moving agent"
    if r.startswith("leaving the drivable area"):
        return "leaving the drivable area"
    if r.endswith("off the route"):
        return "off the route"
    if r.startswith("stood still"):
        return "stood still"
    return "other"


def causes(events: Iterable[dict]) -> dict[str, int]:
    """Take-overs by cause (a repositioning belongs to the take-over it happened in, so it is not one more)."""
    c = Counter(cause_of(e.get("reason", "")) for e in events if e.get("reason") != "repositioned")
    return {k: int(c.get(k, 0)) for k in CAUSES}


def _group(records: Sequence[dict], world_seed: int | None, condition: str) -> dict:
    rs = [r for r in records if r["condition"] == condition and (world_seed is None or r["world_seed"] == world_seed)]
    blocked = [r for r in rs if r.get("expert_completed") is False]
    rs = [r for r in rs if r.get("expert_completed") is not False]
    per_run: dict = {}
    for r in rs:
        per_run.setdefault((r["world_seed"], r["run_seed"]), []).append(r)
    run_interventions = [sum(x["interventions"] for x in v) for v in per_run.values()]
    km = sum(r["progress"] * r["route_length_m"] for r in rs) / 1000.0
    total = sum(r["interventions"] for r in rs)
    cause = Counter()
    for r in rs:
        cause.update(causes(r.get("events", [])))
    return {"town": "all" if world_seed is None else world_seed, "condition": condition,
            "towns": len({r["world_seed"] for r in rs}), "runs": len(per_run), "route_drives": len(rs),
            "blocked": len(blocked), "blocked_drives": " ".join(f"town {r['world_seed']} {r['route']} r{r['run_seed']}" for r in blocked),
            "interventions_per_run_mean": float(np.mean(run_interventions)) if rs else math.nan,
            "interventions_per_run_std": float(np.std(run_interventions)) if rs else math.nan,
            "interventions_per_km": total / km if km > 0 else math.nan, "km": km, "interventions": total,
            "collisions": sum(r["collisions"] for r in rs),
            "repositioned": sum(1 for r in rs for e in r.get("events", []) if e.get("reason") == "repositioned"),
            "completed_fraction": sum(r["completed"] for r in rs) / len(rs) if rs else math.nan,
            **{f"cause_{k.replace(' ', '_')}": int(cause.get(k, 0)) for k in CAUSES}}


def towns_table(records: Sequence[dict]) -> list[dict]:
    """One row per (town, condition), then one per condition over all towns. Each record needs ``world_seed``."""
    conds = list(dict.fromkeys(r["condition"] for r in records))
    seeds = list(dict.fromkeys(r["world_seed"] for r in records))
    rows = [_group(records, s, c) for s in seeds for c in conds]
    return rows + [_group(records, None, c) for c in conds]


def towns_markdown(rows: Sequence[dict], model: str) -> str:
    head = ["town", "condition", "runs", "interventions / run", "per km", "km", "collisions", "completed",
            *CAUSES, "repositioned", "blocked"]
    lines = [f"### Unseen towns: {model}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        town = "**all**" if r["town"] == "all" else str(r["town"])
        lines.append("| " + " | ".join([
            town, r["condition"], str(r["runs"]),
            f"{r['interventions_per_run_mean']:.2f} +- {r['interventions_per_run_std']:.2f}",
            f"{r['interventions_per_km']:.2f}", f"{r['km']:.2f}", str(r["collisions"]),
            f"{100 * r['completed_fraction']:.0f} %",
            *(str(r[f"cause_{k.replace(' ', '_')}"]) for k in CAUSES), str(r["repositioned"]),
            str(r["blocked"])]) + " |")
    return "\n".join(lines) + "\n"
