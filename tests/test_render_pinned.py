"""The mock camera's pictures, pinned: for fixed worlds, scenes, conditions and poses, the colour, depth and labels
the renderer makes must be exactly the ones recorded in ``data/render_pinned.json`` (a sha256 of each array).

Speed-ups of the renderer must keep its pictures: a change that moves a single pixel fails here. A deliberate
change of the pictures records new digests with

    .venv/bin/python tests/test_render_pinned.py --write

and says in its commit why the pictures changed.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers_mock import testing  # noqa: E402
from drivers_mock.render import Frame, Renderer  # noqa: E402
from drivers_mock.scene import Scene  # noqa: E402
from drivers_mock.world_cmd import pose_along  # noqa: E402

PINNED = Path(__file__).parent / "data" / "render_pinned.json"
# (condition, route, metres along it, renderer seed, frame index): noon and evening, streets with buildings,
# parked cars, trees and signs near and far, and a pose turned off the route's heading
CASES = [
    ("noon", "trainval_01", 0.0, 0, 0),
    ("noon", "trainval_07", 100.0, 0, 3),
    ("noon", "test_03", 60.0, 1, 0),
    ("evening", "trainval_04", 35.0, 0, 1),
    ("evening", "test_01", 120.0, 2, 5),
]
YAW_OFFSET = {("noon", "test_03", 60.0, 1, 0): 0.6}


def digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def frames():
    """Every case's frame, keyed by the case's name."""
    w = testing.default_world()
    scene = Scene(w, 0, cache_dir=testing.cache_dir())
    renderers: dict = {}
    for case in CASES:
        cond, route, s_m, seed, k = case
        r = renderers.get((cond, seed)) or renderers.setdefault((cond, seed), Renderer(scene, cond, seed=seed))
        x, y, yaw = pose_along(w.route(route).path_xy, s_m)
        yield f"{cond}/{route}@{s_m:g}m/seed{seed}/frame{k}", r.render(x, y, yaw + YAW_OFFSET.get(case, 0.0), k)


def digests(f: Frame) -> dict[str, str]:
    return {"bgr": digest(f.bgr), "depth": digest(f.depth), "labels": digest(f.labels)}


@pytest.fixture(scope="module")
def rendered() -> dict[str, Frame]:
    return dict(frames())


def test_the_pinned_file_covers_every_case(rendered):
    assert sorted(json.loads(PINNED.read_text())["frames"]) == sorted(rendered)


@pytest.mark.parametrize("part", ["labels", "depth", "bgr"])
def test_pictures_equal_the_pinned_ones(rendered, part):
    pinned = json.loads(PINNED.read_text())["frames"]
    wrong = [name for name, f in rendered.items() if digests(f)[part] != pinned[name][part]]
    assert not wrong, f"{part} differs from {PINNED.name} in {wrong}"


def test_a_changed_pixel_changes_the_digest(rendered):
    f = next(iter(rendered.values()))
    bgr = f.bgr.copy()
    bgr[360, 640, 1] ^= 1
    assert digest(bgr) != digest(f.bgr)


def write() -> None:
    from atomic_file import write_bytes_atomic

    out = {"about": "sha256 of each array of Renderer.render for tests/test_render_pinned.py's CASES",
           "frames": {name: digests(f) for name, f in frames()}}
    write_bytes_atomic(PINNED, (json.dumps(out, indent=1, sort_keys=True) + "\n").encode())


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit("usage: tests/test_render_pinned.py --write  (records the current pictures' digests)")
    write()
