"""u-blox ZED-F9P bridge: ``python -m drivers.ublox --port /dev/ttyACM0 [--rtcm tcp://host:port | --rtcm FILE]``.

Publishes ``gnss.fix`` (position, GGA-style fix quality, RTK none/float/fixed, horizontal and vertical accuracy,
satellites, HDOP) -- the same key and message as the mock GNSS -- one message per NAV-PVT epoch, or per GGA when the
receiver sends no NAV-PVT (``drivers.ublox_protocol.FixBuilder``), stamped with the arrival time of the frame.

Corrections (``--rtcm``): RTCM3 from a TCP stream (``tcp://host:port``: a local caster, ``str2str``, a base
station's TCP server; re-connected with back-off) or from a path (a FIFO or a radio modem's device node is read
as it comes; a regular file is sent once, paced to ``--rtcm-bps``). Only CRC-valid RTCM3 frames are forwarded to
the receiver's port (the same port the bridge reads), so NTRIP/HTTP text or line noise never reaches it.

``--configure uart1|uart2|usb`` sends a CFG-VALSET (RAM layer) at start that turns on NAV-PVT and GGA on that
receiver port and sets the navigation rate to ``--rate-hz``; by default the receiver is used as configured.

Silent receiver (no valid frame for 1 s: no byte, or bytes that never parse, as at a wrong baud rate) or port
down: ``degraded`` with the reason; nothing is published; the port is re-opened after 3 s without a valid frame. Receiver
talking but without a fix: ``gnss.fix`` published with ``valid`` false, NaN position and fix quality 0.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import stat
import threading
import time

from bus.core import Inputs, Out
from bus.shell import node_main

from drivers.common import BridgeCore, Reaction, add_port_args, parse_baud
from drivers.link import Chunk, LinkStatus, SerialLink
from drivers import ublox_protocol as U

log = logging.getLogger(__name__)


class RtcmForwarder:
    """Reads RTCM3 from ``source`` on its own thread and writes whole valid frames to ``link``."""

    def __init__(self, source: str, link, *, file_bps: float = 2000.0, name: str = "rtcm"):
        self.source = source
        self.link = link
        self.file_bps = file_bps
        self.framer = U.RtcmFramer()
        self.frames = 0
        self.bytes = 0
        self.dropped = 0
        self.connects = 0
        self.error = ""
        self.done = threading.Event()  # a regular file was sent completely
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        if source.startswith("tcp://"):
            hp = source[len("tcp://"):].rstrip("/")
            host, _, port = hp.rpartition(":")
            if not host or not port.isdigit():
                raise ValueError(f"--rtcm {source!r}: expected tcp://host:port")
            self._addr = (host, int(port))
        else:
            if not os.path.exists(source):
                raise FileNotFoundError(f"--rtcm {source}: no such file or device")
            self._addr = None

    def start(self) -> "RtcmForwarder":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)

    def counters(self) -> dict[str, int]:
        return {"rtcm.frames_forwarded": self.frames, "rtcm.bytes_forwarded": self.bytes,
                "rtcm.bad_frames": self.framer.bad, "rtcm.dropped": self.dropped, "rtcm.connects": self.connects}

    def _forward(self, data: bytes) -> None:
        for fr in self.framer.feed(data):
            if self.link.write(fr):
                self.frames += 1
                self.bytes += len(fr)
            else:
                self.dropped += 1

    def _run(self) -> None:
        if self._addr is None:
            self._run_path()
        else:
            self._run_tcp()

    def _run_tcp(self) -> None:
        backoff = 0.5
        while not self._stop.is_set():
            try:
                with socket.create_connection(self._addr, timeout=5) as s:
                    s.settimeout(0.5)
                    self.connects += 1
                    self.error = ""
                    backoff = 0.5
                    log.info("RTCM: connected to %s:%d", *self._addr)
                    while not self._stop.is_set():
                        try:
                            data = s.recv(4096)
                        except socket.timeout:
                            continue
                        if not data:
                            raise ConnectionError("closed by the server")
                        self._forward(data)
            except OSError as e:
                self.error = str(e)
                log.warning("RTCM: %s:%d: %s; reconnecting in %.1f s", *self._addr, e, backoff)
                self._stop.wait(backoff)
                backoff = min(10.0, backoff * 2)

    def _run_path(self) -> None:
        regular = stat.S_ISREG(os.stat(self.source).st_mode)
        try:
            with open(self.source, "rb", buffering=0) as f:
                self.connects += 1
                while not self._stop.is_set():
                    data = f.read(512 if regular else 4096)
                    if not data:
                        if regular:
                            break
                        time.sleep(0.05)
                        continue
                    self._forward(data)
                    if regular and self.file_bps > 0:
                        self._stop.wait(len(data) / self.file_bps)
        except OSError as e:
            self.error = str(e)
            log.warning("RTCM: %s: %s", self.source, e)
        finally:
            self.done.set()


class UbloxCore(BridgeCore):
    name = "gnss"
    inputs: dict = {}
    outputs = ("gnss.fix",)
    rate_hz = 50.0  # polls the port; fixes go out as their epochs arrive (10 Hz nominal)

    def __init__(self, link, *, rtcm: RtcmForwarder | None = None, prefer_pvt_s: float = 2.0,
                 silent_s: float = 1.0, configure: bytes | None = None):
        self.silent_s = silent_s
        super().__init__(link)
        self.framer = U.StreamFramer()
        self.fixes = U.FixBuilder(prefer_pvt_s)
        self.rtcm = rtcm
        self.configure = configure
        self.last: dict | None = None
        self.undecoded = 0

    def react(self, inp: Inputs, now_ns: int, st: LinkStatus, chunks: list[Chunk]) -> Reaction:
        writes: list[bytes] = []
        if self.check_link(st, now_ns) and self.configure:
            writes.append(self.configure)
            self.counters["tx.configure"] += 1
        outs: list[Out] = []
        for ch in chunks:
            for fr in self.framer.feed(ch.data):
                self.frame_seen(ch.mono_ns)  # any checksum-valid UBX, NMEA or RTCM frame: the right baud
                if fr.kind == "RTCM":
                    continue
                msg = U.decode(fr)
                if msg is None:
                    self.undecoded += 1
                    continue
                got = self.fixes.add(msg, ch.mono_ns)
                if got is not None:
                    fields, valid = got
                    self.last = fields
                    outs.append(Out("gnss.fix", fields, valid=valid, stamp_ns=ch.wall_ns))
        c = self.counters
        c.update({f"parse.{k}": v for k, v in self.framer.counters().items()})
        c.update({f"msg.{k}": v for k, v in self.fixes.counts.items()})
        c["parse.undecoded"] = self.undecoded
        if self.rtcm is not None:
            c.update(self.rtcm.counters())
        if self.link_reason:
            self.note = self.link_reason
        elif self.last is None:
            self.note = "receiver talking, no NAV-PVT or GGA yet"
        else:
            f = self.last
            src = "NAV-PVT" if self.fixes.last_pvt_ns is not None else "GGA"
            rt = ""
            if self.rtcm is not None:
                rt = f", RTCM {self.rtcm.frames} frames" + (f" ({self.rtcm.error})" if self.rtcm.error else "")
            self.note = (f"{src}: quality {f['fix_quality']} rtk {f['rtk']}, h_acc {f['h_acc_m']:.3f} m, "
                         f"{f['num_sv']} SV{rt}")
        return Reaction(outs, writes)


def configure_message(port: str, rate_hz: float) -> bytes:
    from pyubx2 import SET_LAYER_RAM, TXN_NONE, UBXMessage

    p = port.upper()
    cfg = [(f"CFG_MSGOUT_UBX_NAV_PVT_{p}", 1), (f"CFG_MSGOUT_NMEA_ID_GGA_{p}", 1),
           ("CFG_RATE_MEAS", int(round(1000 / rate_hz)))]
    return UBXMessage.config_set(SET_LAYER_RAM, TXN_NONE, cfg).serialize()


def add_args(p: argparse.ArgumentParser) -> None:
    add_port_args(p, default_port="/dev/ttyACM0", default_baud=38400,
                  baud_help="baud rate of the receiver's UART (default 38400, the F9P's factory rate; "
                            "ignored on USB)")
    g = p.add_argument_group("ZED-F9P")
    g.add_argument("--rtcm", default=None, metavar="tcp://HOST:PORT|PATH",
                   help="RTCM3 corrections to forward to the receiver")
    g.add_argument("--rtcm-bps", type=float, default=2000.0,
                   help="pace of a regular RTCM file, bytes/s (default 2000)")
    g.add_argument("--configure", choices=("none", "uart1", "uart2", "usb"), default="none",
                   help="turn on NAV-PVT + GGA on this receiver port and set the rate (RAM only; default none)")
    g.add_argument("--rate-hz", type=float, default=10.0, help="navigation rate for --configure (default 10)")
    g.add_argument("--prefer-pvt-s", type=float, default=2.0,
                   help="GGA is used only when no NAV-PVT came for this long (default 2)")


def build(args: argparse.Namespace) -> UbloxCore:
    bauds = parse_baud(args.baud)
    cfg = configure_message(args.configure, args.rate_hz) if args.configure != "none" else None
    link = SerialLink(args.port, bauds[0], reopen_after_s=args.reopen_after_s or None, name="gnss")
    rtcm = RtcmForwarder(args.rtcm, link, file_bps=args.rtcm_bps) if args.rtcm else None  # validates first
    link.start()
    if rtcm is not None:
        rtcm.start()
    log.info("ZED-F9P on %s%s", args.port, f", RTCM from {args.rtcm}" if args.rtcm else "")
    return UbloxCore(link, rtcm=rtcm, prefer_pvt_s=args.prefer_pvt_s, silent_s=args.silent_s, configure=cfg)


def main(argv: list[str] | None = None) -> int:
    return node_main("gnss", build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
