"""Mock WHILL: the simulated plant. Drive commands in, wheel speeds and the true pose out.

Like the real WHILL it applies the last drive command it received for 200 ms and then stops; a fresh
``control.manual`` (a joystick: a person, the expert or the safety driver) overrides ``control.cmd``
(``vehicle.whill.live_command``, the real bridge's rule too). The command becomes wheel speed targets
(``vehicle.whill.command_to_wheels``: throttle sets the speed, steering the curvature), the wheels follow within
their acceleration limits (``drivers_mock.kinematics``), and the pose is integrated at 100 Hz.

Published:

* ``whill.state`` (20 Hz): left/right wheel angular speeds as its encoders report them (rad/s, quantised to the
  WHILL's 0.004 km/h unit), the command being applied and where it came from;
* ``sim.pose`` (50 Hz, simulation only): the true pose and motion, whether the vehicle touches an object
  (``collision``: the move into it was blocked, it stands still against it; a moving agent where it is at this
  ``sim_time_ns`` counts, ``drivers_mock.agents``) and whether any part of it stands off
  the drivable ground (``off_road``: road and sidewalk are drivable).

The world does not jump when this process restarts: run by a launcher (``DEEPIPC_RUN_DIR`` set), it writes the
plant's pose to ``whill_plant.json`` in the run folder at 10 Hz, and a new life (a restart, a promoted standby)
that finds one written within ``RESUME_MAX_AGE_S`` for the same world, route and agents starts from there, standing
still (the real WHILL stops 200 ms after its last command, so a vehicle whose driver restarted stands), instead
of at the route's start, and the simulated clock (``sim_time_ns``, where the moving agents are) goes on from the
last life's plus the time it was away. Anything else (no file, a stale or unreadable one, another place) starts at the start,
and the log says why.

Run it as a process with ``python -m drivers_mock.whill`` (options: ``--help``).
"""

from __future__ import annotations

import argparse
import logging
from typing import Callable

import numpy as np

from drivers_mock.cli_args import add_world_args, place_from_args
from drivers_mock.geo import wrap_pi
from drivers_mock.kinematics import DiffDrive
from drivers_mock.scene import WHILL_FOOTPRINT, Footprint, Scene
from bus.core import Core, Inputs, Out
from bus.files import RunState
from units import NS
from vehicle.whill import (COMMAND_HOLD_S, SPEED_SETTING_MPS, V_MAX_MPS, DriveLimits, command_to_wheels,
                           live_command)

ENCODER_UNIT_MPS = 0.004 / 3.6  # WHILL dataset 1 reports motor speed in 0.004 km/h
STATE_PERIOD_NS = 50_000_000  # whill.state at 20 Hz
POSE_PERIOD_NS = 20_000_000  # sim.pose at 50 Hz
MAX_STEP_S = 0.05  # a late tick integrates at most this much (a stalled process does not jump)
PLANT_FILE = "whill_plant.json"  # in the launcher's run folder: where the plant is, for the next life
PERSIST_PERIOD_NS = 100_000_000  # written at 10 Hz: a restart resumes within 0.13 m at 1.25 m/s
RESUME_MAX_AGE_S = 5.0  # an older plant file is another run's (or this one's long ago): start at the start
log = logging.getLogger(__name__)


class MockWhill(Core):
    name = "mock_whill"
    inputs = {"cmd": "control.cmd", "manual": "control.manual", "reset": "sim.reset"}
    intermittent = ("manual",)  # the joystick is only published while somebody drives with it
    outputs = ("whill.state", "sim.pose")
    rate_hz = 100.0

    def __init__(self, scene: Scene | None, start_pose: tuple[float, float, float], *,
                 limits: DriveLimits = DriveLimits(), footprint: Footprint = WHILL_FOOTPRINT,
                 hold_s: float = COMMAND_HOLD_S, seed: int = 0, battery_pct: float = 95.0):
        super().__init__()
        self.scene = scene
        self.footprint = footprint
        self.hold_s = hold_s
        self.drive = DiffDrive(*start_pose, limits=limits)
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x3111]))
        self.battery = battery_pct
        self.last_ns: int | None = None
        self.t0_ns: int | None = None
        self.next_state_ns = 0
        self.next_pose_ns = 0
        self.collision = False
        self.off_road = False
        self.applied = (0.0, 0.0, "none")
        # Restart persistence (set by ``build`` under a launcher): where the plant was, to start from, and where
        # to write it. Applied at the first step, not at build: a standby is built long before it runs.
        self.place_id: dict = {}
        self.load_plant: Callable[[], dict | None] | None = None
        self.persist: Callable[[dict], None] | None = None
        self.next_persist_ns = 0
        self.resume_sim_ns = 0  # simulated time at the first step (a resumed life's clock continues the last one's)

    # -- for a safety driver or an evaluation: put the vehicle somewhere and stop it -------------------------------
    def reset(self, x: float, y: float, yaw: float) -> None:
        self.drive = DiffDrive(x, y, yaw, limits=self.drive.limits)
        self.collision = False

    def _command(self, inp: Inputs) -> tuple[float, float, str]:
        """(steering, throttle, source) to apply now: manual while it is live, else cmd while live, else stop.
        A command is live for ``hold_s`` after it arrived, if it was valid (``vehicle.whill.live_command``)."""
        return live_command(inp.latest, inp.status, self.hold_s)

    def resume(self, plant: dict | None, wall_ns: int) -> str:
        """Starts from a pose an earlier life wrote, if it is recent and of the same place; says what it did."""
        if plant is None:
            return "no earlier plant state: starting at the start"
        if type(plant.get("wall_ns")) is not int:
            return "the earlier plant state has no wall_ns: starting at the start"
        age = (wall_ns - plant["wall_ns"]) / NS
        if not 0 <= age <= RESUME_MAX_AGE_S:
            return f"the earlier plant state is {age:.1f} s old: starting at the start"
        if plant.get("place") != self.place_id:
            return "the earlier plant state is of another world or route: starting at the start"
        try:
            x, y, yaw, battery = (float(plant[k]) for k in ("x_m", "y_m", "yaw_rad", "battery_pct"))
        except (KeyError, TypeError, ValueError) as e:  # a file of this place, but not whole: nothing to trust
            return f"the earlier plant state is incomplete ({type(e).__name__}: {e}): starting at the start"
        if not all(np.isfinite((x, y, yaw, battery))):
            return "the earlier plant state is not finite: starting at the start"
        self.reset(x, y, yaw)
        self.battery = battery
        sim_ns = plant.get("sim_time_ns")
        if type(sim_ns) is int and sim_ns >= 0:
            # the world's clock ran on while no plant stepped it (agents kept walking): it goes on from there
            self.resume_sim_ns = sim_ns + int(age * NS)
        return f"resumed the plant of {age:.2f} s ago at ({x:.2f}, {y:.2f}), standing"

    def plant_state(self, wall_ns: int) -> dict:
        d = self.drive
        sim_ns = 0 if self.last_ns is None or self.t0_ns is None else self.last_ns - self.t0_ns
        return {"wall_ns": int(wall_ns), "place": self.place_id, "x_m": d.x, "y_m": d.y, "yaw_rad": d.yaw,
                "battery_pct": self.battery, "sim_time_ns": int(sim_ns)}

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        if self.t0_ns is None:
            if self.load_plant is not None:
                log.info("mock_whill: %s", self.resume(self.load_plant(), inp.wall_ns))
            self.t0_ns = now_ns - self.resume_sim_ns
            self.next_state_ns = self.next_pose_ns = now_ns
            self.collision = self.scene is not None and self.scene.collides(self.drive.x, self.drive.y,
                                                                              self.drive.yaw, self.footprint)
            self.off_road = self.scene is not None and self.scene.off_road(self.drive.x, self.drive.y,
                                                                            self.drive.yaw, self.footprint)
        for r in inp.new["reset"]:  # a human put the vehicle somewhere (sim only): there it stands, stopped
            self.reset(r["x_m"], r["y_m"], r["yaw_rad"])
            self.counters["resets"] += 1
        dt = 0.0 if self.last_ns is None else min(MAX_STEP_S, max(0.0, (now_ns - self.last_ns) / NS))
        self.last_ns = now_ns
        steering, throttle, source = self._command(inp)
        self.applied = (steering, throttle, source)
        if dt > 0:
            self._integrate(steering, throttle, dt, (now_ns - self.t0_ns) / NS)
        out = []
        if now_ns >= self.next_pose_ns:
            self.next_pose_ns = _next_due(self.next_pose_ns, now_ns, POSE_PERIOD_NS)
            out.append(self._pose_msg(now_ns))
        if now_ns >= self.next_state_ns:
            self.next_state_ns = _next_due(self.next_state_ns, now_ns, STATE_PERIOD_NS)
            out.append(self._state_msg())
        if self.persist is not None and now_ns >= self.next_persist_ns:
            self.next_persist_ns = now_ns + PERSIST_PERIOD_NS
            self.persist(self.plant_state(inp.wall_ns))
        self.note = (f"{source}: steer {steering:+.2f} throttle {throttle:.2f}; v {self.drive.v:.2f} m/s"
                     + ("; COLLISION" if self.collision else "") + ("; off road" if self.off_road else ""))
        return out

    def wheel_targets(self, steering: float, throttle: float) -> tuple[float, float]:
        """Wheel surface speed targets (left, right) in m/s of the command applied now: what a drive command means
        (``vehicle.whill``). A plant driven by joystick frames on a wire (``emulators.whill``) maps its own."""
        return command_to_wheels(steering, throttle, self.drive.limits)

    def _integrate(self, steering: float, throttle: float, dt: float, t_s: float) -> None:
        d = self.drive
        lt, rt = self.wheel_targets(steering, throttle)
        left, right = d.wheels_toward(lt, rt, dt)
        v, omega = (left + right) / 2, (right - left) / d.limits.track_m
        x, y, yaw = DiffDrive.advance(d.x, d.y, d.yaw, v, omega, dt)
        # The agents at this step's simulated time (the time ``sim.pose`` reports): every consumer sees them there.
        # Only a vehicle that drives can run into one: a pedestrian who walks into a standing WHILL is no crash of
        # its driver (their paths are fixed in time, they do not stop for it).
        t_s = t_s if (throttle > 0 or abs(d.v) > 0.02) else None
        blocked = self.scene is not None and self.scene.collides(x, y, yaw, self.footprint, t_s=t_s)
        if blocked:
            # something is in the way: the move is blocked and the wheels stall
            contact = True
            d.left = d.right = 0.0
        else:
            # touching (within 2 cm) counts as a collision too: the vehicle stands against the object
            contact = self.scene is not None and self.scene.collides(x, y, yaw, self.footprint, margin=0.02,
                                                                     t_s=t_s)
            d.x, d.y, d.yaw = x, y, yaw
            d.left, d.right = left, right
        if contact and not self.collision:
            self.counters["collisions"] += 1
        self.collision = contact
        if blocked:
            return
        was_off = self.off_road
        self.off_road = self.scene is not None and self.scene.off_road(x, y, yaw, self.footprint)
        if self.off_road and not was_off:
            self.counters["off_road"] += 1
        self.battery = max(0.0, self.battery - dt * abs(v) * 0.002)  # ~0.2 % per 100 m

    def _pose_msg(self, now_ns: int) -> Out:
        d = self.drive
        return Out("sim.pose", {
            "x_m": d.x, "y_m": d.y, "yaw_rad": wrap_pi(d.yaw), "v_mps": d.v, "omega_radps": d.omega,
            "collision": bool(self.collision), "off_road": bool(self.off_road),
            "sim_time_ns": int(now_ns - (now_ns if self.t0_ns is None else self.t0_ns)),
        })

    def _state_msg(self) -> Out:
        r = self.drive.limits.wheel_radius_m
        # the encoders report speed in whole WHILL units, with a little jitter from the motor controller
        q = [round((w + self.rng.normal(0, 0.3 * ENCODER_UNIT_MPS)) / ENCODER_UNIT_MPS) * ENCODER_UNIT_MPS / r
             if w != 0.0 else 0.0 for w in (self.drive.left, self.drive.right)]
        steering, throttle, source = self.applied
        return Out("whill.state", {
            "left_radps": q[0], "right_radps": q[1],
            "applied_steering": min(1.0, max(-1.0, steering)), "applied_throttle": min(1.0, max(0.0, throttle)),
            "applied_source": source, "power_on": True, "error_code": 0,
            "battery_pct": round(self.battery, 2), "speed_mode": 4,
        })


def _next_due(due_ns: int, now_ns: int, period_ns: int) -> int:
    """The first time on the grid due + k * period that is after now (late ticks skip, they do not bunch)."""
    return due_ns + period_ns * ((now_ns - due_ns) // period_ns + 1)


# -- process ---------------------------------------------------------------------------------------------------------


def add_args(p: argparse.ArgumentParser) -> None:
    add_world_args(p, condition=False)
    g = p.add_argument_group("mock WHILL")
    g.add_argument("--no-collisions", action="store_true",
                   help="drive through objects (the world is still used for off_road)")
    g.add_argument("--command-hold-s", type=float, default=COMMAND_HOLD_S,
                   help=f"how long a drive command is applied after it arrived (default {COMMAND_HOLD_S})")
    g.add_argument("--max-speed", type=float, default=SPEED_SETTING_MPS,
                   help=f"top-speed setting (the WHILL's speed profile), m/s: throttle 1 drives this fast (default "
                        f"{SPEED_SETTING_MPS}, the paper's speed; at most {V_MAX_MPS})")


def build(args: argparse.Namespace, plant: type[MockWhill] = MockWhill) -> MockWhill:
    place = place_from_args(args)
    if not 0.1 <= args.max_speed <= V_MAX_MPS:
        raise ValueError(f"--max-speed must be between 0.1 and {V_MAX_MPS} m/s, got {args.max_speed}")
    core = plant(place.scene, place.start_pose, limits=DriveLimits(v_max=args.max_speed),
                     hold_s=args.command_hold_s, seed=args.run_seed)
    if args.no_collisions:
        core.scene = _OffRoadOnly(place.scene)
    state = RunState.of_run(PLANT_FILE, log)
    if state is not None:
        core.place_id = {"world": args.world or None, "world_seed": args.world_seed, "route": args.route,
                         "run_seed": args.run_seed, "start": [round(float(v), 6) for v in place.start_pose],
                         "agents": args.agents}
        core.load_plant, core.persist = state.load, state.save
    return core


class _OffRoadOnly:
    """A scene that reports off-road ground but never a collision."""

    def __init__(self, scene: Scene):
        self._scene = scene

    def collides(self, *a, **k) -> bool:
        return False

    def off_road(self, *a, **k) -> bool:
        return self._scene.off_road(*a, **k)


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main(MockWhill.name, build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
