"""Sensor trouble: which degradations a simulated run turns on, by name, from options or the world file.

Every effect is off by default, so a run without any is the run of before (bit for bit). Effect names are
``DEVICE.EFFECT``:

* ``gnss.float``: episodes of an RTK float solution, more often where buildings block the sky;
* ``gnss.dropout``: outages, reported as "no fix" or not reported at all (no message), more often near buildings;
* ``gnss.multipath``: metre-scale position jumps whose probability grows with the sky blocked by nearby buildings;
* ``mag.disturbance``: the field of parked cars and other large vehicles bends the magnetometer's reading;
* ``camera.exposure``, ``camera.blur``, ``camera.drops``: exposure changes, motion blur, a few dropped frames.

A spec is a comma-separated list of effect names and presets (``all``: every effect; ``gnss``, ``mag``, ``camera``:
every effect of one device); ``""`` is none. Three places add effects to a run, and a run has their union:
``--sensor-trouble SPEC`` (every mock takes it: the process list passes its ``sensor_trouble`` var to all of them,
``deepipc launch --set sensor_trouble=all``), a device's own option (``--gnss-trouble float,multipath``,
``--mag-disturbance``, ``--camera-trouble blur,drops``) and a world file's ``"sensor_trouble"`` list (a scenario).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable

EFFECTS: dict[str, tuple[str, ...]] = {
    "gnss": ("float", "dropout", "multipath"),
    "mag": ("disturbance",),
    "camera": ("exposure", "blur", "drops"),
}
ALL = tuple(f"{d}.{e}" for d, effects in EFFECTS.items() for e in effects)
PRESETS: dict[str, tuple[str, ...]] = {"all": ALL, **{d: tuple(f"{d}.{e}" for e in EFFECTS[d]) for d in EFFECTS}}


class TroubleError(ValueError):
    """A spec naming an effect or preset that does not exist."""


def _at(where: str | None, text: str) -> str:
    return f"{where}: {text}" if where else text


def parse_spec(spec: str | Iterable[str], where: str | None = "sensor trouble") -> frozenset[str]:
    """The effect names of a spec (a comma-separated string or a list of names and presets); ``where`` names the
    spec's place in the errors (None: an option's value, which argparse names)."""
    items = [s for s in spec.split(",")] if isinstance(spec, str) else list(spec)
    out: set[str] = set()
    for raw in items:
        if not isinstance(raw, str):
            raise TroubleError(_at(where, f"expected effect names (strings), got {raw!r}"))
        name = raw.strip()
        if not name:
            continue
        if name in PRESETS:
            out.update(PRESETS[name])
        elif name in ALL:
            out.add(name)
        else:
            raise TroubleError(_at(where, f"unknown effect {name!r}; known: {', '.join(ALL)} "
                                          f"and the presets {', '.join(PRESETS)}"))
    return frozenset(out)


def device_effects(device: str, spec: str, where: str | None = None) -> frozenset[str]:
    """A device option's effect names (``float,multipath`` for the GNSS) as full names (``gnss.float``, ...)."""
    names = [s.strip() for s in spec.split(",") if s.strip()]
    bad = [n for n in names if n not in EFFECTS[device] and n != "all"]
    if bad:
        raise TroubleError(_at(where, f"unknown effect {bad[0]!r}; known: {', '.join(EFFECTS[device])}, all"))
    return frozenset(PRESETS[device] if "all" in names else (f"{device}.{n}" for n in names))


def _option_type(parse):
    """An argparse ``type`` of ``parse``: its TroubleError becomes the option's error message."""
    def typed(text: str) -> frozenset[str]:
        try:
            return parse(text)
        except TroubleError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
    return typed


def device_option_type(device: str):
    """The argparse ``type`` of a device's own option (``--gnss-trouble float,multipath``)."""
    return _option_type(lambda text: device_effects(device, text))


def check_device_effects(device: str, effects: Iterable[str], label: str) -> None:
    """A device's options name only its own effects (``label`` names the device in the error)."""
    unknown = set(effects) - set(EFFECTS[device])
    if unknown:
        raise ValueError(f"{label} trouble: unknown effect(s) {', '.join(sorted(unknown))}; known: "
                         f"{', '.join(EFFECTS[device])}")


def tag(effects: Iterable[str]) -> str:
    """A short name of a set of effects for file names: ``all``, a device preset's name, or the effects joined by
    ``+`` (``camera.blur+gnss.float``); ``""`` for none."""
    effects = frozenset(effects)
    for name, members in PRESETS.items():
        if effects == frozenset(members):
            return name
    return "+".join(sorted(effects))


def add_trouble_arg(g, applies: str | None = None) -> None:
    """``--sensor-trouble SPEC`` (its value: the spec's effect names, a frozenset). ``applies`` says what the effects
    apply to in a study command (``"every drive"``); None for a device mock, which uses its own device's."""
    tail = "this device uses its own" if applies is None else f"in {applies}"
    g.add_argument("--sensor-trouble", metavar="SPEC", type=_option_type(lambda text: parse_spec(text, None)),
                   default="",
                   help=f"sensor trouble to simulate: effects ({', '.join(ALL)}) or presets "
                        f"({', '.join(PRESETS)}), comma-separated; {tail} (default: none)")


def run_effects(args: argparse.Namespace, world, device_option: frozenset[str] = frozenset()) -> frozenset[str]:
    """Every effect a process's run has: its ``--sensor-trouble``, its device option, the world's scenario."""
    return frozenset(getattr(args, "sensor_trouble", frozenset())) | device_option | world.sensor_trouble


def of_device(effects: Iterable[str], device: str) -> frozenset[str]:
    """The effects of one device, without the device's prefix (``{"float", "multipath"}``)."""
    prefix = device + "."
    return frozenset(e[len(prefix):] for e in effects if e.startswith(prefix))
