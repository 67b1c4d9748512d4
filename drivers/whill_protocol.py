"""The WHILL Model CR / CR2 serial protocol, as pure functions and classes over bytes.

Link: RS-232C, 38400 baud, 8 data bits, no parity, **2 stop bits** (8N2). Every frame, both directions:

    0xAF  LEN  payload[LEN-1]  CS        LEN counts the payload and the checksum; CS = XOR of every byte before it

Host -> WHILL (payload[0] is the command id):

    0x00 StartSendingData   [0x00, dataset, interval_ms hi, interval_ms lo, speed_mode]
    0x01 StopSendingData    [0x01]
    0x02 SetPower           [0x02, 0 off | 1 on]
    0x03 SetJoystick        [0x03, user_control (0 = host drives, 1 = WHILL's own joystick), front s8, side s8]
                             front, side in [-100, 100]; front + = forward, side + = right
    0x08 SetVelocity        [0x08, user_control, front s16 BE, side s16 BE]   front [-500, 1500], side [-750, 750]
                             in units of 0.004 km/h (CR2 firmware; ignored by older CR firmware)

A drive command lasts 200 ms on the WHILL: the host must repeat it at >= 10 Hz.

WHILL -> host: dataset 1 (``payload[0] == 0x01``, LEN 31; LEN 30 on old firmware without the time counter):

    [1..12]  accelerometer/gyro (deprecated, zero on current firmware)
    [13] joystick front s8   [14] joystick side s8   [15] battery level %   [16..17] battery current s16 BE (2 mA)
    [18..19] right motor angle s16 BE (0.001 rad, wraps in [-pi, pi])   [20..21] left motor angle
    [22..23] right motor speed s16 BE (0.004 km/h)                      [24..25] left motor speed
    [26] power status (0 off, 1 on)   [27] speed mode indicator   [28] error code   [29] time counter

The time counter counts **ms from 0 to 200** on the Model CR but **10 ms units from 0 to 255** on the CR2. The
protocol recommends wheel speeds from motor angle differences over the counter's interval; the speed fields are
coarse (0.004 km/h steps, smoothed). Sign: driving forward turns the right motor angle up and the left one down
(the left motor is mirrored; WHILL's own ROS odometry negates the left wheel), so ``WheelSpeeds`` negates the left.

The official PyPI SDK ``whill`` (``whill.ComWHILL``, MIT) is right about the frame layout, the command payloads and
the dataset-1 field offsets, and ``SdkCodec`` uses it for exactly those. It is wrong, and this module does not
follow it, where it:

* opens the port with pyserial's default of 1 stop bit (the specification says 2): ``drivers.link`` opens 8N2;
* computes the counter interval with the CR rule only (``calc_time_diff``: modulo 201 ms), wrong on a CR2:
  ``WheelSpeeds`` takes the model (CR: modulo 201 x 1 ms; CR2: modulo 256 x 10 ms) and resolves whole wraps of
  the counter with the host's arrival times;
* clears ``power_status`` and ``error_code`` at every ``refresh()``, so between two frames they read "off" and
  "no error": we decode each frame into its own immutable ``Dataset1`` and never call ``refresh``;
* writes commands without a lock (its ``hold_joy`` thread and the caller can interleave bytes of two frames): the
  bridge has a single writer behind ``drivers.link.SerialLink``'s lock;
* cannot send StopSendingData (``stop_data_stream()`` raises ``KeyError``: 0x01 is missing from its length
  table in 1.5.0): that one frame is built here;
* reads with blocking ``read()`` calls and without resynchronisation: ``FrameParser`` scans for 0xAF, checks LEN
  and the checksum and drops one byte to resynchronise on a bad frame, counting it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from units import NS
from vehicle.whill import CURVATURE_MAX, TRACK_WIDTH_M
# The framing and the ids are shared with the emulator; imported here, so the bridge's users find them as before.
from vehicle.whill_wire import (BAUD, CMD_JOYSTICK, CMD_POWER, CMD_SPEED_PROFILE, CMD_START, CMD_STOP,  # noqa: F401
                                CMD_VELOCITY, COMMAND_LENGTH, DATASET0, DATASET1, DATASET1_LEN, DATASET1_LEN_OLD,
                                MAX_LEN, RESP_POWER_ON, SOF, VEL_UNIT_KMH, Frame, FrameParser, checksum, frame)

JOY_MAX = 100
VEL_FRONT_MIN, VEL_FRONT_MAX = -500, 1500
VEL_SIDE_MAX = 750


def _s8(v: int) -> int:
    return int(v) & 0xFF


def _s16(v: int) -> bytes:
    return (int(v) & 0xFFFF).to_bytes(2, "big")


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


# ---------------------------------------------------------------------------------------------------------------
# host -> WHILL


class OwnCodec:
    """Command frames built here (byte-identical to the SDK's; tested)."""

    name = "own"

    def start_data(self, dataset: int, interval_ms: int, speed_mode: int = 0) -> bytes:
        if not 10 <= interval_ms <= 0xFFFF:
            raise ValueError(f"data interval {interval_ms} ms out of range 10-65535")
        return frame(bytes([CMD_START, dataset, interval_ms >> 8 & 0xFF, interval_ms & 0xFF, speed_mode]))

    def stop_data(self) -> bytes:
        return frame(bytes([CMD_STOP]))

    def power(self, on: bool) -> bytes:
        return frame(bytes([CMD_POWER, 1 if on else 0]))

    def joystick(self, front: int, side: int, user_control: bool = False) -> bytes:
        return frame(bytes([CMD_JOYSTICK, 1 if user_control else 0, _s8(front), _s8(side)]))

    def velocity(self, front: int, side: int, user_control: bool = False) -> bytes:
        return frame(bytes([CMD_VELOCITY, 1 if user_control else 0]) + _s16(front) + _s16(side))

    def decode(self, payload: bytes) -> "Dataset1":
        return decode_dataset1(payload)


class _Sink:
    """Stands in for the SDK's serial port: keeps what it writes."""

    in_waiting = 0

    def __init__(self) -> None:
        self.buf = bytearray()

    def write(self, b: bytes) -> int:
        self.buf += b
        return len(b)

    def take(self) -> bytes:
        out, self.buf = bytes(self.buf), bytearray()
        return out


class SdkCodec:
    """Command frames built by the official SDK (``whill.ComWHILL``), captured instead of written: the SDK's
    frame building is right; its port handling is not (see the module docstring), so it never sees the port."""

    name = "sdk"

    def __init__(self) -> None:
        from whill import ComWHILL  # the PyPI package `whill`

        # port=None: pyserial builds an unopened port object; it is replaced by a sink at once.
        self.sdk = ComWHILL(port=None)
        self._sink = _Sink()
        self.sdk.com = self._sink

    def start_data(self, dataset: int, interval_ms: int, speed_mode: int = 0) -> bytes:
        if not 10 <= interval_ms <= 0xFFFF:
            raise ValueError(f"data interval {interval_ms} ms out of range 10-65535")
        self.sdk.start_data_stream(interval_ms, dataset, speed_mode)
        return self._sink.take()

    def stop_data(self) -> bytes:
        # The SDK's stop_data_stream() raises KeyError: STOP is missing from its command-length table (1.5.0).
        return OwnCodec().stop_data()

    def power(self, on: bool) -> bytes:
        # Not send_power_on(): it sleeps 200 ms and sends twice; the core schedules the repeat itself.
        self.sdk.send_command([self.sdk.CommandID.SET_POWER, 1 if on else 0])
        return self._sink.take()

    def joystick(self, front: int, side: int, user_control: bool = False) -> bytes:
        if user_control:
            self.sdk.release_joystick()
        else:
            self.sdk.send_joystick(front=int(front), side=int(side))
        return self._sink.take()

    def velocity(self, front: int, side: int, user_control: bool = False) -> bytes:
        if user_control:
            return OwnCodec().velocity(front, side, True)
        self.sdk.send_velocity(front=int(front), side=int(side))
        return self._sink.take()

    def decode(self, payload: bytes) -> "Dataset1":
        return decode_dataset1_sdk(payload, self.sdk)


def make_codec(which: str = "auto"):
    """'sdk' (the official SDK; fails if it is not installed), 'own', or 'auto' (the SDK when installed)."""
    if which not in ("auto", "sdk", "own"):
        raise ValueError(f"unknown WHILL codec {which!r} (auto, sdk, own)")
    if which == "own":
        return OwnCodec()
    try:
        return SdkCodec()
    except ImportError:
        if which == "sdk":
            raise ValueError("--codec sdk: the WHILL SDK is not installed (pip install whill==1.5.0)") from None
        return OwnCodec()


# ---------------------------------------------------------------------------------------------------------------
# command mapping


@dataclass(frozen=True)
class DriveMapping:
    """steering in [-1, 1] (+ right) and throttle in [0, 1] -> the WHILL's command values, meaning what a drive
    command means to the vehicle (``vehicle.whill``, which the mock WHILL drives too): throttle sets the forward
    speed, steering the *curvature* of the path (full steering = ``curvature_max``), so throttle 0 stands still
    whatever the steering.

    joystick (``mode``): front = round(100 * throttle). The WHILL treats a host joystick like its own stick: front
    100 is the forward limit of the active speed mode (mode 4, the serial mode, unless set otherwise), so throttle 1
    = full forward speed of the chosen speed mode. With ``steering="curvature"`` (default) side is the wheel-speed
    difference the mock would use, as a fraction of the speed mode's turning limit:

        side = round(100 * clamp(steering * throttle * curvature_max * track/2 * fwd_kmh / turn_kmh, -1, 1))

    (``fwd_kmh``, ``turn_kmh``: the speed mode's forward and turning limits, the chair's speed profile; the WHILL
    mixes front and side like its own stick, so this is as exact as that mixing is linear: check on the chair
    with the wheels off the ground, ``whill.state`` shows the speeds). ``steering="joystick"``: side = round(100 *
    steering), the chair's own stick (turns on the spot at throttle 0; not what the mock does).

    velocity (``mode``, SetVelocity, CR2 firmware; units 0.004 km/h): front = throttle * fwd_kmh, side = the same
    wheel-speed difference in km/h (curvature) or steering * turn_kmh (joystick).
    """

    mode: str = "joystick"  # joystick | velocity
    steering: str = "curvature"  # curvature | joystick
    fwd_kmh: float = 6.0  # forward speed at front 100 / at throttle 1 (the speed mode's limit)
    turn_kmh: float = 3.5  # wheel turning speed at side 100 (the speed mode's turning limit)
    curvature_max: float = CURVATURE_MAX  # 1/m at |steering| = 1
    track_m: float = TRACK_WIDTH_M

    def __post_init__(self) -> None:
        if self.mode not in ("joystick", "velocity"):
            raise ValueError(f"command mode {self.mode!r}: joystick or velocity")
        if self.steering not in ("curvature", "joystick"):
            raise ValueError(f"steering mapping {self.steering!r}: curvature or joystick")
        if self.fwd_kmh <= 0 or self.turn_kmh <= 0:
            raise ValueError("--fwd-kmh and --turn-kmh must be > 0")

    def values(self, steering: float, throttle: float) -> tuple[int, int]:
        st = _clamp(float(steering), -1.0, 1.0) if math.isfinite(steering) else 0.0
        th = _clamp(float(throttle), 0.0, 1.0) if math.isfinite(throttle) else 0.0
        diff_kmh = st * th * self.curvature_max * self.track_m / 2 * self.fwd_kmh  # outer wheel faster by this
        if self.mode == "joystick":
            if self.steering == "curvature":
                side = _clamp(diff_kmh / self.turn_kmh, -1.0, 1.0)
            else:
                side = st
            return int(round(JOY_MAX * th)), int(round(JOY_MAX * side))
        side_kmh = diff_kmh if self.steering == "curvature" else st * self.turn_kmh
        front = int(round(_clamp(th * self.fwd_kmh / VEL_UNIT_KMH, 0, VEL_FRONT_MAX)))
        side = int(round(_clamp(side_kmh / VEL_UNIT_KMH, -VEL_SIDE_MAX, VEL_SIDE_MAX)))
        return front, side

    def encode(self, codec, steering: float, throttle: float) -> bytes:
        front, side = self.values(steering, throttle)
        return codec.joystick(front, side) if self.mode == "joystick" else codec.velocity(front, side)


# ---------------------------------------------------------------------------------------------------------------
# WHILL -> host


def _i16(b: bytes, i: int) -> int:
    return int.from_bytes(b[i:i + 2], "big", signed=True)


def _i8(v: int) -> int:
    return v - 256 if v > 127 else v


@dataclass(frozen=True)
class Dataset1:
    joy_front: int
    joy_side: int
    battery_pct: int
    battery_current_ma: float
    right_angle_rad: float
    left_angle_rad: float
    right_speed_kmh: float
    left_speed_kmh: float
    power_on: bool
    speed_mode: int
    error_code: int
    counter: int | None  # None on firmware without the time counter


def decode_dataset1(payload: bytes) -> Dataset1:
    """Dataset 1 (payload[0] == 1, 29 or 30 bytes) into its fields; raises ValueError on a wrong payload."""
    if len(payload) not in (DATASET1_LEN - 1, DATASET1_LEN_OLD - 1) or payload[0] != DATASET1:
        raise ValueError(f"not a dataset-1 payload (id {payload[0]:#04x}, {len(payload)} bytes)")
    p = payload
    return Dataset1(
        joy_front=_i8(p[13]), joy_side=_i8(p[14]), battery_pct=p[15], battery_current_ma=_i16(p, 16) * 2.0,
        right_angle_rad=_i16(p, 18) * 0.001, left_angle_rad=_i16(p, 20) * 0.001,
        right_speed_kmh=_i16(p, 22) * 0.004, left_speed_kmh=_i16(p, 24) * 0.004,
        power_on=p[26] != 0, speed_mode=p[27], error_code=p[28],
        counter=p[29] if len(p) == DATASET1_LEN - 1 else None)


def decode_dataset1_sdk(payload: bytes, sdk=None) -> Dataset1:
    """The same, decoded by the SDK's own dataset-1 parser (field offsets and scales); the counter is taken raw,
    not through its CR-only interval rule, and power/error are read right after this one frame."""
    from whill import whill_packet as wp

    if len(payload) not in (DATASET1_LEN - 1, DATASET1_LEN_OLD - 1) or payload[0] != DATASET1:
        raise ValueError(f"not a dataset-1 payload (id {payload[0]:#04x}, {len(payload)} bytes)")
    if sdk is None:
        from whill import ComWHILL

        sdk = ComWHILL(port=None)
    p = bytes(payload) if len(payload) == DATASET1_LEN - 1 else bytes(payload) + b"\x00"
    wp.dispatch_payload(sdk, p)
    return Dataset1(
        joy_front=sdk.joy["front"], joy_side=sdk.joy["side"], battery_pct=sdk.battery["level"],
        battery_current_ma=sdk.battery["current"], right_angle_rad=sdk.right_motor["angle"],
        left_angle_rad=sdk.left_motor["angle"], right_speed_kmh=sdk.right_motor["speed"],
        left_speed_kmh=sdk.left_motor["speed"], power_on=sdk.power_status != 0,
        speed_mode=sdk.speed_mode_indicator, error_code=sdk.error_code,
        counter=p[29] if len(payload) == DATASET1_LEN - 1 else None)


def encode_dataset1(*, right_angle_rad: float = 0.0, left_angle_rad: float = 0.0, right_speed_kmh: float = 0.0,
                    left_speed_kmh: float = 0.0, joy_front: int = 0, joy_side: int = 0, battery_pct: int = 80,
                    battery_current_ma: float = 0.0, power_on: bool = True, speed_mode: int = 4,
                    error_code: int = 0, counter: int | None = 0) -> bytes:
    """A dataset-1 frame as a WHILL sends it (for fakes and tests). Angles are wrapped into [-pi, pi]."""

    def ang(a: float) -> int:
        a = math.remainder(a, 2 * math.pi)
        return int(round(a / 0.001))

    p = bytearray([DATASET1]) + bytes(12)
    p += bytes([_s8(joy_front), _s8(joy_side), battery_pct & 0xFF])
    p += _s16(round(battery_current_ma / 2.0))
    p += _s16(ang(right_angle_rad)) + _s16(ang(left_angle_rad))
    p += _s16(round(right_speed_kmh / 0.004)) + _s16(round(left_speed_kmh / 0.004))
    p += bytes([1 if power_on else 0, speed_mode & 0xFF, error_code & 0xFF])
    if counter is not None:
        p.append(counter & 0xFF)
    return frame(bytes(p))


# ---------------------------------------------------------------------------------------------------------------
# wheel speeds from motor angles


@dataclass(frozen=True)
class CounterRule:
    modulus: int  # distinct counter values
    unit_s: float  # seconds per count


COUNTERS = {"cr": CounterRule(201, 0.001), "cr2": CounterRule(256, 0.010)}


def wrap_pi(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


class WheelSpeeds:
    """Wheel angular speeds (rad/s, + = drives the vehicle forward) from successive dataset-1 frames.

    dt comes from the WHILL's time counter with the model's rule (CR: ms mod 201; CR2: 10 ms mod 256). The counter
    alone cannot tell 1 from 1 + modulus counts, so the host's arrival-time difference picks the number of whole
    wraps (it only has to be right to within half a wrap: 100 ms on a CR, 1.28 s on a CR2). Frames without a counter
    (old firmware) use the host's dt, or the stream interval if that is unavailable. A counter that did not move
    means the motor controller is idle (brakes on): speeds 0. After a gap of more than ``max_gap_s`` between
    frames (the chair was silent) the next frame starts afresh: an average over the gap is not a wheel speed.
    """

    def __init__(self, model: str = "cr2", interval_s: float = 0.05, max_gap_s: float = 0.5):
        if model not in COUNTERS:
            raise ValueError(f"unknown WHILL model {model!r} (cr, cr2)")
        self.rule = COUNTERS[model]
        self.model = model
        self.interval_s = interval_s
        self.max_gap_ns = int(max_gap_s * NS)
        self._prev: tuple[float, float, int | None, int] | None = None
        self.last_dt_s: float | None = None

    def reset(self) -> None:
        self._prev = None

    def dt(self, prev_counter: int | None, counter: int | None, host_dt_s: float) -> float:
        if counter is None or prev_counter is None:
            return host_dt_s if host_dt_s > 0 else self.interval_s
        r = self.rule
        base = (counter - prev_counter) % r.modulus
        wrap_s = r.modulus * r.unit_s
        k = max(0, round((host_dt_s - base * r.unit_s) / wrap_s)) if host_dt_s > 0 else 0
        return (base + k * r.modulus) * r.unit_s

    def update(self, d: Dataset1, host_ns: int) -> tuple[float, float] | None:
        """(left, right) rad/s, or None for the first frame after a reset."""
        prev, self._prev = self._prev, (d.left_angle_rad, d.right_angle_rad, d.counter, host_ns)
        if prev is None or host_ns - prev[3] > self.max_gap_ns:
            return None
        pl, pr, pc, pt = prev
        dt = self.dt(pc, d.counter, (host_ns - pt) / NS)
        self.last_dt_s = dt
        if dt <= 0:
            return 0.0, 0.0
        left = -wrap_pi(d.left_angle_rad - pl) / dt
        right = wrap_pi(d.right_angle_rad - pr) / dt
        return left, right
