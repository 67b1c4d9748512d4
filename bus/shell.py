"""The thin Zenoh shell around a pure core: one process per node.

What the shell does, and nothing more:

* declares a liveliness token ``alive/<node>/<generation>`` (the generation is the wall-clock ns at start, so
  a restarted process is told apart from its previous life), and a 1 Hz ``node/<node>/status`` heartbeat from
  its own thread, so a main loop that hangs shows as ``stalled`` with a growing ``loop_age_s``; a core that turns
  ``degraded`` or back sends its heartbeat at once (a bridge whose device went silent says so when it knows,
  not up to a second later);
* subscribes to the core's inputs with callbacks that only copy the bytes into a bounded latest-value queue and
  set an event: the session's receive path is never blocked by decoding or by the core's work (a slow callback
  would stall every subscriber of the session);
* runs the core on the main thread at its rate, and at once when a ``wake_on`` input arrives (``Inputs.tick``
  tells the two apart; what arrived while a step ran is handed over together, the newest last, so a slow step
  never builds a backlog), and publishes what it returns with the key table's QoS, a large payload as a buffer of
  the process's one shared-memory provider (``bus/shm.py``);
* keeps running whatever arrives: a sample larger than its key's limit is rejected before it is copied, a
  message that does not decode is rejected (``CoreRunner.receive``), and a step that raises on the messages
  that arrived for it rejects those messages and steps again without them. Only the node's own logic failing
  (a step that raises without new messages, or again without them) ``MAX_STEP_ERRORS`` times in a row ends
  the process, for the launcher to restart it;
* stops cleanly on SIGINT/SIGTERM: undeclares, publishes a last ``stopping`` status, closes the session;
* started as a warm standby (``bus/standby.py``), builds its core, then waits to be promoted before it opens
  its session: its generation, liveliness token and READY line are those of the moment it takes over.

``node_main`` is the entry point every node and device module calls.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections import deque
from typing import Callable

from bus import keys as K
from bus.session import BusArgs, BusError, add_bus_args, init_logging, open_session, publisher_options
from bus.codec import encode
from bus.shm import SharedPayloads
from bus.core import Core, CoreRunner, Encoded, _RateLimitedLog
from bus.standby import STANDBY_LINE, is_standby, wait_for_promotion
from units import NS

log = logging.getLogger(__name__)
# Consecutive failures of the node's own logic after which the process exits (non-zero) for the launcher to
# restart it. A step that fails on the messages it was given is not one of them (see NodeShell._step).
MAX_STEP_ERRORS = 5


class NodeShell:
    def __init__(self, core: Core, session, *, name: str | None = None, vehicle: str | None = None,
                 prefix: str = K.PREFIX, input_prefix: dict[str, str] | None = None, queue_len: int = 4,
                 gen: int | None = None, shm: bool = True):
        self.core = core
        self.session = session
        self.name = name or core.name
        K._check_segment("node name", self.name)
        self.vehicle = vehicle
        self.prefix = prefix
        self.gen = gen if gen is not None else time.time_ns()
        self.start_mono = time.monotonic_ns()
        self.runner = CoreRunner(core, source=self.name, gen=self.gen, start_ns=self.start_mono, vehicle=vehicle,
                                 prefix=prefix, input_prefix=input_prefix)
        self.queues = {n: deque(maxlen=queue_len) for n in core.inputs}
        self.dropped = {n: 0 for n in core.inputs}
        self.wake = threading.Event()
        self.stop_event = threading.Event()
        self._pubs: dict[str, object] = {}
        self.payloads = SharedPayloads(enabled=shm)
        self._subs: list = []
        self._token = None
        self._status_pub = None
        self._status_seq = 0
        self._hb_thread: threading.Thread | None = None
        self.status_period_s = 1.0 / K.spec("node.status").rate_hz
        self._status_now = threading.Event()  # the core's state changed: the heartbeat goes out now
        self._reported_degraded = False
        self.loop_mono: int | None = None
        self.steps = 0
        self.step_errors = 0  # consecutive failures of the node's own logic
        self.step_rejected = 0  # messages rejected because a step raised on them
        self._fail_log = _RateLimitedLog()
        self.overruns = 0
        self._snapshot: dict = {"inputs": {}, "counters": {}, "note": ""}
        self.state = "starting"

    # -- setup -------------------------------------------------------------------------------------------------
    def start(self) -> None:
        lv = self.session.liveliness()
        self._token = lv.declare_token(K.liveliness_key(self.name, self.gen, self.vehicle, self.prefix))
        status_spec = K.spec("node.status")
        self._status_pub = self.session.declare_publisher(
            status_spec.key(self.vehicle, self.prefix, node=self.name), **publisher_options(status_spec.qos))
        if any(K.spec(o).max_sample_bytes >= self.payloads.min_bytes for o in self.core.outputs):
            self.payloads.prepare()  # now, not on the first frame: mapping the pool takes tens of milliseconds
        for o in self.core.outputs:
            s = K.spec(o)
            if not s.placeholders:
                self._pubs[s.key(self.vehicle, self.prefix)] = self.session.declare_publisher(
                    s.key(self.vehicle, self.prefix), **publisher_options(s.qos))
        for n in self.core.inputs:
            self._subs.append(self.session.declare_subscriber(self.runner.input_key(n), self._callback(n)))
        self._hb_thread = threading.Thread(target=self._heartbeat_loop, name=f"{self.name}-heartbeat", daemon=True)
        self._hb_thread.start()

    def _callback(self, name: str) -> Callable:
        q, wake = self.queues[name], self.wake

        spec = self.runner.specs[name]

        def on_sample(sample) -> None:
            # Copy out and return at once: this runs on the session's receive thread. ``to_bytes`` is the one
            # copy (zenoh-python gives no view of a payload); the arrays decoded from it are read-only views of
            # those bytes. An oversized sample is not copied: it goes to the main loop as a rejection.
            att = sample.attachment
            if len(q) == q.maxlen:
                self.dropped[name] += 1
            n_payload, n_att = len(sample.payload), 0 if att is None else len(att)
            if n_payload > spec.max_sample_bytes or n_att > spec.max_meta_bytes:
                q.append((None, None, time.monotonic_ns(),
                          f"sample of {n_payload} + {n_att} bytes, more than the key's limit of "
                          f"{spec.max_sample_bytes} + {spec.max_meta_bytes}"))
            else:
                q.append((sample.payload.to_bytes(), None if att is None else att.to_bytes(), time.monotonic_ns(),
                          None))
            wake.set()

        return on_sample

    # -- main loop ---------------------------------------------------------------------------------------------
    def run(self) -> int:
        """Runs until ``stop_event`` is set; returns the process exit code."""
        core = self.core
        period = int(NS / core.rate_hz) if core.rate_hz > 0 else None
        next_tick = time.monotonic_ns()
        while not self.stop_event.is_set():
            now = time.monotonic_ns()
            timeout = max(0.0, (next_tick - now) / NS) if period else 0.2
            if timeout > 0:
                self.wake.wait(timeout)
            self.wake.clear()
            woke = self._drain()
            now = time.monotonic_ns()
            due = period is not None and now >= next_tick
            if due or woke:
                if due:
                    next_tick += period
                    if next_tick <= now:  # fell behind (a slow step): skip ticks, do not burst
                        self.overruns += 1
                        next_tick = now + period
                if not self._step(now, tick=due):
                    return 3
            self.loop_mono = now
            self._snapshot = self.runner.status_fields(now)
            degraded = core.degraded()
            if degraded != self._reported_degraded:  # after the snapshot: the heartbeat carries the new note
                self._reported_degraded = degraded
                self._status_now.set()
        return 0

    def _drain(self) -> bool:
        """Hands what the callbacks queued to the runner; True when a ``wake_on`` input brought a good message."""
        woke = False
        for n, q in self.queues.items():
            while q:
                payload, att, recv, refused = q.popleft()
                if refused is not None:
                    self.runner.reject(n, refused, recv)
                elif self.runner.receive(n, payload, att, recv) is not None and n in self.core.wake_on:
                    woke = True
        return woke

    def _step(self, now: int, tick: bool = True) -> bool:
        """One step of the core. Returns False when the process should exit.

        Which failures are whose: a step that raises after new messages arrived is retried at once without them.
        If the retry succeeds, the messages were to blame: they are rejected like undecodable ones (counted under
        ``rejected.<input>`` and ``step_rejected``, logged, the input invalid until a good message arrives) and
        the node goes on. If the step raises with no new messages, or again without them, the node's own logic
        failed: ``step_errors`` counts it, and ``MAX_STEP_ERRORS`` in a row end the process."""
        try:
            encoded = self.runner.step(now, time.time_ns(), tick=tick)
        except Exception as e:
            if not self.runner.last_new:
                return self._own_failure()
            reason = f"step raised {type(e).__name__}: {str(e)[:120]}"
            self._fail_log(logging.ERROR, ("step", type(e).__name__), now,
                           f"{self.name}: step failed on new input; rejecting it and stepping again without it:\n"
                           f"{traceback.format_exc()}")
            self.step_rejected += self.runner.reject_last_new(reason, now)
            try:
                encoded = self.runner.step(now, time.time_ns(), tick=tick)
            except Exception:
                return self._own_failure()
        self.step_errors = 0
        self.steps += 1
        if self.state == "starting":
            self.state = "running"
        for e in encoded:
            self.put(e)
        return True

    def _own_failure(self) -> bool:
        self.step_errors += 1
        log.error("%s: step failed (%d in a row):\n%s", self.name, self.step_errors, traceback.format_exc())
        if self.step_errors >= MAX_STEP_ERRORS:
            log.critical("%s: %d consecutive step failures; exiting for a restart", self.name, self.step_errors)
            return False
        return True

    def put(self, e: Encoded) -> None:
        pub = self._pubs.get(e.key)
        if pub is None:
            pub = self._pubs[e.key] = self.session.declare_publisher(e.key, **publisher_options(e.spec.qos))
        pub.put(self.payloads.wrap(e.payload), attachment=e.attachment)

    # -- heartbeat ---------------------------------------------------------------------------------------------
    def _heartbeat_loop(self) -> None:
        while True:
            self._status_now.wait(self.status_period_s)  # a period, or until the core's state changes
            self._status_now.clear()
            if self.stop_event.is_set():
                break
            try:
                self.publish_status()
            except Exception as e:  # the heartbeat must never take the node down
                log.warning("%s: heartbeat failed: %s", self.name, e)

    def node_state(self, now: int) -> tuple[str, float]:
        loop_age = (now - (self.loop_mono or self.start_mono)) / NS
        # A loop that has not come round in 2 periods (at least 1 s) is stalled.
        limit = max(1.0, 2.0 / self.core.rate_hz) if self.core.rate_hz > 0 else 1.0
        if self.state in ("starting", "stopping"):
            return self.state, loop_age
        if loop_age > limit:
            return "stalled", loop_age
        if self.core.degraded():
            return "degraded", loop_age
        return "running", loop_age

    def publish_status(self, state: str | None = None) -> None:
        now = time.monotonic_ns()
        st, loop_age = self.node_state(now)
        snap = self._snapshot
        counters = dict(snap["counters"])
        counters.update(steps=self.steps, overruns=self.overruns, step_errors=self.step_errors,
                        step_rejected=self.step_rejected)
        counters.update({f"dropped.{n}": v for n, v in self.dropped.items() if v})
        if self.payloads.fallbacks:  # large payloads that found the shared-memory pool full
            counters["shm_fallbacks"] = self.payloads.fallbacks
        fields = {"node": self.name, "pid": os.getpid(), "host": socket.gethostname(), "state": state or st,
                  "uptime_s": (now - self.start_mono) / NS, "loop_age_s": loop_age,
                  "inputs": snap["inputs"], "counters": counters, "note": snap["note"]}
        payload, _ = encode("NodeStatus", fields, seq=self._status_seq, stamp_ns=time.time_ns(), source=self.name,
                            gen=self.gen)
        self._status_seq += 1
        self._status_pub.put(payload)

    # -- teardown ----------------------------------------------------------------------------------------------
    def close(self) -> None:
        self.stop_event.set()
        self.state = "stopping"
        self._status_now.set()  # the heartbeat thread ends now, not after its period
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=2)
        try:
            if self._status_pub is not None:
                self.publish_status("stopping")
        except Exception:
            pass
        for s in self._subs:
            s.undeclare()
        self._subs.clear()
        for p in self._pubs.values():
            p.undeclare()
        self._pubs.clear()
        if self._status_pub is not None:
            self._status_pub.undeclare()
        if self._token is not None:
            self._token.undeclare()


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop``: the main loop finishes its cycle and the node shuts down cleanly."""

    def handler(signum, _frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def add_node_args(p: argparse.ArgumentParser, name: str) -> None:
    g = p.add_argument_group("node")
    g.add_argument("--name", default=name, help=f"node name in keys and liveliness (default {name})")
    g.add_argument("--vehicle", default=None,
                   help=f"vehicle id in keys (default ${K.VEHICLE_ENV} or {K.DEFAULT_VEHICLE})")
    g.add_argument("--prefix", default=K.PREFIX, help=f"key prefix (default {K.PREFIX})")
    g.add_argument("--log-level", default=os.environ.get("DEEPIPC_LOG_LEVEL", "INFO"),
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"))


def setup_logging(level: str, name: str) -> None:
    logging.basicConfig(level=getattr(logging, level), stream=sys.stdout,
                        format=f"%(asctime)s.%(msecs)03d {name} %(levelname)s %(message)s", datefmt="%H:%M:%S")


def node_main(name: str, build: Callable[[argparse.Namespace], Core], argv: list[str] | None = None,
              add_args: Callable[[argparse.ArgumentParser], None] | None = None) -> int:
    """Parses the standard flags (Zenoh, node) and the node's own, builds the core, runs it until a signal."""
    p = argparse.ArgumentParser(allow_abbrev=False, prog=f"deepipc {name}", description=f"the {name} node")
    add_bus_args(p)
    p.set_defaults(default_identity=name)  # the secure mode's identity of a node run by hand
    add_node_args(p, name)
    if add_args is not None:
        add_args(p)
    args = p.parse_args(argv)
    setup_logging(args.log_level, args.name)
    init_logging("error")
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        core = build(args)
    except (ValueError, FileNotFoundError, KeyError) as e:
        log.error("%s: cannot start: %s", args.name, e)
        return 2
    if is_standby():
        # Built and waiting, with no session yet (bus/standby.py): the launcher promotes it when the running
        # copy dies.
        print(f"{STANDBY_LINE} {args.name}", flush=True)
        log.info("%s: standby: built, waiting to be promoted", args.name)
        if not wait_for_promotion(stop):
            log.info("%s: standby stopped without having run", args.name)
            core.close()
            return 0
        log.info("%s: standby promoted", args.name)
    try:
        session = open_session(BusArgs.from_namespace(args))
    except BusError as e:
        log.error("%s: %s", args.name, e)
        return 2
    shell = NodeShell(core, session, name=args.name, vehicle=args.vehicle, prefix=args.prefix,
                      shm=not args.no_shm)
    shell.stop_event = stop
    rc = 1
    try:
        shell.start()
        print(f"READY {shell.name} gen={shell.gen}", flush=True)
        log.info("%s running (gen %d, inputs %s, outputs %s)", shell.name, shell.gen,
                 ", ".join(core.inputs) or "-", ", ".join(core.outputs) or "-")
        rc = shell.run()
    finally:
        shell.close()
        session.close()
        try:
            core.close()
        except Exception:
            log.error("%s: closing the core failed:\n%s", args.name, traceback.format_exc())
            rc = 1
    log.info("%s stopped", shell.name)
    return rc
