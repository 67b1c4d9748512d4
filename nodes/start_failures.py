"""The launcher's crash-loop rule: when to stop restarting a process that cannot start.

A process that dies before it came up (printed its ``READY`` line, or ran a stable period without one) failed to
start: a missing or corrupt checkpoint, a route or world that does not exist, a device that is not there. Such a
cause does not go away by itself, so after ``limit`` such exits in a row the launcher stops trying (for a process
of the process list: it stops the run with a non-zero exit and the reason) instead of restarting it forever.

A process that came up once in this run is restarted whenever it dies, as before, even when a restart fails
before its READY line: that is the fail-operational path (a driver that lost its device and waits for it to come
back, a node that hit a bug). The rule is for what never worked in this run, so a bad configuration ends the run.
"""

from __future__ import annotations

from dataclasses import dataclass, field

DEFAULT_LIMIT = 3


@dataclass
class StartFailures:
    limit: int = DEFAULT_LIMIT
    _in_a_row: dict[str, int] = field(default_factory=dict)
    _was_up: set[str] = field(default_factory=set)

    def exited(self, name: str, came_up: bool) -> int:
        """Notes an exit of ``name``; returns its failed starts in a row (0 once it has come up in this run)."""
        if came_up:
            self._was_up.add(name)
        n = 0 if name in self._was_up else self._in_a_row.get(name, 0) + 1
        self._in_a_row[name] = n
        return n

    def exhausted(self, name: str) -> bool:
        return self._in_a_row.get(name, 0) >= self.limit

    def count(self, name: str) -> int:
        return self._in_a_row.get(name, 0)

    @staticmethod
    def reason(name: str, n: int, last_error: str | None) -> str:
        return (f"{name} died {n} time{'s' if n != 1 else ''} before its READY line; "
                f"last error: {last_error or '(no output)'}")
