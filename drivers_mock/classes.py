"""The 20 segmentation classes of DeepIPC: 0 None, then the 19 Cityscapes classes in their usual order.

Everything in the simulated world (ground grid, objects, rendered labels, pictures) names classes through this
table, so a class id means the same thing in the world file, the camera's labels and the model's targets.
"""

from __future__ import annotations

import numpy as np

from deepipc.classes import CLASS_NAMES, NUM_CLASSES, PALETTE_RGB  # noqa: F401  (re-exported)

# One table for the model and the world: the names here are deepipc.classes' with "_" for " " (world files are
# written with these), the ids and the palette are the same.
NAMES: tuple[str, ...] = tuple(n.replace(" ", "_") for n in CLASS_NAMES)
ID: dict[str, int] = {n: i for i, n in enumerate(NAMES)}
assert NUM_CLASSES == 20

PALETTE_BGR = np.ascontiguousarray(PALETTE_RGB[:, ::-1])

# Ground a wheelchair base may drive on. Everything else on the ground (terrain, vegetation, building
# footprints, outside the map) counts as leaving the drivable area.
DRIVABLE = frozenset({ID["road"], ID["sidewalk"]})
DRIVABLE_LUT = np.zeros(256, dtype=bool)
DRIVABLE_LUT[list(DRIVABLE)] = True


def class_id(name: str) -> int:
    """The id of a class name (as written in a world file); raises ValueError naming the known ones."""
    try:
        return ID[name]
    except KeyError:
        raise ValueError(f"unknown class {name!r}; known: {', '.join(NAMES)}") from None


def colorize(labels: np.ndarray, bgr: bool = True) -> np.ndarray:
    """A label image in the Cityscapes palette (H, W, 3) uint8."""
    return (PALETTE_BGR if bgr else PALETTE_RGB)[np.asarray(labels, dtype=np.uint8)]
