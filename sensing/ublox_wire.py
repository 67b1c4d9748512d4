"""The u-blox receiver's byte stream, framed: spoken by the real bridge (``drivers.ublox``) and the device emulator
(``emulators.ublox``) alike, so the two cannot drift apart.

``StreamFramer`` splits the receiver's mixed byte stream into whole frames and survives garbage and partial
frames (counted): UBX (``B5 62 class id len16 payload CK_A CK_B``, Fletcher-8 checked), NMEA (``$...*hh\\r\\n``,
XOR checked) and RTCM3 (``D3``, 10-bit length, CRC-24Q checked). ``RtcmFramer`` takes only the RTCM3 frames out of
a correction stream (what the bridge forwards from an NTRIP caster, what the emulated receiver reads from its host).

Standard library only: decoding the frames' contents is the u-blox ecosystem's (pyubx2, pynmeagps), in the bridge.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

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

    @property
    def skipped(self) -> int:
        return self.f.skipped
