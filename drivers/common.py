"""What every serial bridge shares: the base core over an injected link, and the port options.

A bridge is a ``bus.core.Core`` subclass holding a link (``drivers.link``). Its ``react`` is pure: given the link's
status and the byte chunks that arrived, it runs them through a pure parser and returns what to publish and the
bytes the device needs (a ``Reaction``); ``BridgeCore.step`` is the one place that touches the link (status and
chunks in, the bytes written out), so a test can drive ``react`` with no port at all. It reports the link's
health: a port that is down, or a device that sent no *valid frame* for ``silent_s`` (1 s), makes the core
``degraded()`` with the reason in ``note`` ("no bytes ...", or "bytes but no valid frame ...: baud or wiring?"),
and the bridge publishes invalid messages (or none) until frames parse again. Bytes are not life: at a wrong baud
rate a device sends plenty, none of it a frame. ``react`` calls ``frame_seen`` for every chunk that held a
checksum-valid frame; ``step`` hands the time of the last one to the link (``note_frames``), which re-opens the
port (and re-probes the baud) by itself after ``--reopen-after-s`` without one. Link counters (bytes in and out, re-open attempts, refused writes) and the parser's
counters (frames, bad checksums, resynchronisations) go into the node's status heartbeat.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, replace

from bus.core import Core, Inputs, Out

from drivers.link import Chunk, LinkStatus, Silence


@dataclass
class Reaction:
    """What a bridge's pure ``react`` returns: the messages to publish and the bytes to write, in order."""

    outs: list[Out] = field(default_factory=list)
    writes: list[bytes] = field(default_factory=list)


class BridgeCore(Core):
    silent_s: float = 1.0

    def __init__(self, link) -> None:
        super().__init__()
        self.link = link
        self.silence = Silence(self.silent_s)
        self._degraded = False
        self._link_gen = 0
        self.link_reason = ""
        self.last_frame_ns: int | None = None  # arrival of the last chunk that held a valid frame
        self._checked: tuple[LinkStatus, int] | None = None

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        self.link.note_frames(self.last_frame_ns)  # what the steps so far found: the link re-opens on no frames
        r = self.react(inp, now_ns, self.link.status(), self.link.poll())
        for data in r.writes:
            self.link.write(data)  # a refused write (port down) is counted by the link: tx_dropped
        return r.outs

    def react(self, inp: Inputs, now_ns: int, st: LinkStatus, chunks: list[Chunk]) -> Reaction:
        """The bridge's logic, without I/O: the port's state and what arrived since the last step in, what to
        publish and what to write out."""
        raise NotImplementedError

    def check_link(self, st: LinkStatus, now_ns: int) -> bool:
        """Updates health and counters from the link's status; returns whether the port was (re)opened since the
        last call."""
        self._checked = (st, now_ns)
        self._health()
        c = self.counters
        c["link.rx_bytes"] = st.rx_bytes
        c["link.tx_bytes"] = st.tx_bytes
        c["link.reopen_attempts"] = st.reopen_attempts
        c["link.opens"] = st.generation
        if st.tx_dropped:
            c["link.tx_dropped"] = st.tx_dropped
        opened = st.connected and st.generation != self._link_gen
        if opened:
            self._link_gen = st.generation
        return opened

    def frame_seen(self, mono_ns: int) -> None:
        """A chunk read at ``mono_ns`` held a checksum-valid frame: the device is alive at the right baud. Health
        is re-judged at once, so the step that brings frames back is no longer degraded."""
        if self.last_frame_ns is None or mono_ns > self.last_frame_ns:
            self.last_frame_ns = mono_ns
            if self._checked is not None and self.link_reason:
                self._health()

    def _health(self) -> None:
        st, now_ns = self._checked
        self.link_reason = self.silence.check(replace(st, frames_tracked=True, last_frame_mono_ns=self.last_frame_ns),
                                              now_ns)
        self._degraded = bool(self.link_reason)

    def degraded(self) -> bool:
        return self._degraded

    def close(self) -> None:
        self.link.close()


def add_port_args(p: argparse.ArgumentParser, *, default_port: str, default_baud: int | str,
                  baud_help: str | None = None, allow_auto: bool = False) -> None:
    g = p.add_argument_group("device")
    g.add_argument("--port", default=default_port,
                   help=f"device path or pyserial URL (socket://host:port, rfc2217://..., loop://, a pty path); "
                        f"default {default_port}")
    g.add_argument("--baud", default=str(default_baud),
                   help=baud_help or f"baud rate (default {default_baud})" + ("; 'auto' probes" if allow_auto else ""))
    g.add_argument("--silent-s", type=float, default=1.0,
                   help="no valid frame for this long (no byte, or bytes that never parse) = device silent: "
                        "degraded, invalid output (default 1)")
    g.add_argument("--reopen-after-s", type=float, default=3.0,
                   help="re-open the port (and probe again with --baud auto) after this long without a valid "
                        "frame (default 3; 0 = never)")


def parse_baud(text: str, allowed: tuple[int, ...] | None = None, auto: tuple[int, ...] | None = None) -> list[int]:
    """'115200' -> [115200]; 'auto' -> the probe list (when the device supports probing)."""
    t = str(text).strip().lower()
    if t == "auto":
        if not auto:
            raise ValueError("--baud auto is not supported by this device")
        return list(auto)
    try:
        b = int(t)
    except ValueError:
        raise ValueError(f"--baud {text!r}: expected a number{' or auto' if auto else ''}") from None
    if allowed and b not in allowed:
        raise ValueError(f"--baud {b}: this device supports {', '.join(map(str, allowed))}")
    return [b]
