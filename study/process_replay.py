"""Process replay (as openpilot's): pure cores fed recorded inputs in lockstep, outputs compared with references.

For every registered process, the recorded messages of the keys that feed its inputs are read from an MCAP
recording and delivered in log-time order through ``CoreRunner.receive``; the recorded log times are the clock
(``now_ns`` for freshness and ``wall_ns`` for stamps), the core ticks at its ``rate_hz`` from the first message
and steps on every arrival of a ``wake_on`` input, as it does in a process and in ``bus.lockstep``. Every output
is decoded and compared with the stored reference: the same number of outputs, the same keys, valid flags and
sequence numbers in the same order, at the same times, and fields equal (strings, booleans, integers exactly;
floats within ``rtol``/``atol``; arrays by dtype, shape and content). Timing-dependent fields (capture stamps,
``compute_ms``, ``uptime_s``, ...) are ignored.

    python -m study.process_replay              # compare every registered process; exit 1 on a difference
    python -m study.process_replay --update     # regenerate the references (review the diff, commit)
    python -m study.process_replay --list

Register a process (the pipeline cores go here as they land)::

    register(ProcessConfig("localization", core="nodes.localization:LocalizationCore",
                           log="tests/data/process_replay/drive.mcap",
                           ref="tests/data/process_replay/localization.ref.json"))

``core`` is a ``"module:attr"`` or ``"path/to/file.py:attr"`` reference (imported only when the process runs) or a
callable returning a ``Core``; ``inputs`` maps the core's input names to the key-table names recorded in the log
when they differ from ``core.inputs``.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import importlib.util
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from bus import keys as K
from bus.codec import Message, decode
from bus.core import Core, CoreRunner
from bus.mcap_io import MESSAGE_ENCODING, ReadResult, iter_file, list_channels, match_key
from units import NS

REPO = Path(__file__).resolve().parent.parent

DEFAULT_IGNORE = ("stamp_ns", "*_stamp_ns", "compute_ms", "uptime_s", "loop_age_s", "pid", "host", "gen", "source")
SMALL_ARRAY = 4096  # float arrays up to this many elements are stored in full; bigger ones as statistics


@dataclass
class ProcessConfig:
    name: str
    core: str | Callable[[], Core]
    log: str  # recording, relative to the repository root (or absolute)
    ref: str  # reference outputs (JSON), relative to the repository root (or absolute)
    inputs: dict[str, str] | None = None  # core input name -> key-table name in the log (default: core.inputs)
    ignore: tuple[str, ...] = DEFAULT_IGNORE  # field names (fnmatch patterns) never compared
    rtol: float = 1e-6
    atol: float = 1e-9
    gen: int = 1
    vehicle: str | None = None  # the log's vehicle (default: any)
    doc: str = ""


PROCESSES: dict[str, ProcessConfig] = {}


def register(cfg: ProcessConfig) -> ProcessConfig:
    PROCESSES[cfg.name] = cfg
    return cfg


# Processes with their logs and references in tests/data/process_replay (logs made by make_logs.py there).
# The pipeline cores (localization, inference, actuator) are added here as they land.
register(ProcessConfig("toyplant", core="tests/procs/toy_plant.py:ToyPlant",
                       log="tests/data/process_replay/drive.mcap",
                       ref="tests/data/process_replay/toyplant.ref.json",
                       doc="the bus tests' toy plant: control.cmd -> whill.state at 20 Hz"))
register(ProcessConfig("toytracker", core="tests/procs/rec_cores.py:ToyTracker",
                       log="tests/data/process_replay/drive.mcap",
                       ref="tests/data/process_replay/toytracker.ref.json",
                       doc="a two-input core (gnss.fix + imu.heading -> route.local, woken by gnss)"))


def _localization():
    from deepipc.route_file import read_route
    from nodes.localization import LocalizationCore

    return LocalizationCore(read_route(REPO / "tests/data/process_replay/route.json"))


register(ProcessConfig("localization", core=_localization,
                       log="tests/data/process_replay/drive.mcap",
                       ref="tests/data/process_replay/localization.ref.json",
                       doc="the localization node: gnss.fix + imu.heading -> route.local (switching rule, eq. 2-4)"))


def _callable_name(f) -> str:
    """A factory's name, the same on every run and however this module was started (a repr carries a memory
    address; ``__module__`` is ``__main__`` under ``python -m``)."""
    return getattr(f, "__qualname__", type(f).__name__)


# -- running -----------------------------------------------------------------------------------------------------------
def _path(p: str) -> Path:
    q = Path(p)
    return q if q.is_absolute() else REPO / q


def load_core(ref: str | Callable[[], Core]) -> Core:
    if callable(ref):
        return ref()
    target, _, attr = ref.rpartition(":")
    if not target or not attr:
        raise ValueError(f"core {ref!r}: expected 'module:attr' or 'path/file.py:attr'")
    if target.endswith(".py"):
        path = _path(target)
        spec = importlib.util.spec_from_file_location(f"_process_replay_{path.stem}", path)
        if spec is None or spec.loader is None:
            raise ImportError(f"cannot import {path}")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    else:
        mod = importlib.import_module(target)
    return getattr(mod, attr)()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def summarise(m: Message) -> dict[str, Any]:
    """The comparable content of one output message."""
    arrays = {}
    for name, a in m.arrays.items():
        d: dict[str, Any] = {"dtype": str(a.dtype), "shape": list(a.shape)}
        if np.issubdtype(a.dtype, np.floating):
            if a.size <= SMALL_ARRAY:
                d["values"] = [None if not math.isfinite(x) else x for x in a.astype(np.float64).ravel().tolist()]
            else:
                fin = a[np.isfinite(a)]
                d.update(finite=int(fin.size), min=float(fin.min()) if fin.size else None,
                         max=float(fin.max()) if fin.size else None,
                         mean=float(fin.astype(np.float64).mean()) if fin.size else None)
        else:
            d["sha256"] = hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()
        arrays[name] = d
    return {"header": m.header, "valid": m.valid, "fields": m.fields, "arrays": arrays}


def run_process(cfg: ProcessConfig, log: str | Path | None = None) -> list[dict[str, Any]]:
    """Feeds the recording to the core in lockstep; returns its outputs (time from the first message, key,
    comparable content)."""
    core = load_core(cfg.core)
    inputs = dict(cfg.inputs or core.inputs)
    by_key_name: dict[str, list[str]] = {}
    for inp, kname in inputs.items():
        if inp not in core.inputs:
            raise ValueError(f"{cfg.name}: {inp!r} is not an input of {core.name} ({', '.join(core.inputs)})")
        K.spec(kname)
        by_key_name.setdefault(kname, []).append(inp)
    path = _path(str(log or cfg.log))
    channels, _ = list_channels(path)
    feeds: dict[int, list[str]] = {}
    for cid, ch in channels.items():
        if ch.message_encoding != MESSAGE_ENCODING:
            continue
        spec, _, vehicle = match_key(ch.topic)
        if spec is None or spec.name not in by_key_name:
            continue
        if cfg.vehicle is not None and vehicle != cfg.vehicle:
            continue
        feeds[cid] = by_key_name[spec.name]
    if not feeds:
        raise ValueError(f"{cfg.name}: {path} has none of the keys {', '.join(by_key_name)}")
    outputs: list[dict[str, Any]] = []
    runner: CoreRunner | None = None
    t0 = next_tick = 0
    period = int(round(NS / core.rate_hz)) if core.rate_hz > 0 else 0

    def step(t: int, wake: bool = False) -> None:
        if wake and runner.last_step_ns == t and not runner.woken():
            return  # already stepped at this instant after the arrivals, as bus.lockstep does
        for e in runner.step(t, t, tick=not wake):
            outputs.append({"t_ns": t - t0, "key": e.name, **summarise(decode(e.payload, e.attachment))})

    pending_wake: int | None = None
    res = ReadResult()
    for rec in iter_file(path, res, topics={channels[c].topic for c in feeds}):
        t = rec.log_time
        if runner is None:
            t0 = next_tick = t
            runner = CoreRunner(core, source=cfg.name, gen=cfg.gen, start_ns=t0, vehicle=cfg.vehicle or "replay")
        if pending_wake is not None and t > pending_wake:
            step(pending_wake, wake=True)  # woken by arrivals at an earlier instant: one step for all of them
            pending_wake = None
        while period and next_tick <= t:  # ticks due up to this instant run before the arrival
            step(next_tick)
            next_tick += period
        payload, att = rec.sample()
        for inp in feeds[rec.channel.id]:
            if runner.receive(inp, payload, att, t) is not None and inp in core.wake_on:
                pending_wake = t
    if runner is not None and pending_wake is not None:
        step(pending_wake, wake=True)
    if res.truncated:
        raise ValueError(f"{cfg.name}: {path} is truncated ({res.reason})")
    return outputs


# -- comparing -------------------------------------------------------------------------------------------------------
def _ignored(name: str, patterns: tuple[str, ...]) -> bool:
    from fnmatch import fnmatchcase

    return any(fnmatchcase(name, p) for p in patterns)


def _diff(a: Any, b: Any, where: str, cfg: ProcessConfig, out: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if _ignored(str(k), cfg.ignore):
                continue
            if k not in a:
                out.append(f"{where}.{k}: missing (reference has {b[k]!r})")
            elif k not in b:
                out.append(f"{where}.{k}: new field {a[k]!r} (not in the reference)")
            else:
                _diff(a[k], b[k], f"{where}.{k}", cfg, out)
        return
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            out.append(f"{where}: {len(a)} items, reference has {len(b)}")
            return
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{where}[{i}]", cfg, out)
        return
    if isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or isinstance(b, str) or a is None or b is None:
        if a != b:
            out.append(f"{where}: {a!r} != reference {b!r}")
        return
    if isinstance(a, int) and isinstance(b, int):
        if a != b:
            out.append(f"{where}: {a} != reference {b}")
        return
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        fa, fb = float(a), float(b)
        if math.isnan(fa) and math.isnan(fb):
            return
        if not math.isclose(fa, fb, rel_tol=cfg.rtol, abs_tol=cfg.atol):
            out.append(f"{where}: {fa!r} != reference {fb!r} (rtol {cfg.rtol:g}, atol {cfg.atol:g})")
        return
    if a != b:
        out.append(f"{where}: {a!r} != reference {b!r}")


def compare(outputs: list[dict], reference: list[dict], cfg: ProcessConfig, limit: int = 20) -> list[str]:
    """Differences between outputs and reference, named (empty = the same within tolerance)."""
    diffs: list[str] = []
    if len(outputs) != len(reference):
        diffs.append(f"{cfg.name}: {len(outputs)} outputs, the reference has {len(reference)}")
    for i, (o, r) in enumerate(zip(outputs, reference)):
        where = f"{cfg.name}: output {i} ({r.get('key')} at {r.get('t_ns', 0) / NS:.3f} s)"
        one: list[str] = []
        for k in ("key", "t_ns"):
            if o.get(k) != r.get(k):
                one.append(f"{where}: {k} {o.get(k)!r} != reference {r.get(k)!r}")
        _diff({"header": o["header"], "valid": o["valid"], "fields": o["fields"], "arrays": o["arrays"]},
              {"header": r["header"], "valid": r["valid"], "fields": r["fields"], "arrays": r["arrays"]},
              where, cfg, one)
        diffs.extend(one)
        if len(diffs) >= limit:
            diffs.append("(more differences not shown)")
            break
    return diffs


def reference_doc(cfg: ProcessConfig, outputs: list[dict]) -> dict:
    return {"process": cfg.name, "core": cfg.core if isinstance(cfg.core, str) else _callable_name(cfg.core),
            "log": cfg.log, "log_sha256": _sha256(_path(cfg.log)), "outputs": outputs}


def check(cfg: ProcessConfig) -> list[str]:
    """Runs one process and compares it with its reference file."""
    ref_path = _path(cfg.ref)
    if not ref_path.is_file():
        return [f"{cfg.name}: no reference {cfg.ref}; create it with python -m study.process_replay --update "
                f"{cfg.name}"]
    ref = json.loads(ref_path.read_text())
    notes = []
    if ref.get("log_sha256") and ref["log_sha256"] != _sha256(_path(cfg.log)):
        notes.append(f"{cfg.name}: the log {cfg.log} changed since the reference was made; regenerate it with "
                     f"--update if that was intended")
    outputs = json.loads(json.dumps(run_process(cfg)))  # the same JSON round trip as the stored reference
    return notes + compare(outputs, ref["outputs"], cfg)


def update(cfg: ProcessConfig) -> Path:
    outputs = run_process(cfg)
    p = _path(cfg.ref)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(reference_doc(cfg, outputs), indent=1, sort_keys=True) + "\n")
    return p


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m study.process_replay", description=__doc__.split("\n\n")[0], allow_abbrev=False)
    ap.add_argument("names", nargs="*", help="processes to run (default: all registered)")
    ap.add_argument("--update", action="store_true", help="regenerate the reference outputs")
    ap.add_argument("--list", action="store_true", help="list the registered processes")
    a = ap.parse_args(argv)
    if a.list:
        for c in PROCESSES.values():
            print(f"{c.name}: core {c.core}, log {c.log}, ref {c.ref}{' - ' + c.doc if c.doc else ''}")
        return 0
    unknown = [n for n in a.names if n not in PROCESSES]
    if unknown:
        print(f"error: unknown process(es) {', '.join(unknown)}; registered: {', '.join(PROCESSES)}",
              file=sys.stderr)
        return 2
    names = a.names or list(PROCESSES)
    failed = 0
    for n in names:
        cfg = PROCESSES[n]
        if a.update:
            p = update(cfg)
            print(f"{n}: wrote {p.relative_to(REPO) if p.is_relative_to(REPO) else p}")
            continue
        diffs = check(cfg)
        if diffs:
            failed += 1
            print(f"{n}: FAIL")
            for d in diffs:
                print(f"  {d}")
        else:
            print(f"{n}: ok")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
