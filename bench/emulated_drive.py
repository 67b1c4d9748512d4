"""The drive through emulated devices beside the mock drive: the same route, world and run seed, DeepIPC driving.

Launches the pipeline twice, one after the other (``deepipc launch --duration N``, ``deploy/processes.toml``):
with the mock devices, then with ``--emulate gnss,imu,whill`` (the emulators of ``emulators/`` on ptys read by
the real bridges of ``drivers/``). From each run folder it takes the monitor's drive summary (``summary.json``:
completed, progress, interventions, collisions, distance, drive time), the launcher's key rates (``rates.json``:
each key's rate over the run's last 3 s and its messages) and the processes' restarts (``summary.txt``), and
prints one markdown table side by side, with the emulated run's ratio to the mock one.

    .venv/bin/python bench/emulated_drive.py [--route test_01] [--run-seed 0] [--duration 130] [--json]

A drive of test_01 takes ~92 s after the start-up; ``--duration`` counts from the launch, so give it the start-up
too. The two runs are not interleaved: on a loaded machine compare the rates with their expected ones as well.
With ``--json`` the last line is one JSON object: each run's summary, rates and restarts, and the CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bus import keys as K  # noqa: E402
from kill_recovery import free_port  # noqa: E402

STOP_S = 120.0  # after the duration: the launcher stops every process and the monitor writes its files
# The summary's process table: name, variant, restarts, exit, log
_PROCESS_ROW = re.compile(r"^(\S+)\s+(\S+)\s+(\d+)\s+(\S+)\s+\S+\.log$", re.M)
DRIVE_ROWS = (("completed", "route completed"), ("progress", "progress"), ("interventions", "interventions"),
              ("intervention_s", "intervention time (s)"), ("collisions", "collisions"),
              ("off_road_events", "off-road events"), ("distance_m", "distance (m)"), ("duration_s", "drive time (s)"))


def cpu_name() -> str:
    """The CPU's model name and its cores (``deepipc.cpu``: ``/proc/cpuinfo``)."""
    from deepipc.cpu import detect

    return f"{detect().model}, {os.cpu_count()} cores"


def launch_argv(port: int, run_dir: Path, args: argparse.Namespace, emulate: str | None) -> list[str]:
    argv = [sys.executable, "-m", "nodes", "launch", "--port", str(port), "--run-dir", str(run_dir),
            "--duration", f"{args.duration:g}", "--route", args.route, "--set", f"run_seed={args.run_seed}",
            "--set", f"world_seed={args.world_seed}"]
    if args.condition:
        argv += ["--condition", args.condition]
    if emulate:
        # an emulated device is read by its real bridge: real devices need the secure mode or this flag
        argv += ["--emulate", emulate, "--insecure-loopback", "--set", f"emu_dir={run_dir}/emu"]
    for s in args.set:
        argv += ["--set", s]
    return argv


def run_one(name: str, root: Path, args: argparse.Namespace, emulate: str | None) -> dict:
    """One launch to its end; what its run folder says."""
    out_dir = root / name
    out_dir.mkdir(parents=True, exist_ok=True)
    argv = launch_argv(free_port(), out_dir, args, emulate)
    print(f"{name}: {' '.join(argv[1:])}", flush=True)
    t0 = time.monotonic()
    with open(out_dir / "launch.out", "wb") as log:
        p = subprocess.Popen(argv, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            rc = p.wait(timeout=args.duration + STOP_S + 300)  # + the start-up the duration does not cover
        except subprocess.TimeoutExpired:
            p.terminate()
            rc = p.wait(timeout=60)
    runs = sorted(d for d in out_dir.iterdir() if d.is_dir() and (d / "summary.txt").is_file())
    if not runs:
        raise RuntimeError(f"{name}: the launcher wrote no summary (exit {rc}); see {out_dir / 'launch.out'}")
    run = runs[-1]
    drive = _json(run / "summary.json")
    rates = _json(run / "rates.json").get("keys", {})
    restarts = {m[1]: int(m[3]) for m in _PROCESS_ROW.finditer((run / "summary.txt").read_text()) if m[1] != "process"}
    print(f"{name}: exit {rc} after {time.monotonic() - t0:.0f} s; run folder {run}", flush=True)
    return {"name": name, "emulate": emulate or "", "exit": rc, "run_dir": str(run), "drive": drive,
            "rates": {_key_name(k): v for k, v in rates.items()}, "restarts": restarts}


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _key_name(key: str) -> str:
    """A full key expression back to its key-table name (``ipc/v1/whill0/sensor/gnss/fix`` -> ``gnss.fix``)."""
    spec = K.match(key, "*")
    return spec.name if spec is not None else key


def _cell(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.1f}" if abs(v) >= 10 else f"{v:.2f}"
    return "-" if v is None else str(v)


def _ratio(a, b) -> str:
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, (int, float)) or \
            not isinstance(b, (int, float)) or a == 0:
        return ""
    return f"{b / a:.2f}"


def table(base: dict, other: dict) -> str:
    head = f"| | mock | emulated ({other['emulate']}) | emulated / mock |"
    rows = [head, "|---|---|---|---|"]
    for field, label in DRIVE_ROWS:
        a, b = base["drive"].get(field), other["drive"].get(field)
        if field == "progress":
            a, b = (None if v is None else round(100 * v, 1) for v in (a, b))
            label = "progress (%)"
        rows.append(f"| {label} | {_cell(a)} | {_cell(b)} | {_ratio(a, b)} |")
    restarted = lambda r: ", ".join(f"{n} {c}" for n, c in r["restarts"].items() if c) or "none"  # noqa: E731
    rows.append(f"| restarts | {restarted(base)} | {restarted(other)} | |")
    for key in sorted(set(base["rates"]) | set(other["rates"])):
        a, b = base["rates"].get(key, {}), other["rates"].get(key, {})
        exp = a.get("expected_hz", b.get("expected_hz"))
        low = lambda r: " LOW" if r and not r.get("ok", True) else ""  # noqa: E731
        rows.append(f"| `{key}` Hz (expected {_cell(exp)}) | {_cell(a.get('hz'))}{low(a)} | "
                    f"{_cell(b.get('hz'))}{low(b)} | {_ratio(a.get('hz'), b.get('hz'))} |")
    return "\n".join(rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--route", default="test_01")
    ap.add_argument("--run-seed", type=int, default=0, help="the run's seed, the same for both (default 0)")
    ap.add_argument("--world-seed", type=int, default=0)
    ap.add_argument("--condition", default=None, choices=("noon", "evening"))
    ap.add_argument("--duration", type=float, default=130.0,
                    help="seconds of each launch, start-up included (default 130: test_01 takes ~92 s to drive)")
    ap.add_argument("--emulate", default="gnss,imu,whill", help="the devices the second run emulates")
    ap.add_argument("--set", action="append", default=[], metavar="VAR=VALUE", help="passed to both launches")
    ap.add_argument("--run-dir", default=None, help="where both runs go (default: a new temporary folder)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.duration <= 0:
        ap.error(f"--duration {args.duration:g}: must be > 0 s")
    root = Path(args.run_dir or tempfile.mkdtemp(prefix="emulated-drive-")).resolve()  # the launches run in REPO
    cpu = cpu_name()
    load0 = os.getloadavg()
    mock = run_one("mock", root, args, None)
    emulated = run_one("emulated", root, args, args.emulate)
    load1 = os.getloadavg()
    print(f"\n{args.route}, world seed {args.world_seed}, run seed {args.run_seed}, DeepIPC, --duration "
          f"{args.duration:g} s; {cpu}; load average {load0[0]:.1f} before, {load1[0]:.1f} after\n")
    print(table(mock, emulated))
    print("\nrates: the launcher's, over each run's last 3 s (frames from their publishers' heartbeats)")
    if args.json:
        print(json.dumps({"cpu": cpu, "route": args.route, "run_seed": args.run_seed, "world_seed": args.world_seed,
                          "duration_s": args.duration, "load_avg": [load0[0], load1[0]], "mock": mock,
                          "emulated": emulated}))
    return 0 if mock["exit"] == 0 and emulated["exit"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
