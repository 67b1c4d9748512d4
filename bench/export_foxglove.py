"""Foxglove export against the old JSON export: output size and wall time on the same recording.

    .venv/bin/python bench/export_foxglove.py REC.mcap [--old-rev 0dd29e4^] [--repeats 3] [--keep DIR] [--json]

``deepipc export-foxglove`` writes Foxglove's well-known schemas in protobuf through foxglove-sdk's MCAP writer;
before commit 0dd29e4 it wrote them as JSON with images in base64. This script runs both on one recording: the
exporter of this checkout, and the one of ``--old-rev`` (a git revision of this repository), unpacked with
``git archive`` into a temporary folder outside the checkout and run from there, so the old tree's own ``bus``
and ``nodes`` are imported (checked before timing, and its modules are byte-compiled first so that its first run
does not pay for it). Both get the same options (``--level``, ``--jpeg-quality``; depth stays 16-bit millimetres,
the old default and the new one). The runs alternate, old first in the odd rounds and new first in the even ones,
so a load change on a shared machine falls on both; the input is read once before timing (page cache).

It prints the input (size, log-time span, messages), the CPU and the load average, then per exporter the medians
(and ranges) of the output size, the wall time of the whole command (start-up included) and the CPU time it
used, with the ratios new / old of the medians, and what each output holds (channels by message encoding,
messages). With ``--json`` the last line is one JSON object (``size_ratio``, ``wall_ratio``, ``cpu_ratio`` and
``old``/``new``/``input``/``cpu`` in detail). A benchmark, not a test: it never fails on a figure.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
PY = sys.executable
MB = 1e6

from bus.recording_check import mcap_problem  # noqa: E402
from deepipc.cpu import detect  # noqa: E402

# The old tree needs only its code: the checkpoint, pictures and tests stay out of the unpacked copy.
ARCHIVE_EXCLUDE = ("checkpoints", "results", "docs", "tests")


def git(*argv: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *argv], check=True, capture_output=True, text=True).stdout.strip()


def unpack_revision(rev: str, into: Path) -> str:
    """The code of ``rev`` under ``into``; returns its commit. A revision without an exporter is refused."""
    try:
        commit = git("rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
    except subprocess.CalledProcessError:
        raise SystemExit(f"error: --old-rev {rev!r} is not a commit of {REPO}")
    data = subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", commit, "--", ".",
                           *(f":(exclude){p}" for p in ARCHIVE_EXCLUDE)], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    if not (into / "nodes" / "foxglove.py").is_file():
        raise SystemExit(f"error: --old-rev {rev} ({commit[:7]}) has no nodes/foxglove.py (no export-foxglove)")
    # Byte-compiled now, untimed: the working tree's modules are compiled already, the old ones would be on the
    # first timed run.
    subprocess.run([PY, "-m", "compileall", "-q", str(into)], check=True, capture_output=True)
    return commit


def imported_from(cwd: Path) -> Path:
    """Where ``python -m nodes`` run in ``cwd`` takes the exporter from (the editable install points elsewhere)."""
    out = subprocess.run([PY, "-c", "import nodes.foxglove as f; print(f.__file__)"], cwd=cwd, check=True,
                         capture_output=True, text=True).stdout.strip()
    return Path(out).resolve()


def read_once(path: Path) -> None:
    """Reads the file through, so the first timed run does not pay for the disk."""
    with open(path, "rb") as f:
        while f.read(16 << 20):
            pass


def describe_mcap(path: Path) -> dict:
    """Messages, log-time span and channels by message encoding, from the file's summary."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    if s is None or s.statistics is None:
        return {"messages": None, "seconds": None, "channels": {}}
    by_enc: dict[str, int] = {}
    for ch in s.channels.values():
        by_enc[ch.message_encoding] = by_enc.get(ch.message_encoding, 0) + 1
    st = s.statistics
    return {"messages": st.message_count, "seconds": round((st.message_end_time - st.message_start_time) / 1e9, 2),
            "channels": dict(sorted(by_enc.items()))}


def run_export(cwd: Path, inp: Path, out: Path, opts: list[str]) -> dict:
    """One export as its own process: wall time, CPU time (user + system of the child), output size."""
    out.unlink(missing_ok=True)
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([PY, "-m", "nodes", "export-foxglove", str(inp), str(out), *opts], cwd=cwd,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"error: the export in {cwd} exited {p.returncode}:\n{p.stderr[-3000:]}")
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "bytes": out.stat().st_size}


def summarize(runs: list[dict]) -> dict:
    out = {}
    for k in ("wall_s", "cpu_s", "bytes"):
        v = [r[k] for r in runs]
        out[k] = {"median": statistics.median(v), "min": min(v), "max": max(v), "runs": v}
    return out


def fmt_range(s: dict, unit: str, scale: float = 1.0, digits: int = 1) -> str:
    m, lo, hi = s["median"] / scale, s["min"] / scale, s["max"] / scale
    if round(lo, digits) == round(hi, digits):
        return f"{m:.{digits}f} {unit}"
    return f"{m:.{digits}f} {unit} ({lo:.{digits}f}-{hi:.{digits}f})"


def holds(h: dict) -> str:
    """What an output holds, in one table cell: channels by encoding, then messages."""
    return ", ".join(f"{e} {c}" for e, c in h["channels"].items()) + f"; {h['messages']} messages"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    p.add_argument("recording", type=Path, help="the MCAP recording both exporters read")
    p.add_argument("--old-rev", default="0dd29e4^",
                   help="git revision of the old exporter (default 0dd29e4^, the last JSON one)")
    p.add_argument("--repeats", type=int, default=3, help="runs of each exporter, alternated (default 3)")
    p.add_argument("--level", type=int, default=3, help="zstd level given to both (default 3, both defaults)")
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality given to both (default 90)")
    p.add_argument("--keep", type=Path, default=None, metavar="DIR",
                   help="keep the two outputs of the last round in DIR (default: deleted)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    a = p.parse_args(argv)
    problem = mcap_problem(a.recording)
    if problem:
        print(f"error: {a.recording}: {problem}", file=sys.stderr)
        return 2
    if a.repeats < 1:
        print("error: --repeats must be >= 1", file=sys.stderr)
        return 2
    if not 1 <= a.level <= 19 or not 1 <= a.jpeg_quality <= 100:
        print("error: --level must be in [1, 19] and --jpeg-quality in [1, 100]", file=sys.stderr)
        return 2
    inp = a.recording.resolve()
    opts = ["--level", str(a.level), "--jpeg-quality", str(a.jpeg_quality)]
    cpu = detect()
    new_rev = git("describe", "--always", "--dirty")
    work = Path(tempfile.mkdtemp(prefix="export_foxglove_bench_"))
    try:
        old_tree = work / "old"
        old_tree.mkdir()
        old_commit = unpack_revision(a.old_rev, old_tree)
        sources = {"old": old_tree, "new": REPO}
        for name, cwd in sources.items():  # each side must import its own exporter, not the installed one
            got = imported_from(cwd)
            if not got.is_relative_to(cwd.resolve()):
                raise SystemExit(f"error: the {name} export would import {got}, not the tree in {cwd}")
        info = {"path": str(inp), "bytes": inp.stat().st_size, **describe_mcap(inp)}
        print(f"input: {inp}: {info['bytes'] / MB:.1f} MB, {info['seconds']} s of log time, {info['messages']} "
              f"messages", flush=True)
        print(f"CPU: {cpu.model}, {os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f} at the start",
              flush=True)
        print(f"old: {a.old_rev} = {old_commit[:7]} (unpacked in {old_tree}); new: this checkout, {new_rev}",
              flush=True)
        read_once(inp)
        runs: dict[str, list[dict]] = {"old": [], "new": []}
        outputs = {name: work / f"{name}.mcap" for name in sources}
        for i in range(a.repeats):
            for name in (("old", "new") if i % 2 == 0 else ("new", "old")):
                r = run_export(sources[name], inp, outputs[name], opts)
                runs[name].append(r)
                print(f"  round {i + 1} {name}: {r['wall_s']:.1f} s wall, {r['cpu_s']:.1f} s CPU, "
                      f"{r['bytes'] / MB:.1f} MB", flush=True)
        load_end = os.getloadavg()[0]
        res = {name: {**summarize(runs[name]), "holds": describe_mcap(outputs[name])} for name in sources}
        res["old"]["rev"], res["new"]["rev"] = old_commit, new_rev
        ratio = {k: res["new"][k]["median"] / res["old"][k]["median"] for k in ("bytes", "wall_s", "cpu_s")}
        if a.keep is not None:
            a.keep.mkdir(parents=True, exist_ok=True)
            for name, path in outputs.items():
                shutil.copy2(path, a.keep / f"export_{name}.mcap")
    finally:
        shutil.rmtree(work, ignore_errors=True)

    o, n = res["old"], res["new"]
    rows = [
        ("output size", fmt_range(o["bytes"], "MB", MB), fmt_range(n["bytes"], "MB", MB), f"{ratio['bytes']:.2f}"),
        ("output / input size", f"{o['bytes']['median'] / info['bytes']:.3f}",
         f"{n['bytes']['median'] / info['bytes']:.3f}", ""),
        (f"wall time, median of {a.repeats}", fmt_range(o["wall_s"], "s"), fmt_range(n["wall_s"], "s"),
         f"{ratio['wall_s']:.2f}"),
        (f"CPU time, median of {a.repeats}", fmt_range(o["cpu_s"], "s"), fmt_range(n["cpu_s"], "s"),
         f"{ratio['cpu_s']:.2f}"),
        ("input MB per wall second", f"{info['bytes'] / MB / o['wall_s']['median']:.1f}",
         f"{info['bytes'] / MB / n['wall_s']['median']:.1f}", ""),
        ("channels by encoding", holds(o["holds"]), holds(n["holds"]), ""),
    ]
    print()
    print(f"| | old ({old_commit[:7]}, JSON + base64) | new ({new_rev}, protobuf) | new / old |")
    print("|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    print(f"\nCPU: {cpu.model}, {os.cpu_count()} cores; load average {load_end:.1f} at the end "
          "(the wall times count the time other work held the cores, the CPU times do not)")
    if a.json:
        print(json.dumps({"size_ratio": round(ratio["bytes"], 4), "wall_ratio": round(ratio["wall_s"], 4),
                          "cpu_ratio": round(ratio["cpu_s"], 4), "input": info, "old": o, "new": n,
                          "cpu": cpu.model, "cores": os.cpu_count(), "repeats": a.repeats, "level": a.level,
                          "jpeg_quality": a.jpeg_quality}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
