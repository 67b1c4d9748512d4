"""``deepipc swap DEVICE --to real|mock|replay``: replace a running device driver, make-before-break.

1. ask the launcher (its ``launch.control`` queryable) which process now fills the device's slot and note the
   generations publishing the device's keys;
2. ask it to start the replacement: a variant the process list declares for the device (``real``, ``mock``,
   ``emulate``: the device's emulator on a pty read by the real bridge, or ``replay`` with a recording: the list's
   replay template standing in for the device). The request names the variant, never a command: the launcher runs
   only what its process list declares. In a launch that emulates the device (``--emulate``), ``real`` is its
   emulated device; an emulator lives and dies with its bridge (``nodes/supervisor.py``), so swapping an emulated
   device to its mock stops the emulator too (the WHILL's is a plant: no second one stays);
3. wait until the replacement publishes a *valid* message on every key of the device (a new generation);
4. only then ask the launcher to stop the old driver for good;
5. report the overlap, the gap consumers saw on the device's main key and the messages lost to it.

Consumers see the new generation in the headers and reset what depends on the device (filters, PID history).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

from bus import keys as K
from bus import messages as M
from bus.session import open_tool_session
from bus.codec import MessageError, decode, encode


class SwapError(RuntimeError):
    pass


def launcher_request(session, req: dict, vehicle: str | None, prefix: str = K.PREFIX, timeout_s: float = 5.0) -> dict:
    spec = K.spec("launch.control")
    payload, _ = encode(spec.msg_type, req, seq=0, stamp_ns=time.time_ns(), source="swap", gen=0,
                        version=spec.version)
    for reply in session.get(K.key("launch.control", vehicle, prefix), payload=payload, timeout=timeout_s):
        if reply.ok is not None:
            try:
                rep = decode(reply.ok.payload.to_bytes(), expect=("LaunchReply", M.schema("LaunchReply").version))
            except MessageError as e:
                raise SwapError(f"the launcher's reply is not understood: {e.reason}") from None
            rep = rep.fields
            if not rep["ok"]:
                raise SwapError(f"launcher refused {req['op']}: {rep['error']}")
            return rep
    raise SwapError("no launcher answered (is deploy/run_all.sh running for this vehicle?)")


class KeyWatch:
    """Arrival times and generations of the device's keys."""

    def __init__(self):
        self.lock = threading.Lock()
        self.arrivals: dict[str, list[tuple[float, int, bool]]] = {}  # key name -> [(t, gen, valid)]

    def callback(self, name: str):
        def on_sample(sample):
            att = sample.attachment
            t = time.monotonic()
            try:
                m = decode(sample.payload.to_bytes(), None if att is None else att.to_bytes(), key=K.spec(name))
            except MessageError:
                return
            with self.lock:
                self.arrivals.setdefault(name, []).append((t, m.gen, m.valid))

        return on_sample

    def gens(self, name: str, since: float = 0.0) -> set[int]:
        with self.lock:
            return {g for t, g, _ in self.arrivals.get(name, []) if t >= since}

    def first_valid_from_new(self, name: str, old: set[int]) -> float | None:
        with self.lock:
            for t, g, v in self.arrivals.get(name, []):
                if v and g not in old:
                    return t
        return None

    def times(self, name: str) -> list[float]:
        with self.lock:
            return [t for t, _, _ in self.arrivals.get(name, [])]


LIVE_STATES = ("running", "starting", "restarting")  # an old driver in any of them is stopped after the swap


def swap(session, device: str, to: str, *, vehicle: str | None = None, prefix: str = K.PREFIX,
         replay_file: str | None = None, timeout_s: float = 30.0, settle_s: float = 1.0, out=sys.stdout) -> dict:
    if to == "replay" and not replay_file:
        raise SwapError("--to replay needs --file RECORDING.mcap")
    table = launcher_request(session, {"op": "list"}, vehicle, prefix)["processes"]
    old = [p for p in table if p["device"] == device and p["state"] in LIVE_STATES]
    slot = [p for p in table if p["device"] == device]
    if not slot:
        known = sorted({p["device"] for p in table if p["device"]})
        raise SwapError(f"no device {device!r} in the running launch (known: {', '.join(known)})")
    keys = slot[0]["keys"]
    if not keys:
        raise SwapError(f"the process list gives no keys for device {device!r}; cannot tell when the new driver is up")
    watch = KeyWatch()
    subs = [session.declare_subscriber(K.key(k, vehicle, prefix), watch.callback(k)) for k in keys]
    try:
        # The old generations: whatever publishes the device's keys now (give it a moment to be heard).
        t0 = time.monotonic()
        while old and not all(watch.gens(k) for k in keys) and time.monotonic() - t0 < 3.0:
            time.sleep(0.02)
        old_gens = set().union(*(watch.gens(k) for k in keys))
        req = {"op": "start", "device": device, "variant": to}
        if to == "replay":
            # The launcher checks the file and plays it with the list's replay template for the device (a stand-in
            # replay gets a new generation and capture stamps shifted to now: replay's defaults).
            req["recording"] = str(Path(replay_file).resolve())
        t_start = time.monotonic()
        name = launcher_request(session, req, vehicle, prefix)["name"]
        print(f"swap {device}: started {name}; waiting for its first valid messages on {', '.join(keys)}",
              file=out, flush=True)
        firsts: dict[str, float] = {}
        next_check = time.monotonic() + 0.5
        while len(firsts) < len(keys):
            if time.monotonic() >= next_check:  # a replacement that cannot start: say so now, not at the timeout
                next_check = time.monotonic() + 0.5
                mine = [p for p in launcher_request(session, {"op": "list"}, vehicle, prefix)["processes"]
                        if p["name"] == name]
                if mine and mine[0]["state"] in ("failed", "exited"):
                    raise SwapError(f"{name} could not start (the launcher gave up on it; see its log in the run "
                                    f"folder); the old driver keeps running")
            if time.monotonic() - t_start > timeout_s:
                launcher_request(session, {"op": "stop", "name": name}, vehicle, prefix)
                raise SwapError(f"{name} published no valid message on {', '.join(k for k in keys if k not in firsts)}"
                                f" within {timeout_s:g} s; stopped it, the old driver keeps running")
            for k in keys:
                if k not in firsts:
                    t = watch.first_valid_from_new(k, old_gens)
                    if t is not None:
                        firsts[k] = t
            time.sleep(0.01)
        t_ready = max(firsts.values())
        for p in old:
            launcher_request(session, {"op": "stop", "name": p["name"]}, vehicle, prefix)
        t_stopped = time.monotonic()
        time.sleep(settle_s)  # observe the new driver alone for a moment, for the report
        main = keys[0]
        spec = K.spec(main)
        ts = [t for t in watch.times(main) if t >= t_start - 1.0]
        gaps = [b - a for a, b in zip(ts, ts[1:])]
        max_gap = max(gaps) if gaps else float("nan")
        period = 1.0 / spec.rate_hz if spec.rate_hz > 0 else float("nan")
        lost = max(0, round(max_gap / period) - 1) if gaps and spec.rate_hz > 0 else 0
        new_gens = watch.gens(main, since=t_stopped + 0.2) - old_gens
        report = {"device": device, "to": to, "new_process": name, "stopped": [p["name"] for p in old],
                  "startup_s": round(t_ready - t_start, 3), "overlap_s": round(t_stopped - t_ready, 3),
                  "max_gap_ms": round(max_gap * 1000, 1), "lost_messages": lost, "key": main,
                  "new_generation": sorted(new_gens)[-1] if new_gens else None}
        return report
    finally:
        for s in subs:
            s.undeclare()


def add_arguments(p: argparse.ArgumentParser) -> None:
    from bus.session import add_bus_args

    add_bus_args(p)
    p.add_argument("device", help="the device slot: camera, gnss, imu, whill")
    p.add_argument("--to", required=True, choices=("real", "mock", "emulate", "replay"),
                   help="the variant to swap in (emulate: the device's emulator read by its real bridge)")
    p.add_argument("--file", help="--to replay: the recording to stand in with")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the new driver (default 30)")
    p.add_argument("--vehicle", default=None)
    p.add_argument("--prefix", default=K.PREFIX)


def run(args: argparse.Namespace) -> int:
    session = open_tool_session(args)
    if session is None:
        return 2
    try:
        rep = swap(session, args.device, args.to, vehicle=args.vehicle, prefix=args.prefix, replay_file=args.file,
                   timeout_s=args.timeout)
    except SwapError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        session.close()
    print(f"swap {rep['device']} -> {rep['to']}: {rep['new_process']} up after {rep['startup_s']} s, "
          f"overlap {rep['overlap_s']} s, longest gap on {rep['key']} {rep['max_gap_ms']} ms "
          f"({rep['lost_messages']} messages lost)")
    print(json.dumps(rep))
    return 0
