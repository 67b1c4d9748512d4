"""Moving agents: pedestrians, cyclists and vehicles that walk and drive along paths, and stop and start.

An agent is data: what it is (``person``, ``rider``: a cyclist, ``car``), a path of world points, a speed, a
start time and pauses (``[along_m, for_s]``: it stands ``for_s`` seconds when it has come ``along_m`` metres).
Where it is at simulated time ``t`` is a pure function of (agent, t) (``Agent.state_at``): the plant, the
camera, the expert and the safety driver each compute it from the time they are at (the plant's ``sim_time_ns``),
so they agree without exchanging a message and a lockstep run stays deterministic. Before its start an agent
stands at its path's first point, after its path's end at the last.

Agents come from two places: a world file's ``agents`` list (a scenario a person wrote; fields as
``AGENT_FIELDS``) and, with moving agents, ``place_agents``: per run, from the ``run_seed`` and along the route
driven, pedestrians that cross the road ahead of the vehicle (timed to step off the kerb when a vehicle driving like the
expert is 0.5-2 m short of the crossing, they are in the middle of its lane: it can stop, it cannot pass first;
some wait at the kerb before),
pedestrians walking along the sidewalk and pausing, and a cyclist and a car in the oncoming lane that pass the
vehicle and drive off (the car stops for a while on the way).

``MODES``: ``moving`` (the world file's agents move and the run adds its own) or ``static`` (the world file's
agents stand where they start and the run adds none: a world without agents is exactly today's world).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from drivers_mock import classes as C
from drivers_mock import materials as MAT
from vehicle.whill import BODY_HALF_WIDTH_M

MODES = ("moving", "static")
# what every command that uses the world runs unless told (--agents): a campus has people walking across the path.
# The library's own functions (Scene, build_sim, place_from) keep static, the world as it was, for callers that do
# not name one (the tests' fixed scenes, the committed results made before moving agents).
DEFAULT_MODE = "moving"


def add_agents_arg(g, note: str = "") -> None:
    """``--agents moving|static`` (default ``DEFAULT_MODE``), the one option every command that uses the world
    takes; ``note`` adds what the choice means for that command (``"files end in _moving"``)."""
    g.add_argument("--agents", choices=MODES, default=DEFAULT_MODE,
                   help="moving: pedestrians, cyclists and cars walk and drive (the world file's and the run's own "
                        "along the route); static: the world file's stand still and the run adds none, the world "
                        f"before moving agents{'; ' + note if note else ''} (default {DEFAULT_MODE})")


KINDS = ("person", "rider", "car")
NOUN = {"person": "pedestrian", "rider": "cyclist", "car": "vehicle"}  # how a person names it
SPEED_RANGE = {"person": (0.3, 2.5), "rider": (1.0, 7.0), "car": (1.0, 12.0)}
CRUISE_MPS = 1.25  # the vehicle's cruise speed: crossings are timed by it


class AgentError(ValueError):
    """An agent description that cannot be used; the message names the field."""


@dataclass(frozen=True)
class Agent:
    kind: str
    path: np.ndarray  # (N >= 2, 2) world metres
    speed_mps: float
    start_s: float = 0.0
    pauses: tuple[tuple[float, float], ...] = ()  # (along_m, for_s), in order along the path
    look: int = 0  # clothes of a person or cyclist, colour of a car
    height_m: float = 1.7  # a person's
    leaves: bool = False  # gone once at its path's end (drove off), instead of standing there

    def __post_init__(self):
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        object.__setattr__(self, "_cum", np.concatenate([[0.0], np.cumsum(seg)]))

    @property
    def length_m(self) -> float:
        return float(self._cum[-1])

    def along_at(self, t_s: float) -> tuple[float, float]:
        """(metres along the path, speed) at time ``t_s``."""
        t = t_s - self.start_s
        if t <= 0:
            return 0.0, 0.0
        d = 0.0
        for at, hold in self.pauses:
            leg = (min(at, self.length_m) - d) / self.speed_mps
            if t < leg:
                return d + t * self.speed_mps, self.speed_mps
            t -= leg
            d = min(at, self.length_m)
            if t < hold:
                return d, 0.0
            t -= hold
        d += t * self.speed_mps
        if d >= self.length_m:
            return self.length_m, 0.0
        return d, self.speed_mps

    def present_at(self, t_s: float) -> bool:
        """Is it in the world at ``t_s``? (One that ``leaves`` is gone after its path's end.)"""
        return not self.leaves or self.along_at(t_s)[0] < self.length_m

    def state_at(self, t_s: float) -> tuple[float, float, float, float]:
        """(x, y, yaw, speed) at time ``t_s``: where it is, which way it faces, how fast it goes."""
        d, v = self.along_at(t_s)
        i = min(int(np.searchsorted(self._cum, d, side="right")) - 1, len(self.path) - 2)
        a, b = self.path[i], self.path[i + 1]
        f = (d - self._cum[i]) / max(self._cum[i + 1] - self._cum[i], 1e-9)
        p = a + f * (b - a)
        return float(p[0]), float(p[1]), math.atan2(b[1] - a[1], b[0] - a[0]), v

    def object_at(self, t_s: float) -> dict[str, Any]:
        """The agent at ``t_s`` as a world-file object (what ``primitives.compile_objects`` builds)."""
        x, y, yaw, _ = self.state_at(t_s)
        yaw_deg = math.degrees(yaw)
        if self.kind == "person":
            return {"kind": "person", "at": [x, y], "yaw_deg": yaw_deg, "height": self.height_m,
                    "clothes": self.look}
        if self.kind == "rider":
            return {"kind": "rider", "center": [x, y], "yaw_deg": yaw_deg, "clothes": self.look}
        return {"kind": "car", "center": [x, y], "yaw_deg": yaw_deg, "color": self.look}

    def to_dict(self) -> dict[str, Any]:
        d = {"kind": self.kind, "path": self.path.round(3).tolist(), "speed_mps": self.speed_mps,
             "start_s": self.start_s, "pauses": [list(p) for p in self.pauses], "leaves": self.leaves}
        d["color" if self.kind == "car" else "clothes"] = self.look
        if self.kind == "person":
            d["height"] = self.height_m
        return d

    def frozen(self) -> "Agent":
        """The same agent standing where it starts, for ever (``--agents static``)."""
        return Agent(self.kind, self.path, self.speed_mps, math.inf, (), self.look, self.height_m)  # never leaves


def _num(v: Any, where: str, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise AgentError(f"{where}: expected a finite number, got {v!r}")
    if not lo <= v <= hi:
        raise AgentError(f"{where}: {v} is outside [{lo}, {hi}]")
    return float(v)


AGENT_FIELDS = ("kind", "path", "speed_mps", "start_s", "pauses", "clothes", "color", "height", "leaves")


def read_agent(d: Any, where: str) -> Agent:
    """A world file's agent (``{"kind": "person", "path": [[x, y], ...], "speed_mps": 1.3, "start_s": 0,
    "pauses": [[along_m, for_s], ...]}``); AgentError names the field that is wrong."""
    if not isinstance(d, dict):
        raise AgentError(f"{where}: expected a JSON object, got {type(d).__name__}")
    unknown = set(d) - set(AGENT_FIELDS)
    if unknown:
        raise AgentError(f"{where}: unknown field(s) {', '.join(sorted(unknown))}; known: {', '.join(AGENT_FIELDS)}")
    kind = d.get("kind")
    if kind not in KINDS:
        raise AgentError(f"{where}.kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    pts = d.get("path")
    if not isinstance(pts, list) or len(pts) < 2:
        raise AgentError(f"{where}.path: expected a list of at least 2 [x, y] points")
    path = []
    for i, p in enumerate(pts):
        if not isinstance(p, list) or len(p) != 2:
            raise AgentError(f"{where}.path[{i}]: expected [x, y], got {p!r}")
        path.append([_num(v, f"{where}.path[{i}][{j}]", -1e6, 1e6) for j, v in enumerate(p)])
    path = np.array(path, dtype=np.float64)
    if np.any(np.linalg.norm(np.diff(path, axis=0), axis=1) < 1e-3):
        raise AgentError(f"{where}.path: two consecutive points are the same")
    if "speed_mps" not in d:
        raise AgentError(f"{where}: missing 'speed_mps'")
    speed = _num(d["speed_mps"], f"{where}.speed_mps", *SPEED_RANGE[kind])
    start = _num(d.get("start_s", 0.0), f"{where}.start_s", 0.0, 1e6)
    pauses_raw = d.get("pauses", [])
    if not isinstance(pauses_raw, list):
        raise AgentError(f"{where}.pauses: expected a list of [along_m, for_s]")
    pauses = []
    for i, p in enumerate(pauses_raw):
        if not isinstance(p, list) or len(p) != 2:
            raise AgentError(f"{where}.pauses[{i}]: expected [along_m, for_s], got {p!r}")
        at = _num(p[0], f"{where}.pauses[{i}][0] (along_m)", 0.0, 1e6)
        hold = _num(p[1], f"{where}.pauses[{i}][1] (for_s)", 0.0, 1e6)
        if pauses and at < pauses[-1][0]:
            raise AgentError(f"{where}.pauses[{i}]: along_m {at} comes before the previous pause's")
        pauses.append((at, hold))
    look_key = "color" if kind == "car" else "clothes"
    look = d.get(look_key, 0)
    if isinstance(look, bool) or not isinstance(look, int) or look < 0:
        raise AgentError(f"{where}.{look_key}: expected an integer >= 0, got {look!r}")
    height = _num(d.get("height", 1.7), f"{where}.height", 1.0, 2.2) if kind == "person" else 1.7
    leaves = d.get("leaves", False)
    if not isinstance(leaves, bool):
        raise AgentError(f"{where}.leaves: expected true or false, got {leaves!r}")
    return Agent(kind, path, speed, start, tuple(pauses), look, height, leaves)


# ---------------------------------------------------------------------------------------------------------------
# a run's own agents, along the route it drives

ROAD, SIDEWALK = C.ID["road"], C.ID["sidewalk"]
# A crossing pedestrian reaches the middle of the vehicle's lane when a vehicle driving like the expert is this far
# short of the crossing: it must stop (~0.5 m from 1.25 m/s at the WHILL's 1.5 m/s^2, once it sees them), it cannot
# pass first. Timed by the lane's middle, not by the kerb: a person walking across at ~1.1 m/s onto the spot a
# vehicle at 1.25 m/s will reach keeps a constant bearing of ~41 degrees, outside the model's 72-degree view.
# Stepping off the kerb when the vehicle was 2.5-4.5 m short, someone from the far side was on that course and out
# of sight until 1.2 s before the collision (an expert that sees what the camera sees was taken over 4 times in 12
# test drives of towns 2 and 3); meeting it 0.5-2 m short of the spot, they come at 25-35 degrees, in view.
STOP_AHEAD_M = (0.5, 2.0)
ACCEL_LAG_S = 1.0  # the vehicle starts from standstill: it arrives about this much later than at cruise
TURN_LATERAL_ACCEL = 0.5  # m/s^2: the expert's in turns (drivers_mock.expert.ExpertOptions.lateral_accel)
MAX_CROSSING_SIDE_M = 7.0  # from the lane centre to either sidewalk, at most
ONCOMING_KERB_GAP_M = 0.4  # an oncoming cyclist's or car's side from the right kerb
ONCOMING_MIN_GAP_M = 0.6  # and at least this much room between it and the vehicle in its lane
SIZES = {"person": (0.25, 0.25), "rider": (0.9, 0.3), "car": (2.2, 0.9)}  # half length, half width


class _Lane:
    """The route's lane centre line with its arc length and left normals, for laying paths beside it."""

    def __init__(self, path: np.ndarray):
        self.path = np.asarray(path, np.float64)
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        tang = np.gradient(self.path, axis=0)
        tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
        self.normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
        # when a vehicle driving like the expert (cruise speed, slower in turns: v = sqrt(a_lat / curvature))
        # gets to each point, from standstill at the first
        heading = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
        kappa = np.abs(np.gradient(heading) / np.maximum(np.gradient(self.s), 1e-6))
        kappa = np.convolve(kappa, np.ones(5) / 5, mode="same")
        v = np.clip(np.sqrt(TURN_LATERAL_ACCEL / np.maximum(kappa, 1e-6)), 0.3, CRUISE_MPS)
        self.arrival_s = ACCEL_LAG_S + np.concatenate([[0.0], np.cumsum(seg / v[1:])])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def straight(self, i: int, reach_m: float = 5.0, max_turn_deg: float = 8.0) -> bool:
        """Is the lane straight within ``reach_m`` either side of point ``i``?"""
        lo, hi = self.index(self.s[i] - reach_m), self.index(self.s[i] + reach_m)
        dots = self.normal[lo:hi + 1] @ self.normal[i]
        return bool(dots.min() >= math.cos(math.radians(max_turn_deg)))

    def index(self, s: float) -> int:
        return int(np.clip(np.searchsorted(self.s, s), 0, len(self.path) - 1))


def place_agents(path_xy: np.ndarray, run_seed: int, class_at: Callable[[np.ndarray], np.ndarray],
                 free: Callable[[float, float, float, float, float], bool],
                 keep_clear: list[tuple[float, float]] = (), clear_radius_m: float = 4.0) -> list[Agent]:
    """The agents a run adds along the lane ``path_xy`` it drives: deterministic in (path, run_seed, ground,
    obstacles). ``class_at`` gives the ground's class under points, ``free(x, y, yaw, half_l, half_w)`` whether a
    footprint stays clear of the standing objects. Every candidate draws all its random numbers whether it is
    kept or not, so that one candidate's outcome does not reshuffle the later ones."""
    rng = np.random.default_rng(np.random.SeedSequence([int(run_seed), 0xA6E7]))
    lane = _Lane(path_xy)
    out: list[Agent] = []

    def clear_of(p: np.ndarray, kind: str, yaw: float) -> bool:
        hl, hw = SIZES[kind]
        return (all(math.hypot(p[0] - x, p[1] - y) >= clear_radius_m + hl for x, y in keep_clear)
                and free(float(p[0]), float(p[1]), yaw, hl, hw))

    def path_ok(pts: np.ndarray, kind: str, ground: tuple[int, ...]) -> bool:
        if not np.isin(class_at(pts), ground).all():
            return False
        d = np.diff(pts, axis=0)
        yaws = np.arctan2(d[:, 1], d[:, 0])
        return all(clear_of(p, kind, float(a)) for p, a in zip(pts[::2], yaws[::2]))

    def side_offset(i: int, sign: float) -> tuple[float, float] | None:
        """(where the road ends, the middle of the sidewalk beyond it): metres to the left (sign 1) or right (-1)
        of the lane centre, or None when the road is not followed by a sidewalk there."""
        p, n = lane.path[i], lane.normal[i]
        offs = np.arange(0.5, 12.0, 0.1)
        cls = class_at(p + sign * offs[:, None] * n)
        side = np.nonzero(cls == SIDEWALK)[0]
        if not len(side) or not (cls[:side[0]] == ROAD).all():
            return None
        end = side[0] + int(np.argmax(cls[side[0]:] != SIDEWALK)) if (cls[side[0]:] != SIDEWALK).any() else len(cls)
        return float(offs[side[0]]), float(offs[side[0]] + offs[end - 1]) / 2

    # pedestrians crossing ahead: one per 30 m of route, at least two (on a short route, e.g. a 24 m section, the
    # second's window starts past the route's end: it draws its start there, as many numbers as ever, and is
    # dropped below, so a long route places exactly what it always did)
    n_cross = max(2, int(lane.length // 30))
    for k in range(n_cross):
        lo = 12.0 + k * lane.length / n_cross
        s = rng.uniform(lo, max(lo, 12.5, (k + 1) * lane.length / n_cross - 8.0))
        side = 1.0 if rng.random() < 0.5 else -1.0
        speed = rng.uniform(0.9, 1.4)
        ahead = rng.uniform(*STOP_AHEAD_M)
        kerb_wait = rng.uniform(1.0, 3.0) if rng.random() < 0.5 else 0.0
        look = int(rng.integers(len(MAT.SHIRTS)))
        height = float(np.clip(rng.normal(1.68, 0.08), 1.5, 1.9))
        if s > lane.length - 6.0:
            continue
        i = lane.index(s)
        near, far = side_offset(i, side), side_offset(i, -side)
        # on a straight stretch of an ordinary street only: at a corner the scan across runs along the junction
        if near is None or far is None or max(near[0], far[0]) > MAX_CROSSING_SIDE_M or not lane.straight(i):
            continue
        p, n = lane.path[i], lane.normal[i]
        pts = np.array([p + side * near[1] * n, p - side * far[1] * n])
        kerb = near[1] - near[0]  # the road begins this far along its path: it waits there
        t_mid = float(lane.arrival_s[lane.index(s - ahead)])  # when the vehicle is ``ahead`` metres away
        t_off = t_mid - near[0] / speed  # it steps off the kerb, to be in the lane's middle then
        start = t_off - kerb_wait - kerb / speed
        if start < 0 or not path_ok(np.linspace(pts[0], pts[1], 8), "person", (ROAD, SIDEWALK)):
            continue
        out.append(Agent("person", pts, speed, start, ((kerb, kerb_wait),) if kerb_wait else (), look, height))

    # pedestrians walking along the sidewalk on the vehicle's left, pausing on the way
    for k in range(2):
        s0 = rng.uniform(0.0, max(0.0, lane.length - 20.0))
        forward = rng.random() < 0.5
        speed = rng.uniform(0.9, 1.4)
        start = rng.uniform(0.0, 20.0)
        pause = (rng.uniform(3.0, 10.0), rng.uniform(1.5, 4.0))
        look = int(rng.integers(len(MAT.SHIRTS)))
        height = float(np.clip(rng.normal(1.68, 0.08), 1.5, 1.9))
        i0, i1 = lane.index(s0), lane.index(s0 + 20.0)
        w = side_offset((i0 + i1) // 2, 1.0)
        if w is None or i1 - i0 < 5:
            continue
        pts = lane.path[i0:i1 + 1] + w[1] * lane.normal[i0:i1 + 1]
        pts = pts if forward else pts[::-1]
        if not path_ok(pts, "person", (SIDEWALK,)):
            continue
        out.append(Agent("person", pts, speed, start, (pause,), look, height))

    # a cyclist and a car in the oncoming lane, passing the vehicle part-way and driving off; the car stops for a
    # while on the way
    for kind, (lo, hi) in (("rider", (3.0, 4.5)), ("car", (2.5, 4.0))):
        s_meet = rng.uniform(15.0, max(15.5, lane.length - 10.0))
        speed = rng.uniform(lo, hi)
        stop = (rng.uniform(5.0, 15.0), rng.uniform(2.0, 5.0)) if kind == "car" else None
        look = int(rng.integers(len(MAT.CAR_COLORS if kind == "car" else MAT.SHIRTS)))
        if s_meet > lane.length - 5.0:
            continue
        i_meet, i_end, i_gone = lane.index(s_meet), lane.index(s_meet + 30.0), lane.index(s_meet - 15.0)
        right = side_offset(i_meet, -1.0)
        if right is None or i_end - i_meet < 5 or i_meet - i_gone < 5:
            continue
        # it keeps to the right kerb of the road (the vehicle's lane is near the road's middle), and only where
        # that leaves room to pass
        off = right[0] - SIZES[kind][1] - ONCOMING_KERB_GAP_M
        if off < SIZES[kind][1] + BODY_HALF_WIDTH_M + ONCOMING_MIN_GAP_M:
            continue
        pts = (lane.path[i_gone:i_end + 1] - off * lane.normal[i_gone:i_end + 1])[::-1]
        if not path_ok(pts, kind, (ROAD,)):
            continue
        to_meet = float(lane.s[i_end] - lane.s[i_meet])
        hold = stop[1] if stop and stop[0] < to_meet else 0.0
        start = float(lane.arrival_s[i_meet]) - to_meet / speed - hold
        if start < 0:
            continue
        out.append(Agent(kind, pts, speed, start, (stop,) if stop else (), look, leaves=True))
    return out
