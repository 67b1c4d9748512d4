"""Merge the per-condition online evaluation outputs (results/online_noon, results/online_evening) into
results/online.* (run from the repo root: ``python results/merge_tables.py``). The two conditions were run as
separate processes so that they could run in parallel on the 2-core CPU. The offline test writes results/offline.*
itself."""

import sys
sys.path.insert(0, ".")


def online():
    import json, sys
    from pathlib import Path
    from deepipc.evaluate import ONLINE_COLUMNS, markdown_table, write_results
    runs, summary, per_run, cmds = [], {}, [], []
    for cond in ("noon", "evening"):
        p = Path(f"results/online_{cond}/online.json")
        if not p.is_file():
            continue
        d = json.loads(p.read_text())
        runs += d["runs"]; summary.update(d["summary"]); per_run += d["per_run"]; cmds.append(d["command"])
    md = markdown_table(summary, ONLINE_COLUMNS, "Online test (paper Table 4)", "deepipc_lite")
    note = ("A run = one drive of each of the 6 test routes with one run seed (1, 2, 3); interventions and their time "
            "are summed over the run's routes, then mean +- std over the 3 runs. Per route drive: " + "; ".join(
            f"{c}: {d['interventions_per_route_drive']:.2f} interventions, {100 * d['completed_fraction']:.0f} % "
            f"completed, {d['collisions_total']} collisions" for c, d in summary.items()) +
            ".\n\nCommands (one per condition, run in parallel):\n\n" + "\n".join(f"    {c}" for c in cmds))
    write_results("results", "online", runs, summary, md, {"note": note, "per_run": per_run, "commands": cmds})
    print(md); print(note)


if __name__ == "__main__":
    online()
