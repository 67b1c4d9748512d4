"""Recovery after ``kill -9``: how long the vehicle stands still when one process of the pipeline dies.

Starts the whole pipeline with ``deepipc launch`` (``deploy/processes.toml``, DeepIPC driving) on a free port,
waits until the WHILL is driving on DeepIPC's commands, then kills each process in turn with SIGKILL (the
supervisor restarts it) and watches ``whill.state`` and ``control.cmd`` on the bus like the WHILL driver does:

* kill -> stop     = until the WHILL applies throttle 0 or the actuator commands throttle 0 (``-`` when the
  vehicle never stopped, e.g. for the monitor);
* kill -> driving  = until the WHILL applies a non-zero throttle from ``control.cmd`` again and keeps doing so
  (0 when it never stopped);
* kill -> ready    = until the restarted process printed its READY line (from the supervisor's log);
* standby          = how many of the kills were taken over by the process's warm standby (``bus/standby.py``);
  a kill waits until the standby is ready (one death in a steady state, not a second one while the replacement
  of the last is still loading).

For the router itself the bus is down while it restarts, so its stop is the first ``whill.state`` seen after
the bus came back (an upper bound; the WHILL drops a command 200 ms after it arrived, whatever the bus does).

    .venv/bin/python bench/kill_recovery.py [--kills 3] [--processes router,inference] [--route test_01] [--json]

With ``--json`` the last line is one JSON object: per process the kills, their medians and every single kill.
The same harness (:class:`KillDrill`) runs in ``tests/test_kill_recovery.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bus import keys as K  # noqa: E402
from bus.session import BusArgs, init_logging, open_session  # noqa: E402
from bus.codec import MessageError, decode, encode  # noqa: E402

NS = 1_000_000_000
# Every process of the process list with DeepIPC driving, in the order they are killed.
PROCESSES = ("router", "whill", "gnss", "imu", "camera", "localization", "inference", "actuator", "safety",
             "monitor")
DRIVING, STOPPED, OTHER = "driving", "stopped", "other"
RATE_KEYS = ("camera.rgbd", "plan.prediction")  # measured after each recovery (the slow router restart)
_STARTED = re.compile(r" supervisor (\S+): started pid (\d+)")
# A process with a warm standby (bus/standby.py): its standby is loading after "standby started" and after a
# promotion, ready after "standby ready".
_STANDBY = re.compile(r" supervisor (\S+): (standby started|standby ready|started pid \d+ \(its standby, promoted\))")
# The launcher's start sequence is over once every process was waited for (ready or not); until then it does not
# restart anything, so no kill may come before.
_WAITED = re.compile(r" supervisor (\S+): (?:ready after|not ready within)")


@dataclass
class Kill:
    process: str
    pid: int
    stop_s: float | None  # kill -> throttle 0 (None: it never stopped)
    driving_s: float | None  # kill -> driving again (None: not within the timeout)
    restart_pid: int | None
    note: str = ""
    rates_after: dict[str, float] = field(default_factory=dict)  # Hz over the settle time after driving again
    rates_before: dict[str, float] = field(default_factory=dict)  # Hz over the settle time before the kill
    standby: bool = False  # the replacement was its warm standby (not a cold restart)


@dataclass
class Sample:
    mono_ns: int
    what: str  # DRIVING / STOPPED / OTHER
    key: str  # "whill" or "cmd"


@dataclass
class _Log:
    pids: dict[str, int] = field(default_factory=dict)
    starts: dict[str, int] = field(default_factory=dict)
    waited: set[str] = field(default_factory=set)
    standby_ready: dict[str, bool] = field(default_factory=dict)  # only the processes that have standbys
    promoted: set[int] = field(default_factory=set)  # pids that were started as a standby and promoted


class KillDrill:
    """A launched pipeline, a bus watcher of what the WHILL applies, and SIGKILL on request."""

    def __init__(self, run_dir: Path, *, port: int | None = None, route: str | None = None,
                 extra_args: tuple[str, ...] = (), settle_s: float = 1.5, rate_keys: tuple[str, ...] = RATE_KEYS,
                 env: dict[str, str] | None = None, out=sys.stdout):
        self.port = port or free_port()
        self.root = Path(run_dir)
        self.root.mkdir(parents=True, exist_ok=True)
        self.settle_ns = int(settle_s * NS)
        self.rate_keys = tuple(rate_keys)  # each is one more subscriber of that key (camera.rgbd: 6.5 MB frames)
        self.out = out
        argv = [sys.executable, "-m", "nodes", "launch", "--port", str(self.port), "--run-dir", str(self.root)]
        if route:
            argv += ["--route", route]
        argv += list(extra_args)
        self._launch_log = open(self.root / "launch.out", "ab")
        self.launch = subprocess.Popen(argv, cwd=REPO, stdout=self._launch_log, stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL, start_new_session=True,
                                       env=None if env is None else {**os.environ, **env})
        self.samples: list[Sample] = []
        self.arrivals: dict[str, list[int]] = {}
        self.lock = threading.Lock()
        self.session = None
        self._subs = []
        self._launcher_up = False

    # -- the bus watcher -----------------------------------------------------------------------------------------
    def connect(self, timeout_s: float = 60.0) -> None:
        init_logging("error")
        self.session = open_session(BusArgs(connect=[f"tcp/127.0.0.1:{self.port}"], connect_timeout_s=timeout_s))
        self._subs = [self.session.declare_subscriber(K.key("whill.state"), self._on("whill")),
                      self.session.declare_subscriber(K.key("control.cmd"), self._on("cmd"))]
        for name in self.rate_keys:  # arrivals only (no decoding): is everything back at full rate after a kill?
            self._subs.append(self.session.declare_subscriber(K.key(name), self._count(name)))

    def _count(self, name: str):
        times = self.arrivals.setdefault(name, [])

        def cb(_sample) -> None:
            times.append(time.monotonic_ns())
        return cb

    def rate_hz(self, name: str, t0_ns: int, t1_ns: int) -> float:
        n = sum(1 for t in list(self.arrivals.get(name, [])) if t0_ns <= t < t1_ns)
        return n / ((t1_ns - t0_ns) / NS) if t1_ns > t0_ns else float("nan")

    def _on(self, key: str):
        def cb(sample) -> None:
            now = time.monotonic_ns()
            att = sample.attachment
            try:
                m = decode(sample.payload.to_bytes(), None if att is None else att.to_bytes())
            except MessageError:
                return
            if key == "whill":
                th, src = float(m["applied_throttle"]), m["applied_source"]
                what = STOPPED if th <= 0.0 else DRIVING if src == "cmd" else OTHER
                if not m.valid:  # the WHILL bridge without its chair: what it sends, not what the chair applies
                    what = OTHER
            else:  # the actuator's command: only its stops count (driving is what the WHILL applies)
                what = STOPPED if float(m["throttle"]) <= 0.0 else OTHER
            with self.lock:
                self.samples.append(Sample(now, what, key))
        return cb

    def driving_since(self) -> int | None:
        """Start of the current unbroken stretch of driving (the WHILL on DeepIPC's non-zero throttle)."""
        with self.lock:
            since = None
            for s in reversed(self.samples):
                if s.key == "whill" and s.what == DRIVING:
                    since = s.mono_ns
                elif s.what == STOPPED or (s.key == "whill" and s.what == OTHER):
                    break
            if since is not None and time.monotonic_ns() - self._last_whill_ns() > NS // 5:
                return None  # no whill.state lately: not known to be driving
            return since

    def _last_whill_ns(self) -> int:
        return next((s.mono_ns for s in reversed(self.samples) if s.key == "whill"), 0)

    def wait_driving(self, timeout_s: float, settle_ns: int | None = None) -> int | None:
        """Waits until the WHILL has been driving for ``settle_ns``; returns when that stretch began."""
        settle = self.settle_ns if settle_ns is None else settle_ns
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.launch.poll() is not None:
                raise RuntimeError(f"the launcher exited ({self.launch.returncode}); see {self.root}")
            since = self.driving_since()
            if since is not None and time.monotonic_ns() - since >= settle and self.started_all():
                return since
            time.sleep(0.02)
        return None

    def each_while_driving(self, items, timeout_s: float, before: str):
        """The drills' loop: once DeepIPC first drives (within 300 s; ``RuntimeError`` if it never does), each of
        ``items`` in turn as soon as the vehicle drives again (within ``timeout_s``); an item it is not driving
        before is skipped with a line (``before`` names it: ``before.format(item)``)."""
        if self.wait_driving(300) is None:
            raise RuntimeError(f"the vehicle did not start driving within 300 s; see {self.root}")
        for item in items:
            if self.wait_driving(timeout_s) is None:
                print(f"not driving before {before.format(item)}; skipped", flush=True)
                continue
            yield item

    # -- the supervisor's log ------------------------------------------------------------------------------------
    def _supervisor_log(self) -> _Log:
        logs = sorted(self.root.glob("*/supervisor.log"))
        out = _Log()
        if not logs:
            return out
        for line in logs[-1].read_text(errors="replace").splitlines():
            m = _STARTED.search(line)
            if m:
                out.pids[m.group(1)] = int(m.group(2))
                out.starts[m.group(1)] = out.starts.get(m.group(1), 0) + 1
            m = _STANDBY.search(line)
            if m:
                out.standby_ready[m.group(1)] = m.group(2) == "standby ready"
                if m.group(2).startswith("started pid"):
                    out.promoted.add(int(m.group(2).split()[2]))
            m = _WAITED.search(line)
            if m:
                out.waited.add(m.group(1))
        return out

    def started_all(self) -> bool:
        """True once the launcher has started every process of its list, waited for each and answers on the bus
        (its ``launch.control`` queryable is declared after the start sequence, when it begins to restart)."""
        if self._launcher_up:
            return True
        names = self.process_names()
        if not names or not names <= self._supervisor_log().waited:
            return False
        payload, _ = encode("LaunchRequest", {"op": "list"}, seq=0, stamp_ns=time.time_ns(), source="kill-drill",
                            gen=0)
        for reply in self.session.get(K.key("launch.control"), payload=payload, timeout=1.0):
            if reply.ok is not None:
                self._launcher_up = True
        return self._launcher_up

    def process_names(self) -> set[str]:
        """The processes of the launcher's list that keep running (a oneshot step has ended by then)."""
        lists = sorted(self.root.glob("*/processes.json"))
        if not lists:
            return set()
        try:
            return {p["name"] for p in json.loads(lists[-1].read_text()) if not p.get("oneshot")}
        except (json.JSONDecodeError, KeyError, TypeError):
            return set()  # being written

    def pid(self, name: str) -> int:
        pid = self._supervisor_log().pids.get(name)
        if pid is None:
            raise RuntimeError(f"{name} was not started by the launcher (see {self.root})")
        return pid

    # -- one kill ------------------------------------------------------------------------------------------------
    def wait_standby(self, name: str, timeout_s: float = 60.0) -> float:
        """For a process with a warm standby, waits until its standby is ready (a single death in a steady state,
        not a second one while the last promotion's replacement still loads); returns the seconds waited."""
        t0 = time.monotonic()
        if name not in self.standby_names():
            return 0.0
        while self._supervisor_log().standby_ready.get(name) is not True and time.monotonic() - t0 < timeout_s:
            time.sleep(0.05)
        return time.monotonic() - t0

    def standby_names(self) -> set[str]:
        """The processes the launcher keeps a warm standby of (its processes.json)."""
        lists = sorted(self.root.glob("*/processes.json"))
        try:
            return {p["name"] for p in json.loads(lists[-1].read_text()) if p.get("standby")} if lists else set()
        except (json.JSONDecodeError, KeyError, TypeError):
            return set()  # being written

    def kill(self, name: str, timeout_s: float = 30.0) -> Kill:
        """SIGKILL ``name`` while driving (once its standby, if it has one, is ready); waits until it drives
        again (or ``timeout_s``)."""
        self.wait_standby(name)
        pid = self.pid(name)
        t_kill = time.monotonic_ns()
        before = {n: round(self.rate_hz(n, t_kill - self.settle_ns, t_kill), 1) for n in self.rate_keys}
        os.kill(pid, signal.SIGKILL)
        t_end = t_kill + int(timeout_s * NS)
        restart_pid, driving = None, None
        while time.monotonic_ns() < t_end:
            if restart_pid is None:
                new = self._supervisor_log().pids.get(name)
                restart_pid = new if new is not None and new != pid else None
            since = self.driving_since()
            # Done once the process is back and the vehicle has driven for settle_s since (or never stopped).
            if restart_pid is not None and since is not None and time.monotonic_ns() - max(since, t_kill) >= \
                    self.settle_ns:
                driving = max(0, since - t_kill)
                break
            time.sleep(0.02)
        with self.lock:
            stop = next((s.mono_ns for s in self.samples if s.mono_ns > t_kill and s.what == STOPPED), None)
        now = time.monotonic_ns()
        rates = {n: round(self.rate_hz(n, now - self.settle_ns, now), 1) for n in self.rate_keys}
        return Kill(name, pid, None if stop is None else (stop - t_kill) / NS,
                    None if driving is None else driving / NS, restart_pid,
                    "" if driving is not None else f"not driving within {timeout_s:g} s", rates, before,
                    standby=restart_pid in self._supervisor_log().promoted)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        if self.session is not None:
            self.session.close()
        if self.launch.poll() is None:
            os.killpg(self.launch.pid, signal.SIGTERM)
            try:
                self.launch.wait(timeout=40)
            except subprocess.TimeoutExpired:
                os.killpg(self.launch.pid, signal.SIGKILL)
                self.launch.wait()
        self._launch_log.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def median(v: list[float | None]) -> float | None:
    v = [x for x in v if x is not None]
    return statistics.median(v) if v else None


def table(kills: list[Kill], order: tuple[str, ...]) -> tuple[str, dict]:
    rows = ["process       kills  kill->stop s (median)  kill->driving s (median, max)  not recovered  standby"]
    res = {}
    for name in order:
        ks = [k for k in kills if k.process == name]
        if not ks:
            continue
        stops = [k.stop_s for k in ks]
        drives = [k.driving_s for k in ks]
        failed = sum(d is None for d in drives)
        worst = None if failed else max(drives)
        n_standby = sum(k.standby for k in ks)
        res[name] = {"kills": len(ks), "stop_s_median": median(stops), "driving_s_median": median(drives),
                     "driving_s_max": worst, "not_recovered": failed, "by_standby": n_standby,
                     "each": [asdict(k) for k in ks]}
        rows.append(f"{name:<13} {len(ks):>5}  {fmt(median(stops)):>21}  "
                    f"{fmt(median(drives)):>15}, {fmt(worst):>6}         {failed:>13}  {n_standby:>4}/{len(ks)}")
    return "\n".join(rows), res


def add_drill_options(ap: argparse.ArgumentParser, *, timeout_help: str, run_dir_help: str) -> None:
    """The options of every drill over a launched pipeline (this one and ``wire_faults.py``), after its own."""
    ap.add_argument("--route", default=None, help="route to drive (default: the process list's)")
    ap.add_argument("--timeout", type=float, default=30.0, help=timeout_help)
    ap.add_argument("--settle", type=float, default=1.5, help="seconds of driving that count as driving again")
    ap.add_argument("--run-dir", default=None, help=run_dir_help)
    ap.add_argument("--set", action="append", default=[], metavar="VAR=VALUE", help="passed to deepipc launch")
    ap.add_argument("--json", action="store_true")


def start_drill(args: argparse.Namespace, prefix: str) -> tuple[Path, tuple[str, ...]]:
    """The drill's run folder (``--run-dir``, else a new temporary one named ``prefix``...) and the launcher's extra
    arguments (``--set``); from here a TERM raises KeyboardInterrupt like Ctrl-C, so the drill still stops the
    pipeline and prints what it measured."""
    def stop(signum, _frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    return Path(args.run_dir or tempfile.mkdtemp(prefix=prefix)), tuple(x for s in args.set for x in ("--set", s))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--processes", default=",".join(PROCESSES), help="comma-separated, killed in this order")
    ap.add_argument("--kills", type=int, default=1,
                    help="kills per process: rounds over the list, each round a new launch (default 1)")
    add_drill_options(ap, timeout_help="seconds to wait for driving after a kill",
                      run_dir_help="launcher run folder (default: a new temporary one)")
    args = ap.parse_args()
    order = tuple(p.strip() for p in args.processes.split(",") if p.strip())
    run_dir, extra = start_drill(args, "kill-recovery-")
    kills: list[Kill] = []
    # One launch per round: a route is driven in ~90 s, and a drive that reached its goal (or a second round's
    # kill of a process whose standby is still loading) would measure something else than one death.
    for r in range(args.kills):
        drill = KillDrill(run_dir / f"round-{r + 1}", route=args.route, extra_args=extra, settle_s=args.settle)
        try:
            drill.connect()
            print(f"round {r + 1}: pipeline on port {drill.port}, logs in {drill.root}; waiting for DeepIPC to "
                  f"drive", flush=True)
            for name in drill.each_while_driving(order, args.timeout, "killing {}"):
                k = drill.kill(name, args.timeout)
                kills.append(k)
                print(f"kill -9 {name:<13} stop {fmt(k.stop_s):>5} s  driving {fmt(k.driving_s):>5} s  Hz "
                      f"before/after: " + ", ".join(f"{n} {v:g}/{k.rates_after[n]:g}"
                                                    for n, v in k.rates_before.items())
                      + (f"  ({k.note})" if k.note else ""), flush=True)
        except KeyboardInterrupt:
            print("interrupted", flush=True)
            break
        except RuntimeError as e:  # never drove, or the launcher exited: nothing more to measure
            print(e, file=sys.stderr)
            return 1
        finally:
            drill.close()
    text, res = table(kills, order)
    print(text)
    if args.json:
        print(json.dumps({"processes": res, "run_dir": str(run_dir)}))
    return 0 if all(k.driving_s is not None for k in kills) else 1


if __name__ == "__main__":
    raise SystemExit(main())
