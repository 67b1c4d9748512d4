"""Recovery after faults on the wire: how each bridge and the vehicle take a noisy line, a pulled cable, a silent
device and a wrong baud rate, and how long until both are back.

One launch per device (``deepipc launch --emulate gnss,imu,whill``, DeepIPC driving; the harness of
``bench/kill_recovery.py``, :class:`KillDrill`), its faults in sequence: once the vehicle drives, each fault is
started by a trigger file (``$DEEPIPC_WIRE_FAULTS`` ``DEVICE=KIND@file:PATH+DURATION``, ``emulators/faults.py``)
and lasts ``--fault-s``. Measured from the moment the file is made (the emulator starts the fault at its next
step: within 0.1 s for the GNSS at 10 Hz, 0.01 s for the IMU and the WHILL at 100 Hz):

* degraded        = until the bridge reports ``degraded`` (its ``node.status``, sent when its state changes),
  with the reason it gives (``-``: it never did);
* stop            = until the actuator commands throttle 0 or the WHILL applies it (as ``kill_recovery.py``;
  ``-``: the vehicle did not stop); standstill = until the chair is at rest (``sim.pose``);
* gap / budget    = the longest time without a valid message of the key the pipeline reads from the device
  (``gnss.fix``, ``imu.heading``, ``whill.state``) from the fault's start until the bridge was back, beside that
  key's staleness budget (``bus/keys.py``): within its budget the vehicle rightly drives on; over it, it must stop;
* ok after end    = from the fault's end until the bridge reports ``running`` again (negative: it was back before
  the fault ended);
* driving after end = from the fault's end until the WHILL drives on DeepIPC's commands again and keeps doing so
  (``-`` when it never stopped).

    .venv/bin/python bench/wire_faults.py [--devices gnss,imu,whill] [--faults garbage,unplug,silence,baud]
                                          [--fault-s 4] [--repeats 1] [--json]

Each round is one launch per device (a route is driven in ~90 s; the faults stop it for a while each). With
``--repeats N`` the table shows medians over the rounds; ``--json`` prints every fault on the last line.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus import keys as K  # noqa: E402
from bus.codec import MessageError, decode  # noqa: E402
from emulators.device import FAULTS_ENV  # noqa: E402
from emulators.faults import KINDS  # noqa: E402
from emulated_drive import cpu_name  # noqa: E402
from kill_recovery import NS, STOPPED, KillDrill, add_drill_options, fmt, median, start_drill  # noqa: E402

DEVICES = ("gnss", "imu", "whill")
# The key of each device the pipeline reads and goes by (localization: the fix and the heading; the actuator:
# the wheel state): its staleness budget says when the vehicle must stop.
READ_KEY = {"gnss": "gnss.fix", "imu": "imu.heading", "whill": "whill.state"}
AT_REST_MPS = 0.01


@dataclass
class WireFault:
    device: str
    kind: str
    fault_s: float
    degraded_s: float | None  # fault start -> the bridge reports degraded (None: it never did)
    reason: str  # the bridge's note when it did
    stop_s: float | None  # fault start -> throttle 0 commanded or applied (None: it never stopped)
    standstill_s: float | None  # fault start -> the chair at rest
    gap_s: float  # the longest time without a valid message of READ_KEY[device], fault start to recovery
    budget_s: float  # that key's staleness budget
    ok_after_end_s: float | None  # fault end -> the bridge reports running again (None: it never degraded)
    driving_after_end_s: float | None  # fault end -> driving again (None: it never stopped, or not recovered)
    recovered: bool  # the bridge ok and the vehicle driving again within the timeout
    bridge_restarts: int = 0  # the bridge's process restarted meanwhile (it should not: the port is its job)
    note: str = ""


class WireFaultDrill(KillDrill):
    """A launch with emulated devices, one device's faults waiting for their trigger files, and a watcher of that
    bridge's heartbeat, the key the pipeline reads from it and the chair's true speed."""

    def __init__(self, run_dir: Path, device: str, kinds: tuple[str, ...], fault_s: float, *,
                 route: str | None = None, extra_args: tuple[str, ...] = (), settle_s: float = 1.5,
                 emulate: str = ",".join(DEVICES)):
        run_dir = Path(run_dir).resolve()  # the launch runs in the repository, the trigger files are made here
        self.device, self.fault_s = device, fault_s
        self.read_key = READ_KEY[device]
        self.triggers = {k: run_dir / "triggers" / f"{device}-{k}" for k in kinds}
        faults = ",".join(f"{device}={k}@file:{t}+{fault_s:g}" for k, t in self.triggers.items())
        self.statuses: list[tuple[int, str, str]] = []  # (arrival, state, note) of the bridge's heartbeats
        self.valid: list[int] = []  # arrivals of valid messages of read_key
        self.poses: list[tuple[int, float]] = []  # (arrival, speed m/s) of sim.pose
        self.watch_lock = threading.Lock()
        super().__init__(run_dir, route=route, settle_s=settle_s, rate_keys=(), env={FAULTS_ENV: faults},
                         extra_args=("--emulate", emulate, "--insecure-loopback", "--set", f"emu_dir={run_dir}/emu")
                         + tuple(extra_args))

    def connect(self, timeout_s: float = 60.0) -> None:
        super().connect(timeout_s)
        s = self.session
        self._subs += [s.declare_subscriber(K.key("node.status", node=self.device), self._on_status),
                       s.declare_subscriber(K.key(self.read_key), self._on_read),
                       s.declare_subscriber(K.key("sim.pose"), self._on_pose)]

    @staticmethod
    def _decode(sample, spec: str):
        att = sample.attachment
        try:
            return decode(sample.payload.to_bytes(), None if att is None else att.to_bytes(), key=K.spec(spec))
        except MessageError:
            return None

    def _on_status(self, sample) -> None:
        now, m = time.monotonic_ns(), self._decode(sample, "node.status")
        if m is not None:  # the note names the port: the run's folder is left out
            note = m["note"].replace(str(self.root / "emu") + "/", "emu/")
            with self.watch_lock:
                self.statuses.append((now, m["state"], note))

    def _on_read(self, sample) -> None:
        now, m = time.monotonic_ns(), self._decode(sample, self.read_key)
        if m is not None and m.valid:
            with self.watch_lock:
                self.valid.append(now)

    def _on_pose(self, sample) -> None:
        now, m = time.monotonic_ns(), self._decode(sample, "sim.pose")
        if m is not None:
            with self.watch_lock:
                self.poses.append((now, float(m["v_mps"])))

    def bridge_state(self) -> str | None:
        with self.watch_lock:
            return self.statuses[-1][1] if self.statuses else None

    def inject(self, kind: str, timeout_s: float = 30.0) -> WireFault:
        """Starts ``kind`` on the device's wire now; waits until its end, the bridge running again and the vehicle
        driving for the settle time (or ``timeout_s`` after the fault's end)."""
        starts_before = self._supervisor_log().starts.get(self.device, 0)
        trigger = self.triggers[kind]
        trigger.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic_ns()
        trigger.touch()
        t_end = t0 + int(self.fault_s * NS)
        t_give_up = t_end + int(timeout_s * NS)
        recovered = False
        while time.monotonic_ns() < t_give_up:
            now = time.monotonic_ns()
            since = self.driving_since()
            if now > t_end + self.settle_ns and self.bridge_state() == "running" and since is not None and \
                    now - max(since, t_end) >= self.settle_ns:
                recovered = True
                break
            time.sleep(0.02)
        t_done = time.monotonic_ns()
        with self.watch_lock:
            statuses, valid, poses = list(self.statuses), list(self.valid), list(self.poses)
        with self.lock:
            samples = list(self.samples)
        degraded = next(((t, note) for t, st, note in statuses if t > t0 and st == "degraded"), None)
        ok = None
        if degraded is not None:
            last_bad = max(t for t, st, _ in statuses if t > t0 and st == "degraded")
            ok = next((t for t, st, _ in statuses if t > last_bad and st == "running"), None)
        stop = next((s.mono_ns for s in samples if s.mono_ns > t0 and s.what == STOPPED), None)
        rest = next((t for t, v in poses if t > t0 and v <= AT_REST_MPS), None)
        since = self.driving_since() if recovered else None
        # The longest wait for a valid message of the read key, from the fault's start until the bridge was back
        # (or the end of the wait): the freshness the pipeline saw.
        t_back = ok if ok is not None else max(t_end, min(t_done, t_end + self.settle_ns))
        times = [t0] + [t for t in valid if t0 < t <= t_back] + [t_back]
        gap = max((b - a) for a, b in zip(times, times[1:])) / NS
        restarts = self._supervisor_log().starts.get(self.device, 0) - starts_before
        rel = lambda t, ref: None if t is None else (t - ref) / NS  # noqa: E731
        return WireFault(self.device, kind, self.fault_s, rel(degraded and degraded[0], t0),
                         degraded[1] if degraded else "", rel(stop, t0), rel(rest, t0), round(gap, 3),
                         K.spec(self.read_key).stale_s, rel(ok, t_end),
                         rel(since, t_end) if stop is not None and since is not None else None, recovered,
                         restarts, "" if recovered else f"not back within {timeout_s:g} s of the fault's end")


def verdict(f: WireFault) -> str:
    """What the budget says of the vehicle's reaction."""
    stopped = f.stop_s is not None
    if f.gap_s > f.budget_s:
        return "stopped: over budget" if stopped else "DID NOT STOP, over budget"
    return "stopped within budget" if stopped else "drove on: within budget"


def table(faults: list[WireFault]) -> tuple[str, dict]:
    head = ("| device | fault | n | degraded s | reason | stop s | standstill s | gap / budget s | ok after end s | "
            "driving after end s | not recovered | verdict |")
    rows = [head, "|" + "---|" * (head.count("|") - 1)]
    res: dict = {}
    for device, kind in dict.fromkeys((f.device, f.kind) for f in faults):  # in the order they were injected
        fs = [f for f in faults if (f.device, f.kind) == (device, kind)]
        m = {k: median([getattr(f, k) for f in fs]) for k in ("degraded_s", "stop_s", "standstill_s", "gap_s",
                                                                "ok_after_end_s", "driving_after_end_s")}
        failed = sum(not f.recovered for f in fs)
        verdicts = sorted({verdict(f) for f in fs})
        reason = next((f.reason for f in fs if f.reason), "")
        reason = reason.split(";")[0].split(" (")[0]  # its first words; the JSON has all of it
        res.setdefault(device, {})[kind] = {"faults": len(fs), **{f"{k}_median": v for k, v in m.items()},
                                            "not_recovered": failed, "verdicts": verdicts, "reason": reason,
                                            "each": [asdict(f) for f in fs]}
        rows.append(f"| {device} | {kind} | {len(fs)} | {fmt(m['degraded_s'])} | {reason or '-'} | "
                    f"{fmt(m['stop_s'])} | {fmt(m['standstill_s'])} | {fmt(m['gap_s'])} / {fs[0].budget_s:g} | "
                    f"{fmt(m['ok_after_end_s'])} | {fmt(m['driving_after_end_s'])} | {failed} | "
                    f"{'; '.join(verdicts)} |")
    return "\n".join(rows), res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", default=",".join(DEVICES), help="comma-separated; one launch each per round")
    ap.add_argument("--faults", default=",".join(KINDS), help="comma-separated kinds, injected in this order")
    ap.add_argument("--fault-s", type=float, default=4.0, help="how long each fault lasts (default 4 s)")
    ap.add_argument("--repeats", type=int, default=1, help="rounds, each a new launch per device (default 1)")
    add_drill_options(ap, timeout_help="seconds after a fault's end to wait for the bridge and the vehicle "
                                       "(default 30)",
                      run_dir_help="launcher run folders (default: a new temporary one)")
    args = ap.parse_args()
    devices = tuple(d.strip() for d in args.devices.split(",") if d.strip())
    kinds = tuple(k.strip() for k in args.faults.split(",") if k.strip())
    for d in devices:
        if d not in DEVICES:
            ap.error(f"--devices: unknown device {d!r} (devices: {', '.join(DEVICES)})")
    for k in kinds:
        if k not in KINDS:
            ap.error(f"--faults: unknown kind {k!r} (kinds: {', '.join(KINDS)})")
    if not args.fault_s > 0 or args.repeats < 1:
        ap.error("--fault-s must be > 0 and --repeats >= 1")
    run_dir, extra = start_drill(args, "wire-faults-")
    cpu, faults = cpu_name(), []
    print(f"{cpu}; faults of {args.fault_s:g} s; logs in {run_dir}", flush=True)
    try:
        for r in range(args.repeats):
            for device in devices:
                drill = WireFaultDrill(run_dir / f"round-{r + 1}" / device, device, kinds, args.fault_s,
                                       route=args.route, extra_args=extra, settle_s=args.settle)
                try:
                    drill.connect()
                    print(f"round {r + 1}, {device}: pipeline on port {drill.port}; waiting for DeepIPC to drive",
                          flush=True)
                    for kind in drill.each_while_driving(kinds, args.timeout, f"the {device} {{}} fault"):
                        f = drill.inject(kind, args.timeout)
                        faults.append(f)
                        print(f"{device:<5} {kind:<7} degraded {fmt(f.degraded_s):>5} s  stop {fmt(f.stop_s):>5} s  "
                              f"rest {fmt(f.standstill_s):>5} s  gap {f.gap_s:.2f}/{f.budget_s:g} s  ok after end "
                              f"{fmt(f.ok_after_end_s):>5} s  driving after end {fmt(f.driving_after_end_s):>5} s  "
                              f"{verdict(f)}" + (f"  ({f.reason})" if f.reason else "")
                              + (f"  [{f.note}]" if f.note else ""), flush=True)
                except RuntimeError as e:  # never drove, or the launcher exited: nothing more to measure
                    print(e, file=sys.stderr)
                    return 1
                finally:
                    drill.close()
    except KeyboardInterrupt:
        print("interrupted", flush=True)
    text, res = table(faults)
    print(f"\n{cpu}; {args.repeats} round(s), faults of {args.fault_s:g} s, times in s (medians over the rounds)\n")
    print(text)
    if args.json:
        print(json.dumps({"cpu": cpu, "fault_s": args.fault_s, "repeats": args.repeats, "devices": res,
                          "run_dir": str(run_dir)}))
    return 0 if faults and all(f.recovered for f in faults) else 1


if __name__ == "__main__":
    raise SystemExit(main())
