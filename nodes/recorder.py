"""``deepipc record``: attach to a running pipeline and write what it publishes to MCAP.

As rosbag2 and Keelson do: one MCAP channel per Zenoh key, log time = receive time, publish time = the message's
capture stamp (``stamp_ns`` of its header), the whole sample kept bit-exact (payload and attachment in one MCAP
message with the framing of ``bus.mcap_io``), a schema per message type built from ``bus.messages``, and
metadata records describing the run (project version, git commit, process list, configs, route, condition) and,
at the end of each file, its summary (messages, bytes, drops and sequence gaps per key).

It never blocks the bus: the subscriber callbacks copy the sample and append it to a bounded queue (bounded in
bytes and messages; a sample that does not fit is dropped and counted per key); one writer thread stamps nothing,
parses the header, counts sequence gaps (per publisher generation: a new generation starts a new sequence),
writes zstd-compressed chunks and rotates files by size or duration. Every chunk goes to the OS when it closes
(at the latest ``--chunk-seconds`` after its first message), so a recorder killed with -9 leaves a file that reads
up to its last complete chunk. Counters are printed once a second on one line and written into the file as a
JSON channel (``deepipc/recorder/stats``), which survives a kill.

    deepipc record                       # every recorded key of the key table, for this vehicle
    deepipc record camera.rgbd gnss.fix -o runs/x.mcap --duration 60
    deepipc record 'ipc/v1/whill0/**' --exclude camera.rgbd --split-size 1024
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from bus import keys as K
from bus.files import RUN_DIR_ENV
from bus.mcap_io import McapWriter, RecordingWriter, peek_header
from units import NS

log = logging.getLogger(__name__)
MB = 1024 * 1024
REPO = Path(__file__).resolve().parent.parent


# -- counters --------------------------------------------------------------------------------------------------------
@dataclass
class KeyStats:
    messages: int = 0
    bytes: int = 0
    drops: int = 0  # dropped by the recorder (queue full)
    seq_gaps: int = 0  # messages missing by the header's seq, per publisher generation
    seq_reordered: int = 0  # a seq at or below the last one of the same generation (duplicate or out of order)
    generations: int = 0  # publisher generations seen
    no_header: int = 0  # samples that are not deepipc messages (recorded anyway)
    first_ns: int | None = None
    last_ns: int | None = None


class SeqTracker:
    """Sequence gaps per key and publisher (source, generation): a new generation starts a new sequence, so a
    restarted or swapped publisher is not counted as a gap."""

    def __init__(self) -> None:
        self.last: dict[str, dict[tuple[str, int], int]] = {}

    # Publishers remembered per key: headers are untrusted, and forged ones with ever new sources or generations
    # must not grow the table without bound (the oldest is forgotten first).
    MAX_PUBLISHERS = 64

    def observe(self, key: str, source: Any, gen: Any, seq: Any, st: KeyStats) -> None:
        if not isinstance(seq, int):
            return
        per = self.last.setdefault(key, {})
        pub = (str(source)[:256] if isinstance(source, str) else "?", gen if isinstance(gen, int) else -1)
        prev = per.get(pub)
        if prev is None:
            st.generations += 1
            if len(per) >= self.MAX_PUBLISHERS:
                del per[next(iter(per))]
        elif seq > prev + 1:
            st.seq_gaps += seq - prev - 1
        elif seq <= prev:
            st.seq_reordered += 1
        if prev is None or seq > prev:
            per[pub] = seq


# -- the recorder (no Zenoh inside: fed by callbacks, testable alone) -------------------------------------------------
class Recorder:
    def __init__(self, out: str | Path, *, split_bytes: int = 0, split_s: float = 0.0, compression: str = "zstd",
                 level: int = 1, chunk_bytes: int = 4 * MB, chunk_seconds: float = 1.0, queue_bytes: int = 512 * MB,
                 queue_msgs: int = 100_000, metadata: dict[str, Any] | None = None, fsync: bool = False,
                 stats_s: float = 1.0, line: Callable[[str], None] | None = None):
        self.out = Path(out)
        self.split_bytes = int(split_bytes)
        self.split_ns = int(split_s * NS)
        self.writer_opts = dict(compression=compression, level=level, chunk_bytes=chunk_bytes,
                                chunk_seconds=chunk_seconds, fsync=fsync)
        self.chunk_ns = int(chunk_seconds * NS) if chunk_seconds else 0
        self.queue_bytes = int(queue_bytes)
        self.queue_msgs = int(queue_msgs)
        self.metadata = dict(metadata or {})
        self.stats_ns = int(stats_s * NS)
        self.line = line
        self.stats: dict[str, KeyStats] = {}
        self.seq = SeqTracker()
        self._q: deque = deque()
        self._qbytes = 0
        self.queue_peak_bytes = 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._clock_lock = threading.Lock()
        self._last_clock = 0
        self.files: list[Path] = []
        self.file_index = -1
        self._w: McapWriter | None = None
        self._rw: RecordingWriter | None = None
        self._file_stats: dict[str, list[int]] = {}
        self._file_start_ns = 0
        self.error: str | None = None
        self.started_ns = self.clock()
        self.stopped_by = ""
        self.closed_bytes = 0  # bytes of the files closed so far (they may be moved away afterwards)

    def clock(self) -> int:
        """Wall-clock ns, never going back within a recording: an NTP step back holds it instead of reordering log
        times. It follows the wall clock itself, not one anchored once on the monotonic clock: that one drifts from
        the wall clock by the NTP slew (0.2 ms within a test here), so a sample was logged before the capture stamp
        its publisher took from the wall clock."""
        with self._clock_lock:
            self._last_clock = max(time.time_ns(), self._last_clock)
            return self._last_clock

    # -- the callback side ---------------------------------------------------------------------------------------
    def offer(self, key: str, payload: bytes, attachment: bytes | None) -> bool:
        """Queues one sample (called on the Zenoh receive thread: only copies and appends). False if dropped."""
        n = len(payload) + (len(attachment) if attachment is not None else 0)
        with self._lock:
            t = self.clock()
            if self._qbytes + n > self.queue_bytes or len(self._q) >= self.queue_msgs:
                st = self.stats.get(key) or self.stats.setdefault(key, KeyStats())
                st.drops += 1
                return False
            self._q.append((key, payload, attachment, t, n))
            self._qbytes += n
            if self._qbytes > self.queue_peak_bytes:
                self.queue_peak_bytes = self._qbytes
        self._wake.set()
        return True

    # -- the writer thread ---------------------------------------------------------------------------------------
    def start(self) -> None:
        self._open_next()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()

    def _path(self, index: int) -> Path:
        if not (self.split_bytes or self.split_ns):
            return self.out
        return self.out.with_name(f"{self.out.stem}_{index:03d}{self.out.suffix or '.mcap'}")

    def _open_next(self) -> None:
        self.file_index += 1
        path = self._path(self.file_index)
        self._w = McapWriter(path, library=f"deepipc-recorder/{self.metadata.get('project_version', '?')}",
                             **self.writer_opts)
        self._rw = RecordingWriter(self._w)
        self.files.append(path)
        self._file_stats = {}
        self._file_start_ns = self.clock()
        md = dict(self.metadata)
        md.update(file_index=self.file_index, file_started_ns=self._file_start_ns)
        self._w.add_metadata("deepipc.run", md)

    def _close_file(self, final: bool) -> None:
        w = self._w
        if w is None:
            return
        self._w.add_metadata("deepipc.summary", {
            "file_index": self.file_index, "final": final, "stopped_by": self.stopped_by if final else "rotation",
            "file": {k: {"messages": v[0], "bytes": v[1]} for k, v in self._file_stats.items()},
            **self.summary(),
        })
        w.close()
        self._w = None
        try:
            self.closed_bytes += w.path.stat().st_size
        except OSError:
            pass

    def _rotate_if_due(self, log_time: int) -> None:
        w = self._w
        if (self.split_bytes and w.bytes_written >= self.split_bytes) or \
                (self.split_ns and log_time - self._file_start_ns >= self.split_ns and w.message_count):
            self._close_file(final=False)
            self._open_next()

    def _write_one(self, key: str, payload: bytes, att: bytes | None, t: int, n: int) -> None:
        st = self.stats.get(key)
        if st is None:
            with self._lock:
                st = self.stats.setdefault(key, KeyStats())
        h = peek_header(payload, att)
        if h is None:
            st.no_header += 1
        else:
            self.seq.observe(key, h.get("source"), h.get("gen"), h.get("seq"), st)
        self._rw.write(key, payload, att, t, h)
        st.messages += 1
        st.bytes += n
        if st.first_ns is None:
            st.first_ns = t
        st.last_ns = t
        fs = self._file_stats.setdefault(key, [0, 0])
        fs[0] += 1
        fs[1] += n

    def _run(self) -> None:
        next_stats = self.clock() + self.stats_ns
        try:
            while True:
                self._wake.wait(0.1)
                self._wake.clear()
                with self._lock:
                    batch, self._q = self._q, deque()
                for item in batch:
                    self._write_one(*item)
                    with self._lock:
                        self._qbytes -= item[4]
                    self._rotate_if_due(item[3])
                now = self.clock()
                if self.chunk_ns and self._w.chunk_age_ns(now) >= self.chunk_ns:
                    self._w.flush_chunk()
                if self.split_ns:
                    self._rotate_if_due(now)
                if now >= next_stats:
                    next_stats += self.stats_ns
                    if next_stats < now:
                        next_stats = now + self.stats_ns
                    self._rw.write_stats(now, self.summary(brief=True))
                    if self.line is not None:
                        self.line(self.status_line(now))
                if self._stop.is_set():
                    with self._lock:
                        empty = not self._q
                    if empty:
                        break
        except Exception as e:  # a full disk, a closed file: stop recording, say why
            self.error = f"{type(e).__name__}: {e}"
            log.exception("recorder: writing failed")
            return
        self._close_file(final=True)

    def stop(self, reason: str = "stop", timeout: float = 60.0) -> None:
        """Writes everything queued, the summary, and closes the file."""
        self.stopped_by = self.stopped_by or reason
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    # -- reporting -----------------------------------------------------------------------------------------------
    def totals(self) -> dict[str, int]:
        with self._lock:
            vals = list(self.stats.values())
            qb = self._qbytes
        return {"messages": sum(s.messages for s in vals), "bytes": sum(s.bytes for s in vals),
                "drops": sum(s.drops for s in vals), "seq_gaps": sum(s.seq_gaps for s in vals),
                "seq_reordered": sum(s.seq_reordered for s in vals), "queue_bytes": qb}

    def summary(self, brief: bool = False) -> dict[str, Any]:
        now = self.clock()
        with self._lock:
            items = sorted(self.stats.items())
        keys = {}
        for k, s in items:
            d = {"messages": s.messages, "bytes": s.bytes, "drops": s.drops, "seq_gaps": s.seq_gaps}
            if not brief:
                span = (s.last_ns - s.first_ns) / NS if s.first_ns is not None and s.last_ns != s.first_ns else 0.0
                d.update(seq_reordered=s.seq_reordered, generations=s.generations, no_header=s.no_header,
                         hz=round((s.messages - 1) / span, 2) if span > 0 else 0.0)
            keys[k] = d
        out = {**self.totals(), "duration_s": round((now - self.started_ns) / NS, 3), "keys": keys}
        if not brief:
            out.update(files=[str(p) for p in self.files], queue_peak_bytes=self.queue_peak_bytes,
                       written_bytes=self._written_total())
        return out

    def _written_total(self) -> int:
        w = self._w
        return self.closed_bytes + (w.bytes_written if w is not None else 0)

    _last_line = (0, 0, 0)

    def status_line(self, now: int) -> str:
        t = self.totals()
        t0, m0, b0 = self._last_line
        dt = (now - t0) / NS if t0 else (now - self.started_ns) / NS
        rate_m = (t["messages"] - m0) / dt if dt > 0 else 0.0
        rate_b = (t["bytes"] - b0) / dt / MB if dt > 0 else 0.0
        self._last_line = (now, t["messages"], t["bytes"])
        w = self._w
        size = (w.bytes_written / MB) if w is not None else 0.0
        el = (now - self.started_ns) / NS
        return (f"rec {int(el // 60):02d}:{el % 60:04.1f} | {t['messages']} msgs ({rate_m:.0f}/s) | "
                f"{rate_b:.1f} MB/s | queue {t['queue_bytes'] / MB:.1f} MB | drops {t['drops']} | "
                f"gaps {t['seq_gaps']} | {self.files[-1].name if self.files else '-'} {size:.0f} MB")


def format_summary(s: dict[str, Any]) -> str:
    rows = [f"{'key':<48} {'msgs':>8} {'MB':>9} {'Hz':>7} {'drops':>6} {'gaps':>6}"]
    for k, v in s["keys"].items():
        rows.append(f"{k:<48} {v['messages']:>8} {v['bytes'] / MB:>9.1f} {v.get('hz', 0):>7.2f} {v['drops']:>6} "
                    f"{v['seq_gaps']:>6}")
    rows.append(f"{'total':<48} {s['messages']:>8} {s['bytes'] / MB:>9.1f} {'':>7} {s['drops']:>6} "
                f"{s['seq_gaps']:>6}")
    rows.append(f"duration {s['duration_s']:.1f} s, written {s.get('written_bytes', 0) / MB:.1f} MB in "
                f"{len(s.get('files', []))} file(s): {', '.join(s.get('files', []))}")
    return "\n".join(rows)


# -- metadata ------------------------------------------------------------------------------------------------------
def project_version() -> str:
    try:
        from importlib.metadata import version

        return version("deepipc")
    except Exception:
        try:
            import tomllib

            return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
        except Exception:
            return "unknown"


def git_commit() -> str:
    env = os.environ.get("DEEPIPC_GIT_COMMIT")
    if env:
        return env
    try:
        r = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=3)
        return r.stdout.strip() if r.returncode == 0 else "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


def _read_text(path: Path, limit: int = 256 * 1024) -> str:
    data = path.read_bytes()[:limit]
    return data.decode(errors="replace")


def run_metadata(args: argparse.Namespace, keys: list[str]) -> dict[str, Any]:
    run_dir = args.run_dir or os.environ.get(RUN_DIR_ENV)
    processes: Any = None
    configs: dict[str, str] = {}
    if run_dir:
        pj = Path(run_dir) / "processes.json"
        if pj.is_file():
            try:
                processes = json.loads(pj.read_text())
            except ValueError:
                processes = _read_text(pj)
    for item in args.config_file or []:
        p = Path(item)
        if not p.is_file():
            raise FileNotFoundError(f"--config-file {item}: not found")
        configs[str(p)] = _read_text(p)
    extra = {}
    for item in args.meta or []:
        if "=" not in item:
            raise ValueError(f"--meta {item!r}: expected KEY=VALUE")
        k, v = item.split("=", 1)
        extra[k.strip()] = v
    return {
        "project_version": project_version(),
        "git_commit": git_commit(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "command": sys.argv,
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "vehicle": K._vehicle(args.vehicle),
        "prefix": args.prefix,
        "keys": keys,
        "exclude": args.exclude or [],
        "run_dir": run_dir or "",
        "processes": processes,
        "configs": configs,
        "route": args.route if args.route is not None else os.environ.get("DEEPIPC_ROUTE", ""),
        "condition": args.condition if args.condition is not None else os.environ.get("DEEPIPC_CONDITION", ""),
        "recorder": {"compression": args.compression, "level": args.level, "chunk_mb": args.chunk_size,
                     "chunk_seconds": args.chunk_seconds, "split_size_mb": args.split_size,
                     "split_duration_s": args.split_duration, "queue_mb": args.queue_mb},
        **extra,
    }


# -- keys --------------------------------------------------------------------------------------------------------
def resolve_keys(names: list[str] | None, vehicle: str | None, prefix: str, include_sim: bool = True) -> list[str]:
    """Key expressions to subscribe to (table names resolved; expressions included by another dropped so that no
    sample arrives twice)."""
    import zenoh

    if names:
        exprs = [K.resolve(n, vehicle, prefix) for n in names]
    else:
        exprs = [K.resolve(s.name, vehicle, prefix) for s in K.recorded(include_sim)]
    out: list[str] = []
    for e in dict.fromkeys(exprs):
        ke = zenoh.KeyExpr.autocanonize(e)
        if any(zenoh.KeyExpr(o).includes(ke) for o in out):
            continue
        out = [o for o in out if not ke.includes(zenoh.KeyExpr(o))]
        out.append(str(ke))
    return out


class KeyFilter:
    """Is a key excluded? (table names or key expressions; answers cached per key)."""

    def __init__(self, exclude: list[str] | None, vehicle: str | None, prefix: str):
        import zenoh

        self._ex = [zenoh.KeyExpr.autocanonize(K.resolve(n, vehicle, prefix)) for n in exclude or []]
        self._cache: dict[str, bool] = {}
        self._zenoh = zenoh

    def excluded(self, key: str) -> bool:
        v = self._cache.get(key)
        if v is None:
            ke = self._zenoh.KeyExpr(key)
            v = self._cache[key] = any(e.includes(ke) for e in self._ex)
        return v


# -- the command -----------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    from bus.session import add_bus_args

    add_bus_args(p)
    p.add_argument("keys", nargs="*", metavar="KEY",
                   help="key-table names (camera.rgbd) or key expressions (default: every recorded key of the table)")
    p.add_argument("-o", "--output", default=None,
                   help="output .mcap file or folder (default: $DEEPIPC_RUN_DIR or runs/, record-<time>.mcap)")
    p.add_argument("--exclude", action="append", metavar="KEY", help="a key not to record (repeatable)")
    p.add_argument("--no-sim", action="store_true", help="leave out the simulation-only keys of the default set")
    p.add_argument("--vehicle", default=None, help=f"vehicle id (default ${K.VEHICLE_ENV} or {K.DEFAULT_VEHICLE})")
    p.add_argument("--prefix", default=K.PREFIX, help=f"key prefix (default {K.PREFIX})")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--split-size", type=float, default=0, metavar="MB", help="start a new file every MB megabytes")
    p.add_argument("--split-duration", type=float, default=0, metavar="S", help="start a new file every S seconds")
    p.add_argument("--compression", default="zstd", choices=("zstd", "lz4", "none"), help="chunk compression")
    p.add_argument("--level", type=int, default=1, help="compression level (default 1: keeps up with HD720 RGBD "
                                                          "at 10 Hz on one core)")
    p.add_argument("--chunk-size", type=float, default=4.0, metavar="MB", help="close a chunk at MB (default 4)")
    p.add_argument("--chunk-seconds", type=float, default=1.0, metavar="S",
                   help="close a chunk S seconds after its first message at the latest (default 1): what a kill "
                        "-9 can lose")
    p.add_argument("--queue-mb", type=float, default=512, metavar="MB",
                   help="bound of the receive queue; samples beyond it are dropped and counted (default 512)")
    p.add_argument("--fsync", action="store_true", help="fsync every chunk (survives power loss, costs I/O)")
    p.add_argument("--route", default=None, help="route name for the metadata (default $DEEPIPC_ROUTE)")
    p.add_argument("--condition", default=None, help="condition (noon, evening, ...) for the metadata "
                                                      "(default $DEEPIPC_CONDITION)")
    p.add_argument("--meta", action="append", metavar="KEY=VALUE", help="extra metadata (repeatable)")
    p.add_argument("--config-file", action="append", metavar="FILE", help="a config file to store (repeatable)")
    p.add_argument("--run-dir", default=None, help="launcher run folder with processes.json (default "
                                                   "$DEEPIPC_RUN_DIR)")
    p.add_argument("--name", default="recorder", help="process name for liveliness and the heartbeat")
    p.add_argument("--no-status", action="store_true", help="no liveliness token nor node.status heartbeat")
    p.add_argument("--quiet", action="store_true", help="no live counter line")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line at the end")


def output_path(arg: str | None) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    if arg is None:
        base = Path(os.environ.get(RUN_DIR_ENV) or "runs")
        return base / f"record-{stamp}.mcap"
    p = Path(arg)
    if arg.endswith(os.sep) or p.is_dir():
        return p / f"record-{stamp}.mcap"
    return p if p.suffix else p.with_suffix(".mcap")


def run(args: argparse.Namespace) -> int:
    from bus.session import open_tool_session, publisher_options

    logging.basicConfig(level=logging.WARNING, stream=sys.stdout, format="%(asctime)s recorder %(levelname)s "
                                                                        "%(message)s")
    try:
        keys = resolve_keys(args.keys, args.vehicle, args.prefix, include_sim=not args.no_sim)
        # Its own heartbeat is not recorded (its counters are in the file already).
        own = [] if args.no_status else [K.key("node.status", args.vehicle, args.prefix, node=args.name)]
        flt = KeyFilter((args.exclude or []) + own, args.vehicle, args.prefix)
        meta = run_metadata(args, keys)
    except (KeyError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = output_path(args.output)
    rec = Recorder(out, split_bytes=int(args.split_size * MB), split_s=args.split_duration,
                   compression=args.compression, level=args.level, chunk_bytes=int(args.chunk_size * MB),
                   chunk_seconds=args.chunk_seconds, queue_bytes=int(args.queue_mb * MB), metadata=meta,
                   fsync=args.fsync, line=None if args.quiet else (lambda s: print(s, flush=True)))
    stop = threading.Event()
    reason = ["duration"]

    def on_signal(signum, _frame):
        reason[0] = signal.Signals(signum).name
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    session = open_tool_session(args)
    if session is None:
        return 2

    def on_sample(sample) -> None:
        key = str(sample.key_expr)
        if flt.excluded(key):
            return
        att = sample.attachment
        rec.offer(key, sample.payload.to_bytes(), None if att is None else att.to_bytes())

    rec.start()
    subs = []
    token = status_pub = None
    gen = time.time_ns()
    t_start = time.monotonic()
    try:
        for k in keys:
            subs.append(session.declare_subscriber(k, on_sample))
        if not args.no_status:
            # Seen by `deepipc nodes` like every process: a liveliness token and a 1 Hz heartbeat with counters.
            token = session.liveliness().declare_token(K.liveliness_key(args.name, gen, args.vehicle, args.prefix))
            status_pub = session.declare_publisher(K.key("node.status", args.vehicle, args.prefix, node=args.name),
                                                   **publisher_options(K.spec("node.status").qos))
        print(f"READY recorder {rec.files[0]} keys={len(keys)}", flush=True)
        t_end = None if args.duration is None else time.monotonic() + args.duration
        seq = 0
        while not stop.is_set():
            left = 1.0 if t_end is None else min(1.0, t_end - time.monotonic())
            if left <= 0:
                break
            stop.wait(left)
            if rec.error:
                reason[0] = "error"
                break
            if status_pub is not None:
                _heartbeat(status_pub, rec, args.name, gen, seq, time.monotonic() - t_start)
                seq += 1
    finally:
        for s in subs:
            try:
                s.undeclare()
            except Exception:
                pass
        rec.stop(reason[0])
        for x in (status_pub, token):
            if x is not None:
                x.undeclare()
        session.close()
    s = rec.summary()
    s["stopped_by"] = reason[0]
    print(format_summary(s), flush=True)
    if rec.error:
        print(f"error: recording stopped: {rec.error}", flush=True)
    if args.json:
        print(json.dumps(s), flush=True)
    return 1 if rec.error else 0


def _heartbeat(pub, rec: Recorder, name: str, gen: int, seq: int, uptime_s: float) -> None:
    from bus.codec import encode

    t = rec.totals()
    fields = {"node": name, "pid": os.getpid(), "host": socket.gethostname(),
              "state": "degraded" if rec.error else "running", "uptime_s": uptime_s, "loop_age_s": 0.0,
              "inputs": {}, "counters": {k: int(v) for k, v in t.items()},
              "note": (rec.error or str(rec.files[-1]))[:200]}
    try:
        payload, _ = encode("NodeStatus", fields, seq=seq, stamp_ns=time.time_ns(), source=name, gen=gen)
        pub.put(payload)
    except Exception as e:  # the heartbeat must never stop the recording
        log.warning("recorder: heartbeat failed: %s", e)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="deepipc record", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
