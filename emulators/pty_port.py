"""A device's end of a serial line: a pseudo-terminal whose slave side a bridge opens as its ``--port``.

``PtyPort`` opens a pty pair (raw, non-blocking master), and when given a ``link`` path points a symlink there at
the slave (``/dev/pts/N``), replaced atomically so a bridge never sees a half-made link. The slave side is kept
open here too: its line settings survive the bridge closing it, and they are how the device learns the baud rate
the bridge set (``line_baud``), as a UART would by the bits it samples: when it differs from the device's own, the
device's bytes arrive as noise (``write`` garbles them, deterministically), which is what a real baud mismatch
looks like to a parser.

A pulled cable is ``unplug()`` (both ends closed, the link removed: the bridge's port vanishes and its reads
fail) and ``plug()`` (a new pty, the link pointed at it again, as udev re-creates ``/dev/whill`` for a re-plugged
adapter).
"""

from __future__ import annotations

import errno
import os
import termios
import tty
from pathlib import Path

import numpy as np

_SPEEDS = {getattr(termios, f"B{b}"): b for b in (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400,
                                                   460800, 921600) if hasattr(termios, f"B{b}")}


def bytes_per_s(baud: int, stop_bits: int = 1) -> float:
    """What a UART line carries: a start bit, 8 data bits and the stop bits per byte."""
    return baud / (9 + stop_bits)


class PtyPort:
    def __init__(self, link: str | Path | None = None, *, baud: int, seed: int = 0):
        if baud not in _SPEEDS.values():
            raise ValueError(f"baud {baud}: not a standard serial rate ({', '.join(map(str, _SPEEDS.values()))})")
        self.link = Path(link) if link else None
        if self.link is not None:
            try:
                self.link.parent.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise ValueError(f"--link {self.link}: cannot make its folder {self.link.parent}: {e}") from None
        self.baud = baud
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0xBAD]))
        self.master = self.slave = -1
        self.path = ""
        self.counters = {"tx_bytes": 0, "rx_bytes": 0, "tx_dropped": 0, "garbled_bytes": 0, "plugs": 0}
        self.plug()

    @property
    def plugged(self) -> bool:
        return self.master >= 0

    def plug(self) -> None:
        if self.plugged:
            return
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        attrs = termios.tcgetattr(self.slave)
        speed = next(k for k, v in _SPEEDS.items() if v == self.baud)
        attrs[4] = attrs[5] = speed  # the line starts at the device's rate: a bridge opening it sets its own
        termios.tcsetattr(self.slave, termios.TCSANOW, attrs)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
            tmp.unlink(missing_ok=True)
            os.symlink(self.path, tmp)
            os.replace(tmp, self.link)
        self.counters["plugs"] += 1

    def unplug(self) -> None:
        if self.link is not None and self.link.is_symlink() and os.readlink(self.link) == self.path:
            self.link.unlink()
        for fd in (self.master, self.slave):
            if fd >= 0:
                os.close(fd)
        self.master = self.slave = -1

    def close(self) -> None:
        self.unplug()

    def line_baud(self) -> int | None:
        """The baud rate the line is set to now (by whoever opened the slave last), or None when unplugged."""
        if not self.plugged:
            return None
        ospeed = termios.tcgetattr(self.slave)[5]
        return _SPEEDS.get(ospeed, ospeed)

    def read(self) -> bytes:
        """What the host wrote since the last call (b"" when nothing, or unplugged)."""
        if not self.plugged:
            return b""
        out = bytearray()
        while True:
            try:
                chunk = os.read(self.master, 4096)
            except BlockingIOError:
                break
            except OSError as e:  # EIO: nobody holds the slave open (cannot happen while we hold it, but be sure)
                if e.errno == errno.EIO:
                    break
                raise
            if not chunk:
                break
            out += chunk
        self.counters["rx_bytes"] += len(out)
        return bytes(out)

    def write(self, data: bytes) -> int:
        """Writes the device's bytes; at a line baud other than the device's they arrive garbled. Bytes that do not
        fit (nobody reads the port and its buffer is full) are dropped, as a UART drops them."""
        if not self.plugged or not data:
            return 0
        if self.line_baud() != self.baud:
            data = self.rng.integers(0, 256, len(data), dtype=np.uint8).tobytes()
            self.counters["garbled_bytes"] += len(data)
        try:
            n = os.write(self.master, data)
        except (BlockingIOError, OSError):
            n = 0
        self.counters["tx_bytes"] += n
        self.counters["tx_dropped"] += len(data) - n
        return n
