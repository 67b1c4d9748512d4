"""Witmotion HWT905 emulator: the mock IMU's samples (``drivers_mock.imu.MockImu``) as the device's 0x55 frames on
a pty, 100 Hz at 115200 baud (the factory 9600 baud carries about 21 such cycles a second: refused at start).

Per cycle, in type order, 11 bytes each (``0x55 TYPE 4 x int16 LE SUM``):

* 0x51 acceleration: m/s^2 -> counts of 16 g full scale; the 4th value the temperature (x100 degC);
* 0x52 angular rate: rad/s -> counts of 2000 deg/s full scale;
* 0x53 angle: roll, pitch 0 (the vehicle drives on level ground), yaw the device's own 9-axis yaw: counter-clockwise,
  zero at magnetic north (``yaw_enu - 90 deg + declination``), from the true pose; the 4th value a firmware
  version;
* 0x54 magnetic field: uT -> counts of 0.1 uT (mG, what this family reports).

The device is mounted flat, X forward, Z up: device axes are body axes (the bridge's ``--axes +x,+y,+z``).
Values beyond a full scale saturate, as the device's do.

    python -m emulators.witmotion --link /tmp/imu --route test_01
"""

from __future__ import annotations

import argparse
import math

from bus.core import Inputs, Out
from drivers_mock.imu import MockImu, add_args as add_mock_args, build as build_mock
from drivers_mock.pose import pose_at

from emulators.device import EmulatorCore, add_wire_args, port_from_args
from emulators.faults import FaultSchedule
from emulators.pty_port import PtyPort

G = 9.80665
ACCEL_FULL_MPS2 = 16 * G
GYRO_FULL_RADPS = math.radians(2000.0)
ANGLE_FULL_RAD = math.pi
MAG_UT_PER_COUNT = 0.1
FIRMWARE = 0x3412


def _count(v: float, full: float) -> int:
    return max(-32768, min(32767, int(round(v / full * 32768))))


def frame(kind: int, values: tuple[int, int, int, int]) -> bytes:
    body = bytes([0x55, kind]) + b"".join(int(v).to_bytes(2, "little", signed=True) for v in values)
    return body + bytes([sum(body) & 0xFF])


def encode_cycle(accel_mps2, gyro_radps, mag_uT, yaw_rad: float, temperature_c: float = 25.0) -> bytes:
    """One output cycle of the four frames (device frame = body frame; ``yaw_rad`` the device's own yaw)."""
    t = int(round(temperature_c * 100))
    yaw = math.remainder(yaw_rad, 2 * math.pi)
    return (frame(0x51, (*(_count(a, ACCEL_FULL_MPS2) for a in accel_mps2), t))
            + frame(0x52, (*(_count(w, GYRO_FULL_RADPS) for w in gyro_radps), 0))
            + frame(0x53, (0, 0, _count(yaw, ANGLE_FULL_RAD), FIRMWARE))
            + frame(0x54, (*(max(-32768, min(32767, int(round(m / MAG_UT_PER_COUNT)))) for m in mag_uT), t)))


class WitmotionEmulator(EmulatorCore):
    name = "emu_imu"
    inputs = MockImu.inputs
    outputs = ()
    rate_hz = MockImu.rate_hz
    baud = 115200
    cycle_bytes = 44

    def __init__(self, mock: MockImu, port: PtyPort, faults: FaultSchedule | None = None):
        super().__init__(port, faults)
        self.mock = mock
        self.declination = math.radians(mock.field.declination_deg)

    def emulate(self, inp: Inputs, now_ns: int, host: bytes) -> tuple[bytes, list[Out]]:
        if host:  # the host may send configuration commands (0xFF 0xAA ...); this device keeps its settings
            self.counters["host_bytes_ignored"] += len(host)
        out = b""
        for o in self.mock.step(inp, now_ns):
            if o.key != "imu.raw":
                continue  # the heading is the bridge's to compute, from these very samples
            p = pose_at(inp.latest["pose"], inp.wall_ns)
            f = o.fields
            out += encode_cycle(f["accel_mps2"], f["gyro_radps"], f["mag_uT"], p.yaw - math.pi / 2 + self.declination,
                                f.get("temperature_c", 25.0))
            self.counters["cycles"] += 1
        self.note = self.mock.note
        return out, []


def add_args(p: argparse.ArgumentParser) -> None:
    add_mock_args(p)
    add_wire_args(p, baud=WitmotionEmulator.baud)


def build(args: argparse.Namespace) -> WitmotionEmulator:
    mock = build_mock(args)
    port, faults = port_from_args(args, "imu", seed=args.run_seed)
    return WitmotionEmulator(mock, port, faults)


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main(WitmotionEmulator.name, build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
