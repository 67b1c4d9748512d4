"""The inspector: ``deepipc nodes``, ``deepipc hz``, ``deepipc echo``.

``nodes`` lists live processes from their liveliness tokens (the source of truth for "alive": a killed process's
token vanishes within milliseconds) joined with their latest status heartbeat. ``hz`` measures rates per key
against the key table. ``echo`` prints decoded messages with arrays summarised.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections import defaultdict, deque
from contextlib import contextmanager

from bus import keys as K
from bus.session import open_tool_session
from bus.codec import MessageError, decode
from units import NS


@contextmanager
def _subscribed(session, args: argparse.Namespace, on_sample):
    """``hz`` and ``echo``: ``on_sample`` on every key of ``--keys`` while the block runs, which Ctrl-C ends as
    the block's end does; then the subscribers are undeclared and the session is closed."""
    subs = [session.declare_subscriber(K.resolve(k, args.vehicle, args.prefix), on_sample) for k in args.keys]
    try:
        yield
    except KeyboardInterrupt:
        pass
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()


# -- deepipc nodes -----------------------------------------------------------------------------------------------
def live_nodes(session, vehicle: str | None, prefix: str, timeout_s: float = 2.0) -> list[tuple[str, str, int]]:
    """(vehicle, node, generation) of every liveliness token now declared."""
    out = []
    for reply in session.liveliness().get(K.liveliness_pattern(vehicle, prefix), timeout=timeout_s):
        if reply.ok is not None:
            p = K.parse_liveliness(str(reply.ok.key_expr))
            if p:
                out.append(p)
    return sorted(set(out))


def run_nodes(args: argparse.Namespace) -> int:
    session = open_tool_session(args)
    if session is None:
        return 2
    statuses: dict[tuple[str, str], dict] = {}
    lock = threading.Lock()
    got = threading.Event()
    live: list[tuple[str, str, int]] = []

    def on_status(sample):
        try:
            m = decode(sample.payload.to_bytes(), key=K.spec("node.status"))
        except MessageError:
            return
        veh = str(sample.key_expr).split("/")[len(args.prefix.split("/"))]
        with lock:
            statuses[(veh, m.fields["node"])] = {"gen": m.gen, **m.fields}
            if live and all((v, n) in statuses for v, n, _ in live if n != "router"):
                got.set()

    pattern = f"{args.prefix}/{'*' if args.vehicle == '*' else K._vehicle(args.vehicle)}/node/*/status"
    sub = session.declare_subscriber(pattern, on_status)
    try:
        live[:] = live_nodes(session, args.vehicle, args.prefix)
        # Heartbeats come at 1 Hz: wait for one from every live node, at most a little over a period.
        got.wait(args.wait)
        rows = []
        for veh, node, gen in live:
            st = statuses.get((veh, node))
            failing = []
            if st and st.get("gen") == gen:
                # "inputs" is a map of maps by convention only: a forged heartbeat may hold anything there
                failing = [f"{n}: {i.get('reason') if isinstance(i, dict) else repr(i)}"[:200]
                           for n, i in st["inputs"].items() if not (isinstance(i, dict) and i.get("ok"))]
                rows.append({"vehicle": veh, "node": node, "gen": gen, "state": st["state"], "pid": st["pid"],
                             "uptime_s": round(st["uptime_s"], 1), "loop_age_s": round(st["loop_age_s"], 3),
                             "inputs_not_ok": failing, "note": st.get("note", "")})
            else:
                rows.append({"vehicle": veh, "node": node, "gen": gen,
                             "state": "alive" if node == "router" else "no status", "pid": None,
                             "uptime_s": None, "loop_age_s": None, "inputs_not_ok": [], "note": ""})
        if args.json:
            print(json.dumps(rows))
        elif not rows:
            print("no live processes")
        else:
            print(f"{'vehicle':<10} {'node':<16} {'generation':<20} {'state':<10} {'pid':>7} {'uptime':>8} "
                  f"{'loop age':>9}  inputs not ok / note")
            for r in rows:
                detail = "; ".join(r["inputs_not_ok"]) or r["note"]
                pid = "-" if r["pid"] is None else str(r["pid"])
                up = "-" if r["uptime_s"] is None else f"{r['uptime_s']:.0f}s"
                age = "-" if r["loop_age_s"] is None else f"{r['loop_age_s'] * 1000:.0f}ms"
                print(f"{r['vehicle']:<10} {r['node']:<16} {r['gen']:<20} {r['state']:<10} {pid:>7} {up:>8} "
                      f"{age:>9}  {detail}")
    finally:
        sub.undeclare()
        session.close()
    return 0


# -- deepipc hz --------------------------------------------------------------------------------------------------
class RateMeter:
    """Arrival times and sizes per key over a sliding window (pure; fed by the subscriber callback)."""

    def __init__(self, window_s: float = 2.0):
        self.window_ns = int(window_s * NS)
        self.times: dict[str, deque] = defaultdict(deque)
        self.bytes: dict[str, deque] = defaultdict(deque)
        self.total: dict[str, int] = defaultdict(int)
        self.rejected: dict[str, int] = defaultdict(int)
        self.last_reject: dict[str, str] = {}

    def add(self, key: str, t_ns: int, nbytes: int) -> None:
        self.times[key].append(t_ns)
        self.bytes[key].append(nbytes)
        self.total[key] += 1

    def report(self, now_ns: int) -> dict[str, dict]:
        out = {}
        for key, ts in self.times.items():
            bs = self.bytes[key]
            while ts and now_ns - ts[0] > self.window_ns:
                ts.popleft()
                bs.popleft()
            spec = K.match(key, "*") or K.match(key, "*", "replay/" + K.PREFIX)
            n = len(ts)
            rate = (n - 1) / ((ts[-1] - ts[0]) / NS) if n >= 2 and ts[-1] > ts[0] else 0.0
            gaps = [(b - a) / 1e6 for a, b in zip(ts, list(ts)[1:])]
            r = {"hz": round(rate, 2), "count": self.total[key], "window_n": n,
                 "max_gap_ms": round(max(gaps), 1) if gaps else None,
                 "kib_per_s": round(sum(bs) / 1024 / (self.window_ns / NS), 1),
                 "rejected": self.rejected.get(key, 0)}
            if spec is not None:
                r["expected_hz"] = spec.rate_hz
                r["ok"] = spec.rate_hz == 0 or rate >= spec.min_rate_hz
            if key in self.last_reject:
                r["last_reject"] = self.last_reject[key]
            out[key] = r
        return out


class PublishedRates:
    """Rates of keys that are not received, from the ``published.<name>`` counters of their publishers' heartbeats
    (pure; fed with decoded NodeStatus messages). Per node, the rate is the counter's rise between its oldest and
    newest heartbeat in the window over the time between them as the publisher stamped them (a heartbeat delayed
    on the way does not skew it); a key with several publishers (a make-before-break swap) gets their sum. A new
    generation, or a counter that went back, starts that node's history over."""

    VIA = "publishers' heartbeats"

    def __init__(self, names: tuple[str, ...], window_s: float = 3.0):
        self.names = names
        self.window_ns = int(window_s * NS)
        self.history: dict[tuple[str, str], deque] = defaultdict(deque)  # (node, name) -> (recv, stamp, count)
        # (node, name) -> messages counted since the first heartbeat seen (of each life: a new one restarts at 0)
        self.counted: dict[tuple[str, str], int] = defaultdict(int)
        self.gens: dict[str, int] = {}

    def add(self, node: str, gen: int, recv_ns: int, stamp_ns: int, counters: dict) -> None:
        if self.gens.get(node) != gen:
            self.gens[node] = gen
            for k in [k for k in self.history if k[0] == node]:
                self.history[k].clear()
        for name in self.names:
            c = counters.get(f"published.{name}")
            if type(c) is not int:  # a heartbeat's map is whatever its publisher sent
                continue
            h = self.history[(node, name)]
            if h and (c < h[-1][2] or stamp_ns <= h[-1][1]):
                h.clear()
            if h:
                self.counted[(node, name)] += c - h[-1][2]
            h.append((recv_ns, stamp_ns, c))

    def report(self, now_ns: int, key_of) -> dict[str, dict]:
        """Rows as ``RateMeter.report``'s, under ``key_of(name)``, with ``via`` saying where they come from."""
        hz: dict[str, float] = defaultdict(float)
        count: dict[str, int] = defaultdict(int)
        for (node, name), h in self.history.items():
            while h and now_ns - h[0][0] > self.window_ns:
                h.popleft()
            if len(h) >= 2:
                hz[name] += (h[-1][2] - h[0][2]) / ((h[-1][1] - h[0][1]) / NS)
            count[name] += self.counted[(node, name)]
        out = {}
        for name in count:
            spec, rate = K.spec(name), round(hz[name], 2)
            out[key_of(name)] = {"hz": rate, "count": count[name], "expected_hz": spec.rate_hz,
                                 "ok": spec.rate_hz == 0 or rate >= spec.min_rate_hz, "via": self.VIA}
        return out


def run_hz(args: argparse.Namespace) -> int:
    session = open_tool_session(args)
    if session is None:
        return 2
    meter = RateMeter(args.window)
    lock = threading.Lock()

    def on_sample(sample):
        key = str(sample.key_expr)
        now = time.monotonic_ns()
        payload = sample.payload.to_bytes()
        att = sample.attachment
        with lock:
            meter.add(key, now, len(payload))
        if args.check:
            spec = K.match(key, "*")
            try:
                decode(payload, None if att is None else att.to_bytes(), key=spec)
            except MessageError as e:
                with lock:
                    meter.rejected[key] += 1
                    meter.last_reject[key] = e.reason

    with _subscribed(session, args, on_sample):
        t_end = time.monotonic() + args.duration if args.duration else None
        while t_end is None or time.monotonic() < t_end:
            time.sleep(min(1.0, max(0.0, (t_end - time.monotonic()) if t_end else 1.0)))
            with lock:
                rep = meter.report(time.monotonic_ns())
            if args.json:
                continue
            if not rep:
                print("(no messages yet)", flush=True)
            for key, r in sorted(rep.items()):
                exp = f" (expected {r['expected_hz']:g}{'' if r.get('ok', True) else ', LOW'})" if "expected_hz" in r else ""
                rej = f" rejected {r['rejected']}" if r["rejected"] else ""
                print(f"{key}: {r['hz']:.2f} Hz{exp}  max gap {r['max_gap_ms']} ms  {r['kib_per_s']} KiB/s{rej}",
                      flush=True)
    if args.json:
        with lock:
            print(json.dumps(meter.report(time.monotonic_ns())))
    return 0


# -- deepipc echo ------------------------------------------------------------------------------------------------
def run_echo(args: argparse.Namespace) -> int:
    session = open_tool_session(args)
    if session is None:
        return 2
    done = threading.Event()
    count = [0]
    lock = threading.Lock()
    fields = set(args.fields.split(",")) if args.fields else None

    def on_sample(sample):
        key = str(sample.key_expr)
        spec = K.match(key, "*")
        att = sample.attachment
        try:
            m = decode(sample.payload.to_bytes(), None if att is None else att.to_bytes(), key=spec)
            body = m.summary()
            if fields is not None:
                body = {"header": body["header"], **{k: v for k, v in body.items() if k in fields}}
            line = {"key": key, **body}
        except MessageError as e:
            line = {"key": key, "rejected": e.reason, "bytes": len(sample.payload.to_bytes())}
        with lock:
            if done.is_set():
                return
            print(json.dumps(line, default=str), flush=True)
            count[0] += 1
            if args.count and count[0] >= args.count:
                done.set()

    with _subscribed(session, args, on_sample):
        done.wait(args.duration if args.duration else None)
    return 0 if (not args.count or count[0] >= args.count) else 1
