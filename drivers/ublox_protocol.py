"""u-blox ZED-F9P output (UBX and NMEA) into ``GnssFix`` fields, as pure classes over bytes.

``StreamFramer`` splits the receiver's mixed byte stream into whole frames and survives garbage and partial
frames (counted): UBX (``B5 62 class id len16 payload CK_A CK_B``, Fletcher-8 checked), NMEA (``$...*hh\\r\\n``,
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
from dataclasses import dataclass
from typing import Any, Iterator

from units import NS

UBX_SYNC = b"\xb5\x62"
MAX_UBX = 8192
MAX_NMEA = 256


def ubx_checksum(body: bytes) -> bytes:
    a = b = 0
    for x in body:
        a = (a + x) & 0xFF
        b = (b + a) & 0xFF
    return bytes([a, b])


def nmea_checksum_ok(line: bytes) -> bool:
    star = line.rfind(b"*")
    if not line.startswith(b"$") or star < 0 or len(line) < star + 3:
        return False
    c = 0
    for x in line[1:star]:
        c ^= x
    try:
        return int(line[star + 1:star + 3], 16) == c
    except ValueError:
        return False


def crc24q(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc ^= byte << 16
        for _ in range(8):
            crc <<= 1
            if crc & 0x1000000:
                crc ^= 0x1864CFB
    return crc & 0xFFFFFF


def rtcm_frame(payload: bytes) -> bytes:
    """An RTCM3 transport frame around ``payload`` (for tests and fakes)."""
    head = bytes([0xD3, (len(payload) >> 8) & 0x03, len(payload) & 0xFF]) + payload
    return head + crc24q(head).to_bytes(3, "big")


@dataclass(frozen=True)
class Frame:
    kind: str  # UBX | NMEA | RTCM
    raw: bytes


class StreamFramer:
    def __init__(self) -> None:
        self.buf = bytearray()
        self.counts = {"UBX": 0, "NMEA": 0, "RTCM": 0}
        self.bad_checksum = 0
        self.skipped = 0

    def feed(self, data: bytes) -> Iterator[Frame]:
        buf = self.buf
        buf += data
        while buf:
            b0 = buf[0]
            if b0 == 0xB5:
                if len(buf) < 2:
                    return
                if buf[1] != 0x62:
                    self._skip(1)
                    continue
                if len(buf) < 6:
                    return
                n = buf[4] | buf[5] << 8
                if n > MAX_UBX:
                    self._skip(1)
                    continue
                if len(buf) < n + 8:
                    if self._resync_to_complete(buf):
                        continue
                    return
                raw = bytes(buf[:n + 8])
                if ubx_checksum(raw[2:-2]) != raw[-2:]:
                    self.bad_checksum += 1
                    self._skip(1)
                    continue
                yield self._take(raw, "UBX")
            elif b0 == 0x24:  # '$'
                j, n = 1, len(buf)
                while j < n and j < MAX_NMEA:
                    c = buf[j]
                    if c == 0x0A or c == 0x24 or (c != 0x0D and not 0x20 <= c < 0x7F):
                        break  # end of line, or a new start / a binary byte: the line was cut short
                    j += 1
                if j >= MAX_NMEA:
                    self._skip(1)
                    continue
                if j >= n:
                    return  # wait for the rest of the line
                if buf[j] != 0x0A:
                    self._skip(j)
                    continue
                raw = bytes(buf[:j + 1])
                if not nmea_checksum_ok(raw.rstrip(b"\r\n")):
                    self.bad_checksum += 1
                    self._skip(1)
                    continue
                yield self._take(raw, "NMEA")
            elif b0 == 0xD3:
                if len(buf) < 3:
                    return
                if buf[1] & 0xFC:
                    self._skip(1)
                    continue
                n = (buf[1] & 0x03) << 8 | buf[2]
                if len(buf) < n + 6:
                    if self._resync_to_complete(buf):
                        continue
                    return
                raw = bytes(buf[:n + 6])
                if crc24q(raw[:-3]) != int.from_bytes(raw[-3:], "big"):
                    self.bad_checksum += 1
                    self._skip(1)
                    continue
                yield self._take(raw, "RTCM")
            else:
                nxt = _next_start(buf, 1)
                self._skip(nxt if nxt > 0 else len(buf))

    def _resync_to_complete(self, buf: bytearray) -> bool:
        """While a frame start waits for its length's worth of bytes: if a complete, valid frame already starts
        later in the buffer, the start was garbage (a corrupted length would otherwise swallow many frames)."""
        i = 1
        while True:
            i = _next_start(buf, i)
            if i < 0:
                return False
            if _complete_valid_at(buf, i):
                self._skip(i)
                return True
            i += 1

    def _take(self, raw: bytes, kind: str) -> Frame:
        del self.buf[:len(raw)]
        self.counts[kind] += 1
        return Frame(kind, raw)

    def _skip(self, n: int) -> None:
        self.skipped += n
        del self.buf[:n]

    def counters(self) -> dict[str, int]:
        return {"ubx": self.counts["UBX"], "nmea": self.counts["NMEA"], "rtcm": self.counts["RTCM"],
                "bad_checksum": self.bad_checksum, "skipped_bytes": self.skipped}


def _next_start(buf: bytearray, start: int, end: int | None = None) -> int:
    """Index of the next possible frame start at or after ``start`` (before ``end``), or -1."""
    end = len(buf) if end is None else end
    best = -1
    for marker in (b"\xb5\x62", b"$", b"\xd3"):
        i = buf.find(marker, start, end)
        if i >= 0 and (best < 0 or i < best):
            best = i
    return best


def _complete_valid_at(buf: bytearray, i: int) -> bool:
    b = buf[i]
    if b == 0xB5:
        if len(buf) < i + 6 or buf[i + 1] != 0x62:
            return False
        n = buf[i + 4] | buf[i + 5] << 8
        return n <= MAX_UBX and len(buf) >= i + n + 8 and \
            ubx_checksum(bytes(buf[i + 2:i + n + 6])) == bytes(buf[i + n + 6:i + n + 8])
    if b == 0x24:
        end = buf.find(b"\n", i, i + MAX_NMEA)
        return end > 0 and nmea_checksum_ok(bytes(buf[i:end]).rstrip(b"\r"))
    if b == 0xD3:
        if len(buf) < i + 3 or buf[i + 1] & 0xFC:
            return False
        n = (buf[i + 1] & 0x03) << 8 | buf[i + 2]
        return len(buf) >= i + n + 6 and crc24q(bytes(buf[i:i + n + 3])) == int.from_bytes(buf[i + n + 3:i + n + 6], "big")
    return False


class RtcmFramer:
    """RTCM3 frames out of a correction stream (garbage and NTRIP text in between are skipped, counted)."""

    def __init__(self) -> None:
        self.f = StreamFramer()

    def feed(self, data: bytes) -> Iterator[bytes]:
        for fr in self.f.feed(data):
            if fr.kind == "RTCM":
                yield fr.raw

    @property
    def frames(self) -> int:
        return self.f.counts["RTCM"]

    @property
    def bad(self) -> int:
        return self.f.bad_checksum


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
