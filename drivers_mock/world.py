"""The simulated town as data: a JSON world file, its validation, routes and the per-seed cache.

A world file is plain JSON that a person can read and edit (``deepipc world --out DIR`` draws it). Its parts:

* ``origin`` (lat/lon/alt of world (0, 0)) and ``magnetic`` (declination, inclination, field strength: what the
  mock IMU's magnetometer sees);
* ``extent_m`` [x_min, y_min, x_max, y_max] and ``cell_m``, the resolution of the rasterised ground grid;
* ``regions``: named rectangles, ``trainval`` and ``test`` (as the paper's map: separate areas);
* ``ground``: areas painted in order onto the ground grid (later ones on top), each with a class and a material
  (``drivers_mock.materials.GROUND``: what it looks like);
* ``markings``: paint on the road (colour only, the class stays road);
* ``objects``: everything that stands up (buildings, walls, fences, poles, trees, parked cars, people...);
* ``variation``: candidate places for parked cars and people, filled per run from a ``run_seed``;
* ``agents`` (optional): moving agents, pedestrians (``person``), cyclists (``rider``) and cars on a path with a
  speed, a start time and pauses (``drivers_mock.agents``); ``--agents static`` stands them where they start;
* ``routes``: lists of route points (lat/lon, about 12 m apart) with the lane centre line the expert follows;
* ``sensor_trouble`` (optional): a scenario's sensor trouble, effect names or presets of ``drivers_mock.trouble``
  (``["gnss.multipath", "mag.disturbance"]``) that every run in this world has.

Coordinates are metres in the world frame (x east, y north); angles ``yaw_deg`` counter-clockwise from east.
Loading validates everything and names the first problem with its place in the file
(``objects[17].center: expected [x, y]``), so a hand edit that breaks the file says what broke.

``world_for_seed(seed)`` generates the procedural town of that seed (``drivers_mock.town``) once and keeps the
file in the cache directory (``$DEEPIPC_CACHE_DIR`` or ``~/.cache/deepipc``), next to the rasterised grids.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from atomic_file import write_bytes_atomic
from drivers_mock import classes as C
from drivers_mock.agents import Agent, AgentError, read_agent
from drivers_mock.geo import GeoOrigin
from drivers_mock.materials import GROUND as _GROUND
from drivers_mock.trouble import TroubleError, parse_spec

GROUND_MATERIALS = tuple(_GROUND)

FORMAT = "deepipc-world"
VERSION = 1
DEFAULT_WORLD_SEED = 0
REGION_NAMES = ("trainval", "test")
CACHE_ENV = "DEEPIPC_CACHE_DIR"


class WorldError(ValueError):
    """A world file that cannot be used; the message names the file and what is wrong where."""


def default_cache_dir() -> Path:
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "deepipc"


# ---------------------------------------------------------------------------------------------------------------
# field readers: each names the place in the file when the value is wrong


def _num(v: Any, where: str, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise WorldError(f"{where}: expected a finite number, got {v!r}")
    if lo is not None and v < lo:
        raise WorldError(f"{where}: {v} is below the minimum {lo}")
    if hi is not None and v > hi:
        raise WorldError(f"{where}: {v} is above the maximum {hi}")
    return float(v)


def _int(v: Any, where: str, lo: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise WorldError(f"{where}: expected an integer >= {lo}, got {v!r}")
    return v


def _vec(v: Any, where: str, n: int) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise WorldError(f"{where}: expected a list of {n} numbers, got {v!r}")
    return tuple(_num(x, f"{where}[{i}]") for i, x in enumerate(v))


def _points(v: Any, where: str, min_len: int) -> np.ndarray:
    if not isinstance(v, list) or len(v) < min_len:
        raise WorldError(f"{where}: expected a list of at least {min_len} [x, y] points")
    return np.array([_vec(p, f"{where}[{i}]", 2) for i, p in enumerate(v)], dtype=np.float64)


def _rect(v: Any, where: str) -> tuple[float, float, float, float]:
    r = _vec(v, where, 4)
    if not (r[2] > r[0] and r[3] > r[1]):
        raise WorldError(f"{where}: expected [x_min, y_min, x_max, y_max] with max > min, got {list(r)}")
    return r


def _map(v: Any, where: str) -> dict:
    if not isinstance(v, dict):
        raise WorldError(f"{where}: expected a JSON object, got {type(v).__name__}")
    return v


def _get(d: dict, key: str, where: str) -> Any:
    if key not in d:
        raise WorldError(f"{where}: missing {key!r}")
    return d[key]


# ---------------------------------------------------------------------------------------------------------------
# objects: the kinds a world file may hold and their fields (name -> (reader, default or REQUIRED))

REQUIRED = object()
_V2 = lambda v, w: _vec(v, w, 2)  # noqa: E731
_POS = lambda v, w: _num(v, w, lo=1e-3)  # noqa: E731
_ANY = lambda v, w: _num(v, w)  # noqa: E731
_IDX = lambda v, w: _int(v, w)  # noqa: E731

OBJECT_FIELDS: dict[str, dict[str, tuple]] = {
    "building": {"center": (_V2, REQUIRED), "size": (_V2, REQUIRED), "height": (_POS, REQUIRED),
                 "yaw_deg": (_ANY, 0.0), "style": (_IDX, 0)},
    "wall": {"from": (_V2, REQUIRED), "to": (_V2, REQUIRED), "height": (_POS, REQUIRED),
             "thickness": (_POS, 0.2), "style": (_IDX, 0)},
    "fence": {"from": (_V2, REQUIRED), "to": (_V2, REQUIRED), "height": (_POS, REQUIRED),
              "thickness": (_POS, 0.06), "style": (_IDX, 0)},
    "hedge": {"center": (_V2, REQUIRED), "size": (_V2, REQUIRED), "height": (_POS, REQUIRED),
              "yaw_deg": (_ANY, 0.0)},
    "bush": {"at": (_V2, REQUIRED), "radius": (_POS, REQUIRED), "height": (_POS, REQUIRED)},
    "tree": {"at": (_V2, REQUIRED), "trunk_radius": (_POS, 0.15), "crown_radius": (_POS, REQUIRED),
             "crown_base": (_POS, REQUIRED), "crown_top": (_POS, REQUIRED), "style": (_IDX, 0)},
    "pole": {"at": (_V2, REQUIRED), "radius": (_POS, 0.08), "height": (_POS, REQUIRED), "style": (_IDX, 0)},
    "traffic_sign": {"at": (_V2, REQUIRED), "yaw_deg": (_ANY, 0.0), "height": (_POS, 2.2), "style": (_IDX, 0)},
    "traffic_light": {"at": (_V2, REQUIRED), "yaw_deg": (_ANY, 0.0), "height": (_POS, 3.0)},
    "car": {"center": (_V2, REQUIRED), "yaw_deg": (_ANY, 0.0), "color": (_IDX, 0)},
    "truck": {"center": (_V2, REQUIRED), "yaw_deg": (_ANY, 0.0), "color": (_IDX, 0)},
    "bus": {"center": (_V2, REQUIRED), "yaw_deg": (_ANY, 0.0), "color": (_IDX, 0)},
    "motorcycle": {"center": (_V2, REQUIRED), "yaw_deg": (_ANY, 0.0), "color": (_IDX, 0)},
    "bicycle": {"center": (_V2, REQUIRED), "yaw_deg": (_ANY, 0.0), "color": (_IDX, 0)},
    "person": {"at": (_V2, REQUIRED), "yaw_deg": (_ANY, 0.0), "height": (_POS, 1.7), "clothes": (_IDX, 0)},
    "rider": {"center": (_V2, REQUIRED), "yaw_deg": (_ANY, 0.0), "clothes": (_IDX, 0)},
}


def _read_object(o: Any, where: str) -> dict[str, Any]:
    o = _map(o, where)
    kind = _get(o, "kind", where)
    if kind not in OBJECT_FIELDS:
        raise WorldError(f"{where}.kind: unknown kind {kind!r}; known: {', '.join(OBJECT_FIELDS)}")
    out: dict[str, Any] = {"kind": kind}
    spec = OBJECT_FIELDS[kind]
    for name, (reader, default) in spec.items():
        if name in o:
            out[name] = reader(o[name], f"{where}.{name}")
        elif default is REQUIRED:
            raise WorldError(f"{where} ({kind}): missing {name!r}")
        else:
            out[name] = default
    unknown = set(o) - set(spec) - {"kind"}
    if unknown:
        raise WorldError(f"{where} ({kind}): unknown field(s) {', '.join(sorted(unknown))}")
    if kind == "tree" and not out["crown_top"] > out["crown_base"]:
        raise WorldError(f"{where} (tree): crown_top must be above crown_base")
    if kind in ("wall", "fence") and math.dist(out["from"], out["to"]) < 1e-3:
        raise WorldError(f"{where} ({kind}): 'from' and 'to' are the same point")
    return out


# ---------------------------------------------------------------------------------------------------------------
# the parsed world


@dataclass(frozen=True)
class Shape:
    """An area of the ground: a polygon, or a polyline with a width (paths, painted lines), optionally dashed."""

    points: np.ndarray  # (N, 2) world metres
    width: float | None = None  # None: a polygon
    dash: tuple[float, float] | None = None  # (on, off) metres along a line


@dataclass(frozen=True)
class GroundArea:
    cls: int
    material: str
    shape: Shape


@dataclass(frozen=True)
class Marking:
    color: str  # white | yellow
    shape: Shape


@dataclass(frozen=True)
class WorldRoute:
    """A route: route points as lat/lon (what the pipeline is given) and in world metres, plus the lane centre
    line an expert drives along (dense, ~1 m spacing)."""

    name: str
    region: str
    latlon: np.ndarray  # (N, 2) degrees
    xy: np.ndarray  # (N, 2) world metres, from latlon with the paper's equations
    path_xy: np.ndarray  # (M, 2) lane centre line, world metres

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.path_xy, axis=0), axis=1).sum())

    @property
    def start_pose(self) -> tuple[float, float, float]:
        """(x, y, yaw): at the first route point, facing the second."""
        d = self.xy[1] - self.xy[0]
        return float(self.xy[0, 0]), float(self.xy[0, 1]), math.atan2(d[1], d[0])

    def path_index(self, k: int) -> int:
        """The index of the lane centre line's point nearest to route point ``k``."""
        return int(np.argmin(np.linalg.norm(self.path_xy - self.xy[k], axis=1)))

    def section(self, first: int, last: int) -> "WorldRoute":
        """The part of the route from route point ``first`` to route point ``last`` (0-based, inclusive): a
        drive that starts at standstill somewhere along the route, as after a stop or a safety-driver
        intervention. The lane centre line is cut at its points nearest to the two route points."""
        n = len(self.xy)
        if not (0 <= first < last < n):
            raise WorldError(f"route {self.name}: a section needs 0 <= first < last < {n}, got {first}..{last}")
        i0, i1 = self.path_index(first), self.path_index(last)
        if i1 - i0 < 2:
            raise WorldError(f"route {self.name}: route points {first}..{last} cut no lane between them")
        return WorldRoute(self.name, self.region, self.latlon[first:last + 1], self.xy[first:last + 1],
                     self.path_xy[i0:i1 + 1])


@dataclass(frozen=True)
class Slot:
    xy: tuple[float, float]
    yaw_deg: float
    kinds: tuple[str, ...]  # what may stand there
    jitter_m: float | None = None  # people: how far from ``xy`` a run may place them (None: the world's default)


@dataclass
class World:
    seed: int | None
    origin: GeoOrigin
    declination_deg: float
    inclination_deg: float
    field_uT: float
    extent: tuple[float, float, float, float]
    cell_m: float
    regions: dict[str, tuple[float, float, float, float]]
    ground: list[GroundArea]
    markings: list[Marking]
    objects: list[dict[str, Any]]
    car_slots: list[Slot]
    car_probability: float
    person_slots: list[Slot]
    person_probability: float
    person_jitter_m: float
    routes: dict[str, WorldRoute]
    source: str = "<dict>"
    raw: dict[str, Any] = field(default_factory=dict, repr=False)
    sensor_trouble: frozenset[str] = frozenset()  # the scenario's effects (drivers_mock.trouble names)
    agents: tuple[Agent, ...] = ()  # the scenario's moving agents (every run in this world has them)

    # -- routes ----------------------------------------------------------------------------------------------
    def route(self, name: str) -> WorldRoute:
        try:
            return self.routes[name]
        except KeyError:
            raise WorldError(f"{self.source}: unknown route {name!r}; this world has: "
                             f"{', '.join(self.routes) or 'no routes'}") from None

    def route_names(self, region: str | None = None) -> list[str]:
        if region is not None and region not in self.regions:
            raise WorldError(f"{self.source}: unknown region {region!r}; known: {', '.join(self.regions)}")
        return [n for n, r in self.routes.items() if region is None or r.region == region]

    # -- identity ----------------------------------------------------------------------------------------------
    @property
    def content_hash(self) -> str:
        """A digest of the file's content: names the raster cache of this world."""
        return hashlib.sha1(json.dumps(self.raw, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        return self.raw

    def save(self, path: str | Path) -> Path:
        # Atomic: processes starting together never read a half written world (each may generate the same one).
        return write_bytes_atomic(path, json.dumps(self.raw, indent=1).encode())

    # -- parsing -----------------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: Any, source: str = "<dict>") -> "World":
        try:
            return cls._parse(d, source)
        except WorldError as e:
            raise WorldError(f"{source}: {e}") from None

    @classmethod
    def _parse(cls, d: Any, source: str) -> "World":
        d = _map(d, "world")
        if d.get("format") != FORMAT:
            raise WorldError(f"format: expected {FORMAT!r}, got {d.get('format')!r} (is this a world file?)")
        if d.get("version") != VERSION:
            raise WorldError(f"version: this program reads version {VERSION}, the file is {d.get('version')!r}")
        o = _map(_get(d, "origin", "world"), "origin")
        origin = GeoOrigin(_num(_get(o, "lat_deg", "origin"), "origin.lat_deg", -85, 85),
                           _num(_get(o, "lon_deg", "origin"), "origin.lon_deg", -180, 180),
                           _num(o.get("alt_m", 0.0), "origin.alt_m"))
        mag = _map(_get(d, "magnetic", "world"), "magnetic")
        extent = _rect(_get(d, "extent_m", "world"), "extent_m")
        cell = _num(_get(d, "cell_m", "world"), "cell_m", 0.02, 1.0)
        ncells = (extent[2] - extent[0]) * (extent[3] - extent[1]) / cell ** 2
        if ncells > 60e6:
            raise WorldError(f"extent_m/cell_m: the ground grid would have {ncells / 1e6:.0f} M cells (max 60 M)")
        regions_raw = _map(_get(d, "regions", "world"), "regions")
        regions = {name: _rect(r, f"regions.{name}") for name, r in regions_raw.items()}

        ground = []
        for i, g in enumerate(_get(d, "ground", "world")):
            w = f"ground[{i}]"
            g = _map(g, w)
            cls_id = _class(_get(g, "class", w), f"{w}.class")
            material = g.get("material", C.NAMES[cls_id])
            if material not in GROUND_MATERIALS:
                raise WorldError(f"{w}.material: unknown material {material!r}; known: {', '.join(GROUND_MATERIALS)}")
            ground.append(GroundArea(cls_id, material, _area(g, w)))
        markings = []
        for i, m in enumerate(d.get("markings", [])):
            w = f"markings[{i}]"
            m = _map(m, w)
            color = m.get("color", "white")
            if color not in ("white", "yellow"):
                raise WorldError(f"{w}.color: expected 'white' or 'yellow', got {color!r}")
            markings.append(Marking(color, _area(m, w, dashes=True)))
        objects = [_read_object(o, f"objects[{i}]") for i, o in enumerate(_get(d, "objects", "world"))]

        var = _map(d.get("variation", {}), "variation")
        cars = _map(var.get("parked_cars", {"slots": []}), "variation.parked_cars")
        people = _map(var.get("people", {"slots": []}), "variation.people")
        car_slots = [_slot(s, f"variation.parked_cars.slots[{i}]", vehicle=True)
                     for i, s in enumerate(cars.get("slots", []))]
        person_slots = [_slot(s, f"variation.people.slots[{i}]", vehicle=False)
                        for i, s in enumerate(people.get("slots", []))]

        routes: dict[str, WorldRoute] = {}
        for i, r in enumerate(_get(d, "routes", "world")):
            w = f"routes[{i}]"
            r = _map(r, w)
            name = _get(r, "name", w)
            if not isinstance(name, str) or not name:
                raise WorldError(f"{w}.name: expected a non-empty string")
            if name in routes:
                raise WorldError(f"{w}.name: duplicate route name {name!r}")
            region = _get(r, "region", w)
            if region not in regions:
                raise WorldError(f"{w}.region: unknown region {region!r}; known: {', '.join(regions)}")
            pts = _get(r, "points", w)
            if not isinstance(pts, list) or len(pts) < 2:
                raise WorldError(f"{w}.points: a route needs at least 2 [lat, lon] points")
            latlon = np.array([_vec(p, f"{w}.points[{j}]", 2) for j, p in enumerate(pts)], dtype=np.float64)
            xy = origin.to_xy(latlon)
            if np.any(np.linalg.norm(np.diff(xy, axis=0), axis=1) < 0.5):
                raise WorldError(f"{w}.points: two consecutive route points closer than 0.5 m")
            path = _points(r["path"], f"{w}.path", 2) if "path" in r else _densify(xy, 1.0)
            routes[name] = WorldRoute(name, region, latlon, xy, path)

        seed = d.get("seed")
        if seed is not None:
            seed = _int(seed, "seed")
        trouble = d.get("sensor_trouble", [])
        if not isinstance(trouble, list):
            raise WorldError(f"sensor_trouble: expected a list of effect names, got {trouble!r}")
        try:
            trouble = parse_spec(trouble, "sensor_trouble")
        except TroubleError as e:
            raise WorldError(str(e)) from None
        agents_raw = d.get("agents", [])
        if not isinstance(agents_raw, list):
            raise WorldError(f"agents: expected a list of agents, got {type(agents_raw).__name__}")
        try:
            agents = tuple(read_agent(a, f"agents[{i}]") for i, a in enumerate(agents_raw))
        except AgentError as e:
            raise WorldError(str(e)) from None
        return cls(
            seed=seed, origin=origin,
            declination_deg=_num(_get(mag, "declination_deg", "magnetic"), "magnetic.declination_deg", -30, 30),
            inclination_deg=_num(_get(mag, "inclination_deg", "magnetic"), "magnetic.inclination_deg", -90, 90),
            field_uT=_num(_get(mag, "total_uT", "magnetic"), "magnetic.total_uT", 10, 100),
            extent=extent, cell_m=cell, regions=regions, ground=ground, markings=markings, objects=objects,
            car_slots=car_slots, car_probability=_num(cars.get("probability", 0.0), "variation.parked_cars."
                                                      "probability", 0, 1),
            person_slots=person_slots,
            person_probability=_num(people.get("probability", 0.0), "variation.people.probability", 0, 1),
            person_jitter_m=_num(people.get("jitter_m", 0.0), "variation.people.jitter_m", 0, 5),
            routes=routes, source=source, raw=d, sensor_trouble=trouble, agents=agents)


def _class(name: Any, where: str) -> int:
    if not isinstance(name, str):
        raise WorldError(f"{where}: expected a class name")
    try:
        return C.class_id(name)
    except ValueError as e:
        raise WorldError(f"{where}: {e}") from None


def _area(g: dict, where: str, dashes: bool = False) -> Shape:
    if "rect" in g:
        x0, y0, x1, y1 = _rect(g["rect"], f"{where}.rect")
        return Shape(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64))
    if "polygon" in g:
        return Shape(_points(g["polygon"], f"{where}.polygon", 3))
    if "line" in g:
        pts = _points(g["line"], f"{where}.line", 2)
        width = _num(_get(g, "width", where), f"{where}.width", 0.01, 50)
        dash = None
        if "dash" in g:
            if not dashes:
                raise WorldError(f"{where}: 'dash' is only for markings")
            on, off = _vec(g["dash"], f"{where}.dash", 2)
            if on <= 0 or off < 0:
                raise WorldError(f"{where}.dash: expected [on > 0, off >= 0] metres")
            dash = (on, off)
        return Shape(pts, width, dash)
    raise WorldError(f"{where}: needs 'rect' [x_min, y_min, x_max, y_max], 'polygon' [[x, y], ...] or "
                     f"'line' [[x, y], ...] with 'width'")


def _slot(s: Any, where: str, vehicle: bool) -> Slot:
    s = _map(s, where)
    xy = _vec(_get(s, "center" if vehicle else "at", where), f"{where}.{'center' if vehicle else 'at'}", 2)
    kinds = s.get("kinds", ["car"] if vehicle else ["person"])
    if not isinstance(kinds, list) or not kinds:
        raise WorldError(f"{where}.kinds: expected a non-empty list of object kinds")
    kinds = tuple(kinds)
    allowed = ("car", "truck", "bus", "motorcycle", "bicycle") if vehicle else ("person", "rider")
    for k in kinds:
        if k not in allowed:
            raise WorldError(f"{where}.kinds: {k!r} cannot stand in this slot; allowed: {', '.join(allowed)}")
    for k in kinds:
        if k not in OBJECT_FIELDS:
            raise WorldError(f"{where}.kinds: unknown kind {k!r}")
    jitter = _num(s["jitter_m"], f"{where}.jitter_m", 0, 5) if "jitter_m" in s else None
    return Slot((xy[0], xy[1]), _num(s.get("yaw_deg", 0.0), f"{where}.yaw_deg"), kinds, jitter)


def _densify(xy: np.ndarray, step: float) -> np.ndarray:
    out = [xy[0]]
    for a, b in zip(xy[:-1], xy[1:]):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
        out.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return np.array(out)


# ---------------------------------------------------------------------------------------------------------------
# loading


def load_world(path: str | Path) -> World:
    """Reads and validates a world file; WorldError names the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise WorldError(f"world file {str(path)!r} does not exist")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise WorldError(f"{path}: not valid JSON ({e})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise WorldError(f"{path}: cannot read ({e})") from None
    return World.from_dict(d, source=str(path))


def world_file_for_seed(seed: int, cache_dir: str | Path | None = None) -> Path:
    from drivers_mock import town

    folder = f"seed-{seed}-{town.generator_version(seed)}"
    return Path(cache_dir or default_cache_dir()) / "worlds" / folder / "world.json"


def world_for_seed(seed: int = DEFAULT_WORLD_SEED, cache_dir: str | Path | None = None) -> World:
    """The procedural town of ``seed``: read from the cache, generated (and cached) the first time."""
    from drivers_mock import town

    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise WorldError(f"world seed must be a non-negative integer, got {seed!r}")
    path = world_file_for_seed(seed, cache_dir)
    if path.is_file():
        try:
            return load_world(path)
        except WorldError:
            pass  # a stale or damaged cache entry: make it again
    world = World.from_dict(town.generate(seed), source=f"world seed {seed}")
    world.save(path)
    world.source = str(path)
    return world


def recorded_in(meta: dict, world: World) -> bool:
    """Whether a recording (or an evaluation) whose metadata is ``meta`` was made in ``world``: by the world's
    content hash where it was recorded (a world file and the town of its seed differ in it, and an edited file
    differs from its original), else by the world seed (older recordings; None there means unknown and matches)."""
    recorded = meta.get("world_hash")
    if recorded:
        return recorded == world.content_hash
    return meta.get("world_seed") in (None, world.seed)


def resolve_world(world_file: str | Path | None = None, world_seed: int | None = None,
                  cache_dir: str | Path | None = None) -> World:
    """A world file when one is named, else the town of ``world_seed`` (default seed when None)."""
    if world_file:
        return load_world(world_file)
    return world_for_seed(DEFAULT_WORLD_SEED if world_seed is None else world_seed, cache_dir)
