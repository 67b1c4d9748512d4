"""What the launcher may be asked over the bus, checked before anything is done.

Nothing received from the bus is ever executed (DESIGN.md, rule 9). A request names what the process list
declares and nothing more:

* ``list``: no other field;
* ``start``: a ``device`` of the list and one of the variants the list declares for it (``mock``, ``real``,
  ``emulate``, ``replay``); ``replay`` also names a ``recording``, an existing readable MCAP file, which fills the ``{recording}``
  placeholder of the list's replay template as one argument;
* ``stop``: the ``name`` of a process of this launch.

Any other field (an argv, extra arguments, environment) is refused, with the reason. ``check_request`` is pure
apart from the recording check it is given, so the same rules can sit behind any transport.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from bus.recording_check import mcap_problem

# The fields each op may carry besides ``op`` (the schema, bus/messages.py LaunchRequest, lists them all).
FIELDS_BY_OP: dict[str, frozenset[str]] = {
    "list": frozenset(),
    "start": frozenset({"device", "variant", "recording"}),
    "stop": frozenset({"name"}),
}


class RequestRefused(ValueError):
    """A launcher request that is not allowed or names something the process list does not declare."""


@dataclass(frozen=True)
class ListProcesses:
    pass


@dataclass(frozen=True)
class StartVariant:
    device: str
    variant: str
    recording: str | None = None  # absolute path, replay only


@dataclass(frozen=True)
class StopProcess:
    name: str


Action = ListProcesses | StartVariant | StopProcess


def check_request(req: Mapping, *, variants: Mapping[str, tuple[str, ...]], processes: tuple[str, ...],
                  recording_problem: Callable[[str], str | None] = mcap_problem) -> Action:
    """The action a decoded request asks for, or RequestRefused naming what is wrong.

    ``variants``: device -> the variant names the process list declares for it; ``processes``: the names of the
    processes of this launch (what ``stop`` may name)."""
    op = req.get("op")
    if op not in FIELDS_BY_OP:
        raise RequestRefused(f"unknown op {op!r} (known: {', '.join(FIELDS_BY_OP)})")
    given = {k for k, v in req.items() if k != "op" and v is not None}
    extra = given - FIELDS_BY_OP[op]
    if extra:
        allowed = ", ".join(sorted(FIELDS_BY_OP[op])) or "none"
        raise RequestRefused(f"{op}: field(s) {', '.join(sorted(map(str, extra)))} not allowed (allowed: {allowed});"
                             f" the launcher starts only what the process list declares, never a command")
    if op == "list":
        return ListProcesses()
    if op == "stop":
        name = req.get("name")
        if not isinstance(name, str) or not name:
            raise RequestRefused("stop: needs the name of a process")
        if name not in processes:
            raise RequestRefused(f"stop: no process {name!r} in this launch (processes: {', '.join(processes)})")
        return StopProcess(name)
    device, variant = req.get("device"), req.get("variant")
    if not isinstance(device, str) or not device:
        raise RequestRefused("start: needs a device")
    if device not in variants:
        raise RequestRefused(f"start: no device {device!r} in this launch (known: {', '.join(sorted(variants))})")
    if not isinstance(variant, str) or not variant:
        raise RequestRefused(f"start: needs a variant for device {device!r} (declared: {', '.join(variants[device])})")
    if variant not in variants[device]:
        raise RequestRefused(f"start: device {device!r} has no {variant!r} variant in the process list "
                             f"(declared: {', '.join(variants[device]) or 'none'})")
    recording = req.get("recording")
    if variant != "replay":
        if recording is not None:
            raise RequestRefused(f"start: a recording goes with the replay variant only, not {variant!r}")
        return StartVariant(device, variant)
    if not isinstance(recording, str) or not recording:
        raise RequestRefused(f"start: the replay variant of {device!r} needs a recording (an MCAP file)")
    if "\x00" in recording:
        raise RequestRefused("start: the recording path contains a NUL byte")
    # An absolute path is one argument that cannot be read as an option (it starts with '/').
    try:
        path = str(Path(recording).resolve())
    except (OSError, RuntimeError) as e:  # a symlink loop, a path too long
        raise RequestRefused(f"start: recording {recording!r}: {e}") from None
    problem = recording_problem(path)
    if problem:
        raise RequestRefused(f"start: recording {path}: {problem}")
    return StartVariant(device, variant, path)
