"""WHILL Model CR / CR2 emulator: the simulated plant (``drivers_mock.whill``) driven by the host's frames on a
pty, and its dataset-1 stream written back, at 38400 baud 8N2.

The emulator is the plant, as the mock WHILL is: it publishes ``sim.pose`` (and takes ``sim.reset``) on the bus,
but its drive commands come only from the wire, and what the bridge publishes as ``whill.state`` comes from the
dataset-1 frames it writes. Host frames (``0xAF LEN payload XOR``) it obeys:

* StartSendingData (dataset 1, interval ms) / StopSendingData: the stream on and off;
* SetPower: on (answered with the 0x52 power-on frame) or off (the chair ignores drive commands);
* SetJoystick (front, side in -100..100) and SetVelocity (0.004 km/h units): applied for ``COMMAND_HOLD_S``
  (200 ms, ``vehicle.whill``) after each arrives, then the chair stops; ``user_control`` 1 hands the chair to its
  own joystick, which nobody touches here: it stops.

Joystick to wheels, as the chair's speed mode does: front 100 is the forward limit ``--fwd-kmh`` (default the
vehicle's speed setting, 4.5 km/h = 1.25 m/s) and side 100 a wheel-speed difference of ``--turn-kmh`` (3.5)
between each wheel and the middle (side + = right: the left wheel faster); the wheels then follow within their
acceleration limits as on the mock. The bridge's ``--fwd-kmh``/``--turn-kmh`` must match for its curvature mapping
to mean what the mock's does.

Dataset 1: motor angles integrated from the plant's wheels (0.001 rad, wrapping at +-pi; the left motor mirrored),
motor speeds (0.004 km/h), the joystick being applied, battery, power, speed mode 4, the time counter of
``--model`` (CR: ms mod 201; CR2: 10 ms units mod 256).

    python -m emulators.whill --link /tmp/whill --route test_01 --model cr2
"""

from __future__ import annotations

import argparse
import math

from bus.core import Inputs, Out
from drivers_mock.whill import MAX_STEP_S, MockWhill, add_args as add_mock_args, build as build_plant
from units import NS
from vehicle.whill import COMMAND_HOLD_S, SPEED_SETTING_MPS
from vehicle.whill_wire import (CMD_JOYSTICK, CMD_POWER, CMD_START, CMD_STOP, CMD_VELOCITY, DATASET1,
                                RESP_POWER_ON, VEL_UNIT_KMH, FrameParser, frame)

from emulators.device import EmulatorCore, add_wire_args, port_from_args
from emulators.faults import FaultSchedule
from emulators.pty_port import PtyPort

COUNTERS = {"cr": (201, 1_000_000), "cr2": (256, 10_000_000)}  # (modulus, ns per count)


def _s8(b: int) -> int:
    return b - 256 if b > 127 else b


def _be16(v: int) -> bytes:
    return (int(v) & 0xFFFF).to_bytes(2, "big")


def encode_dataset1(*, right_angle_rad: float, left_angle_rad: float, right_speed_kmh: float, left_speed_kmh: float,
                    joy_front: int, joy_side: int, battery_pct: float, power_on: bool, counter: int | None,
                    speed_mode: int = 4, error_code: int = 0) -> bytes:
    """A dataset-1 frame (payload id 1, 30 bytes with the time counter, 29 without)."""

    def ang(a: float) -> int:
        return int(round(math.remainder(a, 2 * math.pi) / 0.001))

    def speed(kmh: float) -> int:
        return max(-32768, min(32767, int(round(kmh / VEL_UNIT_KMH))))

    p = bytearray([DATASET1]) + bytes(12)  # accelerometer and gyro: zero on current firmware
    p += bytes([joy_front & 0xFF, joy_side & 0xFF, max(0, min(100, int(battery_pct)))])
    p += _be16(0)  # battery current
    p += _be16(ang(right_angle_rad)) + _be16(ang(left_angle_rad))
    p += _be16(speed(right_speed_kmh)) + _be16(speed(left_speed_kmh))
    p += bytes([1 if power_on else 0, speed_mode & 0xFF, error_code & 0xFF])
    if counter is not None:
        p.append(counter & 0xFF)
    return frame(bytes(p))


class JoystickPlant(MockWhill):
    """The mock plant, its wheels set by the chair's joystick mapping instead of a bus drive command."""

    fwd_mps = SPEED_SETTING_MPS
    turn_mps = 3.5 / 3.6
    drive_cmd: tuple[float, float] | None = None  # (forward m/s, half wheel difference m/s, + = right) or None

    def _command(self, inp: Inputs) -> tuple[float, float, str]:
        c = self.drive_cmd
        if c is None or self.fwd_mps <= 0:
            return 0.0, 0.0, "none"
        throttle = max(0.0, min(1.0, c[0] / self.fwd_mps))
        k = c[0] * self.drive.limits.curvature_max * self.drive.limits.track_m / 2
        return (max(-1.0, min(1.0, c[1] / k)) if k > 0 else 0.0), throttle, "wire"

    def wheel_targets(self, steering: float, throttle: float) -> tuple[float, float]:
        if self.drive_cmd is None:
            return 0.0, 0.0
        v, half = self.drive_cmd
        left, right = v + half, v - half
        top = max(abs(left), abs(right))
        if top > self.fwd_mps:  # the speed mode's limit holds for the faster wheel, as the chair mixes its stick
            left, right = left * self.fwd_mps / top, right * self.fwd_mps / top
        return left, right


class WhillEmulator(EmulatorCore):
    name = "emu_whill"
    inputs = {"reset": "sim.reset"}
    outputs = ("sim.pose",)
    rate_hz = MockWhill.rate_hz
    baud = 38400
    stop_bits = 2
    cycle_bytes = 33  # a dataset-1 frame

    def wire_bytes_per_s(self) -> float:
        return self.cycle_bytes / 0.010  # at the shortest interval a host may ask for (10 ms)

    def __init__(self, plant: JoystickPlant, port: PtyPort, faults: FaultSchedule | None = None, *,
                 model: str = "cr2", hold_s: float = COMMAND_HOLD_S, power_on: bool = False):
        super().__init__(port, faults)
        if model not in COUNTERS:
            raise ValueError(f"--model {model!r}: cr or cr2")
        self.plant = plant
        self.model = model
        self.hold_ns = int(hold_s * NS)
        self.host = FrameParser()  # the host's frames (garbage and bad checksums skipped, counted)
        self.power = power_on
        self.interval_ns: int | None = None  # None: not streaming
        self.next_data_ns = 0
        self.command: tuple[float, float, int, int, int] | None = None  # (v, half, front, side, arrival ns)
        self.angle_l = self.angle_r = 0.0  # motor angles (vehicle convention: + forward)
        self.last_ns: int | None = None
        self.t0_ns: int | None = None

    def _obey(self, p: bytes, now_ns: int) -> bytes:
        kind = p[0]
        self.counters[f"host.{kind:#04x}"] += 1
        if kind == CMD_START and len(p) == 5 and p[1] == DATASET1:
            self.interval_ns = max(10, (p[2] << 8) | p[3]) * 1_000_000
            self.next_data_ns = now_ns
        elif kind == CMD_STOP and len(p) == 1:
            self.interval_ns = None
        elif kind == CMD_POWER and len(p) == 2:
            self.power = bool(p[1])
            if self.power:
                return frame(bytes([RESP_POWER_ON]))
            self.command = None
        elif kind == CMD_JOYSTICK and len(p) == 4:
            if p[1]:  # the chair's own joystick, untouched
                self.command = None
            else:
                front, side = max(-100, min(100, _s8(p[2]))), max(-100, min(100, _s8(p[3])))
                pl = self.plant
                self.command = (front / 100 * pl.fwd_mps, side / 100 * pl.turn_mps, front, side, now_ns)
        elif kind == CMD_VELOCITY and len(p) == 6:
            if p[1]:
                self.command = None
            else:
                front = int.from_bytes(p[2:4], "big", signed=True)
                side = int.from_bytes(p[4:6], "big", signed=True)
                v, half = front * VEL_UNIT_KMH / 3.6, side * VEL_UNIT_KMH / 3.6
                pl = self.plant
                self.command = (v, half, round(100 * v / pl.fwd_mps), round(100 * half / pl.turn_mps), now_ns)
        else:
            self.counters["host.unknown"] += 1
        return b""

    def _obey_all(self, host: bytes, now_ns: int) -> bytes:
        """Obeys every whole frame in ``host``; returns the answers."""
        out = b"".join(self._obey(f.payload, now_ns) for f in self.host.feed(host))
        self.counters["host.bad_frames"] = self.host.bad_checksum + self.host.bad_length
        return out

    def _live(self, now_ns: int) -> bool:
        """A drive command is applied for ``hold_s`` after it arrived, while the power is on."""
        return self.command is not None and self.power and now_ns - self.command[4] <= self.hold_ns

    def emulate(self, inp: Inputs, now_ns: int, host: bytes) -> tuple[bytes, list[Out]]:
        out = self._obey_all(host, now_ns)
        live = self._live(now_ns)
        pl = self.plant
        pl.drive_cmd = self.command[:2] if live else None
        outs = [o for o in pl.step(inp, now_ns) if o.key == "sim.pose"]
        # the plant integrates a late step only this far: the motors turn as far as the plant moved
        dt = 0.0 if self.last_ns is None else min(MAX_STEP_S, max(0.0, (now_ns - self.last_ns) / NS))
        self.last_ns = now_ns
        if self.t0_ns is None:
            self.t0_ns = now_ns
        r = pl.drive.limits.wheel_radius_m
        self.angle_l += pl.drive.left / r * dt
        self.angle_r += pl.drive.right / r * dt
        if self.interval_ns is not None and now_ns >= self.next_data_ns:
            self.next_data_ns += self.interval_ns * ((now_ns - self.next_data_ns) // self.interval_ns + 1)
            modulus, unit_ns = COUNTERS[self.model]
            front, side = (self.command[2], self.command[3]) if live else (0, 0)
            out += encode_dataset1(right_angle_rad=self.angle_r, left_angle_rad=-self.angle_l,
                                   right_speed_kmh=pl.drive.right * 3.6, left_speed_kmh=-pl.drive.left * 3.6,
                                   joy_front=front, joy_side=side, battery_pct=pl.battery, power_on=self.power,
                                   counter=((now_ns - self.t0_ns) // unit_ns) % modulus)
            self.counters["datasets"] += 1
        self.note = (f"power {'on' if self.power else 'off'}, "
                     + (f"streaming every {self.interval_ns // 1_000_000} ms" if self.interval_ns else "not streaming")
                     + f"; {pl.note}")
        return out, outs


def add_args(p: argparse.ArgumentParser) -> None:
    add_mock_args(p)
    add_wire_args(p, baud=WhillEmulator.baud)
    g = p.add_argument_group("WHILL on the wire")
    g.add_argument("--model", choices=tuple(COUNTERS), default="cr2", help="time-counter rule (default cr2)")
    g.add_argument("--fwd-kmh", type=float, default=round(SPEED_SETTING_MPS * 3.6, 3),
                   help="speed mode's forward limit: the speed at joystick front 100, km/h (default 4.5)")
    g.add_argument("--turn-kmh", type=float, default=3.5,
                   help="speed mode's turning limit: each wheel's difference at side 100, km/h (default 3.5)")


def build(args: argparse.Namespace) -> WhillEmulator:
    if not 0 < args.fwd_kmh <= 3.6 * 1.7 or not 0 < args.turn_kmh <= 3.6 * 1.7:
        raise ValueError(f"--fwd-kmh {args.fwd_kmh} / --turn-kmh {args.turn_kmh}: each must be in (0, 6.12] "
                         "(the WHILL's top speed)")
    plant = build_plant(args, JoystickPlant)
    plant.fwd_mps, plant.turn_mps = args.fwd_kmh / 3.6, args.turn_kmh / 3.6
    port, faults = port_from_args(args, "whill", seed=args.run_seed)
    return WhillEmulator(plant, port, faults, model=args.model, hold_s=args.command_hold_s)


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main(WhillEmulator.name, build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
