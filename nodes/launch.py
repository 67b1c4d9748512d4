"""``deepipc launch``: the supervisor with a bus watcher for its summary (what ``deploy/run_all.sh`` calls).

The summary is printed at the end and kept in the run folder: ``summary.txt`` as printed, ``rates.json`` the key
rates it shows (each key's rate over the run's last ``RATE_WINDOW_S``, its message count and expected rate), for
scripts that compare runs (``bench/emulated_drive.py``), and the monitor's ``summary.json`` of the drive.

Exit status: 0 when the run ended by ``--duration`` or a signal; 2 for a bad command line or process list; 1 when a
process of the list kept dying before its ``READY`` line (the last line printed says which and its last error).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

from bus import keys as K
from bus.session import ENDPOINT_ENV, BusError, init_logging, open_session
from bus import messages as M
from bus.codec import MessageError, decode, encode
from nodes.inspect import PublishedRates, RateMeter
from bus.files import RUN_DIR_ENV, new_run_dir, write_json_atomic
from bus.security import LaunchBus, SecurityError
from nodes.supervisor import ProcessListError, Supervisor, load_process_list



# Keys whose messages are frames (the camera's RGBD, 3.5 MiB at 10 Hz, and the simulator's labels): receiving
# them would cost the launcher a copy of every frame, so their rates come from the ``published.<name>`` counters
# in their publishers' heartbeats instead. plan.prediction's small pictures (bounded at 1 MiB) are received.
FRAME_BYTES = 2 * 1024 * 1024
FRAME_KEYS = tuple(s.name for s in K.TABLE if s.max_array_bytes > FRAME_BYTES)
RATE_WINDOW_S = 3.0  # the summary's rates: over the last seconds of the run


class BusWatch:
    """Measures the key table's rates for one vehicle and keeps the latest heartbeat of each node, for the summary:
    every key but the frames is received and counted; the frames are counted from their publishers' heartbeats."""

    def __init__(self, session, vehicle: str | None, prefix: str = K.PREFIX, supervisor: Supervisor | None = None):
        self.meter = RateMeter(window_s=RATE_WINDOW_S)
        self.published = PublishedRates(FRAME_KEYS, window_s=RATE_WINDOW_S)
        self.statuses: dict[str, dict] = {}
        self.lock = threading.Lock()
        self.session = session
        self.supervisor = supervisor
        self.control_seq = 0
        self.vehicle, self.prefix = vehicle, prefix
        self.subs = [session.declare_subscriber(s.pattern(vehicle, prefix), self._on_sample)
                     for s in K.TABLE if s.name not in FRAME_KEYS]
        self.queryable = None
        if supervisor is not None:
            self.queryable = session.declare_queryable(K.key("launch.control", vehicle, prefix), self._on_query)

    def _on_query(self, query) -> None:
        """The launcher's control endpoint (deepipc swap): decode the request, let the supervisor check and act on
        it, reply (a refusal names the reason)."""
        spec = K.spec("launch.control")
        try:
            if query.payload is None:
                raise MessageError("no payload (a LaunchRequest was expected)")
            req = decode(query.payload.to_bytes(), expect=(spec.msg_type, spec.version)).fields
            rep = self.supervisor.control(req)
        except MessageError as e:
            self.supervisor.log(f"control request refused: bad request: {e.reason}")
            rep = {"ok": False, "error": f"bad request: {e.reason}", "processes": []}
        self.control_seq += 1
        payload, _ = encode("LaunchReply", rep, seq=self.control_seq, stamp_ns=time.time_ns(), source="launcher",
                            gen=0, version=M.schema("LaunchReply").version)
        query.reply(query.key_expr, payload)

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        now = time.monotonic_ns()
        with self.lock:
            self.meter.add(key, now, len(sample.payload))
        if "/node/" in key and key.endswith("/status"):
            try:
                m = decode(sample.payload.to_bytes(), key=K.spec("node.status"))  # the key's type and limits
            except MessageError:
                return
            counters = m.fields["counters"] if isinstance(m.fields["counters"], dict) else {}
            with self.lock:
                self.statuses[m.fields["node"]] = dict(m.fields)
                self.published.add(m.fields["node"], m.gen, now, m.stamp_ns, counters)

    def report(self) -> tuple[dict, dict]:
        now = time.monotonic_ns()
        with self.lock:
            rates = {k: v for k, v in self.meter.report(now).items() if "/node/" not in k}
            rates.update(self.published.report(now, lambda name: K.key(name, self.vehicle, self.prefix)))
            return rates, dict(self.statuses)

    def close(self) -> None:
        if self.queryable is not None:
            self.queryable.undeclare()
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _pairs(items: list[str] | None, what: str) -> dict[str, str]:
    out = {}
    for it in items or []:
        if "=" not in it:
            raise ProcessListError(f"{what} {it!r}: expected NAME=VALUE")
        k, v = it.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING)
    run_dir, runs_existed = None, Path(args.run_dir).exists()
    try:
        variables = _pairs(args.set, "--set")
        for name in ("driver", "route", "condition", "world_seed", "world", "checkpoint"):
            if getattr(args, name, None) is not None:
                variables[name] = str(getattr(args, name))
        for option, name in (("--world", "world"), ("--checkpoint", "checkpoint"),
                             ("--set route_file", "route_file")):
            path = variables.get(name)
            # the processes would say so too, each after its start-up; one spelled with {run_dir} is made in the run
            if path and "{" not in path and not Path(path).is_file():
                raise ProcessListError(f"{option} {path}: no such file")
        driver = variables.get("driver")
        devices = _pairs(args.device, "--device")
        for d in (args.real.split(",") if getattr(args, "real", None) else []):
            devices[d.strip()] = "real"
        for d in (args.emulate.split(",") if getattr(args, "emulate", None) else []):
            devices[d.strip()] = "emulate"
        run_dir = new_run_dir(args.run_dir)  # named before the list is loaded: it may use {run_dir}
        specs = load_process_list(args.processes, devices=devices, variables=variables,
                                  only=set(args.only.split(",")) if args.only else None,
                                  profile=driver if driver is not None else _default_profile(args.processes),
                                  run_dir=run_dir.resolve(),
                                  include={"view"} if getattr(args, "view", False) else None)
        bus = LaunchBus(args, specs, args.processes)  # the secure mode, and the refusals of the insecure one
    except (ProcessListError, SecurityError) as e:
        print(f"error: {e}", file=sys.stderr)
        if run_dir is not None and not any(run_dir.iterdir()):  # a refused launch leaves no empty folder behind
            run_dir.rmdir()
            if not runs_existed and not any(run_dir.parent.iterdir()):
                run_dir.parent.rmdir()
        return 2
    bus.apply(specs)
    endpoint = bus.endpoint
    # Torch's spinning OpenMP threads collapse under contention on a small CPU (measured: lite inference 57 ms ->
    # 2 s with another busy process); passive waiting costs little when idle. A user's own setting wins.
    env = {ENDPOINT_ENV: endpoint, RUN_DIR_ENV: str(run_dir)}
    env.setdefault("OMP_WAIT_POLICY", os.environ.get("OMP_WAIT_POLICY", "PASSIVE"))
    sup = Supervisor(specs, run_dir, env=env)

    def on_signal(signum, _frame):
        sup.log(f"{signal.Signals(signum).name}: stopping everything")
        sup.stop_event.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    for note in bus.notes:
        sup.log(note)
    refusal = bus.refuse_real_swap()  # on an unauthenticated bus, no swap may start a real bridge
    if refusal:
        sup.refused_variants["real"] = refusal
        sup.refused_variants["emulate"] = refusal  # an emulated device is read by its real bridge
    sup.log(f"run folder {run_dir}; {bus.describe()}; processes: "
            + ", ".join(s.name + (f"({s.variant})" if s.device else "") for s in specs))
    watch = None
    try:
        sup.start_all()
        if not sup.stop_event.is_set():
            init_logging("error")
            try:
                watch = BusWatch(open_session(bus.watch_args()), args.vehicle, supervisor=sup)
                sup.log(f"control endpoint up on {K.key('launch.control', args.vehicle)}")
            except BusError as e:
                sup.log(f"bus watcher not started: {e}")
        remaining = None if args.duration is None else max(0.0, args.duration - (time.monotonic() - sup.t0))
        t_end = None if remaining is None else time.monotonic() + remaining
        while not sup.stop_event.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                sup.log(f"duration {args.duration:g} s reached")
                break
            sup.poll()
            sup.stop_event.wait(0.1)
        rates, statuses = watch.report() if watch else ({}, {})
    finally:
        if watch is not None:
            watch.close()
        sup.stop_all()
    text = sup.summary(rates, statuses)
    if rates:
        write_json_atomic(run_dir / "rates.json", {"window_s": RATE_WINDOW_S, "keys": rates})
    drive = _drive_summary(run_dir)
    if drive is not None:
        text += "\n\n" + format_drive(drive)
        if args.summary_json:
            write_json_atomic(Path(args.summary_json), drive)
    elif args.summary_json:
        print(f"warning: no drive summary was written (is the monitor in the process list?); "
              f"{args.summary_json} not written")
    (run_dir / "summary.txt").write_text(text + (f"\n\nerror: {sup.failure}" if sup.failure else "") + "\n")
    print(text, flush=True)
    if sup.failure:
        print(f"error: {sup.failure}", file=sys.stderr, flush=True)
        return 1
    return 0


def _default_profile(path) -> str | None:
    """The list's ``[vars] driver`` when it has one (so --driver is optional)."""
    import tomllib

    try:
        v = tomllib.loads(Path(path).read_text()).get("vars", {}).get("driver")
    except (OSError, tomllib.TOMLDecodeError):
        return None  # load_process_list reports the problem with the file
    return str(v) if v else None


def _drive_summary(run_dir: Path) -> dict | None:
    import json

    p = run_dir / "summary.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return None


def format_drive(d: dict) -> str:
    dist = d.get("distance_m", 0.0)
    lines = [f"drive: route {d.get('route')} ({d.get('condition') or '-'}), driver {d.get('driver')}",
             f"  completed {'yes' if d.get('completed') else 'no'}, progress {100 * (d.get('progress') or 0):.0f} %, "
             f"distance {dist:.0f} m in {d.get('duration_s', 0):.0f} s",
             f"  interventions {d.get('interventions', 0)} ({d.get('intervention_s', 0):.1f} s), "
             f"collisions {d.get('collisions', 0)}, off-road events {d.get('off_road_events', 0)}"]
    files = [d[k] for k in ("strip", "video") if d.get(k)]
    if files:
        lines.append("  pictures: " + ", ".join(files) + " (in the run folder)")
    return "\n".join(lines)
