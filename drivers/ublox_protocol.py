"""u-blox ZED-F9P output (UBX and NMEA) into ``GnssFix`` fields, as pure classes over bytes.

``sensing.ublox_wire.StreamFramer`` (imported here) splits the receiver's mixed byte stream into whole frames and
survives garbage and partial frames (counted): UBX (``B5 62 class id len16 payload CK_A CK_B``, Fletcher-8 checked), NMEA (``$...*hh\\r\\n``,
XOR checked) and RTCM3 (``D3``, 10-bit length, CRC-24Q checked; passed through, e.g. a receiver echoing its
corrections). The frames are then decoded by the u-blox ecosystem's own parsers, ``pyubx2.UBXReader.parse`` and
``pynmeagps.NMEAReader.parse``.

``FixBuilder`` turns decoded messages into fixes:

* UBX NAV-PVT (preferred): lat/lon, ``hMSL`` (mm) -> ``alt_m``, ``hAcc``/``vAcc`` (mm) -> metres, ``numSV``,
  RTK from ``carrSoln`` (2 fixed, 1 float, 0 none), ``fix_quality`` in GGA terms (4 fixed, 5 float, 2 DGNSS from
  ``diffSoln``, 1 single, 6 dead reckoning, 0 none: ``gnssFixOk`` clear, fix type 0 or time-only, or
  ``invalidLlh``); HDOP from a fresh NAV-DOP or GGA when there is one.
* NMEA GGA (fallback, when no NAV-PVT came for ``prefer_pvt_s``): quality (4 = RTK fixed, 5 = float), lat/lon,
  altitude (MSL), satellites, HDOP; accuracy from a fresh GST (``sqrt(stdLat^2 + stdLong^2)``, ``stdAlt``),
  else NaN.

A fix is ``valid`` when it has a position (quality 1, 2, 4, 5 from NAV-PVT, 1-5 from GGA, and finite lat/lon); a
no-fix is published invalid with NaN position and accuracy (as the mock GNSS does), so consumers see "receiver
alive, no fix" apart from "receiver silent".
"""

from __future__ import annotations

import math
from typing import Any

from sensing.ublox_wire import (  # noqa: F401  (the bridge's and its tests' names for the shared wire format)
    MAX_NMEA, MAX_UBX, UBX_SYNC, Frame, RtcmFramer, StreamFramer, crc24q, nmea_checksum_ok, rtcm_frame, ubx_checksum)
from units import NS

def decode(frame: Frame) -> Any | None:
    """The pyubx2 / pynmeagps message of a frame (None for RTCM or a message the libraries cannot parse)."""
    try:
        if frame.kind == "UBX":
            from pyubx2 import UBXReader

            return UBXReader.parse(frame.raw)
        if frame.kind == "NMEA":
            from pynmeagps import NMEAReader

            return NMEAReader.parse(frame.raw)
    except Exception:  # the libraries raise their own error types for unknown or malformed messages
        return None
    return None


def _num(v: Any) -> float:
    if v is None or v == "":
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _int(v: Any) -> int:
    x = _num(v)
    return int(x) if math.isfinite(x) and x >= 0 else 0


RTK_OF_CARR = {0: "none", 1: "float", 2: "fixed"}
RTK_OF_QUALITY = {4: "fixed", 5: "float"}


class FixBuilder:
    def __init__(self, prefer_pvt_s: float = 2.0, aux_fresh_s: float = 1.5):
        self.prefer_ns = int(prefer_pvt_s * NS)
        self.aux_ns = int(aux_fresh_s * NS)
        self.last_pvt_ns: int | None = None
        self._hdop: tuple[int, float] | None = None
        self._gst: tuple[int, float, float] | None = None
        self.counts = {"nav_pvt": 0, "gga": 0, "gga_suppressed": 0, "gst": 0, "nav_dop": 0, "other": 0}

    def add(self, msg: Any, t_ns: int) -> tuple[dict, bool] | None:
        """(fields, valid) of a new fix, or None when the message holds no fix to publish."""
        ident = getattr(msg, "identity", "")
        if ident == "NAV-PVT":
            self.counts["nav_pvt"] += 1
            self.last_pvt_ns = t_ns
            return self._pvt(msg, t_ns)
        if ident == "NAV-DOP":
            self.counts["nav_dop"] += 1
            self._hdop = (t_ns, _num(getattr(msg, "hDOP", None)))
            return None
        msg_id = getattr(msg, "msgID", "")
        if msg_id == "GGA":
            hdop = _num(getattr(msg, "HDOP", None))
            if math.isfinite(hdop):
                self._hdop = (t_ns, hdop)
            if self.last_pvt_ns is not None and t_ns - self.last_pvt_ns < self.prefer_ns:
                self.counts["gga_suppressed"] += 1
                return None
            self.counts["gga"] += 1
            return self._gga(msg, t_ns)
        if msg_id == "GST":
            self.counts["gst"] += 1
            lat, lon, alt = (_num(getattr(msg, k, None)) for k in ("stdLat", "stdLong", "stdAlt"))
            self._gst = (t_ns, math.hypot(lat, lon), alt)
            return None
        self.counts["other"] += 1
        return None

    def _fresh_hdop(self, t_ns: int) -> float | None:
        if self._hdop is not None and t_ns - self._hdop[0] <= self.aux_ns and math.isfinite(self._hdop[1]):
            return self._hdop[1]
        return None

    def _pvt(self, m: Any, t_ns: int) -> tuple[dict, bool]:
        fix_type = int(getattr(m, "fixType", 0) or 0)
        ok = bool(getattr(m, "gnssFixOk", 0)) and fix_type in (1, 2, 3, 4) and not getattr(m, "invalidLlh", 0)
        carr = int(getattr(m, "carrSoln", 0) or 0)
        if not ok:
            quality = 0
        elif carr == 2:
            quality = 4
        elif carr == 1:
            quality = 5
        elif getattr(m, "diffSoln", 0):
            quality = 2
        elif fix_type == 1:
            quality = 6
        else:
            quality = 1
        fields = {
            "lat_deg": _num(getattr(m, "lat", None)) if ok else math.nan,
            "lon_deg": _num(getattr(m, "lon", None)) if ok else math.nan,
            "alt_m": _num(getattr(m, "hMSL", None)) / 1000.0 if ok else math.nan,
            "fix_quality": quality,
            "rtk": RTK_OF_CARR.get(carr, "none") if ok else "none",
            "h_acc_m": _num(getattr(m, "hAcc", None)) / 1000.0 if ok else math.nan,  # no fix: NaN, as the mock
            "v_acc_m": _num(getattr(m, "vAcc", None)) / 1000.0 if ok else math.nan,
            "num_sv": int(getattr(m, "numSV", 0) or 0),
        }
        hdop = self._fresh_hdop(t_ns)
        if hdop is not None:
            fields["hdop"] = hdop
        valid = quality in (1, 2, 4, 5) and math.isfinite(fields["lat_deg"]) and math.isfinite(fields["lon_deg"])
        return fields, valid

    def _gga(self, m: Any, t_ns: int) -> tuple[dict, bool]:
        quality = int(getattr(m, "quality", 0) or 0)
        lat, lon = _num(getattr(m, "lat", None)), _num(getattr(m, "lon", None))
        h_acc = v_acc = math.nan
        if self._gst is not None and t_ns - self._gst[0] <= self.aux_ns:
            h_acc, v_acc = self._gst[1], self._gst[2]
        fields = {"lat_deg": lat, "lon_deg": lon, "alt_m": _num(getattr(m, "alt", None)),
                  "fix_quality": max(0, min(8, quality)), "rtk": RTK_OF_QUALITY.get(quality, "none"),
                  "h_acc_m": h_acc if h_acc >= 0 else math.nan, "v_acc_m": v_acc if v_acc >= 0 else math.nan,
                  "num_sv": _int(getattr(m, "numSV", 0))}
        hdop = _num(getattr(m, "HDOP", None))
        if math.isfinite(hdop) and hdop >= 0:
            fields["hdop"] = hdop
        valid = quality in (1, 2, 3, 4, 5) and math.isfinite(lat) and math.isfinite(lon)
        if quality == 0:
            fields["lat_deg"] = fields["lon_deg"] = fields["alt_m"] = math.nan
        return fields, valid
