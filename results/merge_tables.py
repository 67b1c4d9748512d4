"""Merge the split evaluation outputs into results/offline.* and results/online.* (run from the repo root:
``python results/merge_tables.py``). The evaluations were run as separate processes (per town for the offline test,
per condition for the online test) so that they could run in parallel on the shared CPU."""

import sys
sys.path.insert(0, ".")


def offline():
    import json
    from pathlib import Path
    from deepipc.evaluate import OFFLINE_COLUMNS, markdown_table, summarize, write_results
    runs, per_run, cmds = [], [], []
    for town in ("t2", "t3"):
        d = json.loads(Path(f"results/offline_town_{town}/offline.json").read_text())
        for r in d["runs"]:
            r["town"] = town
        for r in d["per_run"]:
            r["town"] = town
        runs += d["runs"]; per_run += d["per_run"]; cmds.append(d["command"])
    summary = summarize(per_run, [c for c, _ in OFFLINE_COLUMNS])
    md = markdown_table(summary, OFFLINE_COLUMNS, "Offline test (paper Table 3)", "deepipc_lite")
    note = ("Runs: run seed 1 recorded in town generator t2 (the town the model was trained in; routes ~210-270 m) and "
            "run seed 2 in town generator t3 (the town the simulator generates for world seed 0 since 01:58 UTC today; "
            "routes ~110 m); mean +- std over these 2 runs per condition, each run = all 6 test routes, every 2nd "
            "sample (4,600 + 2,200 samples). Per town tables: offline_town_t2.md, offline_town_t3.md.\n\nCommands:\n\n"
            + "\n".join(f"    {c}" for c in cmds))
    write_results("results", "offline", runs, summary, md, {"note": note, "per_run": per_run, "commands": cmds})
    print(md)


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
    offline()
    online()
