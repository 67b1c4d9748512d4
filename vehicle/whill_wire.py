"""The WHILL Model CR / CR2 serial framing, the same in both directions: what the real bridge
(``drivers.whill_protocol``) and the device emulator (``emulators.whill``) both speak, so it is written once.

    0xAF  LEN  payload[LEN-1]  CS        LEN counts the payload and the checksum; CS = XOR of every byte before it

The host's command ids and the dataset numbers are here too: the bridge writes the commands and reads the datasets,
the emulator reads the commands and writes the datasets. Pure functions on bytes, standard library only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

SOF = 0xAF
BAUD = 38400  # RS-232C, 8 data bits, no parity, 2 stop bits (8N2)

CMD_START = 0x00
CMD_STOP = 0x01
CMD_POWER = 0x02
CMD_JOYSTICK = 0x03
CMD_SPEED_PROFILE = 0x04
CMD_VELOCITY = 0x08
RESP_POWER_ON = 0x52

DATASET0 = 0x00
DATASET1 = 0x01
DATASET1_LEN = 31  # LEN byte of a dataset-1 frame with the time counter
DATASET1_LEN_OLD = 30  # without it (early CR firmware)

VEL_UNIT_KMH = 0.004  # SetVelocity's and dataset 1's speed unit

# Payload length of each host command (command byte included), as the specification and the SDK list them.
COMMAND_LENGTH = {CMD_START: 5, CMD_STOP: 1, CMD_POWER: 2, CMD_JOYSTICK: 4, CMD_SPEED_PROFILE: 11,
                  0x05: 2, 0x06: 3, CMD_VELOCITY: 6}
MAX_LEN = 40  # no frame of either direction is longer; a larger LEN byte is garbage


def checksum(data: bytes) -> int:
    """XOR of every byte (0 over a whole frame, its checksum included)."""
    c = 0
    for b in data:
        c ^= b
    return c


def frame(payload: bytes) -> bytes:
    """0xAF, LEN, payload, XOR checksum."""
    body = bytes([SOF, len(payload) + 1]) + bytes(payload)
    return body + bytes([checksum(body)])


@dataclass(frozen=True)
class Frame:
    payload: bytes  # LEN-1 bytes, payload[0] = command id or dataset number

    @property
    def kind(self) -> int:
        return self.payload[0]


class FrameParser:
    """Turns a byte stream into checksum-valid frames, resynchronising on garbage. Pure: feed bytes, get frames.

    Counters: ``frames`` (good), ``bad_checksum``, ``bad_length`` (a LEN byte no frame has), ``skipped`` (bytes
    dropped while looking for a frame start)."""

    def __init__(self, max_len: int = MAX_LEN):
        self.buf = bytearray()
        self.max_len = max_len
        self.frames = 0
        self.bad_checksum = 0
        self.bad_length = 0
        self.skipped = 0

    def feed(self, data: bytes) -> Iterator[Frame]:
        buf = self.buf
        buf += data
        while True:
            i = buf.find(SOF)
            if i < 0:
                self.skipped += len(buf)
                buf.clear()
                return
            if i:
                self.skipped += i
                del buf[:i]
            if len(buf) < 2:
                return
            n = buf[1]
            if n < 2 or n > self.max_len:
                self.bad_length += 1
                self.skipped += 1
                del buf[:1]
                continue
            if len(buf) < n + 2:
                return
            raw = bytes(buf[:n + 2])
            if checksum(raw) != 0:
                self.bad_checksum += 1
                self.skipped += 1
                del buf[:1]
                continue
            del buf[:n + 2]
            self.frames += 1
            yield Frame(raw[2:-1])

    def counters(self) -> dict[str, int]:
        return {"frames": self.frames, "bad_checksum": self.bad_checksum, "bad_length": self.bad_length,
                "skipped_bytes": self.skipped}
