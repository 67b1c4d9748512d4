"""Freshness of inputs: is each input alive, at its rate, and valid?

Every consumer keeps one ``InputMonitor`` per input. Times are nanoseconds on the consumer's monotonic clock
(injected: the simulated clock in lockstep and replay tests). The monitor answers:

* alive    -- the last message is younger than the key's staleness budget;
* rate_ok  -- the rate measured over a sliding window is at least the key's minimum rate;  after the publisher
  (re)started -- the first message, a new generation, or the first message after a gap longer than the staleness
  budget (a restarted router) -- the window only holds what arrived since, so the rate is judged on those
  arrivals once they span a few periods instead of waiting for a full window of the new publisher (or, worse,
  averaging its arrivals with the gap and calling a healthy restarted publisher too slow for a whole window);
* valid    -- the last message decoded, passed validation and carried ``valid = true``;

and ``ok = alive and rate_ok and valid``, with ``reason`` naming what failed. During the startup grace period an
input that has not arrived yet, or whose publisher has so far only said it is not valid yet (the localization before
its first fix), is reported as ``waiting`` (not ok, but not an error worth logging).
A change of the publisher's generation (the driver restarted or was swapped) is reported by ``observe``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from bus.keys import KeySpec
from units import NS

PUBLISHER_INVALID = "publisher marked it invalid"  # the reason of a message sent with valid = false


@dataclass(frozen=True)
class InputStatus:
    name: str
    ok: bool
    alive: bool
    rate_ok: bool
    valid: bool
    waiting: bool  # nothing (valid) received yet, still inside the startup grace period
    age_s: float | None
    rate_hz: float | None
    reason: str  # "" when ok

    def as_dict(self) -> dict:
        return {"ok": self.ok, "alive": self.alive, "rate_ok": self.rate_ok, "valid": self.valid,
                "age_s": None if self.age_s is None else round(self.age_s, 3),
                "rate_hz": None if self.rate_hz is None else round(self.rate_hz, 2), "reason": self.reason}


class InputMonitor:
    def __init__(self, spec: KeySpec, start_ns: int, grace_s: float = 3.0, name: str | None = None,
                 window_s: float | None = None):
        self.spec = spec
        self.name = name or spec.name
        self.start_ns = start_ns
        self.grace_ns = int(grace_s * NS)
        # Long enough to hold a few periods of the nominal rate, so one late message does not flap the state.
        period = 1.0 / spec.rate_hz if spec.rate_hz > 0 else 1.0
        self.window_ns = int((window_s or max(2.0, 5 * period)) * NS)
        # A run of arrivals is judged once it spans this much: 1 s and at least 3 periods, so the first messages
        # of a (re)started publisher, or one late message among them, do not flap the state (the staleness
        # budget is what protects before).
        self.min_span_ns = min(self.window_ns, int(max(1.0, 3 * period) * NS))
        # A gap this long ends a run of arrivals: the input was stale (or, without a budget, a whole window).
        self.gap_ns = int(spec.stale_s * NS) if spec.stale_s is not None else self.window_ns
        self._times: deque[int] = deque()
        self.last_ns: int | None = None
        self.first_ns: int | None = None
        self.run_ns: int | None = None  # first arrival of the current run (start, restart, after a gap)
        self.valid = False
        self.ever_valid = False  # a valid message has arrived since the start
        self.invalid_reason = "nothing received"
        self.generation: int | None = None

    def observe(self, recv_ns: int, valid: bool, gen: int | None = None, error: str | None = None) -> bool:
        """Records one arrival. ``error`` is the decode/validation failure of a rejected message (it still
        proves the publisher is alive, but makes the input invalid). Returns True when the publisher's
        generation changed (not on the first message)."""
        changed = gen is not None and self.generation is not None and gen != self.generation
        if self.last_ns is None or changed or recv_ns - self.last_ns > self.gap_ns:
            self.run_ns = recv_ns
            self._times.clear()
        self.last_ns = recv_ns
        if self.first_ns is None:
            self.first_ns = recv_ns
        self._times.append(recv_ns)
        while self._times and recv_ns - self._times[0] > self.window_ns:
            self._times.popleft()
        if error is not None:
            self.reject(error)
            return False
        self.valid = bool(valid)
        self.ever_valid = self.ever_valid or self.valid
        self.invalid_reason = "" if valid else PUBLISHER_INVALID
        if gen is not None:
            self.generation = gen
        return changed

    def reject(self, error: str) -> None:
        """Makes the input invalid for a rejected message, until a good one arrives. ``observe(error=...)`` calls
        it for an arrival; called alone it rejects a message already recorded as one (a step failed on it)."""
        self.valid, self.invalid_reason = False, f"rejected: {error}"

    def rate_hz(self, now_ns: int) -> float | None:
        """Messages per second over the window ending now. A run younger than a window (see the module doc) is
        measured over its own span, arrivals / time since its first one, once that spans ``min_span_ns``; None
        before (nothing to judge yet: staleness is what protects then)."""
        if self.run_ns is None:
            return None
        span = now_ns - self.run_ns
        if span < self.window_ns:
            return None if span < self.min_span_ns else len(self._times) / (span / NS)
        # arrival times are in order: skip the old ones at the left instead of scanning all (runs every step)
        times, k = self._times, 0
        while k < len(times) and now_ns - times[k] > self.window_ns:
            k += 1
        return (len(times) - k) / (self.window_ns / NS)

    def status(self, now_ns: int) -> InputStatus:
        s = self.spec
        if self.last_ns is None:
            waiting = now_ns - self.start_ns < self.grace_ns
            return InputStatus(self.name, False, False, False, False, waiting, None, None,
                               "waiting for the first message" if waiting else "never received")
        age = (now_ns - self.last_ns) / NS
        alive = s.stale_s is None or age <= s.stale_s
        rate = self.rate_hz(now_ns) if s.rate_hz > 0 else None
        rate_ok = rate is None or rate >= s.min_rate_hz
        reasons = []
        if not alive:
            reasons.append(f"stale (age {age:.2f} s > {s.stale_s:g} s)")
        if not rate_ok:
            reasons.append(f"rate {rate:.1f} Hz < {s.min_rate_hz:.1f} Hz")
        if not self.valid:
            reasons.append(f"invalid ({self.invalid_reason})")
        # a publisher that says "not yet" (localization before its first fix) during the startup grace is still
        # coming up, as one that has sent nothing is; a rejected message or staleness is never waiting
        waiting = (reasons == [f"invalid ({PUBLISHER_INVALID})"] and not self.ever_valid
                   and now_ns - self.start_ns < self.grace_ns)
        return InputStatus(self.name, not reasons, alive, rate_ok, self.valid, waiting, age, rate, "; ".join(reasons))


class FreshnessSet:
    """The monitors of one consumer, by input name."""

    def __init__(self, specs: dict[str, KeySpec], start_ns: int, grace_s: float = 3.0):
        self.monitors = {name: InputMonitor(spec, start_ns, grace_s, name) for name, spec in specs.items()}

    def __getitem__(self, name: str) -> InputMonitor:
        return self.monitors[name]

    def statuses(self, now_ns: int) -> dict[str, InputStatus]:
        return {n: m.status(now_ns) for n, m in self.monitors.items()}
