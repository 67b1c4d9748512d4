"""``deepipc view [FILE.mcap...]``: watch the vehicle live in Foxglove.

A bridge from the bus to a Foxglove WebSocket server (``foxglove-sdk``'s server, its well-known schemas): open
Foxglove, connect to ``ws://127.0.0.1:8765`` (its default) and load ``deploy/foxglove/deepipc.json``. The topics and
schemas are those of ``nodes.foxglove_map``, the same as ``deepipc export-foxglove`` writes: the camera (JPEG at
``--max-hz``, ``--jpeg-quality``), depth colour-mapped, segmentation and the BEV in the class palette with waypoints
and route points as image annotations, the GNSS fix on the map, the plan and the simulated vehicle in the 3D
scene, every key's fields for plots, node states as a table, and a node that is degraded or stalled as a problem
in Foxglove's problems list.

It never slows the pipeline (``nodes.view_feed``): the Zenoh callbacks only file samples, one sender thread decodes,
encodes and logs them, a frame the sender could not take in time is replaced by the next one and counted, and the
server drops the oldest messages of a client that reads too slowly (``--backlog``) instead of waiting for it. Images
nobody has subscribed to are not encoded. The counters go out once a second on ``/deepipc/view/stats``.

With recordings given it serves them instead of the bus, at their original timing (``--rate``, ``--loop``), on the
same channels. It reads only (the read-only ``observer`` identity with ``--secure``).

    deepipc view                                   # the live pipeline of this vehicle
    deepipc view --keys camera.rgbd --keys gnss.fix --max-hz 2 --jpeg-quality 60
    deepipc view runs/x/record.mcap --loop         # a recording
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from bus import keys as K
from bus import messages as M
from bus.codec import MessageError, decode
from nodes.foxglove_map import Channels, Images, Json, Mapper
from nodes.view_feed import Feed
from units import NS

log = logging.getLogger(__name__)
# What deploy/gen_readmes.py writes for its inputs and outputs (it has no core to read them from).
IO_DOC = ("no core: it subscribes to every key of the vehicle (or `--keys`) and publishes nothing on the bus; "
          "it serves Foxglove's channels on its WebSocket port.")
STATS_TOPIC = "/deepipc/view/stats"
STATS_SCHEMA = {"title": "deepipc.ViewStats", "type": "object", "properties": {
    "timestamp": {"type": "object"}, "subscriptions": {"type": "integer"}, "sent": {"type": "integer"},
    "received": {"type": "object"}, "rate_skipped": {"type": "object"}, "superseded": {"type": "object"},
    "queue_dropped": {"type": "object"}, "unwatched": {"type": "object"}, "decode_errors": {"type": "object"},
    "dropped_total": {"type": "integer", "description": "frames the viewer did not get: superseded + queue_dropped"},
}}
UNHAPPY = ("degraded", "stalled")


def carries_images(key: str, prefix: str) -> bool:
    """Does the key-table entry of this key carry arrays (images)? Keys the table does not list do not."""
    s = K.match(key, "*", prefix) or K.match(key, "*", K.PREFIX)
    return s is not None and bool(M.schema(s.msg_type, s.version).arrays)


class Subscriptions:
    """How many clients are subscribed to what (the server calls it on its own threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.by_topic: dict[str, int] = {}

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self.by_topic[channel.topic] = self.by_topic.get(channel.topic, 0) + 1

    def on_unsubscribe(self, client, channel) -> None:
        with self._lock:
            n = self.by_topic.get(channel.topic, 0) - 1
            if n > 0:
                self.by_topic[channel.topic] = n
            else:
                self.by_topic.pop(channel.topic, None)

    def total(self) -> int:
        with self._lock:
            return sum(self.by_topic.values())


def _bytes(b) -> bytes:
    return b if isinstance(b, bytes) else b.to_bytes()


class Sender:
    """The one thread that turns filed samples into Foxglove messages."""

    def __init__(self, feed: Feed, mapper: Mapper, channels: Channels, topic_key: Callable[[str], str],
                 status: Callable[[str, str | None], None] | None = None):
        self.feed, self.mapper, self.channels = feed, mapper, channels
        self.topic_key = topic_key
        self.status = status  # (id, message or None to clear): a node's problem in the viewer
        self.produced: dict[str, list[str]] = {}  # key -> topics its last message went to
        self.unwatched: dict[str, int] = {}
        self.decode_errors: dict[str, int] = {}
        self.sent = 0
        self.unhappy: set[str] = set()

    def _watched(self, key: str) -> bool:
        topics = self.produced.get(key)
        if not topics:
            return True  # its channels do not exist yet: make them, so that they are advertised
        chans = self.channels.channels
        return any(chans[t].has_sinks() for t in topics if t in chans)

    def handle(self, key: str, payload, attachment, t_ns: int) -> None:
        """One filed sample: payload and attachment as bytes or as Zenoh's buffers (copied only here)."""
        tkey = self.topic_key(key)
        if self.feed.heavy(key) and not self._watched(tkey):
            self.unwatched[tkey] = self.unwatched.get(tkey, 0) + 1
            return
        try:
            m = decode(_bytes(payload), None if attachment is None else _bytes(attachment))
        except (MessageError, ValueError) as e:
            n = self.decode_errors.get(tkey, 0)
            if n == 0:
                log.warning("view: %s: %s", key, e)
            self.decode_errors[tkey] = n + 1
            return
        out = self.mapper.convert(tkey, m)
        self.produced[tkey] = [t for t, _ in out]
        for topic, msg in out:
            self.channels.log(topic, msg, log_time=t_ns)
            self.sent += 1
        if m.type == "NodeStatus" and self.status is not None:
            node, state = m.fields["node"], m.fields["state"]
            if state in UNHAPPY:
                self.unhappy.add(node)
                self.status(f"node:{node}", f"{node} is {state}: {m.fields['note']}"[:300])
            elif node in self.unhappy:
                self.unhappy.discard(node)
                self.status(f"node:{node}", None)

    def stats(self, subscriptions: int) -> dict[str, Any]:
        c = self.feed.counters()
        now = time.time_ns()
        return {"timestamp": {"sec": now // NS, "nsec": now % NS}, "subscriptions": subscriptions, "sent": self.sent,
                **c, "unwatched": dict(self.unwatched), "decode_errors": dict(self.decode_errors),
                "dropped_total": sum(c["superseded"].values()) + sum(c["queue_dropped"].values())}

    def run(self, stop: threading.Event, subscriptions: Subscriptions, stats_every_s: float = 1.0) -> None:
        next_stats = time.monotonic()
        while not stop.is_set():
            for key, payload, att, t_ns in self.feed.take(timeout=min(0.2, stats_every_s)):
                try:
                    self.handle(key, payload, att, t_ns)
                except Exception:  # one bad message must not end the view
                    log.exception("view: %s", key)
            if time.monotonic() >= next_stats:
                next_stats += stats_every_s
                self.channels.log(STATS_TOPIC, Json("deepipc.ViewStats", STATS_SCHEMA,
                                                    self.stats(subscriptions.total())))


def play(files: list[Path], feed: Feed, stop: threading.Event, rate: float, loop: bool) -> None:
    """Files the recordings' samples at their original timing (scaled by ``rate``), as the bus would."""
    from bus.mcap_io import MESSAGE_ENCODING, iter_file

    while not stop.is_set():
        t0_log = None
        t0 = time.monotonic()
        for path in files:
            for rec in iter_file(path):
                if stop.is_set():
                    return
                if rec.channel.message_encoding != MESSAGE_ENCODING:
                    continue
                if t0_log is None:
                    t0_log = rec.log_time
                due = t0 + (rec.log_time - t0_log) / NS / rate
                wait = due - time.monotonic()
                if wait > 0 and stop.wait(wait):  # pacing the playback, not synchronising
                    return
                payload, att = rec.sample()
                feed.offer(rec.channel.topic, payload, att, now=due)
        if not loop:
            return


# -- the command -----------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    from bus.session import add_bus_args

    add_bus_args(p)
    p.add_argument("files", nargs="*", metavar="FILE.mcap",
                   help="recordings to serve instead of the live bus (played in order)")
    p.add_argument("--host", default="127.0.0.1", help="address the WebSocket server listens on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="its port (default 8765, Foxglove's; 0 = any free one)")
    p.add_argument("--keys", action="append", metavar="KEY",
                   help="key-table names or key expressions to show (repeatable; default every key of the vehicle)")
    p.add_argument("--vehicle", default=None, help=f"vehicle id (default ${K.VEHICLE_ENV} or {K.DEFAULT_VEHICLE})")
    p.add_argument("--prefix", default=K.PREFIX, help=f"key prefix to subscribe under (default {K.PREFIX}; "
                                                      "replay/ipc/v1 for a replay); topics keep the live prefix")
    p.add_argument("--max-hz", type=float, default=5.0,
                   help="most frames a second per image key (default 5); the rest are skipped and counted")
    p.add_argument("--jpeg-quality", type=int, default=75, help="JPEG quality of camera and depth (default 75)")
    p.add_argument("--image-scale", type=float, default=1.0, help="scale every image by this factor (default 1)")
    p.add_argument("--depth", choices=("colormap", "raw16"), default="colormap",
                   help="depth as a colour-mapped JPEG (default) or 16-bit millimetres")
    # ~1-2 s of the whole pipeline (about 400 messages a second, most of them small): a hiccup of the viewer's link
    # costs nothing, a stalled viewer holds at most this many messages in memory.
    p.add_argument("--backlog", type=int, default=512,
                   help="messages buffered per client before the oldest is dropped (default 512)")
    p.add_argument("--rate", type=float, default=1.0, help="with FILE: playback speed (default 1)")
    p.add_argument("--loop", action="store_true", help="with FILE: play again from the start at the end")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")


def _check(args: argparse.Namespace) -> str | None:
    if not 0 < args.max_hz <= 100:
        return "--max-hz must be in (0, 100]"
    if not 1 <= args.jpeg_quality <= 100:
        return "--jpeg-quality must be in [1, 100]"
    if not 0 < args.image_scale <= 4:
        return "--image-scale must be in (0, 4]"
    if not 0 <= args.port <= 65535:
        return "--port must be in [0, 65535]"
    if args.backlog < 1:
        return "--backlog must be >= 1"
    if not args.rate > 0:
        return "--rate must be > 0"
    if args.duration is not None and not args.duration > 0:
        return "--duration must be > 0"
    if (args.loop or args.rate != 1.0) and not args.files:
        return "--loop and --rate are for recordings: give FILE.mcap"
    return None


def run(args: argparse.Namespace) -> int:
    import foxglove
    from foxglove.websocket import StatusLevel

    logging.basicConfig(level=logging.WARNING, stream=sys.stdout, format="%(asctime)s view %(levelname)s %(message)s")
    problem = _check(args)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    files = [Path(f) for f in args.files]
    if files:
        from bus.recording_check import mcap_problem

        for f in files:
            why = mcap_problem(f)
            if why:
                print(f"error: {f}: {why}", file=sys.stderr)
                return 2
    try:
        exprs = ([K.resolve(k, args.vehicle, args.prefix) for k in args.keys] if args.keys
                 else [f"{args.prefix}/{K._vehicle(args.vehicle)}/**"])
    except (KeyError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    prefix = args.prefix

    def topic_key(key: str) -> str:
        # A replay's keys are shown under the live prefix, so the same layout opens them.
        return K.PREFIX + key[len(prefix):] if prefix != K.PREFIX and key.startswith(prefix + "/") else key

    ctx = foxglove.Context()
    subs = Subscriptions()
    try:
        server = foxglove.start_server(name="deepipc", host=args.host, port=args.port, context=ctx,
                                       server_listener=subs, message_backlog_size=args.backlog)
    except Exception as e:  # the SDK raises its own errors for a port in use or a bad address
        print(f"error: cannot start the Foxglove server on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 2

    def status(sid: str, message: str | None) -> None:
        if message is None:
            server.remove_status([sid])
        else:
            server.publish_status(message, StatusLevel.Warning, id=sid)

    feed = Feed(args.max_hz, lambda k: carries_images(k, prefix if not files else K.PREFIX))
    channels = Channels(ctx)
    sender = Sender(feed, Mapper(Images(args.jpeg_quality, args.image_scale, args.depth)), channels, topic_key,
                    status)
    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    session = None
    zsubs: list = []
    threads = [threading.Thread(target=sender.run, args=(stop, subs), name="view-sender", daemon=True)]
    try:
        if files:
            threads.append(threading.Thread(target=play, args=(files, feed, stop, args.rate, args.loop),
                                            name="view-player", daemon=True))
            source = f"files={len(files)}"
        else:
            from bus.session import open_tool_session

            session = open_tool_session(args)
            if session is None:
                return 2

            def on_sample(sample) -> None:
                # Zenoh's buffers, not copies: a camera frame (3.5 MiB) is copied only if the sender takes it,
                # not for the frames skipped by --max-hz or replaced before their turn.
                feed.offer(str(sample.key_expr), sample.payload, sample.attachment)

            for e in exprs:
                zsubs.append(session.declare_subscriber(e, on_sample))
            source = f"keys={len(exprs)}"
        for t in threads:
            t.start()
        print(f"READY view ws://{args.host}:{server.port} {source}", flush=True)
        # A recording played to its end stays served (the viewer keeps its last frames) until Ctrl-C or S.
        stop.wait(args.duration)
    finally:
        stop.set()
        for s in zsubs:
            try:
                s.undeclare()
            except Exception:
                pass
        if session is not None:
            session.close()
        for t in threads:
            if t.is_alive():
                t.join(timeout=5)
        channels.close()
        server.stop()
    s = sender.stats(subs.total())
    print(f"view: sent {s['sent']} messages; dropped {s['dropped_total']} (superseded "
          f"{sum(s['superseded'].values())}, queue {sum(s['queue_dropped'].values())}), rate-skipped "
          f"{sum(s['rate_skipped'].values())}, unwatched {sum(s['unwatched'].values())}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="deepipc view", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
