"""A world as one run sees it: the static town plus that run's parked cars and people, with collision queries.

The world file lists *slots* where cars may be parked at the roadside and people may stand; ``place_variation``
fills some of them from a ``run_seed`` (which slots, what stands there, a little jitter, colours and clothes), so
runs of one route differ in their obstacles as the paper's three test days did. Placement is deterministic in
(world, run_seed, keep_clear): every mock process of a run builds the same scene on its own.

``Scene`` holds what the mocks share: the ground grid, all primitives, the run's moving agents
(``drivers_mock.agents``: the world file's and, with ``agents="moving"``, the run's own along the route), and the
footprint tests the WHILL mock uses for collisions and leaving the drivable area. An agent is where it is at a
simulated time: a query given ``t_s`` (seconds of the plant's ``sim_time_ns``) sees the agents there, one without
it sees only what stands still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers_mock import materials as MAT
from drivers_mock.agents import MODES, SIZES, Agent, place_agents
from drivers_mock.primitives import VEHICLE_SIZE, Primitives, compile_objects
from drivers_mock.raster import GroundGrid
from drivers_mock.world import World
from vehicle.whill import BODY_FRONT_M, BODY_HALF_WIDTH_M, BODY_REAR_M

CLEAR_RADIUS_M = 4.0  # nothing is placed this close to a kept-clear point (the start of the route driven)


@dataclass(frozen=True)
class Footprint:
    """The vehicle's outline relative to its reference point (the middle of the drive-wheel axle)."""

    front_m: float = BODY_FRONT_M
    rear_m: float = BODY_REAR_M
    half_width_m: float = BODY_HALF_WIDTH_M

    def rect(self, x: float, y: float, yaw: float) -> tuple[float, float, float, float, float]:
        """(centre x, centre y, yaw, half length, half width) of the outline at a pose."""
        off = (self.front_m - self.rear_m) / 2
        return (x + off * math.cos(yaw), y + off * math.sin(yaw), yaw, (self.front_m + self.rear_m) / 2,
                self.half_width_m)

    def sample_points(self, x: float, y: float, yaw: float) -> np.ndarray:
        """Corners, edge midpoints and centre of the outline: where the ground is checked for being drivable."""
        ca, sa = math.cos(yaw), math.sin(yaw)
        pts = []
        for u in (-self.rear_m, (self.front_m - self.rear_m) / 2, self.front_m):
            for v in (-self.half_width_m, 0.0, self.half_width_m):
                pts.append((x + u * ca - v * sa, y + u * sa + v * ca))
        return np.array(pts)


WHILL_FOOTPRINT = Footprint()


def place_variation(world: World, run_seed: int, static: Primitives,
                    keep_clear: list[tuple[float, float]] = ()) -> list[dict]:
    """The objects a run adds to the world (in world-file form)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(run_seed), 0xCA75]))
    placed: list[dict] = []
    placed_prims: list[Primitives] = []

    def free(x, y, yaw, hl, hw) -> bool:
        if any(math.hypot(x - cx, y - cy) < CLEAR_RADIUS_M + hl for cx, cy in keep_clear):
            return False
        for p in [static] + placed_prims:
            if p.overlaps_rect(x, y, yaw, hl, hw, margin=0.15).any():
                return False
        return True

    # every slot draws all its random numbers whether it is filled or not, so that one slot's outcome (or an edit
    # to one slot) does not reshuffle what every later slot gets
    for s in world.car_slots:
        draw = rng.random()
        kind = s.kinds[int(rng.integers(len(s.kinds)))]
        along = rng.uniform(-0.4, 0.4)
        color = int(rng.integers(len(MAT.CAR_COLORS)))
        if draw >= world.car_probability:
            continue
        yaw = math.radians(s.yaw_deg)
        x, y = s.xy[0] + along * math.cos(yaw), s.xy[1] + along * math.sin(yaw)
        L, W, _ = VEHICLE_SIZE[kind]
        # slots are laid out for a car at the left kerb of its lane; a wider vehicle keeps the same kerb gap, so its
        # centre moves right (toward the middle of the road), a narrower one left
        shift = (W - VEHICLE_SIZE["car"][1]) / 2
        x, y = x + shift * math.sin(yaw), y - shift * math.cos(yaw)
        if not free(x, y, yaw, L / 2, W / 2):
            continue
        o = {"kind": kind, "center": [x, y], "yaw_deg": s.yaw_deg, "color": color}
        placed.append(o)
        placed_prims.append(compile_objects([o]))

    for s in world.person_slots:
        draw = rng.random()
        kind = s.kinds[int(rng.integers(len(s.kinds)))]
        jitter = world.person_jitter_m if s.jitter_m is None else s.jitter_m
        r = jitter * math.sqrt(rng.random())
        a = rng.uniform(0, 2 * math.pi)
        height = float(np.clip(rng.normal(1.68, 0.08), 1.5, 1.9))
        clothes = int(rng.integers(len(MAT.SHIRTS)))
        turn = rng.uniform(-30, 30)
        if draw >= world.person_probability:
            continue
        x, y = s.xy[0] + r * math.cos(a), s.xy[1] + r * math.sin(a)
        yaw = s.yaw_deg + turn
        if kind == "rider":
            o = {"kind": "rider", "center": [x, y], "yaw_deg": yaw, "clothes": clothes}
            hl, hw = 0.9, 0.3
        else:
            o = {"kind": "person", "at": [x, y], "yaw_deg": yaw, "height": height, "clothes": clothes}
            hl = hw = 0.25
        if not free(x, y, math.radians(yaw), hl, hw):
            continue
        placed.append(o)
        placed_prims.append(compile_objects([o]))
    return placed


class Scene:
    def __init__(self, world: World, run_seed: int = 0, *, keep_clear: list[tuple[float, float]] = (),
                 cache_dir: str | Path | None = None, variation: bool = True, agents: str = "static",
                 lane_xy: np.ndarray | None = None):
        if agents not in MODES:
            raise ValueError(f"agents must be one of {', '.join(MODES)}, got {agents!r}")
        self.world = world
        self.run_seed = int(run_seed)
        self.cache_dir = cache_dir
        self.grid = GroundGrid.for_world(world, cache_dir)
        self.static = compile_objects(world.objects)
        self.placed = place_variation(world, run_seed, self.static, list(keep_clear)) if variation else []
        self.prims = Primitives.concat([self.static, compile_objects(self.placed)])
        self.agents_mode = agents
        self.agents: list[Agent] = self._agents(agents, lane_xy, list(keep_clear))

    def _agents(self, mode: str, lane_xy, keep_clear) -> list[Agent]:
        if mode == "static":
            return [a.frozen() for a in self.world.agents]
        own = []
        if lane_xy is not None:
            def free(x, y, yaw, hl, hw):
                return not self.prims.overlaps_rect(x, y, yaw, hl, hw, margin=0.15).any()

            own = place_agents(lane_xy, self.run_seed, self.class_at, free, keep_clear, CLEAR_RADIUS_M)
        return list(self.world.agents) + own

    # -- moving agents -------------------------------------------------------------------------------------------
    def agent_objects_at(self, t_s: float) -> list[dict]:
        """The agents at simulated time ``t_s`` as world-file objects (what the camera draws)."""
        return [a.object_at(t_s) for a in self.agents if a.present_at(t_s)]

    def agent_hit(self, x: float, y: float, yaw: float, t_s: float, footprint: Footprint | None = None,
                  margin: float = 0.0, agents: list[Agent] | None = None) -> Agent | None:
        """The agent (of ``agents``, default all) the vehicle's outline at (x, y, yaw) touches at time ``t_s``
        (within ``margin``), or None."""
        agents = self.agents if agents is None else agents
        if not agents:
            return None
        cx, cy, a, hl, hw = (footprint or WHILL_FOOTPRINT).rect(x, y, yaw)
        reach = math.hypot(hl, hw) + margin
        for ag in agents:
            if not ag.present_at(t_s):
                continue
            ax, ay, _, _ = ag.state_at(t_s)
            if math.hypot(ax - cx, ay - cy) > reach + math.hypot(*SIZES[ag.kind]):
                continue
            if compile_objects([ag.object_at(t_s)]).overlaps_rect(cx, cy, a, hl, hw, margin).any():
                return ag
        return None

    # -- the vehicle in the world ------------------------------------------------------------------------------------
    # Collision queries come every step from the plant, the expert and the safety driver, all near one place:
    # they test a cached neighbourhood (the solid primitives within NEAR_RADIUS_M of a centre) instead of the
    # whole town. The cache is refreshed when a query would reach outside it, so answers are exact.
    NEAR_RADIUS_M = 12.0

    def collides(self, x: float, y: float, yaw: float, footprint: Footprint = WHILL_FOOTPRINT,
                 margin: float = 0.0, t_s: float | None = None) -> bool:
        """Does the outline at (x, y, yaw) touch anything solid (within ``margin``): the standing objects, and
        the agents where they are at ``t_s`` when it is given."""
        if t_s is not None and self.agent_hit(x, y, yaw, t_s, footprint, margin) is not None:
            return True
        cx, cy, a, hl, hw = footprint.rect(x, y, yaw)
        reach = math.hypot(hl + margin, hw + margin)
        c = getattr(self, "_near_centre", None)
        if c is None or math.hypot(cx - c[0], cy - c[1]) + reach > self.NEAR_RADIUS_M:
            self._near_centre = (cx, cy)
            self._near_prims = self.obstacles_near(cx, cy, self.NEAR_RADIUS_M)
        return bool(self._near_prims.overlaps_rect(cx, cy, a, hl, hw, margin).any())

    def off_road(self, x: float, y: float, yaw: float, footprint: Footprint = WHILL_FOOTPRINT) -> bool:
        """True when any part of the outline stands on ground that is not road or sidewalk."""
        return not bool(self.grid.drivable_at(footprint.sample_points(x, y, yaw)).all())

    def class_at(self, xy) -> np.ndarray:
        return self.grid.class_at(np.asarray(xy, np.float64))

    def obstacles_near(self, x: float, y: float, radius: float) -> Primitives:
        """Solid primitives whose footprint comes within ``radius`` of a point (for planners)."""
        p = self.prims
        near = (np.hypot(p.x - x, p.y - y) <= p.radius + radius) & p.solid
        return p.take(np.nonzero(near)[0])

    def count(self, kind: str) -> int:
        """How many objects of a kind this run placed."""
        return sum(1 for o in self.placed if o["kind"] == kind)
