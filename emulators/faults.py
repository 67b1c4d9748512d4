"""Faults on the wire, on a schedule: ``KIND@START+DURATION`` (seconds from the emulator's first step).

* ``garbage``: random bytes mixed in between the device's frames (a noisy line, a loose ground);
* ``unplug``: the cable pulled: the pty closed and its link removed, then a new one made (``PtyPort.unplug``);
* ``silence``: the device stops talking (its line stays open);
* ``baud``: the device switches to another baud rate, so the host reads its bytes as noise.

    --fault unplug@20+3 --fault garbage@40+2
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from units import NS

KINDS = ("garbage", "unplug", "silence", "baud")
_SPEC = re.compile(r"(?P<kind>[a-z]+)@(?P<start>\d+(\.\d*)?)\+(?P<dur>\d+(\.\d*)?)")


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float
    duration_s: float

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s


def parse_fault(text: str) -> Fault:
    m = _SPEC.fullmatch(text.strip())
    if m is None:
        raise ValueError(f"--fault {text!r}: expected KIND@START+DURATION in seconds, e.g. unplug@20+3 "
                         f"(kinds: {', '.join(KINDS)})")
    if m["kind"] not in KINDS:
        raise ValueError(f"--fault {text!r}: unknown kind {m['kind']!r} (kinds: {', '.join(KINDS)})")
    f = Fault(m["kind"], float(m["start"]), float(m["dur"]))
    if f.duration_s <= 0:
        raise ValueError(f"--fault {text!r}: the duration must be > 0")
    return f


class FaultSchedule:
    def __init__(self, faults: list[Fault] | tuple[Fault, ...] = ()):
        self.faults = tuple(faults)
        self.t0_ns: int | None = None

    def active(self, now_ns: int) -> set[str]:
        """The kinds of fault in force at ``now_ns`` (monotonic)."""
        if self.t0_ns is None:
            self.t0_ns = now_ns
        t = (now_ns - self.t0_ns) / NS
        return {f.kind for f in self.faults if f.active(t)}
