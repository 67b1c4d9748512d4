"""u-blox ZED-F9P emulator: the mock GNSS's fixes (``drivers_mock.gnss.MockGnss``) as the receiver's output on a
pty, at 10 Hz: UBX NAV-DOP and NAV-PVT, NMEA GGA and GST per epoch, built by pyubx2 / pynmeagps.

From each simulated fix: NAV-PVT with lat/lon (1e-7 deg), ``hMSL`` and ``height`` (mm; the geoid separation is
``GEOID_SEP_M``), ``hAcc``/``vAcc`` (mm), ``numSV``, ``pDOP``, the fix type and flags of its solution (RTK fixed:
``carrSoln`` 2, float: 1, both ``diffSoln``; no fix: fix type 0, ``gnssFixOk`` clear), velocity and heading of
motion from the true motion, and GPS time of week from the wall clock; GGA with the quality (4 fixed, 5 float,
0 none), satellites, HDOP and altitude; GST with the per-axis standard deviations (h_acc / sqrt 2 each, as the
mock's errors are per axis). An outage the mock keeps silent is silence on the wire too.

Like the receiver it takes RTCM3 from the host on the same port (what ``drivers.ublox --rtcm`` forwards): frames
are found by their CRC-24Q and counted (``rtcm.frames``, ``rtcm.bad``); the solution does not depend on them here.

    python -m emulators.ublox --link /tmp/gnss --route test_01
"""

from __future__ import annotations

import argparse
import math
import time

from pynmeagps import NMEAMessage
from pyubx2 import GET, UBXMessage

from bus.core import Inputs, Out
from drivers_mock.gnss import MockGnss, add_args as add_mock_args, build as build_mock
from drivers_mock.pose import pose_at
from sensing.ublox_wire import RtcmFramer
from units import NS

from emulators.device import EmulatorCore, add_wire_args, port_from_args
from emulators.faults import FaultSchedule
from emulators.pty_port import PtyPort

GEOID_SEP_M = 40.3  # ellipsoid above the geoid at the site (height = hMSL + this)
GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06
GPS_LEAP_S = 18  # GPS time runs ahead of UTC by this
WEEK_MS = 604_800_000
EPOCH_MAX_BYTES = 26 + 100 + 90 + 70  # NAV-DOP, NAV-PVT, GGA and GST of one epoch


def gps_itow_ms(wall_ns: int) -> int:
    return int((wall_ns // 1_000_000 - GPS_EPOCH_UNIX_S * 1000 + GPS_LEAP_S * 1000) % WEEK_MS)


def encode_epoch(fix: dict, valid: bool, wall_ns: int, *, v_mps: float = 0.0, yaw_rad: float = 0.0) -> bytes:
    """One navigation epoch of a fix (the fields of ``gnss.fix``) as the receiver's bytes."""
    t = time.gmtime(wall_ns // NS)
    nano = int(wall_ns % NS)
    rtk = fix.get("rtk", "none") if valid else "none"
    carr = {"fixed": 2, "float": 1}.get(rtk, 0)
    num_sv = int(fix.get("num_sv", 0))
    hdop = float(fix.get("hdop", 0.0) or 0.0)
    when = dict(iTOW=gps_itow_ms(wall_ns), year=t.tm_year, month=t.tm_mon, day=t.tm_mday, hour=t.tm_hour,
                min=t.tm_min, second=t.tm_sec, nano=nano, validDate=1, validTime=1, fullyResolved=1)
    if valid:
        alt_mm = int(round(fix["alt_m"] * 1000))
        pvt = UBXMessage("NAV", "NAV-PVT", GET, **when, fixType=3, gnssFixOk=1, diffSoln=1 if carr else 0,
                         carrSoln=carr, numSV=num_sv, lat=fix["lat_deg"], lon=fix["lon_deg"], hMSL=alt_mm,
                         height=alt_mm + int(GEOID_SEP_M * 1000), hAcc=int(round(fix["h_acc_m"] * 1000)),
                         vAcc=int(round(fix["v_acc_m"] * 1000)), velN=int(round(v_mps * math.sin(yaw_rad) * 1000)),
                         velE=int(round(v_mps * math.cos(yaw_rad) * 1000)), gSpeed=int(round(abs(v_mps) * 1000)),
                         headMot=(90.0 - math.degrees(yaw_rad)) % 360.0, pDOP=round(hdop * 1.6, 2),
                         lastCorrectionAge=2 if carr else 0)
        quality = {2: 4, 1: 5}.get(carr, 1)
        gga = NMEAMessage("GN", "GGA", GET, lat=fix["lat_deg"], lon=fix["lon_deg"], quality=quality, numSV=num_sv,
                          HDOP=hdop, alt=round(fix["alt_m"], 3), altUnit="M", sep=GEOID_SEP_M, sepUnit="M",
                          diffAge=1.0 if carr else "", diffStation=0 if carr else "")
        per_axis = fix["h_acc_m"] / math.sqrt(2)
        gst = NMEAMessage("GN", "GST", GET, rangeRms=round(per_axis, 3), stdLat=round(per_axis, 3),
                          stdLong=round(per_axis, 3), stdAlt=round(fix["v_acc_m"], 3))
        # NAV-DOP first: the receiver writes an epoch's UBX messages in class / id order (0x01 0x04 before 0x07)
        dop = UBXMessage("NAV", "NAV-DOP", GET, iTOW=when["iTOW"], gDOP=round(hdop * 1.9, 2),
                         pDOP=round(hdop * 1.6, 2), tDOP=round(hdop * 0.9, 2), vDOP=round(hdop * 1.3, 2), hDOP=hdop,
                         nDOP=round(hdop * 0.7, 2), eDOP=round(hdop * 0.7, 2))
        return dop.serialize() + pvt.serialize() + gga.serialize() + gst.serialize()
    pvt = UBXMessage("NAV", "NAV-PVT", GET, **when, fixType=0, gnssFixOk=0, numSV=num_sv, hAcc=0xFFFFFFFF,
                     vAcc=0xFFFFFFFF, pDOP=99.99)
    gga = NMEAMessage("GN", "GGA", GET, quality=0, numSV=num_sv, lat="", lon="", HDOP="", alt="", sep="")
    return pvt.serialize() + gga.serialize()


class UbloxEmulator(EmulatorCore):
    name = "emu_gnss"
    inputs = MockGnss.inputs
    outputs = ()
    rate_hz = MockGnss.rate_hz
    baud = 38400
    cycle_bytes = EPOCH_MAX_BYTES

    def __init__(self, mock: MockGnss, port: PtyPort, faults: FaultSchedule | None = None):
        super().__init__(port, faults)
        self.mock = mock
        self.rtcm = RtcmFramer()  # the bridge's own framer: one definition of the wire format

    def emulate(self, inp: Inputs, now_ns: int, host: bytes) -> tuple[bytes, list[Out]]:
        for _ in self.rtcm.feed(host):  # counted, not used: the solution does not depend on them here
            pass
        self.counters["rtcm.frames"] = self.rtcm.frames
        self.counters["rtcm.bad"] = self.rtcm.bad
        out = b""
        pose = inp.latest.get("pose")
        for o in self.mock.step(inp, now_ns):
            if o.key != "gnss.fix":
                continue
            p = pose_at(pose, inp.wall_ns) if pose is not None else None
            out += encode_epoch(o.fields, o.valid, inp.wall_ns, v_mps=p.v if p else 0.0, yaw_rad=p.yaw if p else 0.0)
            self.counters["epochs"] += 1
        self.note = self.mock.note + (f"; {self.rtcm.frames} RTCM frames in" if self.rtcm.frames else "")
        return out, []


def add_args(p: argparse.ArgumentParser) -> None:
    add_mock_args(p)
    add_wire_args(p, baud=UbloxEmulator.baud)


def build(args: argparse.Namespace) -> UbloxEmulator:
    mock = build_mock(args)
    port, faults = port_from_args(args, "gnss", seed=args.run_seed)
    return UbloxEmulator(mock, port, faults)


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main(UbloxEmulator.name, build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
