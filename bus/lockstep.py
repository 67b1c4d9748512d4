"""Run many cores in one process on a simulated clock, faster than real time.

Data collection and closed-loop evaluation step the mock devices and the pipeline cores together here. Every
message goes through the real codec (encode on publish, decode and validate on receipt), so a lockstep run
exercises exactly the bytes a Zenoh run would carry; only the transport is replaced by a direct hand-over.

Scheduling is deterministic: each core ticks at its ``rate_hz`` from its first due time; cores due at the
same instant run in the order they were added; a message reaches its subscribers at the instant it is
published (plus ``latency_ns``), and a subscriber that lists the input in ``wake_on`` steps at that instant, once
for all that arrived at it, and again if it had already ticked at that instant before the message came: a step on
arrival as in a process, where the wake follows the message (``Inputs.tick`` False).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Callable

from bus.core import Core, CoreRunner, Encoded
from bus.codec import decode
from units import NS


@dataclass(order=True)
class _Due:
    t_ns: int
    order: int
    idx: int = field(compare=False)
    periodic: bool = field(compare=False, default=True)


class Lockstep:
    def __init__(self, start_ns: int = 0, *, wall_offset_ns: int = 0, latency_ns: int = 0, vehicle: str = "sim"):
        self.now_ns = start_ns
        self.start_ns = start_ns
        self.wall_offset_ns = wall_offset_ns
        self.latency_ns = latency_ns
        self.vehicle = vehicle
        self.runners: list[CoreRunner] = []
        self._subs: dict[str, list[tuple[int, str]]] = {}  # key name -> [(runner idx, input name)]
        self._heap: list[_Due] = []
        self._order = 0
        self._inflight: list[tuple[int, int, Encoded]] = []  # (deliver_ns, order, msg) when latency > 0
        self.taps: list[Callable[[Encoded, int], None]] = []
        self.counts: dict[str, int] = {}

    def add(self, core: Core, *, gen: int = 1, first_due_ns: int | None = None) -> CoreRunner:
        r = CoreRunner(core, gen=gen, start_ns=self.now_ns, vehicle=self.vehicle,
                       wall_offset_ns=self.wall_offset_ns)
        idx = len(self.runners)
        self.runners.append(r)
        for name, kname in core.inputs.items():
            self._subs.setdefault(kname, []).append((idx, name))
        if core.rate_hz > 0:
            self._push(self.now_ns if first_due_ns is None else first_due_ns, idx)
        return r

    def remove(self, runner: CoreRunner) -> None:
        """Stops a core (its inputs are no longer delivered and it is never stepped again)."""
        idx = self.runners.index(runner)
        for subs in self._subs.values():
            subs[:] = [s for s in subs if s[0] != idx]
        self._heap = [d for d in self._heap if d.idx != idx]
        heapq.heapify(self._heap)
        self.runners[idx] = None  # type: ignore[assignment]  # keep indices stable

    def tap(self, fn: Callable[[Encoded, int], None]) -> None:
        """Calls ``fn(encoded, t_ns)`` for every published message (recorders, tests)."""
        self.taps.append(fn)

    def publish(self, msgs: list[Encoded], t_ns: int) -> None:
        """Hands messages (from a core or from outside: a test, a replayed log) to their subscribers."""
        for m in msgs:
            self.counts[m.name] = self.counts.get(m.name, 0) + 1
            for fn in self.taps:
                fn(m, t_ns)
            if self.latency_ns:
                self._order += 1
                heapq.heappush(self._inflight, (t_ns + self.latency_ns, self._order, m))
            else:
                self._deliver(m, t_ns)

    def _deliver(self, m: Encoded, t_ns: int) -> None:
        for idx, name in self._subs.get(m.name, ()):
            r = self.runners[idx]
            r.receive(name, m.payload, m.attachment, t_ns)
            if name in r.core.wake_on:
                self._push(t_ns, idx, periodic=False)

    def _push(self, t_ns: int, idx: int, periodic: bool = True) -> None:
        self._order += 1
        heapq.heappush(self._heap, _Due(t_ns, self._order, idx, periodic))

    def run_until(self, end_ns: int, stop: Callable[[], bool] | None = None) -> int:
        """Steps every core until the clock reaches ``end_ns`` or ``stop()`` is true; returns the clock."""
        while True:
            t_next = self._heap[0].t_ns if self._heap else None
            if self._inflight and (t_next is None or self._inflight[0][0] <= t_next):
                t, _, m = heapq.heappop(self._inflight)
                if t > end_ns:
                    heapq.heappush(self._inflight, (t, 0, m))
                    break
                self.now_ns = t
                self._deliver(m, t)
                continue
            if t_next is None or t_next > end_ns:
                break
            due = heapq.heappop(self._heap)
            r = self.runners[due.idx]
            if r is None:
                continue
            self.now_ns = due.t_ns
            if due.periodic:
                self._push(due.t_ns + int(round(NS / r.core.rate_hz)), due.idx)
            elif r.last_step_ns == due.t_ns and not r.woken():
                continue  # already stepped at this instant, after what woke it (a tick or an earlier arrival)
            self.publish(r.step(due.t_ns, tick=due.periodic), due.t_ns)
            if stop is not None and stop():
                return self.now_ns
        self.now_ns = max(self.now_ns, end_ns)
        return self.now_ns

    def run_for(self, seconds: float, stop: Callable[[], bool] | None = None) -> int:
        return self.run_until(self.now_ns + int(seconds * NS), stop)


def decoded(m: Encoded):
    """The decoded message of an ``Encoded`` (for taps in tests)."""
    return decode(m.payload, m.attachment)
