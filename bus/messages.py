"""Message schemas: every message type, its version, fields (SI units; a unit suffix where not SI) and arrays.

Conventions used by every schema:

* vehicle frame (route points, waypoints): x to the right, y forward, metres, origin at the vehicle;
* world frame (simulation only): x east, y north, metres from the world's geographic origin; yaw counter-clockwise
  from east;
* ``bearing_rad``: compass heading, clockwise from true north, wrapped to (-pi, pi];
* wheel angular speeds: rad/s, positive when the wheel drives the vehicle forward;
* steering in [-1, 1] (positive = right, as the WHILL joystick's x axis), throttle in [0, 1];
* every message carries ``valid`` (next to the header): for a sensor, "this reading is usable"; for a derived
  message, "all its inputs were fresh and valid".

A change that only adds optional fields keeps the version; anything else bumps it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

NUM_CLASSES = 20  # None + the 19 Cityscapes classes

# Wire layout of arrays (bus.codec): each starts at a multiple of this in the payload.
ARRAY_ALIGN = 64
# The largest frame a camera of the system can send: the ZED's 2K mode, 2208 x 1242 (it runs at HD720, 1280 x
# 720). Bounds the free dimensions of camera-sized arrays, and so the payload a consumer accepts on their keys.
CAMERA_MAX_HW = (1242, 2208)
# The monitoring images of a plan (nodes.inference publishes at most 128 x 256; room for larger configs).
MONITOR_MAX_HW = (512, 1024)


@dataclass(frozen=True)
class Field:
    kind: str  # float | int | bool | str | vec | map | list
    required: bool = True
    allow_nan: bool = False  # floats and vecs: NaN/inf rejected unless allowed
    lo: float | None = None
    hi: float | None = None
    shape: tuple[int, ...] | None = None  # vec
    choices: tuple[str, ...] | None = None  # str
    doc: str = ""


@dataclass(frozen=True)
class ArraySpec:
    """One array of a message. On the wire its dtype is exactly ``wire_dtype`` (little-endian; the codec accepts
    no other spelling or byte order) and each dimension is at most its entry of ``bounds``, so a consumer knows
    the most bytes an array may take before it looks at one."""

    dtype: str
    shape: tuple[int | str, ...]  # ints are fixed, strings name a free dimension ("H", "W")
    # Upper bound of every dimension, in the order of ``shape`` (a fixed dimension's bound is itself); the lower
    # bound of a free one is 1 (an empty image is no image).
    max_shape: tuple[int, ...]
    required: bool = True
    max_value: int | None = None
    doc: str = ""
    wire_dtype: np.dtype = field(init=False, repr=False, compare=False)  # set from dtype

    def __post_init__(self) -> None:
        if len(self.max_shape) != len(self.shape) or any(
                isinstance(d, int) and b != d for d, b in zip(self.shape, self.max_shape)):
            raise ValueError(f"max_shape {self.max_shape} does not fit shape {self.shape}")
        wire = np.dtype(self.dtype).newbyteorder("<")
        if wire.hasobject or wire.itemsize == 0 or wire.fields is not None or wire.subdtype is not None:
            raise ValueError(f"dtype {self.dtype!r} cannot travel as raw bytes")
        object.__setattr__(self, "wire_dtype", wire)

    @property
    def max_nbytes(self) -> int:
        return math.prod(self.max_shape) * self.wire_dtype.itemsize


def max_array_bytes(s: "Schema") -> int:
    """The largest raw-array payload a message of schema ``s`` may have: every array at its bounds, aligned."""
    return sum(-(-a.max_nbytes // ARRAY_ALIGN) * ARRAY_ALIGN for a in s.arrays.values())


@dataclass(frozen=True)
class Schema:
    type: str
    version: int
    fields: dict[str, Field]
    arrays: dict[str, ArraySpec] = field(default_factory=dict)
    # A whole-message check (consistency between fields); returns a reason or None.
    check: Callable[[dict[str, Any], dict[str, np.ndarray], bool], str | None] | None = None
    doc: str = ""


def f(kind: str = "float", **kw: Any) -> Field:
    return Field(kind, **kw)


def opt(kind: str = "float", **kw: Any) -> Field:
    return Field(kind, required=False, **kw)


STEER = f(lo=-1.0, hi=1.0)
THROTTLE = f(lo=0.0, hi=1.0)
STAMP = f("int", lo=0)


def _check_rgbd(fields: dict, arrays: dict, valid: bool) -> str | None:
    h, w = fields["height"], fields["width"]
    for name in ("rgb", "depth"):
        if arrays[name].shape[:2] != (h, w):
            return f"array {name!r}: shape {arrays[name].shape[:2]} does not match height x width {h} x {w}"
    return None


def _check_gnss(fields: dict, arrays: dict, valid: bool) -> str | None:
    if valid and not (math.isfinite(fields["lat_deg"]) and math.isfinite(fields["lon_deg"])):
        return "a valid fix needs finite lat_deg and lon_deg"
    if valid and fields["fix_quality"] == 0:
        return "fix_quality 0 (no fix) cannot be valid"
    return None


RTK = ("none", "float", "fixed")

SCHEMAS: tuple[Schema, ...] = (
    Schema("RGBD", 1, {
        "width": f("int", lo=1), "height": f("int", lo=1),
        "fx": f(lo=0.0), "fy": f(lo=0.0), "cx": f(), "cy": f(),
        "baseline_m": opt(lo=0.0),
        "frame_id": f("str"),
        "color_order": f("str", choices=("bgr", "rgb")),
        "depth_unit": f("str", choices=("m",)),
    }, {
        "rgb": ArraySpec("uint8", ("H", "W", 3), (*CAMERA_MAX_HW, 3), doc="colour image, color_order channel order"),
        "depth": ArraySpec("float32", ("H", "W"), CAMERA_MAX_HW,
                           doc="metric depth along the optical axis; ZED codes: NaN = occluded/unknown, "
                               "+inf = beyond range, -inf = closer than the minimum range"),
    }, check=_check_rgbd, doc="one camera frame"),
    Schema("SegLabels", 1, {"camera_seq": f("int", lo=0)}, {
        "labels": ArraySpec("uint8", ("H", "W"), CAMERA_MAX_HW, max_value=NUM_CLASSES - 1,
                            doc="class id per pixel (0 = None, 1.. = Cityscapes order)"),
    }, doc="ground-truth segmentation of the camera frame with the same stamp_ns"),
    Schema("GnssFix", 1, {
        "lat_deg": f(lo=-90.0, hi=90.0, allow_nan=True),
        "lon_deg": f(lo=-180.0, hi=180.0, allow_nan=True),
        "alt_m": f(allow_nan=True),
        "fix_quality": f("int", lo=0, hi=8, doc="NMEA GGA quality: 0 none, 1 single, 2 DGPS, 4 RTK fixed, 5 float"),
        "rtk": f("str", choices=RTK),
        "h_acc_m": f(lo=0.0, allow_nan=True), "v_acc_m": f(lo=0.0, allow_nan=True),
        "num_sv": f("int", lo=0),
        "hdop": opt(lo=0.0),
    }, check=_check_gnss),
    Schema("Imu", 1, {
        "accel_mps2": f("vec", shape=(3,)),
        "gyro_radps": f("vec", shape=(3,)),
        "mag_uT": f("vec", shape=(3,)),
        "temperature_c": opt(),
        "device_yaw_rad": opt(doc="the device's own yaw estimate, where it has one (HWT905)"),
    }, doc="body frame: x forward, y left, z up"),
    Schema("Heading", 1, {
        "bearing_rad": f(lo=-math.pi, hi=math.pi),
        "yaw_rate_radps": f(doc="counter-clockwise positive, as the body-frame gyro z"),
        "std_rad": f(lo=0.0),
        "mag_ok": f("bool", doc="the last magnetometer update was accepted"),
    }),
    Schema("WhillState", 1, {
        "left_radps": f(), "right_radps": f(),
        "applied_steering": STEER, "applied_throttle": THROTTLE,
        "applied_source": f("str", choices=("none", "cmd", "manual")),
        "power_on": f("bool"),
        "error_code": f("int", lo=0),
        "battery_pct": opt(lo=0.0, hi=100.0),
        "speed_mode": opt("int", lo=0),
    }, doc="wheel angular speeds from the encoders and the command the WHILL is applying"),
    Schema("LocalRoute", 1, {
        "route": f("str"),
        "rp1": f("vec", shape=(2,)), "rp2": f("vec", shape=(2,)),
        "index": f("int", lo=0, doc="route-point index of rp1"),
        "count": f("int", lo=1, doc="route points in the route"),
        "progress": f(lo=0.0, hi=1.0, doc="fraction of the route's length driven"),
        "distance_to_go_m": f(lo=0.0),
        "arrived": f("bool"),
        "gnss_stamp_ns": STAMP, "heading_stamp_ns": STAMP,
    }),
    Schema("Prediction", 1, {
        "waypoints": f("vec", shape=(3, 2), doc="vehicle frame, positions 1, 2, 3 s ahead"),
        "mlp_steering": STEER, "mlp_throttle": THROTTLE,
        "pid_steering": STEER, "pid_throttle": THROTTLE,
        "steering": STEER, "throttle": THROTTLE,
        "camera_stamp_ns": STAMP, "route_stamp_ns": STAMP, "whill_stamp_ns": STAMP,
        "compute_ms": f(lo=0.0),
        "model": f("str", doc="checkpoint or config name"),
        "yielding": opt("bool", doc="the yield guard holds the vehicle: throttle is 0 (deepipc.yield_guard)"),
        "yield_reason": opt("str", doc="what the guard yields to, or slows past, and how far ahead; empty if not"),
        "clear_m": opt(lo=0.0, doc="along the plan to the guard's nearest person or vehicle; absent: none in view"),
    }, {
        "seg": ArraySpec("uint8", ("H", "W"), MONITOR_MAX_HW, required=False, max_value=NUM_CLASSES - 1),
        "bev": ArraySpec("uint8", ("H", "W"), MONITOR_MAX_HW, required=False, max_value=NUM_CLASSES - 1),
    }),
    Schema("DriveCommand", 1, {
        "steering": STEER, "throttle": THROTTLE,
        "plan_seq": f("int", lo=-1, doc="seq of the plan this command came from, -1 if none"),
        "plan_stamp_ns": opt("int", lo=0, doc="capture stamp of the camera frame behind the plan"),
    }),
    Schema("EngageRequest", 1, {"engage": f("bool"), "requester": f("str")}),
    Schema("ActuatorState", 1, {
        "engaged": f("bool"), "reason": f("str"),
        "filter_active": f("bool", doc="a clamp or rate limit changed the command"),
        "steering": STEER, "throttle": THROTTLE,
        "plan_age_ms": f(lo=0.0, allow_nan=True),
    }),
    Schema("SimPose", 1, {
        "x_m": f(), "y_m": f(), "yaw_rad": f(), "v_mps": f(), "omega_radps": f(),
        "collision": f("bool"), "off_road": f("bool"),
        "sim_time_ns": f("int", lo=0),
    }),
    Schema("SimReset", 1, {
        "x_m": f(), "y_m": f(), "yaw_rad": f(), "reason": f("str"),
    }, doc="world frame pose to put the simulated vehicle at"),
    Schema("SafetyState", 1, {
        "intervening": f("bool"), "interventions": f("int", lo=0), "intervention_s": f(lo=0.0),
        "reason": f("str"),
    }),
    Schema("NodeStatus", 1, {
        "node": f("str"), "pid": f("int", lo=0), "host": f("str"),
        "state": f("str", choices=("starting", "running", "degraded", "stalled", "stopping")),
        "uptime_s": f(lo=0.0),
        "loop_age_s": f(lo=0.0, doc="time since the main loop last completed a cycle"),
        "inputs": f("map", doc="input name -> {ok, alive, rate_hz, valid, reason}"),
        "counters": f("map", doc="name -> count (published, rejected, skipped, ...)"),
        "note": f("str"),
    }, doc="heartbeat"),
    # v2: a request names declared things only (no command, no extra arguments): DESIGN.md rule 9.
    Schema("LaunchRequest", 2, {
        "op": f("str", choices=("list", "start", "stop")),
        "name": opt("str", doc="stop: the process to stop for good"),
        "device": opt("str", doc="start: the device slot the new process will fill"),
        "variant": opt("str", choices=("mock", "real", "emulate", "replay"),
                       doc="start: one of the variants the process list declares for the device"),
        "recording": opt("str", doc="start, replay: the MCAP file the list's replay template plays"),
    }, doc="a request to the launcher: the process list's names and variants, never a command"),
    Schema("LaunchReply", 2, {
        "ok": f("bool"), "error": f("str", doc="why the request was refused ('' when ok)"),
        "name": opt("str", doc="start: the new process's name"),
        "processes": f("list", doc="[{name, device, variant, state, pid, restarts, keys, standby}]; no command lines"),
    }, doc="the launcher's answer"),
)

_BY_TYPE: dict[tuple[str, int], Schema] = {(s.type, s.version): s for s in SCHEMAS}
_LATEST: dict[str, Schema] = {}
for _s in SCHEMAS:
    if _s.type not in _LATEST or _s.version > _LATEST[_s.type].version:
        _LATEST[_s.type] = _s


def schema(msg_type: str, version: int | None = None) -> Schema:
    if version is None:
        if msg_type not in _LATEST:
            raise KeyError(f"unknown message type {msg_type!r}")
        return _LATEST[msg_type]
    s = _BY_TYPE.get((msg_type, version))
    if s is None:
        if msg_type in _LATEST:
            raise KeyError(f"unsupported version {version} of {msg_type} (known: v{_LATEST[msg_type].version})")
        raise KeyError(f"unknown message type {msg_type!r}")
    return s


def example(msg_type: str, version: int | None = None, height: int = 4, width: int = 6) -> tuple[dict, dict]:
    """A valid (fields, arrays) of a message type, built from its schema: for tests, fuzzing and benches."""
    s = schema(msg_type, version)
    fields: dict[str, Any] = {}
    for name, fl in s.fields.items():
        if fl.kind in ("float", "int"):
            lo = fl.lo if fl.lo is not None else (fl.hi - 1.0 if fl.hi is not None else 0.0)
            hi = fl.hi if fl.hi is not None else lo + 1.0
            v = (lo + hi) / 2
            fields[name] = int(math.ceil(v)) if fl.kind == "int" else float(v)
        elif fl.kind == "bool":
            fields[name] = False
        elif fl.kind == "str":
            fields[name] = fl.choices[0] if fl.choices else "example"
        elif fl.kind == "vec":
            fields[name] = np.zeros(fl.shape).tolist()
        elif fl.kind == "map":
            fields[name] = {}
        elif fl.kind == "list":
            fields[name] = []
    dims = {"H": height, "W": width}
    arrays = {name: np.zeros(tuple(dims.get(d, d) for d in a.shape), dtype=a.dtype)
              for name, a in s.arrays.items()}
    if msg_type == "RGBD":
        fields.update(width=width, height=height)
    if msg_type == "GnssFix":
        fields.update(fix_quality=4, rtk="fixed")
    return fields, arrays
