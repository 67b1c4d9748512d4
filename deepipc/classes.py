"""The 20 semantic classes DeepIPC segments and projects into its BEV map.

Class 0 is "None" (anything SegFormer/Cityscapes does not name); classes 1..19 are the 19 Cityscapes
evaluation classes in their usual order. The palette is the Cityscapes palette, with black for None.
"""

from __future__ import annotations

import numpy as np

CLASS_NAMES: tuple[str, ...] = (
    "none",
    "road",
    "sidewalk",
    "building",
    "wall",
    "fence",
    "pole",
    "traffic light",
    "traffic sign",
    "vegetation",
    "terrain",
    "sky",
    "person",
    "rider",
    "car",
    "truck",
    "bus",
    "train",
    "motorcycle",
    "bicycle",
)

NUM_CLASSES = len(CLASS_NAMES)

# RGB colours, one row per class (Cityscapes palette; "none" is black).
PALETTE_RGB = np.array(
    [
        (0, 0, 0),
        (128, 64, 128),
        (244, 35, 232),
        (70, 70, 70),
        (102, 102, 156),
        (190, 153, 153),
        (153, 153, 153),
        (250, 170, 30),
        (220, 220, 0),
        (107, 142, 35),
        (152, 251, 152),
        (70, 130, 180),
        (220, 20, 60),
        (255, 0, 0),
        (0, 0, 142),
        (0, 0, 70),
        (0, 60, 100),
        (0, 80, 100),
        (0, 0, 230),
        (119, 11, 32),
    ],
    dtype=np.uint8,
)


def colorize(class_map: np.ndarray) -> np.ndarray:
    """Return an HxWx3 uint8 RGB image for an HxW class map; cells < 0 (e.g. empty BEV cells) are black."""
    class_map = np.asarray(class_map)
    if class_map.ndim != 2:
        raise ValueError(f"class_map must be 2-D (H, W), got shape {class_map.shape}")
    if class_map.size and int(class_map.max()) >= NUM_CLASSES:
        raise ValueError(f"class_map holds class {int(class_map.max())}, but there are only {NUM_CLASSES} classes")
    out = PALETTE_RGB[np.clip(class_map, 0, NUM_CLASSES - 1)]
    out[class_map < 0] = 0
    return out
