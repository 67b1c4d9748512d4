"""Faults on the wire, on a schedule: ``KIND@START+DURATION``, START in seconds from the emulator's first step, or
``file:PATH``: from the moment PATH exists (a test or an operator pulls the cable when the drive is where they want
it, not at a time guessed ahead of a start-up whose length depends on the machine).

* ``garbage``: random bytes mixed in between the device's frames (a noisy line, a loose ground);
* ``unplug``: the cable pulled: the pty closed and its link removed, then a new one made (``PtyPort.unplug``);
* ``silence``: the device stops talking (its line stays open);
* ``baud``: the device switches to another baud rate, so the host reads its bytes as noise.

    --fault unplug@20+3 --fault garbage@40+2 --fault silence@file:/tmp/mute-gnss+5
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

from units import NS

KINDS = ("garbage", "unplug", "silence", "baud")
_SPEC = re.compile(r"(?P<kind>[a-z]+)@(?:(?P<start>\d+(\.\d*)?)|file:(?P<path>[^+,]+))\+(?P<dur>\d+(\.\d*)?)")


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float  # from the first step; for a file trigger, from the step that first saw the file
    duration_s: float
    trigger_path: str | None = None  # the fault starts when this file exists (then start_s is 0)

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s


def parse_fault(text: str) -> Fault:
    m = _SPEC.fullmatch(text.strip())
    if m is None:
        raise ValueError(f"--fault {text!r}: expected KIND@START+DURATION in seconds, e.g. unplug@20+3, "
                         f"or KIND@file:PATH+DURATION "
                         f"(kinds: {', '.join(KINDS)})")
    if m["kind"] not in KINDS:
        raise ValueError(f"--fault {text!r}: unknown kind {m['kind']!r} (kinds: {', '.join(KINDS)})")
    f = Fault(m["kind"], float(m["start"] or 0.0), float(m["dur"]), m["path"])
    if f.duration_s <= 0:
        raise ValueError(f"--fault {text!r}: the duration must be > 0")
    return f


class FaultSchedule:
    def __init__(self, faults: list[Fault] | tuple[Fault, ...] = ()):
        self.faults = tuple(faults)
        self.t0_ns: int | None = None
        self.triggered_ns: dict[int, int] = {}  # fault index -> when its file was first seen

    def active(self, now_ns: int) -> set[str]:
        """The kinds of fault in force at ``now_ns`` (monotonic)."""
        if self.t0_ns is None:
            self.t0_ns = now_ns
        kinds = set()
        for i, f in enumerate(self.faults):
            if f.trigger_path is None:
                t0 = self.t0_ns
            else:
                if i not in self.triggered_ns:
                    if not os.path.exists(f.trigger_path):  # one stat a step: cheap beside the step's write
                        continue
                    self.triggered_ns[i] = now_ns
                t0 = self.triggered_ns[i]
            if f.active((now_ns - t0) / NS):
                kinds.add(f.kind)
        return kinds
