"""The expert: a careful human driver with the map, for data collection.

It follows the lane centre line (``WorldRoute.path_xy``) with pure pursuit at 1.25 m/s (the paper's speed),
slows for tight turns, steers around obstacles on its path (parked cars on the road side, people) by shifting its
path sideways onto free drivable ground, stops when no way round is free, yields to a moving agent (a pedestrian
crossing, a car turning across: ``drivers_mock.agents``) whose way it would meet within ``yield_horizon_s`` and
drives on once it has passed, and stops at the end of the route. It
publishes ``control.manual`` the way the WHILL joystick is recorded (steering [-1, 1] + = right, throttle [0, 1]),
mapped through what a command means to the WHILL (``vehicle.whill``), so what it commands is what the
vehicle does.

``PathFollower`` is the planner (pure: pose in, command out); the safety driver reuses it to steer back to the
route when it takes over.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np

from drivers_mock.scene import WHILL_FOOTPRINT, Scene
from drivers_mock.world import WorldRoute
from bus.core import Core, Inputs, Out
from units import NS
from vehicle.whill import CURVATURE_MAX, SPEED_SETTING_MPS, DriveLimits

CRUISE_MPS = SPEED_SETTING_MPS  # the paper's 1.25 m/s: full throttle at the WHILL's default speed setting


@dataclass
class ExpertOptions:
    cruise_mps: float = CRUISE_MPS
    lookahead_m: float = 2.2
    lateral_accel: float = 0.5  # m/s^2 in turns: slows to sqrt(a / kappa)
    check_ahead_m: float = 7.0  # how far along its path it looks for obstacles
    clearance_m: float = 0.25  # margin kept from obstacles
    # A new way round is first looked for with this much room, then with ``clearance_m``: between a tight gap on
    # one side and open road on the other, a careful driver takes the open side (a squeeze leaves no room for the
    # corner the vehicle cuts when it shifts sideways from a standstill)
    roomy_clearance_m: float = 0.5
    offsets_m: tuple[float, ...] = (0.6, -0.6, 1.0, -1.0, 1.4, -1.4, 1.8, -1.8, 2.3, -2.3)
    goal_tolerance_m: float = 1.0
    # Moving agents: where the vehicle would be at cruise speed along its path over the next few seconds is
    # checked against where each agent will be then; meeting one within this margin makes it stop and wait
    yield_horizon_s: float = 3.0
    yield_margin_m: float = 0.4
    # What it yields to. None: every agent, wherever it is (it knows where each will be: the safety driver's and
    # the expert check's view). A field of view in degrees: only agents it has seen in that cone ahead within
    # ``yield_view_m`` during the last ``yield_memory_s``, or within ``yield_near_m`` of it (occlusion ignored).
    # A data collection uses the camera's (CAMERA_VIEW_DEG): an all-knowing expert stops for a person still out of
    # the camera's sight, and the model, which sees only the camera, learns stops it has no reason for.
    yield_view_deg: float | None = None
    yield_view_m: float = 30.0
    yield_memory_s: float = 2.0
    yield_near_m: float = 1.5


# The horizontal field of view the model sees: the 1024-px-wide centre crop (deepipc.config.CROP_HW) of the mock
# camera's 700 px focal length (drivers_mock.render.CameraModel.fx): 2 atan(512 / 700).
CAMERA_VIEW_DEG = 2.0 * math.degrees(math.atan(512.0 / 700.0))


@dataclass
class Command:
    steering: float
    throttle: float
    offset_m: float  # lateral shift of its path now (obstacle avoidance)
    blocked: bool  # no free way round: stopped
    done: bool  # at the end of the route
    cross_track_m: float  # distance from the route's lane centre
    heading_error_rad: float
    yielding: bool = False  # stopped for a moving agent in its way


class PathFollower:
    def __init__(self, path_xy: np.ndarray, scene: Scene | None, options: ExpertOptions = ExpertOptions(),
                 limits: DriveLimits = DriveLimits()):
        path = np.asarray(path_xy, dtype=np.float64)
        if path.ndim != 2 or path.shape[1] != 2 or len(path) < 2:
            raise ValueError(f"path must be an (N >= 2, 2) array of world metres, got shape {path.shape}")
        self.path = path
        self.scene = scene
        self.opt = options
        self.limits = limits  # the WHILL's: throttle = speed / its top-speed setting
        self.seen_at: dict[int, float] = {}  # agent index -> when it was last in sight (ExpertOptions.yield_view_deg)
        seg = np.diff(path, axis=0)
        self.seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])  # arc length at each path point
        tang = seg / np.maximum(self.seg_len[:, None], 1e-9)
        self.tangent = np.vstack([tang, tang[-1:]])
        self.normal = np.stack([-self.tangent[:, 1], self.tangent[:, 0]], axis=1)  # left of the path
        self.index = 0
        self.offset = 0.0
        self.offset_until_s = -1.0

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def _nearest(self, x: float, y: float) -> int:
        # Search a window ahead of the last match (routes may pass near themselves; never jump back far).
        lo = max(0, self.index - 5)
        hi = min(len(self.path), self.index + 60)
        d = np.hypot(self.path[lo:hi, 0] - x, self.path[lo:hi, 1] - y)
        i = lo + int(np.argmin(d))
        if d.min() > 5.0:  # lost (e.g. after a safety take-over): search everywhere
            i = int(np.argmin(np.hypot(self.path[:, 0] - x, self.path[:, 1] - y)))
        self.index = max(i, self.index - 5)
        return i

    def _point_at(self, s: float, offset: float) -> tuple[np.ndarray, float]:
        s = min(max(s, 0.0), self.length_m)
        i = min(int(np.searchsorted(self.s, s, side="right")) - 1, len(self.path) - 2)
        f = (s - self.s[i]) / max(self.seg_len[i], 1e-9)
        p = self.path[i] + f * (self.path[i + 1] - self.path[i]) + offset * self.normal[i]
        return p, math.atan2(self.tangent[i, 1], self.tangent[i, 0])

    def _free(self, s0: float, offset: float, ramp_from: float, near, clearance_m: float | None = None) -> bool:
        """Is the path shifted by ``offset`` (ramped in from ``ramp_from``) free of obstacles, with
        ``clearance_m`` of room (default: the options'), and on drivable ground over the look-ahead window?
        ``near``: the obstacles close enough to matter (or None: none)."""
        clearance = self.opt.clearance_m if clearance_m is None else clearance_m
        if self.scene is None:
            return True
        for s in np.arange(s0, min(s0 + self.opt.check_ahead_m, self.length_m) + 1e-6, 0.5):
            w = min(1.0, max(0.0, (s - s0) / 2.0)) if ramp_from != offset else 1.0
            off = ramp_from + (offset - ramp_from) * w
            p, yaw = self._point_at(s, off)
            if near is not None:
                cx, cy, a, hl, hw = WHILL_FOOTPRINT.rect(p[0], p[1], yaw)
                # Right where the vehicle is, only a true overlap counts: having come close must not block
                # every way out.
                margin = clearance if s - s0 > 1.5 else 0.0
                if near.overlaps_rect(cx, cy, a, hl, hw, margin).any():
                    return False
            if off != 0.0 and self.scene.off_road(p[0], p[1], yaw):
                return False
        return True

    def _near(self, s0: float):
        """Obstacles within reach of the look-ahead window (one pass over the scene per cycle)."""
        if self.scene is None:
            return None
        mid, _ = self._point_at(s0 + self.opt.check_ahead_m / 2, 0.0)
        near = self.scene.obstacles_near(mid[0], mid[1], self.opt.check_ahead_m / 2 + max(self.opt.offsets_m) + 1.5)
        return near if len(near) else None

    def _choose_offset(self, s0: float) -> tuple[float, bool]:
        near = self._near(s0)
        if self.offset != 0.0 and s0 < self.offset_until_s and self._free(s0, self.offset, self.offset, near):
            return self.offset, False  # keep going round what we are passing
        if self._free(s0, 0.0, self.offset, near):
            return 0.0, False
        # the first free offset in the list (the smallest shift, left before right) with room to spare, else the
        # first with the minimum clearance
        for clearance in (max(self.opt.roomy_clearance_m, self.opt.clearance_m), self.opt.clearance_m):
            for off in self.opt.offsets_m:
                if self._free(s0, off, self.offset, near, clearance):
                    self.offset_until_s = s0 + self.opt.check_ahead_m
                    return off, False
        return self.offset, True

    def lane_pose_near(self, x: float, y: float, ahead_m: float = 1.0) -> tuple[float, float, float]:
        """A pose on the lane centre near (x, y), a little ahead, facing along the route, free of obstacles when
        one can be found within 10 m (where a person would put the vehicle back)."""
        i = int(np.argmin(np.hypot(self.path[:, 0] - x, self.path[:, 1] - y)))
        for extra in np.arange(0.0, 10.0, 0.5):
            p, yaw = self._point_at(float(self.s[i]) + ahead_m + extra, 0.0)
            if self.scene is None or not self.scene.collides(p[0], p[1], yaw, margin=0.2):
                return float(p[0]), float(p[1]), yaw
        p, yaw = self._point_at(float(self.s[i]) + ahead_m, 0.0)
        return float(p[0]), float(p[1]), yaw

    def _in_sight(self, agents, x: float, y: float, yaw: float, t_s: float) -> list:
        """The agents it takes into account at pose (x, y, yaw) and time ``t_s``: all of them, or with a field of
        view (``yield_view_deg``) those seen in it lately or standing close."""
        if self.opt.yield_view_deg is None:
            return list(agents)
        half = math.radians(self.opt.yield_view_deg) / 2.0
        c, s = math.cos(yaw), math.sin(yaw)
        out = []
        for k, a in enumerate(agents):
            ax, ay = a.state_at(t_s)[:2]
            dx, dy = ax - x, ay - y
            ahead, left = c * dx + s * dy, -s * dx + c * dy
            dist = math.hypot(dx, dy)
            if dist <= self.opt.yield_near_m or (
                    ahead > 0 and dist <= self.opt.yield_view_m and abs(math.atan2(left, ahead)) <= half):
                self.seen_at[k] = t_s
            if t_s - self.seen_at.get(k, -math.inf) <= self.opt.yield_memory_s:
                out.append(a)
        return out

    def _agent_ahead(self, s0: float, offset: float, t_s: float, pose: tuple[float, float, float]) -> bool:
        """Would the vehicle, going on along its path at cruise speed, meet a moving agent (one it takes into
        account: ``_in_sight`` from ``pose``) where that agent will be, within the yield horizon?"""
        agents = self.scene.agents if self.scene is not None else ()
        if agents:
            agents = self._in_sight(agents, *pose, t_s)
        if not agents:
            return False
        # only agents that can come near within the horizon
        p0, _ = self._point_at(s0, offset)
        reach = self.opt.cruise_mps * self.opt.yield_horizon_s + 4.0
        near = [a for a in agents if math.hypot(a.state_at(t_s)[0] - p0[0], a.state_at(t_s)[1] - p0[1])
                < reach + a.speed_mps * self.opt.yield_horizon_s]
        if not near:
            return False
        for tau in np.arange(0.0, self.opt.yield_horizon_s + 1e-9, 0.25):
            p, yaw = self._point_at(s0 + self.opt.cruise_mps * tau, offset)
            if self.scene.agent_hit(p[0], p[1], yaw, t_s + tau, margin=self.opt.yield_margin_m,
                                    agents=near) is not None:
                return True
        return False

    def command(self, x: float, y: float, yaw: float, speed_scale: float = 1.0,
                t_s: float | None = None) -> Command:
        """The command at pose (x, y, yaw); ``t_s``, the simulated time (the pose's ``sim_time_ns``), is where
        the moving agents are (None: it sees only what stands still)."""
        i = self._nearest(x, y)
        # arc length of the projection onto the segment at i
        j = min(i, len(self.path) - 2)
        t = float(np.dot([x - self.path[j, 0], y - self.path[j, 1]], self.tangent[j]))
        s0 = float(self.s[j] + min(max(t, 0.0), self.seg_len[j]))
        cross = float(np.dot([x - self.path[j, 0], y - self.path[j, 1]], self.normal[j]))
        heading_err = math.remainder(yaw - math.atan2(self.tangent[j, 1], self.tangent[j, 0]), math.tau)
        end = self.path[-1]
        if s0 >= self.length_m - self.opt.goal_tolerance_m or math.hypot(x - end[0], y - end[1]) < self.opt.goal_tolerance_m:
            return Command(0.0, 0.0, 0.0, False, True, cross, heading_err)
        offset, blocked = self._choose_offset(s0)
        self.offset = offset
        target, _ = self._point_at(s0 + self.opt.lookahead_m, offset)
        dx, dy = target[0] - x, target[1] - y
        c, s = math.cos(yaw), math.sin(yaw)
        ahead, left = c * dx + s * dy, -s * dx + c * dy
        dist2 = max(ahead * ahead + left * left, 1e-6)
        kappa = 2.0 * left / dist2  # pure pursuit, counter-clockwise (left) positive
        if ahead < 0.2:  # target behind or beside: turn on the spot's tightest arc toward it
            kappa = math.copysign(CURVATURE_MAX, left if abs(left) > 1e-3 else 1.0)
        steering = max(-1.0, min(1.0, -kappa / CURVATURE_MAX))
        v = self.opt.cruise_mps * speed_scale
        v = min(v, math.sqrt(self.opt.lateral_accel / max(abs(kappa), 1e-6)))
        v = min(v, max(0.3, (self.length_m - s0) * 0.8))  # ease in at the goal
        if blocked:
            v = 0.0
        yielding = t_s is not None and self._agent_ahead(s0, offset, t_s, (x, y, yaw))
        if yielding:
            v = 0.0
        return Command(steering, max(0.0, min(1.0, v / self.limits.v_max)), offset, blocked, False, cross,
                       heading_err, yielding)


class ExpertCore(Core):
    name = "expert"
    inputs = {"pose": "sim.pose"}
    outputs = ("control.manual",)
    rate_hz = 20.0
    grace_s = 5.0

    def __init__(self, route: WorldRoute, scene: Scene | None, options: ExpertOptions = ExpertOptions()):
        super().__init__()
        self.route = route
        self.follower = PathFollower(route.path_xy, scene, options)
        self.done = False

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        pose = inp.fresh("pose")
        if pose is None:
            self.note = "waiting for the pose: " + "; ".join(inp.failures("pose"))
            return [Out("control.manual", {"steering": 0.0, "throttle": 0.0, "plan_seq": -1})]
        cmd = self.follower.command(pose["x_m"], pose["y_m"], pose["yaw_rad"], t_s=pose["sim_time_ns"] / NS)
        self.done = cmd.done
        if cmd.blocked:
            self.counters["blocked_cycles"] += 1
        if cmd.yielding:
            self.counters["yield_cycles"] += 1
        self.note = (f"route {self.route.name}: {100 * self.follower.s[self.follower.index] / self.follower.length_m:.0f} %"
                     + (" done" if cmd.done else "") + (" BLOCKED" if cmd.blocked else "")
                     + (" yielding to a moving agent" if cmd.yielding else "")
                     + (f" passing at {cmd.offset_m:+.1f} m" if cmd.offset_m else ""))
        return [Out("control.manual", {"steering": cmd.steering, "throttle": cmd.throttle, "plan_seq": -1})]


def add_args(p: argparse.ArgumentParser) -> None:
    from drivers_mock.cli_args import add_world_args

    add_world_args(p, condition=False)
    g = p.add_argument_group("expert")
    g.add_argument("--cruise", type=float, default=CRUISE_MPS, help=f"cruise speed, m/s (default {CRUISE_MPS})")


def build(args: argparse.Namespace) -> ExpertCore:
    from drivers_mock.cli_args import place_from_args

    place = place_from_args(args)
    return ExpertCore(place.route, place.scene, ExpertOptions(cruise_mps=args.cruise))


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main("expert", build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
