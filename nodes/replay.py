"""``deepipc replay FILE...``: publish a recording back onto the bus.

Every ``deepipc-msgpack`` channel of the file(s) is published again, sample by sample (payload and attachment as
recorded, with the key table's QoS), at the original timing by log time, scaled by ``--rate`` (``--rate 0``: as
fast as possible), from ``--start`` seconds into the recording, once or ``--loop``-ed.

Where it publishes (so replayed data never mixes with live data by accident):

* by default under ``--prefix replay/ipc/v1``: ``ipc/v1/whill0/sensor/gnss/fix`` plays as
  ``replay/ipc/v1/whill0/sensor/gnss/fix``;
* ``--stand-in camera,gnss`` publishes those devices' keys (or any key-table names / key expressions given)
  under the live prefix ``ipc/v1`` instead, so live downstream nodes consume them in place of the device. Only the
  stand-in keys are played unless ``--keys`` selects more. For stand-in keys the header's generation is replaced
  by a new one (a new generation per loop) and the capture stamps are shifted to now (each message keeps its
  recorded capture-to-receive latency), so consumers see a fresh publisher; ``--gen keep`` / ``--stamps keep``
  keep them as recorded. Stamps inside fields (``gnss_stamp_ns``...) are not rewritten.

``--keys`` / ``--exclude`` select channels by key-table name (``gnss.fix``; ``node.status`` = every node), device
(``camera``) or key expression matched against the *recorded* key (``ipc/v1/*/sensor/**``).

Prints the key mapping, ``READY replay keys=N`` once its publishers are declared (and matched by subscribers,
up to ``--wait-match`` seconds), and a summary at the end (messages per key, timing error).
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import msgpack

from bus import keys as K
from bus.shell import install_stop_handlers
from bus.mcap_io import MESSAGE_ENCODING, Channel, ReadResult, iter_file, list_channels, match_key
from bus.recording_check import mcap_problem
from units import NS

log = logging.getLogger(__name__)
REPLAY_PREFIX = "replay/" + K.PREFIX
DEVICES = tuple(sorted({s.name.split(".")[0] for s in K.TABLE}))


@dataclass
class ChannelTarget:
    """Where one recorded channel goes."""

    topic: str  # recorded key
    out_key: str
    spec: K.KeySpec | None
    stand_in: bool
    gen: str = "keep"  # keep | new
    stamps: str = "keep"  # keep | shift


def _spec_of(ch: Channel) -> tuple[K.KeySpec | None, str | None]:
    name = ch.metadata.get("name")
    spec, prefix, _ = match_key(ch.topic, [ch.metadata["prefix"]] if ch.metadata.get("prefix") else [])
    if spec is None and name in K.BY_NAME:
        spec = K.BY_NAME[name]
    return spec, prefix or ch.metadata.get("prefix")


def _matcher(items: list[str] | None, vehicle: str | None) -> Callable[[str, K.KeySpec | None], bool] | None:
    """A predicate (recorded key, spec) -> selected, for names, devices and key expressions; None if no items."""
    import zenoh

    if not items:
        return None
    names, devices, exprs = set(), set(), []
    for it in (x.strip() for item in items for x in item.split(",")):
        if not it:
            continue
        if it in K.BY_NAME:
            names.add(it)
        elif it in DEVICES:
            devices.add(it)
        elif "/" in it or "*" in it:
            exprs.append(zenoh.KeyExpr.autocanonize(it))
        else:
            raise ValueError(f"{it!r} is neither a key-table name ({', '.join(K.BY_NAME)}), a device "
                             f"({', '.join(DEVICES)}) nor a key expression")

    def pred(topic: str, spec: K.KeySpec | None) -> bool:
        if spec is not None and (spec.name in names or spec.name.split(".")[0] in devices):
            return True
        if exprs:
            ke = zenoh.KeyExpr(topic)
            return any(e.includes(ke) for e in exprs)
        return False

    return pred


def plan_routes(channels: dict[int, Channel], *, keys: list[str] | None = None, exclude: list[str] | None = None,
                stand_in: list[str] | None = None, prefix: str = REPLAY_PREFIX, vehicle: str | None = None,
                gen: str | None = None, stamps: str | None = None) -> dict[int, ChannelTarget]:
    """Which recorded channels are played, and under which key (pure: no bus)."""
    sel, excl, standin = _matcher(keys, vehicle), _matcher(exclude, vehicle), _matcher(stand_in, vehicle)
    routes: dict[int, ChannelTarget] = {}
    for cid, ch in sorted(channels.items()):
        if ch.message_encoding != MESSAGE_ENCODING:
            continue  # the recorder's own JSON counters, foreign channels
        spec, rec_prefix = _spec_of(ch)
        is_standin = standin is not None and standin(ch.topic, spec)
        if sel is not None:
            if not sel(ch.topic, spec):
                continue
        elif standin is not None and not is_standin:
            continue
        if excl is not None and excl(ch.topic, spec):
            continue
        rest = ch.topic[len(rec_prefix):] if rec_prefix and ch.topic.startswith(rec_prefix + "/") else "/" + ch.topic
        out = (K.PREFIX if is_standin else prefix.rstrip("/")) + rest
        routes[cid] = ChannelTarget(ch.topic, out, spec, is_standin,
                            gen=gen or ("new" if is_standin else "keep"),
                            stamps=stamps or ("shift" if is_standin else "keep"))
    return routes


def rewrite(payload: bytes, att: bytes | None, *, gen: int | None, stamp_shift_ns: int) -> tuple[bytes, bytes | None]:
    """The sample with its header's generation and/or capture stamp replaced (unchanged if not a deepipc message)."""
    if gen is None and not stamp_shift_ns:
        return payload, att
    try:
        meta = msgpack.unpackb(att if att is not None else payload, raw=False)
        h = meta["header"]
        if gen is not None:
            h["gen"] = gen
        if stamp_shift_ns:
            h["stamp_ns"] = max(0, int(h["stamp_ns"]) + stamp_shift_ns)
        packed = msgpack.packb(meta, use_bin_type=True)
    except Exception:
        return payload, att
    return (payload, packed) if att is not None else (packed, None)


@dataclass
class KeyCount:
    messages: int = 0
    bytes: int = 0


@dataclass
class ReplaySummary:
    keys: dict[str, KeyCount] = field(default_factory=dict)
    loops: int = 0
    elapsed_s: float = 0.0
    recording_s: float = 0.0
    late_ms: list[float] = field(default_factory=list)
    truncated: list[str] = field(default_factory=list)
    stopped_by: str = "end"

    def as_dict(self) -> dict:
        late = sorted(self.late_ms)
        q = (lambda f: round(late[min(len(late) - 1, int(f * len(late)))], 3)) if late else (lambda f: None)
        return {"messages": sum(k.messages for k in self.keys.values()),
                "bytes": sum(k.bytes for k in self.keys.values()),
                "keys": {k: {"messages": v.messages, "bytes": v.bytes} for k, v in sorted(self.keys.items())},
                "loops": self.loops, "elapsed_s": round(self.elapsed_s, 3), "recording_s": round(self.recording_s, 3),
                "late_ms_p50": q(0.5), "late_ms_p99": q(0.99), "late_ms_max": round(late[-1], 3) if late else None,
                "truncated_files": self.truncated, "stopped_by": self.stopped_by}


def recording_start(path: str | Path) -> int | None:
    """Log time of the first message (any channel) of a file."""
    for rec in iter_file(path):
        return rec.log_time
    return None


class Replayer:
    """Plays recorded samples through ``publish(route, payload, attachment)`` at the recorded timing (no bus)."""

    def __init__(self, paths: list[str | Path], routes_per_file: list[dict[int, ChannelTarget]], *, rate: float = 1.0,
                 start_s: float = 0.0, until_s: float | None = None, loop: bool = False,
                 duration_s: float | None = None, sleep: Callable[[float], None] = time.sleep,
                 mono: Callable[[], int] = time.monotonic_ns, wall: Callable[[], int] = time.time_ns):
        if rate < 0:
            raise ValueError("--rate must be >= 0")
        self.paths = [Path(p) for p in paths]
        self.routes = routes_per_file
        self.rate = rate
        self.start_s = start_s
        self.until_s = until_s
        self.loop = loop
        self.duration_s = duration_s
        self.sleep, self.mono, self.wall = sleep, mono, wall

    def run(self, publish: Callable[[ChannelTarget, bytes, bytes | None], None],
            stop: threading.Event | None = None) -> ReplaySummary:
        stop = stop or threading.Event()
        summ = ReplaySummary()
        rec0 = recording_start(self.paths[0])
        if rec0 is None:
            return summ
        start_ns = rec0 + int(self.start_s * NS)
        until_ns = rec0 + int(self.until_s * NS) if self.until_s is not None else None
        t0 = self.mono()
        t_stop = t0 + int(self.duration_s * NS) if self.duration_s else None
        shift = 0  # log-time offset added by looping
        gen0 = self.wall()
        first = last = None
        gaps: list[int] = []
        while not stop.is_set():
            gen = gen0 + summ.loops
            n_this_loop = 0
            for path, routes in zip(self.paths, self.routes):
                res = ReadResult()
                topics = {r.topic for r in routes.values()}
                for rec in iter_file(path, res, start_ns=start_ns, topics=topics):
                    if stop.is_set():
                        break
                    if until_ns is not None and rec.log_time > until_ns:
                        break
                    route = routes.get(rec.channel.id)
                    if route is None:
                        continue
                    if first is None:
                        first = rec.log_time
                    if last is not None and summ.loops == 0 and rec.log_time > last:
                        gaps.append(rec.log_time - last)
                    if summ.loops == 0:
                        last = rec.log_time if last is None else max(last, rec.log_time)
                    now = self.mono()
                    if t_stop is not None and now >= t_stop:
                        stop.set()
                        summ.stopped_by = "duration"
                        break
                    if self.rate > 0:
                        due = t0 + int((rec.log_time - first + shift) / self.rate)
                        if due > now:
                            self.sleep((due - now) / NS)
                            now = self.mono()
                        summ.late_ms.append((now - due) / 1e6)
                    payload, att = rec.sample()
                    if route.gen == "new" or route.stamps == "shift":
                        payload, att = rewrite(payload, att, gen=gen if route.gen == "new" else None,
                                               stamp_shift_ns=(self.wall() - rec.log_time)
                                               if route.stamps == "shift" else 0)
                    publish(route, payload, att)
                    c = summ.keys.setdefault(route.out_key, KeyCount())
                    c.messages += 1
                    c.bytes += len(payload) + (len(att) if att is not None else 0)
                    n_this_loop += 1
                if res.truncated and str(path) not in summ.truncated:
                    summ.truncated.append(str(path))
                    log.warning("replay: %s ends early (%s): played up to its last complete chunk", path, res.reason)
                if stop.is_set():
                    break
            summ.loops += 1
            if first is not None and last is not None:
                summ.recording_s = (last - first) / NS
            if not self.loop or n_this_loop == 0 or stop.is_set():
                break
            # The next loop starts one typical inter-message gap after the last message.
            step = int(statistics.median(gaps)) if gaps else NS // 10
            shift += (last - first) + step
        summ.elapsed_s = (self.mono() - t0) / NS
        if stop.is_set() and summ.stopped_by == "end":
            summ.stopped_by = "signal"
        return summ


# -- the command -----------------------------------------------------------------------------------------------------
def unplayable(path: Path, channels: dict[int, Channel], res: ReadResult) -> str | None:
    """Why a file (its magic bytes already checked) has nothing deepipc can play, naming the file, or None."""
    ours = [c for c in channels.values() if c.message_encoding == MESSAGE_ENCODING]
    if ours:
        return None
    if res.truncated and not channels:
        return f"{path}: not a readable MCAP recording ({res.reason or 'cut short'}; no channel before that)"
    if not channels:
        return f"{path}: an MCAP file with no channels (nothing was recorded)"
    found = sorted({f"{c.topic} ({c.message_encoding or 'no encoding'})" for c in channels.values()})
    return (f"{path}: no {MESSAGE_ENCODING} channel (this is not a deepipc recording; it has "
            f"{', '.join(found[:5])}{' ...' if len(found) > 5 else ''})")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from bus.session import add_bus_args

    add_bus_args(p)
    p.add_argument("files", nargs="+", metavar="FILE", help="MCAP file(s) from deepipc record, played in order")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed (default 1; 2 = twice as fast; "
                                                           "0 = as fast as possible)")
    p.add_argument("--start", type=float, default=0.0, metavar="S", help="start S seconds into the recording")
    p.add_argument("--until", type=float, default=None, metavar="S", help="stop S seconds into the recording")
    p.add_argument("--loop", action="store_true", help="play again from --start when the end is reached")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds of playback")
    p.add_argument("--keys", action="append", metavar="KEY", help="play only these (names, devices, key "
                                                                  "expressions; repeatable or comma-separated)")
    p.add_argument("--exclude", action="append", metavar="KEY", help="do not play these (as --keys)")
    p.add_argument("--prefix", default=REPLAY_PREFIX, help=f"key prefix for replayed keys (default {REPLAY_PREFIX})")
    p.add_argument("--stand-in", action="append", metavar="DEVICE",
                   help=f"publish these devices' keys under the live prefix {K.PREFIX} (devices: "
                        f"{', '.join(DEVICES)}; or key-table names / key expressions; comma-separated)")
    p.add_argument("--gen", choices=("keep", "new"), default=None,
                   help="header generation: keep the recorded one or a new one per loop (default: new for stand-in "
                        "keys, keep for the others)")
    p.add_argument("--stamps", choices=("keep", "shift"), default=None,
                   help="capture stamps: as recorded, or shifted to now (default: shift for stand-in keys)")
    p.add_argument("--vehicle", default=None, help="vehicle id used to resolve key-table names")
    p.add_argument("--wait-match", type=float, default=1.0, metavar="S",
                   help="wait up to S s for subscribers of every key before playing (default 1)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line at the end")
    p.add_argument("--quiet", action="store_true", help="do not print the key mapping")


def run(args: argparse.Namespace) -> int:
    from bus.session import open_tool_session, publisher_options

    logging.basicConfig(level=logging.WARNING, stream=sys.stdout, format="%(asctime)s replay %(levelname)s "
                                                                        "%(message)s")
    paths = [Path(f) for f in args.files]
    for pth in paths:
        problem = mcap_problem(pth)
        if problem:
            print(f"error: {pth}: {problem}", file=sys.stderr)
            return 2
    try:
        per_file = []
        for pth in paths:
            channels, res = list_channels(pth)
            problem = unplayable(pth, channels, res)
            if problem:
                print(f"error: {problem}", file=sys.stderr)
                return 2
            per_file.append(plan_routes(channels, keys=args.keys, exclude=args.exclude, stand_in=args.stand_in,
                                        prefix=args.prefix, vehicle=args.vehicle, gen=args.gen, stamps=args.stamps))
        replayer = Replayer(paths, per_file, rate=args.rate, start_s=args.start, until_s=args.until, loop=args.loop,
                            duration_s=args.duration)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    routes = {r.out_key: r for rs in per_file for r in rs.values()}
    if not routes:
        chosen = [f"{o} {', '.join(v)}" for o, v in (("--keys", args.keys), ("--exclude", args.exclude),
                                                    ("--stand-in", args.stand_in)) if v]
        print(f"error: nothing to play: {' '.join(chosen) or 'the selection'} matches none of the deepipc channels "
              f"of {', '.join(map(str, paths))}", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)
    session = open_tool_session(args)
    if session is None:
        return 2
    pubs = {}
    try:
        for out, r in sorted(routes.items()):
            pubs[out] = session.declare_publisher(out, **publisher_options(r.spec.qos if r.spec else K.Qos()))
            if not args.quiet:
                print(f"{r.topic} -> {out}{' (stand-in)' if r.stand_in else ''} gen={r.gen} stamps={r.stamps}",
                      flush=True)
        t_end = time.monotonic() + args.wait_match
        while time.monotonic() < t_end and not stop.is_set():
            if all(p.matching_status.matching for p in pubs.values()):
                break
            time.sleep(0.01)
        print(f"READY replay keys={len(pubs)} rate={args.rate:g}", flush=True)

        def publish(route: ChannelTarget, payload: bytes, att: bytes | None) -> None:
            pubs[route.out_key].put(payload, attachment=att)

        summ = replayer.run(publish, stop)
    finally:
        for p in pubs.values():
            p.undeclare()
        session.close()
    d = summ.as_dict()
    for k, v in d["keys"].items():
        print(f"{k}: {v['messages']} messages, {v['bytes'] / 1e6:.1f} MB", flush=True)
    print(f"replayed {d['messages']} messages in {d['elapsed_s']:.2f} s (recording span {d['recording_s']:.2f} s, "
          f"{d['loops']} loop(s)); lateness p50 {d['late_ms_p50']} ms, p99 {d['late_ms_p99']} ms; "
          f"stopped by {d['stopped_by']}", flush=True)
    if args.json:
        print(json.dumps(d), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="deepipc replay", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
