"""Pure node cores and the runner that feeds them decoded, freshness-checked inputs.

A *core* is the whole behaviour of a node or device: ``step(inputs, now_ns)`` takes the messages that arrived
and the time, and returns the messages to publish. It does no I/O, reads no clock and knows nothing of Zenoh.
The same core then runs

* as a process over Zenoh (``bus.shell.NodeShell`` binds it to keys),
* in lockstep with other cores in one process, faster than real time (``bus.lockstep``), and
* in replay tests fed from recordings.

``CoreRunner`` is the part shared by all three: it decodes and validates incoming payloads against the key
table, tracks each input's freshness, counts and logs rejected messages with their reason (rate-limited), calls
``on_generation_change`` when a publisher restarts or is swapped, and encodes what the core returns with a
header (type, version, per-key seq, capture stamp, source id, process generation).

Time: ``now_ns`` is the consumer's monotonic clock (freshness); ``Inputs.wall_ns`` is the wall clock used for
capture stamps. In lockstep and replay both come from the simulated clock.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bus import keys as K
from bus.codec import Message, MessageError, decode, encode
from bus.freshness import FreshnessSet, InputStatus

log = logging.getLogger(__name__)


@dataclass
class Out:
    """One message a core wants published. ``key`` is a key-table name; ``params`` fill its placeholders."""

    key: str
    fields: dict[str, Any]
    arrays: dict[str, np.ndarray] | None = None
    valid: bool = True
    stamp_ns: int | None = None  # capture time (wall ns); None = the wall time of this step
    params: dict[str, str] = field(default_factory=dict)


@dataclass
class Inputs:
    """What a core sees at one step."""

    new: dict[str, list[Message]]  # messages that arrived since the previous step, oldest first
    latest: dict[str, Message]  # the newest accepted message of each input (may be stale: check status)
    status: dict[str, InputStatus]
    wall_ns: int
    # Why this step: the core's regular tick (True), or only the arrival of a ``wake_on`` input (False). A core
    # that does something once per cycle (a heartbeat, a rate-limited report) does it on ticks only, so extra
    # steps on arrivals do not change its cadence.
    tick: bool = True

    def fresh(self, name: str) -> Message | None:
        """The newest message of ``name`` if that input is ok (alive, at rate, valid), else None."""
        st = self.status.get(name)
        return self.latest.get(name) if st is not None and st.ok else None

    def ok(self, *names: str) -> bool:
        return all(self.status[n].ok for n in (names or self.status))

    def failures(self, *names: str) -> list[str]:
        """``"input: reason"`` for every listed input (all when none listed) that is not ok."""
        return [f"{n}: {self.status[n].reason}" for n in (names or self.status) if not self.status[n].ok]


class Core:
    """Base of every pure core. Subclasses set the class attributes and implement ``step``."""

    name: str = "core"
    # input name -> key-table name; the input name is what ``Inputs`` uses (usually the same string).
    inputs: dict[str, str] = {}
    outputs: tuple[str, ...] = ()
    # Ticks per second of ``step``; 0 = step only when an input in ``wake_on`` arrives. A good message on a
    # ``wake_on`` input steps the core at once, between ticks (``Inputs.tick`` is then False): the shell, lockstep
    # and process replay all do so.
    rate_hz: float = 10.0
    wake_on: tuple[str, ...] = ()
    grace_s: float = 3.0
    # Inputs that are published only for a while (an override such as the joystick): their going stale is how
    # they normally end, so it is logged as information, not as a warning.
    intermittent: tuple[str, ...] = ()

    def __init__(self) -> None:
        self.counters: dict[str, int] = defaultdict(int)
        self.note = ""  # one line for the status heartbeat: what the core is doing or why it is degraded

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        raise NotImplementedError

    def on_generation_change(self, input_name: str, old_gen: int | None, new_gen: int) -> None:
        """A publisher of ``input_name`` restarted or was swapped: reset what depends on it (filters, PID)."""

    def close(self) -> None:
        """The node is stopping: flush what the core keeps (the monitor writes its files here)."""

    def degraded(self) -> bool:
        """True when the core runs but cannot do its job (reported as the node state)."""
        return False


@dataclass
class Encoded:
    name: str  # key-table name
    key: str  # full key expression
    payload: bytes
    attachment: bytes | None
    spec: K.KeySpec


class _RateLimitedLog:
    """Logs a repeated complaint once, then at most every ``period_ns`` with the count of repeats.

    Complaints are told apart by ``what``, which may quote untrusted bytes (a rejection's reason): at most
    ``max_kinds`` are remembered, and beyond that the rest share one entry, so forged messages with ever new
    reasons cannot grow the table without bound nor flood the log."""

    def __init__(self, period_ns: int = 5_000_000_000, max_kinds: int = 64):
        self.period_ns = period_ns
        self.max_kinds = max_kinds
        self._last: dict[tuple, int] = {}
        self._repeats: dict[tuple, int] = defaultdict(int)

    def __call__(self, level: int, what: tuple, now_ns: int, msg: str) -> None:
        if what not in self._last and len(self._last) >= self.max_kinds:
            for k in [k for k, t in self._last.items() if now_ns - t >= self.period_ns and not self._repeats.get(k)]:
                del self._last[k]
            if len(self._last) >= self.max_kinds:
                what = ("other", what[0])
        last = self._last.get(what)
        if last is not None and now_ns - last < self.period_ns:
            self._repeats[what] += 1
            return
        n = self._repeats.pop(what, 0)
        self._last[what] = now_ns
        log.log(level, "%s%s", msg, f" (and {n} more like it)" if n else "")


class CoreRunner:
    def __init__(self, core: Core, *, source: str | None = None, gen: int = 0, start_ns: int = 0,
                 vehicle: str | None = None, prefix: str = K.PREFIX, input_prefix: dict[str, str] | None = None,
                 wall_offset_ns: int = 0):
        self.core = core
        self.source = source or core.name
        self.gen = int(gen)
        self.vehicle = vehicle
        self.prefix = prefix
        # Replay and tests can feed an input from another prefix (e.g. replay/ipc/v1).
        self.input_prefix = input_prefix or {}
        self.wall_offset_ns = wall_offset_ns
        self.specs = {name: K.spec(kname) for name, kname in core.inputs.items()}
        for o in core.outputs:
            K.spec(o)  # unknown output names fail at construction, not at the first publish
        self.fresh = FreshnessSet(self.specs, start_ns, core.grace_s)
        self.latest: dict[str, Message] = {}
        self.pending: dict[str, list[Message]] = {n: [] for n in self.specs}
        self.seq: dict[str, int] = defaultdict(int)
        self.rejected: dict[str, int] = defaultdict(int)
        self.published: dict[str, int] = defaultdict(int)
        self.last_reject: dict[str, str] = {}
        self._log = _RateLimitedLog()
        self._failing: dict[str, str] = {}
        self.start_ns = start_ns
        self.last_step_ns: int | None = None
        self.last_new: dict[str, list[Message]] = {}  # what the latest step saw arrive, by input
        self._stepped_latest: dict[str, Message] = {}  # ``latest`` as of the last step that succeeded

    # -- inputs ------------------------------------------------------------------------------------------------
    def input_key(self, name: str) -> str:
        s = self.specs[name]
        prefix = self.input_prefix.get(name, self.prefix)
        return s.pattern(self.vehicle, prefix) if s.placeholders else s.key(self.vehicle, prefix)

    def receive(self, name: str, payload: bytes | bytearray | memoryview, attachment: bytes | None,
                recv_ns: int) -> Message | None:
        """Decodes one arrival on input ``name``. A bad message is counted, logged with its reason and makes
        the input invalid until a good one arrives; it never raises."""
        s = self.specs[name]
        mon = self.fresh[name]
        try:
            msg = decode(payload, attachment, key=s)
        except MessageError as e:
            self.reject(name, e.reason, recv_ns)
            return None
        except Exception as e:  # decode raises only MessageError; should a bug let anything else out, the
            # message is still just rejected (and the bug logged), never the end of the process
            log.exception("%s: decoding a message on %s failed", self.core.name, name)
            self.reject(name, f"decoder failed ({type(e).__name__})", recv_ns)
            return None
        old_gen = mon.generation
        if old_gen is not None and msg.gen != old_gen:
            log.info("%s: %s publisher generation changed %s -> %s (%s)", self.core.name, name, old_gen, msg.gen,
                     msg.source)
            try:
                self.core.on_generation_change(name, old_gen, msg.gen)
            except Exception as e:
                log.exception("%s: on_generation_change(%s) failed", self.core.name, name)
                self.reject(name, f"on_generation_change raised {type(e).__name__}", recv_ns)
                return None
        mon.observe(recv_ns, msg.valid, msg.gen)
        self.latest[name] = msg
        self.pending[name].append(msg)
        return msg

    def reject(self, name: str, reason: str, recv_ns: int, arrival: bool = True) -> None:
        """Counts and logs (rate-limited) one rejected message on ``name``, and makes the input invalid until a
        good message arrives. Also for what the shell refuses before decoding (an oversized sample), and
        (``arrival=False``) for an accepted message that a step then failed on."""
        self.rejected[name] += 1
        self.last_reject[name] = reason
        mon = self.fresh[name]
        if arrival:
            mon.observe(recv_ns, False, error=reason)
        else:  # a message already counted as an arrival when it was accepted
            mon.reject(reason)
        self._log(logging.WARNING, ("reject", name, reason), recv_ns,
                  f"{self.core.name}: rejected a message on {name}: {reason}")

    # -- stepping ----------------------------------------------------------------------------------------------
    def inputs(self, now_ns: int) -> Inputs:
        status = self.fresh.statuses(now_ns)
        return Inputs({n: list(v) for n, v in self.pending.items()}, dict(self.latest), status,
                      now_ns + self.wall_offset_ns)

    def step(self, now_ns: int, wall_ns: int | None = None, *, tick: bool = True) -> list[Encoded]:
        """One step of the core; ``tick`` False when only a ``wake_on`` arrival caused it (``Inputs.tick``)."""
        self.last_new = {}
        inp = self.inputs(now_ns)
        inp.tick = tick
        if wall_ns is not None:
            inp.wall_ns = wall_ns
        for v in self.pending.values():
            v.clear()
        self.last_new = {n: v for n, v in inp.new.items() if v}
        self._log_freshness(inp, now_ns)
        outs = self.core.step(inp, now_ns) or []
        self.last_step_ns = now_ns
        encoded = [self.encode(o, inp.wall_ns) for o in outs]
        self._stepped_latest = dict(self.latest)
        return encoded

    def woken(self) -> bool:
        """True when a ``wake_on`` input has brought a message since the last step: a step is owed to it."""
        return any(self.pending[n] for n in self.core.wake_on)

    def reject_last_new(self, reason: str, recv_ns: int) -> int:
        """After a step that raised: rejects the messages that step saw arrive (counted and logged as bad input,
        the input invalid until a good one comes), and puts back, as the newest of each input, the message the
        last successful step had. Returns how many were rejected; the shell then steps again without them."""
        n = 0
        for name, msgs in self.last_new.items():
            for m in msgs:
                if self.latest.get(name) is m:  # nothing newer has arrived since
                    prev = self._stepped_latest.get(name)
                    if prev is None:
                        self.latest.pop(name, None)
                    else:
                        self.latest[name] = prev
                self.reject(name, f"{reason} (seq {m.seq} from {m.source[:40]})", recv_ns, arrival=False)
                n += 1
        self.last_new = {}
        return n

    def encode(self, o: Out, wall_ns: int) -> Encoded:
        if o.key not in self.core.outputs:
            raise ValueError(f"{self.core.name} published {o.key!r}, which is not among its outputs "
                             f"{self.core.outputs}")
        s = K.spec(o.key)
        key = s.key(self.vehicle, self.prefix, **o.params)
        seq = self.seq[key]
        self.seq[key] += 1
        payload, att = encode(s.msg_type, o.fields, o.arrays, seq=seq,
                              stamp_ns=wall_ns if o.stamp_ns is None else o.stamp_ns,
                              source=self.source, gen=self.gen, valid=o.valid, version=s.version)
        self.published[o.key] += 1
        return Encoded(o.key, key, payload, att, s)

    def _log_freshness(self, inp: Inputs, now_ns: int) -> None:
        """Logs when an input starts or stops failing, naming which input and why (transitions only)."""
        for n, st in inp.status.items():
            was = self._failing.get(n)
            if self.specs[n].stale_s is None and st.reason == "never received":
                continue  # an event input (engage requests) that has simply not happened yet
            if not st.ok and not st.waiting:
                if was is None:
                    level = logging.INFO if n in self.core.intermittent else logging.WARNING
                    log.log(level, "%s: input %s not ok: %s", self.core.name, n, st.reason)
                self._failing[n] = st.reason
            elif st.ok and was is not None:
                log.info("%s: input %s ok again", self.core.name, n)
                del self._failing[n]

    # -- status ------------------------------------------------------------------------------------------------
    def status_fields(self, now_ns: int) -> dict[str, Any]:
        """The freshness and counters part of a NodeStatus heartbeat."""
        statuses = self.fresh.statuses(now_ns)
        counters = {f"published.{k}": v for k, v in self.published.items()}
        counters.update({f"rejected.{k}": v for k, v in self.rejected.items()})
        counters.update(self.core.counters)
        return {
            "inputs": {n: st.as_dict() for n, st in statuses.items()},
            "counters": {k: int(v) for k, v in counters.items()},
            "note": self.core.note[:200],
        }

