"""What every serial bridge shares: the base core over an injected link, and the port options.

A bridge is a ``bus.core.Core`` subclass holding a link (``drivers.link``). Its ``step`` drains the link's byte
chunks through a pure parser, publishes what they hold, writes what the device needs, and reports the link's
health: a port that is down or a device that sent no byte for ``silent_s`` (1 s) makes the core ``degraded()``
with the reason in ``note``, and the bridge publishes invalid messages (or none) until bytes flow again; the link
re-opens the port by itself. Link counters (bytes in and out, re-open attempts, refused writes) and the parser's
counters (frames, bad checksums, resynchronisations) go into the node's status heartbeat.
"""

from __future__ import annotations

import argparse

from bus.core import Core

from drivers.link import LinkStatus, Silence


class BridgeCore(Core):
    silent_s: float = 1.0

    def __init__(self, link) -> None:
        super().__init__()
        self.link = link
        self.silence = Silence(self.silent_s)
        self._degraded = False
        self._link_gen = 0
        self.link_reason = ""

    def check_link(self, now_ns: int) -> tuple[LinkStatus, bool]:
        """Updates health and counters; returns (status, whether the port was (re)opened since the last call)."""
        st = self.link.status()
        self.link_reason = self.silence.check(st, now_ns)
        self._degraded = bool(self.link_reason)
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
        return st, opened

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
                   help="no byte for this long = device silent: degraded, invalid output (default 1)")
    g.add_argument("--reopen-after-s", type=float, default=3.0,
                   help="re-open the port after this long without a byte (default 3; 0 = never)")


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
