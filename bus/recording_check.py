"""Is this path a recording we can play? A cheap check (the file and its MCAP magic bytes), done before a replay
starts: by ``deepipc replay`` itself and by the launcher before it starts a replay stand-in for a device, so a
wrong path is refused with the reason instead of becoming a process that dies at once."""

from __future__ import annotations

from pathlib import Path

from bus.mcap_io import MAGIC


def mcap_problem(path: str | Path) -> str | None:
    """What is wrong with ``path`` as an MCAP recording, or None when it is a readable file that starts with the
    MCAP magic bytes (its records are read later; a file cut short still plays up to its last chunk)."""
    p = Path(path)
    if not p.exists():
        return "no such file"
    if not p.is_file():
        return "not a regular file"
    try:
        with open(p, "rb") as f:
            head = f.read(len(MAGIC))
    except OSError as e:
        return f"cannot be read ({e.strerror or e})"
    if not head:
        return "empty file (0 bytes)"
    if head != MAGIC[:len(head)]:
        return "not an MCAP file (it does not start with the MCAP magic bytes)"
    if len(head) < len(MAGIC):
        return f"not an MCAP file (only {len(head)} bytes)"
    return None
