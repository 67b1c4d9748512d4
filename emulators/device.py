"""What every emulator shares: a core that runs a mock device's core against the bus and writes the device's bytes
on a ``PtyPort`` instead of publishing its messages, with the faults on the wire applied on the way out.

A subclass says what its device is (``baud``, ``stop_bits``, the most bytes one cycle writes) and implements
``emulate(inp, now_ns, host_bytes) -> (bytes to write, Outs still to publish)``. The line must carry a cycle's
bytes in one cycle: a device configured for more than its baud allows is refused at start, as the real one would
drop frames.
"""

from __future__ import annotations

import argparse
import os

from bus.core import Core, Inputs, Out

from emulators.faults import FaultSchedule, parse_fault
from emulators.pty_port import PtyPort, bytes_per_s

GARBAGE_BYTES = 23  # per cycle while a garbage fault is on: enough to break frames, not to flood the line
OTHER_BAUD = {9600: 115200, 115200: 9600}  # what a baud fault switches to (any other rate: to 9600)


class EmulatorCore(Core):
    baud: int = 9600
    stop_bits: int = 1
    cycle_bytes: int = 0  # the most bytes one step writes (checked against the baud)

    def wire_bytes_per_s(self) -> float:
        """The most the device writes a second: a cycle's bytes every step, unless a subclass knows better."""
        return self.cycle_bytes * self.rate_hz

    def __init__(self, port: PtyPort, faults: FaultSchedule | None = None):
        super().__init__()
        need = self.wire_bytes_per_s()
        have = bytes_per_s(port.baud, self.stop_bits)
        if need > have:
            raise ValueError(f"{self.name}: its output needs {need:.0f} bytes/s; {port.baud} baud carries "
                             f"{have:.0f}: raise --baud")
        self.port = port
        self.faults = faults if faults is not None else FaultSchedule()  # its clock is its own
        self._baud = port.baud

    def emulate(self, inp: Inputs, now_ns: int, host: bytes) -> tuple[bytes, list[Out]]:
        raise NotImplementedError

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        faults = self.faults.active(now_ns)
        port = self.port
        if "unplug" in faults:
            if port.plugged:
                port.unplug()
                self.counters["unplugs"] += 1
        elif not port.plugged:
            port.plug()
        port.baud = OTHER_BAUD.get(self._baud, 9600) if "baud" in faults else self._baud
        data, outs = self.emulate(inp, now_ns, port.read())
        if "silence" in faults:
            data = b""
        if "garbage" in faults:
            junk = port.rng.integers(0, 256, GARBAGE_BYTES, dtype="uint8").tobytes()
            cut = len(data) // 2
            data = data[:cut] + junk + data[cut:]
        port.write(data)
        for k, v in port.counters.items():
            self.counters[f"wire.{k}"] = v
        if faults:
            self.note = f"fault on the wire: {', '.join(sorted(faults))}; " + self.note
        return outs

    def close(self) -> None:
        self.port.close()


def add_wire_args(p: argparse.ArgumentParser, *, baud: int) -> None:
    g = p.add_argument_group("wire")
    g.add_argument("--link", default=None,
                   help="make this path a symlink to the pty (the bridge's --port); default: print the pty's path")
    g.add_argument("--baud", type=int, default=baud, help=f"the device's baud rate (default {baud})")
    g.add_argument("--fault", action="append", default=[], metavar="KIND@START+DURATION",
                   help="a fault on the wire: garbage, unplug, silence or baud, from START for DURATION s")


FAULTS_ENV = "DEEPIPC_WIRE_FAULTS"  # faults for a launched run: "whill=unplug@20+3,gnss=garbage@10+2"


def faults_from_env(device: str, text: str | None) -> list[str]:
    """The fault specs of ``device`` in ``$DEEPIPC_WIRE_FAULTS`` (DEVICE=KIND@START+DURATION, comma-separated)."""
    out = []
    for item in filter(None, (t.strip() for t in (text or "").split(","))):
        dev, sep, spec = item.partition("=")
        if not sep or not dev or not spec:
            raise ValueError(f"${FAULTS_ENV} item {item!r}: expected DEVICE=KIND@START+DURATION")
        if dev == device:
            out.append(spec)
    return out


def port_from_args(args: argparse.Namespace, device: str, seed: int = 0) -> tuple[PtyPort, FaultSchedule]:
    specs = list(args.fault) + faults_from_env(device, os.environ.get(FAULTS_ENV))
    faults = FaultSchedule([parse_fault(f) for f in specs])
    port = PtyPort(args.link, baud=args.baud, seed=seed)
    print(f"PTY {port.path}" + (f" LINK {args.link}" if args.link else ""), flush=True)
    return port, faults
