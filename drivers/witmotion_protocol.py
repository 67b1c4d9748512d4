"""The Witmotion HWT905 output protocol ("WIT standard protocol"), as pure classes over bytes.

Every output frame is 11 bytes: ``0x55, TYPE, 4 x int16 little-endian, SUM`` where SUM is the low byte of the sum
of the 10 bytes before it. Types used here (the device may send others: 0x50 time, 0x59 quaternion, ...):

    0x51 acceleration     ax ay az  /32768*16 g          4th value: temperature /100 degC
    0x52 angular rate     wx wy wz  /32768*2000 deg/s    4th value: voltage or 0 (firmware dependent)
    0x53 angle            roll pitch yaw /32768*180 deg  4th value: firmware version
    0x54 magnetic field   hx hy hz  raw counts (mG on this family, i.e. 0.1 uT; ``--mag-scale-uT``)

The device sends one frame of each enabled type per output cycle, in type order. ``FrameParser`` finds frames in a
byte stream and survives garbage, partial frames and bad sums (each counted): it scans for 0x55, checks the type
and the sum, and after any loss of sync accepts a candidate frame only when the byte after it starts the next frame
(so a 0x55 inside a frame's data cannot fake a frame start). ``SampleAssembler`` groups the frames of one cycle
into one ``Sample``. ``AxisMap`` turns device axes into the body frame (x forward, y left, z up).

The PyPI ``witmotion`` package is not used: it loses frames on resynchronisation (REFERENCE.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from sensing.angles import wrap_pi  # into (-pi, pi]

HEADER = 0x55
FRAME_LEN = 11
ACCEL, GYRO, ANGLE, MAG = 0x51, 0x52, 0x53, 0x54
KNOWN_TYPES = frozenset(range(0x50, 0x60))  # the protocol's output types 0x50-0x5F
G = 9.80665
ACCEL_FULL_G = 16.0
GYRO_FULL_DPS = 2000.0
ANGLE_FULL_DEG = 180.0
BAUDS = (9600, 115200)


def frame_sum(body: bytes) -> int:
    return sum(body) & 0xFF


def make_frame(kind: int, values: tuple[int, int, int, int]) -> bytes:
    body = bytes([HEADER, kind]) + b"".join(int(v).to_bytes(2, "little", signed=True) for v in values)
    return body + bytes([frame_sum(body)])


@dataclass(frozen=True)
class Frame:
    kind: int
    values: tuple[int, int, int, int]


class FrameParser:
    def __init__(self) -> None:
        self.buf = bytearray()
        self.locked = False  # the previous frame ended exactly where this one starts
        self.frames = 0
        self.bad_checksum = 0
        self.bad_type = 0
        self.skipped = 0
        self.resyncs = 0

    def feed(self, data: bytes) -> Iterator[Frame]:
        buf = self.buf
        buf += data
        while True:
            i = buf.find(HEADER)
            if i < 0:
                self._lose(len(buf))
                buf.clear()
                return
            if i:
                self._lose(i)
                del buf[:i]
            need = FRAME_LEN if self.locked else FRAME_LEN + 1
            if len(buf) < FRAME_LEN:
                return
            if buf[1] not in KNOWN_TYPES:
                self.bad_type += 1
                self._lose(1)
                del buf[:1]
                continue
            if frame_sum(buf[:FRAME_LEN - 1]) != buf[FRAME_LEN - 1]:
                self.bad_checksum += 1
                self._lose(1)
                del buf[:1]
                continue
            if not self.locked:
                if len(buf) < need:
                    return  # wait for the next byte: it must start the next frame
                if buf[FRAME_LEN] != HEADER:
                    self._lose(1)
                    del buf[:1]
                    continue
            raw = bytes(buf[:FRAME_LEN])
            del buf[:FRAME_LEN]
            self.locked = True
            self.frames += 1
            yield Frame(raw[1], tuple(int.from_bytes(raw[2 + 2 * k:4 + 2 * k], "little", signed=True)
                                      for k in range(4)))

    def _lose(self, n: int) -> None:
        if n <= 0:
            return
        if self.locked:
            self.resyncs += 1
        self.locked = False
        self.skipped += n

    def counters(self) -> dict[str, int]:
        return {"frames": self.frames, "bad_checksum": self.bad_checksum, "bad_type": self.bad_type,
                "skipped_bytes": self.skipped, "resyncs": self.resyncs}


def count_valid_frames(data: bytes) -> int:
    """Checksum-valid frames in ``data`` (for baud probing)."""
    p = FrameParser()
    return sum(1 for _ in p.feed(data))


def probe(data: bytes) -> bool:
    """A baud rate is right when its bytes hold at least 3 valid frames."""
    return count_valid_frames(data) >= 3


@dataclass(frozen=True)
class Sample:
    """One output cycle in device units converted to SI, still in the *device* frame."""

    accel_mps2: tuple[float, float, float]
    gyro_radps: tuple[float, float, float]
    mag_uT: tuple[float, float, float] | None
    angles_rad: tuple[float, float, float] | None  # roll, pitch, yaw
    temperature_c: float | None
    kinds: tuple[int, ...]


class SampleAssembler:
    """Groups frames into samples. A cycle ends when its last type arrives (learned from the first repeat of a
    type) or when a type repeats; a sample needs acceleration and angular rate."""

    def __init__(self, mag_scale_uT: float = 0.1):
        self.mag_scale = mag_scale_uT
        self.cur: dict[int, tuple[int, int, int, int]] = {}
        self.order: list[int] = []
        self.last_kind: int | None = None
        self.incomplete = 0
        self.mag_carried = 0
        self._last_mag: tuple[float, float, float] | None = None

    def add(self, fr: Frame) -> Sample | None:
        out = None
        if fr.kind in self.cur:
            if self.last_kind is None and self.order:
                self.last_kind = self.order[-1]
            out = self._emit()
        self.cur[fr.kind] = fr.values
        self.order.append(fr.kind)
        if self.last_kind is not None and fr.kind == self.last_kind:
            done = self._emit()
            out = out or done
        return out

    def _emit(self) -> Sample | None:
        cur, order = self.cur, self.order
        self.cur, self.order = {}, []
        if ACCEL not in cur or GYRO not in cur:
            if cur:
                self.incomplete += 1
            return None
        a, w = cur[ACCEL], cur[GYRO]
        acc = tuple(v / 32768.0 * ACCEL_FULL_G * G for v in a[:3])
        gyr = tuple(math.radians(v / 32768.0 * GYRO_FULL_DPS) for v in w[:3])
        if MAG in cur:
            mag = self._last_mag = tuple(v * self.mag_scale for v in cur[MAG][:3])
        else:
            mag = self._last_mag  # a lost magnetometer frame: the previous cycle's field (counted)
            if mag is not None:
                self.mag_carried += 1
        ang = tuple(math.radians(v / 32768.0 * ANGLE_FULL_DEG) for v in cur[ANGLE][:3]) if ANGLE in cur else None
        return Sample(acc, gyr, mag, ang, a[3] / 100.0, tuple(order))


_AXES = {"x": 0, "y": 1, "z": 2}


class AxisMap:
    """Body axes (x forward, y left, z up) as signed device axes, e.g. ``"+x,+y,+z"`` (the device's X arrow points
    forward and its Z up: identity) or ``"+y,-x,+z"`` (its Y arrow forward, X to the right). Must be a rotation."""

    def __init__(self, spec: str = "+x,+y,+z"):
        parts = [p.strip().lower() for p in spec.split(",")]
        if len(parts) != 3 or any(len(p) != 2 or p[0] not in "+-" or p[1] not in _AXES for p in parts):
            raise ValueError(f"--axes {spec!r}: expected three signed device axes such as +x,+y,+z")
        m = np.zeros((3, 3))
        for row, p in enumerate(parts):
            m[row, _AXES[p[1]]] = 1.0 if p[0] == "+" else -1.0
        if sorted(_AXES[p[1]] for p in parts) != [0, 1, 2] or round(np.linalg.det(m)) != 1:
            raise ValueError(f"--axes {spec!r}: not a rotation (each device axis once, right-handed)")
        self.spec = spec
        self.m = m

    def vec(self, v) -> list[float]:
        return (self.m @ np.asarray(v, dtype=float)).tolist()

    def yaw(self, device_yaw_rad: float) -> float | None:
        """The body's yaw (counter-clockwise about body z) from the device's, when the device is mounted level
        (body z = +-device z); None otherwise."""
        m = self.m
        if abs(m[2, 2]) != 1.0:
            return None
        if m[2, 2] > 0:
            off = math.atan2(m[0, 1], m[0, 0])
            return wrap_pi(device_yaw_rad + off)
        off = math.atan2(-m[0, 1], m[0, 0])
        return wrap_pi(device_yaw_rad + off)
