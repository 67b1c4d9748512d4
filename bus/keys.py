"""The key table: the one place where Zenoh keys are spelled.

Every key of the system is listed here with its message type and version, nominal rate, staleness budget,
whether the recorder takes it by default, and its QoS. Shells, freshness trackers, the recorder, the inspector
and the tests all read this table; no other module writes a key string by hand.

Keys are versioned and scoped by vehicle:  ``<prefix>/<vehicle>/<suffix>`` with the default prefix ``ipc/v1``,
e.g. ``ipc/v1/whill0/sensor/camera/rgbd``. A fleet is many vehicles on one Zenoh network. Replay publishes under
another prefix (``replay/ipc/v1/...``) unless asked to stand in for a device.

This module imports nothing from Zenoh so that pure cores and tools can read it; ``bus.session`` maps the QoS
names below to Zenoh's enums.

Size limits: the bus is untrusted, so every key bounds what a consumer accepts before it decodes anything. The
msgpack part of a message (the payload of a message without arrays, the attachment of one with arrays) is at most
``max_meta_bytes``; the raw-array payload is at most ``max_array_bytes``, derived from the schema's array bounds
(``bus.messages.ArraySpec.max_shape``: for the camera, the ZED's largest frame).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from functools import cached_property

from bus import messages as M
from vehicle.whill import COMMAND_HOLD_S

PREFIX = "ipc/v1"
DEFAULT_VEHICLE = "whill0"
VEHICLE_ENV = "DEEPIPC_VEHICLE"

# The msgpack part of a message: header, fields and array table. The largest in use are a node's heartbeat and the
# launcher's process list (a few KiB); 64 KiB leaves room and keeps a forged map cheap to reject.
META_MAX_BYTES = 64 * 1024

_SEGMENT = re.compile(r"^[A-Za-z0-9_\-]+$")


@dataclass(frozen=True)
class Qos:
    """Publication QoS, in words; ``bus.session.publisher_options`` turns it into Zenoh options.

    congestion: "block" waits for room (commands, small sensor data that must not be lost);
                "drop" drops under pressure (big frames: the newest frame matters, not an old one).
    priority:   a Zenoh priority name: real_time, interactive_high, interactive_low, data_high, data,
                data_low, background.
    express:    send at once, without batching (latency over throughput).
    """

    congestion: str = "block"
    priority: str = "data"
    express: bool = False
    reliable: bool = True


@dataclass(frozen=True)
class KeySpec:
    name: str  # short id used in code: "camera.rgbd"
    suffix: str  # key below <prefix>/<vehicle>/, may hold {placeholders}
    msg_type: str  # message type in bus.messages
    version: int  # message version carried in every header
    rate_hz: float  # nominal publication rate; 0 = event (published on change)
    stale_s: float | None  # an input older than this is stale; None = never (events)
    recorded: bool  # taken by the recorder by default
    qos: Qos = field(default_factory=Qos)
    sim_only: bool = False  # exists only in the simulated world (ground truth, safety driver)
    doc: str = ""
    # Lower bound of an acceptable measured rate, as a fraction of rate_hz.
    min_rate_fraction: float = 0.6
    max_meta_bytes: int = META_MAX_BYTES  # the msgpack part of one message (see the module's docstring)

    @cached_property
    def max_array_bytes(self) -> int:
        """The largest raw-array payload of one message on this key (0 for a type without arrays)."""
        return M.max_array_bytes(M.schema(self.msg_type, self.version))

    @property
    def max_sample_bytes(self) -> int:
        """The largest payload of one sample on this key, whichever half carries the msgpack part."""
        return max(self.max_meta_bytes, self.max_array_bytes)

    @property
    def min_rate_hz(self) -> float:
        return self.rate_hz * self.min_rate_fraction

    @property
    def placeholders(self) -> tuple[str, ...]:
        return tuple(re.findall(r"{(\w+)}", self.suffix))

    def key(self, vehicle: str | None = None, prefix: str = PREFIX, **params: str) -> str:
        """The full key of this entry; placeholders of the suffix are filled from ``params``."""
        missing = [p for p in self.placeholders if p not in params]
        if missing:
            raise KeyError(f"key {self.name!r} needs {', '.join(missing)}")
        for p, v in params.items():
            _check_segment(p, str(v))
        return f"{prefix}/{_vehicle(vehicle)}/{self.suffix.format(**params)}"

    def pattern(self, vehicle: str | None = None, prefix: str = PREFIX) -> str:
        """A key expression matching every instance of this entry (placeholders become ``*``)."""
        wild = re.sub(r"{\w+}", "*", self.suffix)
        return f"{prefix}/{_vehicle(vehicle)}/{wild}"


def _check_segment(what: str, value: str) -> None:
    if not _SEGMENT.match(value):
        raise ValueError(f"{what} {value!r} is not a valid key segment (letters, digits, '_' and '-' only)")


def _vehicle(vehicle: str | None) -> str:
    v = vehicle or os.environ.get(VEHICLE_ENV) or DEFAULT_VEHICLE
    _check_segment("vehicle", v)
    return v


_BIG = Qos(congestion="drop", priority="data_high")
_SENSOR = Qos(congestion="block", priority="data_high")
_CONTROL = Qos(congestion="block", priority="real_time", express=True)
_INFO = Qos(congestion="drop", priority="data_low")

TABLE: tuple[KeySpec, ...] = (
    # -- sensors (published by a mock driver or a real bridge, identically) ------------------------------------
    KeySpec("camera.rgbd", "sensor/camera/rgbd", "RGBD", 1, 10.0, 0.35, True, _BIG,
            doc="ZED HD720 colour (bgr8) and metric depth (float32 m, ZED invalid codes), with intrinsics"),
    KeySpec("gnss.fix", "sensor/gnss/fix", "GnssFix", 1, 10.0, 0.5, True, _SENSOR,
            doc="RTK-GNSS position, fix quality and accuracy"),
    KeySpec("imu.raw", "sensor/imu/raw", "Imu", 1, 100.0, 0.1, True, _SENSOR,
            doc="9-axis IMU: acceleration, angular rate, magnetic field (body frame x fwd, y left, z up)"),
    KeySpec("imu.heading", "sensor/imu/heading", "Heading", 1, 50.0, 0.2, True, _SENSOR,
            doc="Kalman-filtered heading (bearing) and yaw rate from the IMU"),
    KeySpec("whill.state", "sensor/whill/state", "WhillState", 1, 20.0, 0.25, True, _SENSOR,
            doc="WHILL wheel angular speeds, the command it applied, battery and errors"),
    # -- pipeline ------------------------------------------------------------------------------------------------
    KeySpec("route.local", "plan/route/local", "LocalRoute", 1, 10.0, 0.5, True, _SENSOR,
            doc="the two current route points in the vehicle frame, progress and arrival"),
    KeySpec("plan.prediction", "plan/prediction", "Prediction", 1, 4.0, 0.6, True, _SENSOR,
            doc="DeepIPC output: waypoints, MLP/PID/final controls, small segmentation and BEV images"),
    # The drive commands' budget is the WHILL's command hold: a command older than that no longer drives it.
    KeySpec("control.cmd", "control/cmd", "DriveCommand", 1, 20.0, COMMAND_HOLD_S, True, _CONTROL,
            doc="actuator to WHILL driver: the drive command to apply now"),
    KeySpec("control.manual", "control/manual", "DriveCommand", 1, 20.0, COMMAND_HOLD_S, True, _CONTROL,
            doc="manual joystick (a human, the expert or the safety driver); overrides control.cmd while fresh"),
    KeySpec("control.engage", "control/engage", "EngageRequest", 1, 0.0, None, True, _CONTROL,
            doc="request to engage or disengage autonomous driving"),
    KeySpec("control.actuator", "control/actuator/state", "ActuatorState", 1, 10.0, 0.5, True, _SENSOR,
            doc="actuator gate state: engaged, the reason when not, filter active"),
    # -- simulation only -----------------------------------------------------------------------------------------
    KeySpec("sim.pose", "sim/truth/pose", "SimPose", 1, 50.0, 0.1, True, _SENSOR, sim_only=True,
            doc="true pose and motion of the simulated vehicle (world frame), collisions"),
    KeySpec("sim.labels", "sim/camera/labels", "SegLabels", 1, 10.0, 0.35, True, _BIG, sim_only=True,
            doc="ground-truth segmentation of the mock camera frame with the same stamp"),
    KeySpec("sim.safety", "sim/safety/state", "SafetyState", 1, 10.0, 0.5, True, _SENSOR, sim_only=True,
            doc="safety driver: intervening now, interventions so far and their time"),
    KeySpec("sim.reset", "sim/truth/reset", "SimReset", 1, 0.0, None, True, _CONTROL, sim_only=True,
            doc="put the simulated vehicle at a pose, stopped (the safety driver pushing it back onto the path)"),
    # -- system --------------------------------------------------------------------------------------------------
    KeySpec("node.status", "node/{node}/status", "NodeStatus", 1, 1.0, 3.0, True, _INFO,
            doc="heartbeat of every process: generation, state, input freshness, counters"),
    KeySpec("launch.control", "launch/control", "LaunchRequest", 2, 0.0, None, False, _CONTROL,
            doc="queryable of the launcher: list, start and stop processes (deepipc swap); replies LaunchReply"),
)

# Liveliness tokens are key expressions without payload: the generation is part of the key.
LIVELINESS_SUFFIX = "alive/{node}/{gen}"

BY_NAME: dict[str, KeySpec] = {s.name: s for s in TABLE}
# The most a consumer that does not know the key (a tool reading any key) accepts: the largest key's bound.
MAX_SAMPLE_BYTES = max(s.max_sample_bytes for s in TABLE)
assert len(BY_NAME) == len(TABLE), "duplicate key names"
assert len({s.suffix for s in TABLE}) == len(TABLE), "duplicate key suffixes"


def spec(name: str) -> KeySpec:
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown key {name!r}; known: {', '.join(BY_NAME)}") from None


def key(name: str, vehicle: str | None = None, prefix: str = PREFIX, **params: str) -> str:
    return spec(name).key(vehicle, prefix, **params)


def liveliness_key(node: str, gen: int, vehicle: str | None = None, prefix: str = PREFIX) -> str:
    _check_segment("node", node)
    return f"{prefix}/{_vehicle(vehicle)}/" + LIVELINESS_SUFFIX.format(node=node, gen=gen)


def liveliness_pattern(vehicle: str | None = None, prefix: str = PREFIX) -> str:
    v = "*" if vehicle == "*" else _vehicle(vehicle)
    return f"{prefix}/{v}/alive/*/*"


def parse_liveliness(key_expr: str) -> tuple[str, str, int] | None:
    """(vehicle, node, generation) of a liveliness key, or None if it is not one."""
    parts = str(key_expr).split("/")
    if len(parts) < 4 or parts[-3] != "alive":
        return None
    try:
        return parts[-4], parts[-2], int(parts[-1])
    except ValueError:
        return None


def _suffix_regex(suffix: str) -> str:
    return "[^/]+".join(re.escape(part) for part in re.split(r"{\w+}", suffix))


def match(key_expr: str, vehicle: str | None = None, prefix: str = PREFIX) -> KeySpec | None:
    """The table entry whose key (any placeholder value) equals ``key_expr``, if any.
    ``vehicle="*"`` accepts any vehicle."""
    head = re.escape(prefix) + "/" + ("[^/]+" if vehicle == "*" else re.escape(_vehicle(vehicle))) + "/"
    for s in TABLE:
        if re.fullmatch(head + _suffix_regex(s.suffix), str(key_expr)):
            return s
    return None


def resolve(name_or_key: str, vehicle: str | None = None, prefix: str = PREFIX) -> str:
    """A user-facing argument to a key expression: a table name ("camera.rgbd", "node.status" -> all nodes),
    or a key expression used as given (wildcards allowed)."""
    if name_or_key in BY_NAME:
        s = BY_NAME[name_or_key]
        return s.pattern(vehicle, prefix) if s.placeholders else s.key(vehicle, prefix)
    return name_or_key


def recorded(include_sim: bool = True) -> tuple[KeySpec, ...]:
    return tuple(s for s in TABLE if s.recorded and (include_sim or not s.sim_only))


def markdown() -> str:
    """The table as markdown, for the README and `deepipc keys`."""
    rows = ["| name | key (under ipc/v1/<vehicle>/) | type v | rate Hz | stale s | recorded | QoS | what |",
            "|---|---|---|---|---|---|---|---|"]
    for s in TABLE:
        q = f"{s.qos.congestion}, {s.qos.priority}" + (", express" if s.qos.express else "")
        rows.append(f"| {s.name} | `{s.suffix}` | {s.msg_type} v{s.version} | {s.rate_hz:g} | "
                    f"{'-' if s.stale_s is None else f'{s.stale_s:g}'} | {'yes' if s.recorded else 'no'}"
                    f"{' (sim)' if s.sim_only else ''} | {q} | {s.doc} |")
    return "\n".join(rows)
