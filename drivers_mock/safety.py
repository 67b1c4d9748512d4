"""The safety driver of the online test: watches the true state and takes over before a crash.

Every 50 ms it rolls the vehicle forward along the arc of what autonomy is commanding now (``control.cmd``)
for ``horizon_s`` and checks the predicted poses against the world: a collision, leaving the drivable area, or
straying far from the route is *imminent* (a moving agent of ``drivers_mock.agents`` is checked where it will be
at each predicted instant, and named: "collision with a pedestrian in 1.2 s") -> it takes over by publishing ``control.manual`` (which the WHILL obeys
over ``control.cmd``): it brakes and then steers back onto the route's lane with the expert's planner, slowly.
It hands back once the vehicle is on the lane, heading along it, and at least ``min_takeover_s`` has passed.
It also takes over a vehicle that has stood still on its route for ``idle_takeover_s`` while autonomy commands it
(after it first drove): a person would not wait for ever behind a car the autonomy will not pass or beside a person
it will not leave; that take-over is handed back once the vehicle has got ``idle_handback_m`` further.
Interventions are counted with their total time on ``sim.safety`` (10 Hz), as the paper's online test scores.
"""

from __future__ import annotations

import argparse
import logging
import math
from dataclasses import dataclass

import numpy as np

from drivers_mock.agents import NOUN
from drivers_mock.expert import ExpertOptions, PathFollower
from drivers_mock.scene import Scene
from drivers_mock.world import WorldRoute
from bus.core import Core, Inputs, Out
from units import NS
from vehicle.whill import DriveLimits, command_to_wheels

log = logging.getLogger(__name__)


@dataclass
class SafetyOptions:
    horizon_s: float = 1.2
    dt_s: float = 0.1
    max_cross_track_m: float = 2.5
    min_takeover_s: float = 1.5
    handback_cross_track_m: float = 0.5
    handback_heading_rad: float = math.radians(20)
    takeover_speed_scale: float = 0.6
    clearance_m: float = 0.05
    stuck_s: float = 2.0  # boxed in this long: the vehicle is put back onto the lane
    idle_takeover_s: float = 15.0
    idle_speed_mps: float = 0.05
    idle_handback_m: float = 3.0
    idle_end_m: float = 5.0  # this near the route's end it has arrived (localization's reach radius is 4 m)


class SafetyDriverCore(Core):
    name = "safety"
    inputs = {"pose": "sim.pose", "cmd": "control.cmd"}
    outputs = ("control.manual", "sim.safety", "sim.reset")
    rate_hz = 20.0
    grace_s = 10.0

    def __init__(self, route: WorldRoute, scene: Scene, options: SafetyOptions = SafetyOptions(),
                 limits: DriveLimits = DriveLimits()):
        super().__init__()
        self.route = route
        self.scene = scene
        self.opt = options
        self.limits = limits
        self.follower = PathFollower(route.path_xy, scene, ExpertOptions())
        self.intervening = False
        self.braking = False
        self.stuck_ticks = 0  # cycles in a row with no safe way forward (the WHILL cannot reverse on our commands)
        self.since_ns: int | None = None
        self.interventions = 0
        self.total_ns = 0
        self.last_ns: int | None = None
        self.reason = ""
        self.idle_since_ns: int | None = None  # autonomy has held the vehicle still since
        self.has_driven = False
        self.idle_from: tuple[float, float] | None = None  # where a stand-still take-over began
        self.ticks = 0
        self.events: list[dict] = []  # where and why each take-over happened (trajectory plots)

    def imminent(self, x: float, y: float, yaw: float, steering: float, throttle: float, v_now: float,
                 t_s: float | None = None) -> str:
        """Why the commanded motion leads to trouble within the horizon ("" if it does not). ``t_s``: the simulated
        time now (the pose's ``sim_time_ns``), where the moving agents are; None: only what stands still."""
        lt, rt = command_to_wheels(steering, throttle, self.limits)
        v_cmd = (lt + rt) / 2
        omega_cmd = (rt - lt) / self.limits.track_m
        # The vehicle is at v_now and accelerates toward the command: use the larger speed (worst case).
        v = max(v_cmd, v_now)
        omega = omega_cmd * (v / v_cmd) if v_cmd > 1e-6 else 0.0
        t = 0.0
        px, py, pyaw = x, y, yaw
        while t < self.opt.horizon_s - 1e-9 and v > 0.05:
            t += self.opt.dt_s
            if abs(omega) < 1e-6:
                px += v * self.opt.dt_s * math.cos(pyaw)
                py += v * self.opt.dt_s * math.sin(pyaw)
            else:
                r = v / omega
                px += r * (math.sin(pyaw + omega * self.opt.dt_s) - math.sin(pyaw))
                py -= r * (math.cos(pyaw + omega * self.opt.dt_s) - math.cos(pyaw))
                pyaw += omega * self.opt.dt_s
            if t_s is not None:
                hit = self.scene.agent_hit(px, py, pyaw, t_s + t, margin=self.opt.clearance_m)
                if hit is not None:
                    return f"collision with a {NOUN[hit.kind]} in {t:.1f} s"
            if self.scene.collides(px, py, pyaw, margin=self.opt.clearance_m):
                return f"collision in {t:.1f} s"
            if self.scene.off_road(px, py, pyaw):
                return f"leaving the drivable area in {t:.1f} s"
        return ""

    def takeover(self, x: float, y: float, yaw: float, v: float, plan, danger: bool,
                 t_s: float | None = None) -> tuple[float, float]:
        """What the safety driver does while in control: brake while the danger is ahead and the vehicle still
        rolls; then drive back onto the lane slowly along the expert's arc if that arc is safe, else along the
        safe arc that best points along the route, else stay stopped."""
        if self.braking and v > 0.2:
            return plan.steering, 0.0
        self.braking = False
        if plan.done:
            return 0.0, 0.0
        if not self.imminent(x, y, yaw, plan.steering, plan.throttle, v, t_s):
            return plan.steering, plan.throttle
        slow = 0.4 / self.limits.v_max
        best, best_score = None, math.inf
        agent_in_way = False
        for st in np.linspace(-1.0, 1.0, 9):
            why = self.imminent(x, y, yaw, float(st), slow, 0.0, t_s)
            if why:
                agent_in_way |= why.startswith("collision with a")
                continue
            # score: heading error after a short move along this arc, relative to the lane direction
            kappa = -st * 0.5
            yaw_after = yaw + kappa * 0.4 * self.opt.horizon_s
            score = abs(math.remainder(yaw_after - (yaw - plan.heading_error_rad), math.tau))
            if score < best_score:
                best, best_score = float(st), score
        if best is None and agent_in_way:
            # a pedestrian or a car passing in front: a person waits for it to pass, they do not push the chair
            self.counters["waiting_for_agents"] += 1
            return 0.0, 0.0
        if best is None:
            self.counters["stuck_cycles"] += 1
            self.stuck_ticks += 1
            return 0.0, 0.0
        self.stuck_ticks = 0
        return best, slow

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        self.ticks += 1
        if self.last_ns is not None and self.intervening:
            self.total_ns += now_ns - self.last_ns
        self.last_ns = now_ns
        outs: list[Out] = []
        pose = inp.fresh("pose")
        if pose is not None:
            x, y, yaw = pose["x_m"], pose["y_m"], pose["yaw_rad"]
            t_s = pose["sim_time_ns"] / NS  # the plant's clock: where the agents are
            plan = self.follower.command(x, y, yaw, self.opt.takeover_speed_scale, t_s=t_s)
            cmd = inp.fresh("cmd")
            st, th = (cmd["steering"], cmd["throttle"]) if cmd is not None else (0.0, 0.0)
            danger = ""
            if pose["collision"]:
                danger = "collided"
            elif abs(plan.cross_track_m) > self.opt.max_cross_track_m and not plan.done:
                danger = f"{abs(plan.cross_track_m):.1f} m off the route"
            elif cmd is not None:
                danger = self.imminent(x, y, yaw, st, th, pose["v_mps"], t_s)
            end = self.route.path_xy[-1]
            at_end = plan.done or math.hypot(x - end[0], y - end[1]) < self.opt.idle_end_m
            idle = self._idle(pose["v_mps"], cmd is not None and not at_end, now_ns)
            stood_still = not danger and not self.intervening and idle >= self.opt.idle_takeover_s
            if stood_still:
                danger = f"stood still for {idle:.0f} s"
            # With no fresh command there is nothing to judge: the WHILL drops a command 200 ms after it arrived
            # and stops by itself. (Judging "no command" as steering 0 at the current speed made a safety driver
            # restarted mid-route take over on every curve: 2.4 s of manual control after its kill -9.)
            if not self.intervening and danger:
                self.intervening = True
                self.braking = "off the route" not in danger and not stood_still  # a real danger ahead: stop first
                self.idle_from = (x, y) if stood_still else None
                self.idle_since_ns = None
                self.since_ns = now_ns
                self.interventions += 1
                self.reason = danger
                self.events.append({"t_s": now_ns / NS, "x_m": x, "y_m": y, "reason": danger})
                log.info("safety: taking over at (%.1f, %.1f): %s", x, y, danger)
                self.counters["interventions"] = self.interventions
            elif self.intervening:
                held = (now_ns - self.since_ns) / NS
                on_lane = (abs(plan.cross_track_m) < self.opt.handback_cross_track_m
                           and abs(plan.heading_error_rad) < self.opt.handback_heading_rad)
                got_on = self.idle_from is None or plan.done or \
                    math.hypot(x - self.idle_from[0], y - self.idle_from[1]) >= self.opt.idle_handback_m
                if held >= self.opt.min_takeover_s and (on_lane or plan.done) and not danger and got_on:
                    log.info("safety: handing back after %.1f s", held)
                    self.intervening = False
                    self.reason = ""
                    self.idle_from = None
            if self.intervening:
                steering, throttle = self.takeover(x, y, yaw, pose["v_mps"], plan, bool(danger), t_s)
                outs.append(Out("control.manual", {"steering": steering, "throttle": throttle, "plan_seq": -1}))
                if self.stuck_ticks >= self.opt.stuck_s * self.rate_hz:
                    # Boxed in (no arc forward is safe): like a person would, push the chair back onto the lane.
                    rx, ry, ryaw = self.follower.lane_pose_near(x, y)
                    outs.append(Out("sim.reset", {"x_m": rx, "y_m": ry, "yaw_rad": ryaw,
                                                  "reason": "safety driver: boxed in, pushed back onto the lane"}))
                    self.counters["repositions"] += 1
                    self.events.append({"t_s": now_ns / NS, "x_m": x, "y_m": y, "reason": "repositioned"})
                    self.stuck_ticks = 0
        elif self.intervening:
            outs.append(Out("control.manual", {"steering": 0.0, "throttle": 0.0, "plan_seq": -1}))
        if self.ticks % 2 == 1:
            outs.append(Out("sim.safety", {"intervening": self.intervening, "interventions": self.interventions,
                                           "intervention_s": self.total_ns / NS, "reason": self.reason}))
        self.note = (f"{self.interventions} interventions, {self.total_ns / NS:.1f} s"
                     + (f"; TAKING OVER: {self.reason}" if self.intervening else ""))
        return outs

    def _idle(self, v_mps: float, commanded: bool, now_ns: int) -> float:
        """Seconds autonomy has held the vehicle still (0 while it moves, before it first drove, or without a
        fresh command: a pipeline still starting is not a vehicle standing)."""
        if abs(v_mps) > 0.3:
            self.has_driven = True
        if self.intervening or not commanded or not self.has_driven or abs(v_mps) >= self.opt.idle_speed_mps:
            self.idle_since_ns = None
            return 0.0
        if self.idle_since_ns is None:
            self.idle_since_ns = now_ns
        return (now_ns - self.idle_since_ns) / NS


def add_args(p: argparse.ArgumentParser) -> None:
    from drivers_mock.cli_args import add_world_args

    add_world_args(p, condition=False)


def build(args: argparse.Namespace) -> SafetyDriverCore:
    from drivers_mock.cli_args import place_from_args

    place = place_from_args(args)
    return SafetyDriverCore(place.route, place.scene)


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main("safety", build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
