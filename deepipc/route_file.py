"""Route files: reading the routes a vehicle is given, and writing them as GeoJSON.

Two formats are read, told apart by their content:

* GeoJSON (RFC 7946): a ``FeatureCollection`` of ``LineString`` features, each named by ``properties.name``; a
  single ``Feature``; or a bare ``LineString``. Its coordinates are ``[lon, lat]`` (an altitude after them is
  ignored) -- the other way round from the project's own format, so a file with ``[lat, lon]`` is refused where
  that shows (a "latitude" beyond +-90).
* The project's route JSON: ``{"name": ..., "points": [[lat, lon], ...]}``.

A route without a name is named after the file (``campus.geojson`` holds route ``campus``). Every problem is a
:class:`RouteFileError` naming the file and what is wrong where. Pure: JSON and NumPy only, usable by the
localization node and the study alike.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable

from .route import GeoRoute

GEOJSON_TYPES = ("FeatureCollection", "Feature", "LineString")


class RouteFileError(ValueError):
    """A route file that cannot be used; the message names the file and what is wrong."""


def read_routes(path: str | Path) -> dict[str, GeoRoute]:
    """Every route of the file, by name, in the file's order."""
    path = Path(path)
    if not path.is_file():
        raise RouteFileError(f"route file not found: {path}")
    try:
        doc = json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RouteFileError(f"route file {path} is not JSON: {e}") from None
    try:
        named = _routes_of(doc, path.stem)
    except ValueError as e:
        raise RouteFileError(f"route file {path}: {e}") from None
    if not named:
        raise RouteFileError(f"route file {path}: holds no route (an empty FeatureCollection)")
    return named


def read_route(path: str | Path, name: str | None = None) -> GeoRoute:
    """The route ``name`` of the file; without a name, its only route."""
    routes = read_routes(path)
    if name:
        if name not in routes:
            raise RouteFileError(f"route file {path}: no route named {name!r}; it has: {', '.join(routes)}")
        return routes[name]
    if len(routes) > 1:
        raise RouteFileError(f"route file {path}: holds {len(routes)} routes ({', '.join(routes)}); name the one "
                             f"to drive")
    return next(iter(routes.values()))


def _routes_of(doc: Any, stem: str) -> dict[str, GeoRoute]:
    """The routes of a parsed file. GeoRoute's own checks (at least two points, not all in one place) name the
    route; read_routes adds the file to every message."""
    if not isinstance(doc, dict):
        raise ValueError(f"expected a JSON object (GeoJSON or {{\"name\": ..., \"points\": ...}}), got "
                         f"{type(doc).__name__}")
    kind = doc.get("type")
    if kind is None and "points" in doc:
        name = doc.get("name", stem)
        if not isinstance(name, str) or not name:
            raise ValueError(f"'name' must be a non-empty string, got {name!r}")
        points = _coordinates(doc["points"], "points", lat_first=True)
        return {name: GeoRoute(name, points)}
    if kind == "FeatureCollection":
        features = doc.get("features")
        if not isinstance(features, list):
            raise ValueError("a FeatureCollection needs a 'features' list")
        out: dict[str, GeoRoute] = {}
        for i, f in enumerate(features):
            where = f"features[{i}]"
            if not isinstance(f, dict) or f.get("type") != "Feature":
                raise ValueError(f"{where}: expected a Feature, got {_kind(f)}")
            name = _feature_name(f, where, stem if len(features) == 1 else None)
            if name in out:
                raise ValueError(f"{where}: a second route named {name!r}")
            out[name] = GeoRoute(name, _line(f.get("geometry"), f"{where}.geometry"))
        return out
    if kind == "Feature":
        name = _feature_name(doc, "the Feature", stem)
        return {name: GeoRoute(name, _line(doc.get("geometry"), "geometry"))}
    if kind == "LineString":
        return {stem: GeoRoute(stem, _line(doc, "the LineString"))}
    if kind is None:
        raise ValueError("neither GeoJSON (no 'type') nor the project's route JSON (no 'points')")
    raise ValueError(f"GeoJSON type {kind!r} holds no route; expected one of {', '.join(GEOJSON_TYPES)}")


def _kind(v: Any) -> str:
    return repr(v.get("type")) if isinstance(v, dict) else type(v).__name__


def _feature_name(f: dict, where: str, default: str | None) -> str:
    props = f.get("properties")
    name = props.get("name") if isinstance(props, dict) else None
    if name is None:
        if default is None:
            raise ValueError(f"{where}: no properties.name (each route of a collection needs one to be chosen by)")
        return default
    if not isinstance(name, str) or not name:
        raise ValueError(f"{where}: properties.name must be a non-empty string, got {name!r}")
    return name


def _line(geom: Any, where: str) -> list[tuple[float, float]]:
    if not isinstance(geom, dict) or geom.get("type") != "LineString":
        raise ValueError(f"{where}: expected a LineString geometry, got {_kind(geom)}")
    return _coordinates(geom.get("coordinates"), f"{where}.coordinates", lat_first=False)


def _coordinates(pts: Any, where: str, *, lat_first: bool) -> list[tuple[float, float]]:
    """(lat, lon) pairs from ``[lat, lon]`` (the project's order) or ``[lon, lat(, alt)]`` (GeoJSON's)."""
    order = "[lat, lon]" if lat_first else "[lon, lat]"
    if not isinstance(pts, list):
        raise ValueError(f"{where}: expected a list of {order}, got {type(pts).__name__}")
    out = []
    for j, p in enumerate(pts):
        if not isinstance(p, list) or len(p) not in ((2,) if lat_first else (2, 3)):
            raise ValueError(f"{where}[{j}]: expected {order}{'' if lat_first else ' (or [lon, lat, altitude])'}, "
                             f"got {p!r}")
        if not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in p):
            raise ValueError(f"{where}[{j}]: coordinates must be numbers, got {p!r}")
        if not all(math.isfinite(c) for c in p):
            raise ValueError(f"{where}[{j}]: not finite: {p!r}")
        lat, lon = (p[0], p[1]) if lat_first else (p[1], p[0])
        if abs(lat) > 90:
            hint = ("the file looks like [lon, lat]; this format is [lat, lon]" if lat_first else
                    "the file looks like [lat, lon]; GeoJSON is [lon, lat]")
            raise ValueError(f"{where}[{j}]: latitude {lat!r} is beyond +-90: {hint}")
        if abs(lon) > 180:
            raise ValueError(f"{where}[{j}]: longitude {lon!r} is beyond +-180")
        out.append((float(lat), float(lon)))
    return out


def geojson_routes(routes: Iterable[tuple[str, Any, dict]], properties: dict | None = None) -> dict:
    """A GeoJSON FeatureCollection of ``(name, (N, 2) lat/lon degrees, more feature properties)``; ``properties``
    describe the collection (where the routes come from). Coordinates are written [lon, lat], as RFC 7946 says,
    at full float precision, so reading the file back gives the same points."""
    features = []
    for name, latlon, props in routes:
        coords = [[float(lon), float(lat)] for lat, lon in latlon]
        features.append({"type": "Feature", "properties": {"name": name, **props},
                         "geometry": {"type": "LineString", "coordinates": coords}})
    return {"type": "FeatureCollection", "properties": dict(properties or {}), "features": features}
