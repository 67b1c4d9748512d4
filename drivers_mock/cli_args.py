"""Command-line options shared by every process that uses the simulated world, and turning them into a scene.

All mock devices of one run must build the same scene (the same obstacles in the same places), so they all take
the same world options and derive everything from them: ``--world-seed`` (or ``--world FILE``), ``--route``,
``--run-seed``, ``--start-pose`` (where the vehicle starts is kept clear of obstacles) and ``--agents``
(``moving``, the default: pedestrians, cyclists and cars move, and the run adds its own along the route;
``static``: the world file's agents stand still and the run adds none, the runs before moving agents).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from drivers_mock.agents import DEFAULT_MODE as DEFAULT_AGENTS, add_agents_arg
from drivers_mock.lighting import CONDITIONS
from drivers_mock.scene import Scene
from drivers_mock.world import DEFAULT_WORLD_SEED, WorldRoute, World, WorldError, resolve_world


def add_world_source(g) -> None:
    """Which world: ``--world-seed`` (a procedural town) or ``--world FILE`` (a world file a person may have
    edited: its streets, parked cars, agents), and ``--world-cache``. The same three options on every process and
    study command that uses the world (``world_from_args`` reads them)."""
    g.add_argument("--world-seed", type=int, default=DEFAULT_WORLD_SEED,
                   help=f"procedural town to use (default {DEFAULT_WORLD_SEED})")
    g.add_argument("--world", metavar="FILE", default=None,
                   help="a world file (JSON, e.g. from 'deepipc world') to use instead of the town of --world-seed")
    g.add_argument("--world-cache", metavar="DIR", default=None,
                   help="where generated worlds and their grids are cached (default $DEEPIPC_CACHE_DIR or "
                        "~/.cache/deepipc)")


def add_world_args(p: argparse.ArgumentParser, *, route: bool = True, condition: bool = True) -> None:
    g = p.add_argument_group("simulated world")
    add_world_source(g)
    if route:
        g.add_argument("--route", default=None, help="route to drive (default: the first train-val route)")
        g.add_argument("--start-pose", metavar="X,Y,YAW_DEG", default=None, type=parse_pose,
                       help="start here (world metres, yaw counter-clockwise from east) instead of the route's "
                            "first point")
        g.add_argument("--run-seed", type=int, default=0,
                       help="which run: places parked cars and people and seeds the sensor noise (default 0)")
        add_agents_arg(g)
    if condition:
        g.add_argument("--condition", choices=CONDITIONS, default="noon", help="lighting (default noon)")


def parse_pose(text: str) -> tuple[float, float, float]:
    try:
        x, y, yaw_deg = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,YAW_DEG (three numbers), got {text!r}") from None
    return x, y, math.radians(yaw_deg)


def world_from_args(args: argparse.Namespace) -> World:
    return resolve_world(getattr(args, "world", None), getattr(args, "world_seed", None),
                         getattr(args, "world_cache", None))


def pick_route(world: World, name: str | None) -> WorldRoute:
    if name is None:
        names = world.route_names("trainval") or list(world.routes)
        if not names:
            raise WorldError(f"{world.source}: has no routes")
        return world.route(names[0])
    return world.route(name)


@dataclass
class SimPlace:
    """Where a run happens: the world, the route, the start pose and the scene (world + this run's obstacles)."""

    world: World
    route: WorldRoute
    start_pose: tuple[float, float, float]
    scene: Scene


def place_from(world: World, route: str | WorldRoute | None = None, run_seed: int = 0,
               start_pose: tuple[float, float, float] | None = None, cache_dir=None,
               agents: str = "static") -> SimPlace:
    r = route if isinstance(route, WorldRoute) else pick_route(world, route)
    pose = start_pose if start_pose is not None else r.start_pose
    scene = Scene(world, run_seed, keep_clear=[(pose[0], pose[1])], cache_dir=cache_dir, agents=agents,
                  lane_xy=r.path_xy)
    return SimPlace(world, r, pose, scene)


def place_from_args(args: argparse.Namespace) -> SimPlace:
    return place_from(world_from_args(args), getattr(args, "route", None), getattr(args, "run_seed", 0),
                      getattr(args, "start_pose", None), getattr(args, "world_cache", None),
                      getattr(args, "agents", DEFAULT_AGENTS))
