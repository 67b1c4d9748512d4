"""The 20 segmentation classes of DeepIPC: 0 None, then the 19 Cityscapes classes in their usual order.

Everything in the simulated world (ground grid, objects, rendered labels, pictures) names classes through this
table, so a class id means the same thing in the world file, the camera's labels and the model's targets.
"""

from __future__ import annotations

import numpy as np

NAMES: tuple[str, ...] = (
    "none", "road", "sidewalk", "building", "wall", "fence", "pole", "traffic_light", "traffic_sign",
    "vegetation", "terrain", "sky", "person", "rider", "car", "truck", "bus", "train", "motorcycle", "bicycle",
)
ID: dict[str, int] = {n: i for i, n in enumerate(NAMES)}
NUM_CLASSES = len(NAMES)
assert NUM_CLASSES == 20

# Cityscapes palette (RGB); None is black.
PALETTE_RGB = np.array([
    (0, 0, 0), (128, 64, 128), (244, 35, 232), (70, 70, 70), (102, 102, 156), (190, 153, 153), (153, 153, 153),
    (250, 170, 30), (220, 220, 0), (107, 142, 35), (152, 251, 152), (70, 130, 180), (220, 20, 60), (255, 0, 0),
    (0, 0, 142), (0, 0, 70), (0, 60, 100), (0, 80, 100), (0, 0, 230), (119, 11, 32),
], dtype=np.uint8)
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
