"""``deepipc world``: pictures of a simulated world for a person to look at, and its routes as a file.

    deepipc world --out DIR [--world-seed N [--layout grid|varied] | --world FILE] [--route NAME] [--at-m M]
                  [--run-seed N]
    deepipc world --export-routes FILE.geojson [--export-site FILE.json] [--world-seed N | --world FILE]

writes into DIR:

* ``map.png``: the town from above with its routes (route points as dots, the start circled), the train-val and
  test regions marked, and below it the ground classes and objects in the Cityscapes palette with a legend;
* ``frame.png``: what the camera sees at ``--at-m`` metres along the route, colour | depth | classes, one row
  for noon and one for the evening;
* ``world.json``: the world file itself, to read or edit (``--world`` takes an edited one back).

``--export-routes FILE`` writes every route of the world as a GeoJSON FeatureCollection (RFC 7946: LineStrings of
[lon, lat]), each feature with its ``name``, ``length_m`` (the lane the vehicle drives) and ``split`` (``test`` or
``trainval``), the collection with where the routes come from (``world_seed`` or ``world_file``, and the world's
``content_hash``). It is the route file the localization node reads (``--route-file``), written atomically: the
launcher runs this before the pipeline, so the node follows the same town as the mock devices.

``--export-site FILE`` writes the world's site facts as JSON (``declination_deg``, ``inclination_deg``,
``field_uT``, the ``origin``, and which world they are of), atomically: what a real bridge is told about the site
(``drivers.witmotion --site-file``: its heading filter's declination), so an emulated IMU's bridge uses the
world's declination, not a number copied by hand. With ``--export-routes`` or ``--export-site`` alone no
pictures are made.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from drivers_mock.cli_args import place_from, world_from_args
from drivers_mock.lighting import CONDITIONS, lighting
from drivers_mock.pictures import frame_row, world_map
from drivers_mock.render import Renderer
from drivers_mock.town import LAYOUTS, generate
from drivers_mock.world import DEFAULT_WORLD_SEED, World, WorldError
from bus.files import write_json_atomic
from deepipc.route_file import geojson_routes


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default=None, metavar="DIR", help="folder for map.png, frame.png and world.json")
    p.add_argument("--export-routes", default=None, metavar="FILE",
                   help="write every route of the world to FILE as GeoJSON (what localization's --route-file reads)")
    p.add_argument("--export-site", default=None, metavar="FILE",
                   help="write the world's site facts (magnetic declination, inclination, field, origin) to FILE as "
                        "JSON (what drivers.witmotion --site-file reads)")
    p.add_argument("--world-seed", type=int, default=DEFAULT_WORLD_SEED,
                   help=f"procedural town (default {DEFAULT_WORLD_SEED})")
    p.add_argument("--world", metavar="FILE", default=None, help="a world file instead of --world-seed")
    p.add_argument("--layout", choices=LAYOUTS, default=None,
                   help="the town's streets: grid (the training town's) or varied (curves, offset crossings, a "
                        "plaza); default: the seed's own, grid for seed 0 and varied for every other. With --out, "
                        "world.json drives with --world FILE")
    p.add_argument("--world-cache", metavar="DIR", default=None, help="cache of worlds and their grids")
    p.add_argument("--route", default=None, help="route of the frame (default: the first train-val route)")
    p.add_argument("--at-m", type=float, default=30.0, help="where along the route the frame is taken (m)")
    p.add_argument("--run-seed", type=int, default=0, help="which run's parked cars and people to show")


def pose_along(path: np.ndarray, s_m: float) -> tuple[float, float, float]:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    t = min(max(s_m, 0.0), s[-1] - 0.5)
    x, y = np.interp(t, s, path[:, 0]), np.interp(t, s, path[:, 1])
    x2, y2 = np.interp(t + 0.5, s, path[:, 0]), np.interp(t + 0.5, s, path[:, 1])
    return float(x), float(y), math.atan2(y2 - y, x2 - x)


def routes_collection(world: World, world_file: str | None = None) -> dict:
    """Every route of ``world`` as a GeoJSON FeatureCollection, saying which world they are of."""
    where = {"world_file": str(world_file)} if world_file else {"world_seed": world.seed}
    return geojson_routes(((r.name, r.latlon, {"length_m": round(r.length_m, 3), "split": r.region})
                           for r in world.routes.values()),
                          {"source": "deepipc world --export-routes", **where, "content_hash": world.content_hash})


def export_routes(world: World, path: str | Path, world_file: str | None = None) -> Path:
    path = Path(path)
    write_json_atomic(path, routes_collection(world, world_file))
    return path


def site_facts(world: World, world_file: str | None = None) -> dict:
    """What a site survey would say of ``world``: its geomagnetic field and origin, and which world it is."""
    where = {"world_file": str(world_file)} if world_file else {"world_seed": world.seed}
    o = world.origin
    return {"declination_deg": world.declination_deg, "inclination_deg": world.inclination_deg,
            "field_uT": world.field_uT, "origin": {"lat_deg": o.lat_deg, "lon_deg": o.lon_deg, "alt_m": o.alt_m},
            "source": "deepipc world --export-site", **where, "content_hash": world.content_hash}


def export_site(world: World, path: str | Path, world_file: str | None = None) -> Path:
    path = Path(path)
    write_json_atomic(path, site_facts(world, world_file))
    return path


def run(args: argparse.Namespace) -> int:
    if not (args.out or args.export_routes or args.export_site):
        print("deepipc world: give --out DIR (pictures) and/or --export-routes FILE (the routes) and/or "
              "--export-site FILE (the site's facts)", file=sys.stderr)
        return 2
    try:
        if args.layout and args.world:
            raise WorldError("--layout makes a town from --world-seed; a --world file has its own streets")
        world = world_from_args(args) if not args.layout else World.from_dict(
            generate(args.world_seed, args.layout), source=f"world seed {args.world_seed}, {args.layout} layout")
        if args.export_routes:
            print(export_routes(world, args.export_routes, args.world or None))
        if args.export_site:
            print(export_site(world, args.export_site, args.world or None))
        if not args.out:
            return 0
        place = place_from(world, args.route, args.run_seed, cache_dir=args.world_cache)
    except WorldError as e:
        print(f"deepipc world: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = place.scene
    world.save(out / "world.json")
    aerial = scene.grid.colour(lighting("noon"), args.world_cache)
    cv2.imwrite(str(out / "map.png"), world_map(scene, aerial))
    pose = pose_along(place.route.path_xy, args.at_m)
    rows = []
    for cond in CONDITIONS:
        r = Renderer(scene, lighting(cond, args.run_seed), seed=args.run_seed)
        rows.append(frame_row(r.render(*pose), f"{cond} - {place.route.name} at {args.at_m:g} m"))
    img = np.concatenate(rows, axis=0)
    cv2.imwrite(str(out / "frame.png"), cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2),
                                                   interpolation=cv2.INTER_AREA))
    for name in ("map.png", "frame.png", "world.json"):
        print(out / name)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="deepipc world", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
