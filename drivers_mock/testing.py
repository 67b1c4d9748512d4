"""Worlds for tests: tiny hand-made ones with objects at known places, and the default town in a private cache.

Tests must not write to the user's cache, and should generate and bake the default town only once per process:
``default_world()`` keeps it in one temporary directory for the whole test session.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Any

from drivers_mock.geo import GeoOrigin
from drivers_mock.town import MAGNETIC, ORIGIN
from drivers_mock.world import DEFAULT_WORLD_SEED, FORMAT, VERSION, World, world_for_seed


@lru_cache(maxsize=1)
def cache_dir() -> Path:
    d = Path(tempfile.mkdtemp(prefix="deepipc-test-cache-"))
    atexit.register(shutil.rmtree, d, True)
    return d


def default_world() -> World:
    return world_for_seed(DEFAULT_WORLD_SEED, cache_dir())


def world_dict(objects: list[dict[str, Any]] | None = None, ground: list[dict[str, Any]] | None = None,
               routes: list[dict[str, Any]] | None = None,
               extent: tuple[float, float, float, float] = (-20.0, -20.0, 60.0, 20.0), **extra) -> dict[str, Any]:
    """A world file: terrain everywhere, a 6 m road along the x axis, the given objects, one straight route."""
    x0, y0, x1, y1 = extent
    d = {
        "format": FORMAT, "version": VERSION, "seed": None, "origin": ORIGIN, "magnetic": MAGNETIC,
        "extent_m": list(extent), "cell_m": 0.1,
        "regions": {"trainval": list(extent), "test": list(extent)},
        "ground": ground if ground is not None else [
            {"class": "terrain", "material": "grass", "rect": list(extent)},
            {"class": "road", "material": "asphalt", "rect": [x0, -3.0, x1, 3.0]},
        ],
        "markings": [],
        "objects": objects or [],
        "routes": routes if routes is not None else [{
            "name": "straight", "region": "trainval",
            "points": GeoOrigin(**ORIGIN).to_latlon([[0.0, 0.0], [12.0, 0.0], [24.0, 0.0]]).tolist()}],
    }
    d.update(extra)
    return d


def tiny_world(**kw) -> World:
    return World.from_dict(world_dict(**kw), source="test world")
