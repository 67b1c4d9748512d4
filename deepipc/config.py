"""Model configurations: the paper's DeepIPC and smaller presets for CPU training and tests.

A :class:`DeepIPCConfig` fully determines the network's shapes; it is saved inside every checkpoint and a checkpoint
only loads into a model built from an equal config. Presets:

``paper``
    DeepIPC exactly as published: 256x512 input (the centre 512x1024 of a 720x1280 ZED frame, nearest /2),
    EfficientNet-B3 RGB encoder, EfficientNet-B1 BEV encoder, 20x256x512 BEV grid (X in [-24, 24] m, Z in
    [0, 24] m), fusion 2816->384, GRU hidden 232, MLP 232->136->2. 20,983,128 parameters.

``lite``
    Trainable on a 2-core CPU. Input 128x256 (the same 512x1024 crop, nearest /4) with an EfficientNet-B0 RGB
    encoder (torchvision's ``efficientnet_b0`` ImageNet weights load into it) and a half-width, half-depth
    EfficientNet BEV encoder (not pretrained, like the paper's) on a 20x128x256 BEV grid (the same 48 m x 24 m
    area, 0.19 m cells). 7.1 M parameters. See :data:`LITE_CHOICE_NOTE` for the measurements behind the choice.

``tiny``
    64x128 input, quarter-width EfficientNets, for unit tests and pipeline smoke runs (~0.5 M parameters).

The fusion width, GRU hidden size and MLP hidden size follow the paper's pattern (they equal the RGB encoder's
stage 7, stage 6 and stage 5 widths: 384, 232, 136 for B3) so the smaller presets keep the paper's proportions.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

from .classes import NUM_CLASSES

# How RGB pixels are scaled before the encoder.
#   "imagenet_rgb": RGB order, x/255, then ImageNet mean/std. What torchvision's ImageNet weights expect.
#   "deepipc_code_bgr255": the authors' code quirk: BGR order, raw 0..255 values, ImageNet mean/std (in 0..1 units)
#       applied without the /255. Kept for fidelity with models trained that way; do not mix the two.
RGB_NORMALIZATIONS = ("imagenet_rgb", "deepipc_code_bgr255")

# The camera frame the paper's preprocessing is defined on (a ZED at HD720) and the centre region of it that every
# preset resizes (nearest) to its input: DeepIPCConfig.crop_height/crop_width. What the model sees of a frame is
# this crop; the collection's stored grid, the data set's extraction and the monitor's camera panel cut the same.
FRAME_HW = (720, 1280)
CROP_HW = (512, 1024)

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # RGB order
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class EfficientNetSpec:
    """Width/depth multipliers of an EfficientNet-B* (torchvision naming: B0 = 1.0/1.0, B1 = 1.0/1.1,
    B3 = 1.2/1.4). ``stochastic_depth_prob`` is torchvision's (0.2, scaled linearly with block index)."""

    width_mult: float
    depth_mult: float
    stochastic_depth_prob: float = 0.2
    bn_eps: float = 1e-5  # torchvision uses BatchNorm2d defaults for B0..B4

    def __post_init__(self) -> None:
        for name in ("width_mult", "depth_mult"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"EfficientNetSpec.{name} must be a positive number, got {value!r}")
        if not 0.0 <= self.stochastic_depth_prob < 1.0:
            raise ValueError(f"EfficientNetSpec.stochastic_depth_prob must be in [0, 1), got {self.stochastic_depth_prob}")
        if not self.bn_eps > 0:
            raise ValueError(f"EfficientNetSpec.bn_eps must be > 0, got {self.bn_eps}")

    @property
    def torchvision_name(self) -> str | None:
        """Name of the torchvision model with these multipliers (its ImageNet weights fit), or None."""
        return _TORCHVISION_NAMES.get((float(self.width_mult), float(self.depth_mult)))


EFFICIENTNET_B0 = EfficientNetSpec(1.0, 1.0)
EFFICIENTNET_B1 = EfficientNetSpec(1.0, 1.1)
EFFICIENTNET_B2 = EfficientNetSpec(1.1, 1.2)
EFFICIENTNET_B3 = EfficientNetSpec(1.2, 1.4)
_TORCHVISION_NAMES = {
    (1.0, 1.0): "efficientnet_b0",
    (1.0, 1.1): "efficientnet_b1",
    (1.1, 1.2): "efficientnet_b2",
    (1.2, 1.4): "efficientnet_b3",
}


@dataclass(frozen=True)
class CameraInputConfig:
    """The first fields of every model's configuration (DeepIPC's, AIM-MT's and Huang et al.'s, in this order):
    the preset's name and the camera input the model takes, with their checks."""

    name: str
    input_height: int = 256
    input_width: int = 512
    # The centre region of the camera frame that is resized (nearest) to the input size.
    crop_height: int = CROP_HW[0]
    crop_width: int = CROP_HW[1]
    num_classes: int = NUM_CLASSES

    def _check_camera_input(self, multiples_of_32: tuple[str, ...] = (), positive: tuple[str, ...] = ()) -> None:
        """The name, the input sizes (and ``multiples_of_32``: the encoders downsample by 32), the crop, the class
        count (and ``positive``, more integer sizes): each error names the class and the field."""
        cls = type(self).__name__
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"{cls}.name must be a non-empty string, got {self.name!r}")
        for fname in ("input_height", "input_width") + multiples_of_32:
            value = getattr(self, fname)
            if not isinstance(value, int) or value <= 0 or value % 32:
                raise ValueError(
                    f"{cls}.{fname} must be a positive multiple of 32 (the encoders downsample by 32), got {value!r}")
        for fname in ("crop_height", "crop_width", "num_classes") + positive:
            value = getattr(self, fname)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"{cls}.{fname} must be a positive integer, got {value!r}")


@dataclass(frozen=True)
class DeepIPCConfig(CameraInputConfig):
    """Every size of a DeepIPC network. Build one with :func:`get_config` or ``dataclasses.replace`` on a preset."""

    rgb_encoder: EfficientNetSpec = EFFICIENTNET_B3
    bev_encoder: EfficientNetSpec = EFFICIENTNET_B1
    # BEV grid: bev_height rows over Z in [0, bev_forward_range_m], bev_width columns over
    # X in [-bev_lateral_range_m, +bev_lateral_range_m]; ego at the bottom centre.
    bev_height: int = 256
    bev_width: int = 512
    bev_lateral_range_m: float = 24.0
    bev_forward_range_m: float = 24.0
    fusion_channels: int = 384
    gru_hidden: int = 232
    mlp_hidden: int = 136
    num_waypoints: int = 3
    rgb_normalization: str = "imagenet_rgb"

    def __post_init__(self) -> None:
        self._check_camera_input(multiples_of_32=("bev_height", "bev_width"),
                                 positive=("fusion_channels", "gru_hidden", "mlp_hidden", "num_waypoints"))
        if self.crop_height < self.input_height or self.crop_width < self.input_width:
            raise ValueError(
                f"crop {self.crop_height}x{self.crop_width} is smaller than the input "
                f"{self.input_height}x{self.input_width}; the pipeline only downsizes"
            )
        # The fusion block concatenates the two encoders' last feature maps channel-wise, so they need equal
        # spatial sizes.
        if (self.input_height // 32, self.input_width // 32) != (self.bev_height // 32, self.bev_width // 32):
            raise ValueError(
                f"BEV grid {self.bev_height}x{self.bev_width} and input {self.input_height}x{self.input_width} "
                "must give the same feature-map size after /32 (the fusion block concatenates them)"
            )
        for fname in ("bev_lateral_range_m", "bev_forward_range_m"):
            value = getattr(self, fname)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"DeepIPCConfig.{fname} must be a positive number of metres, got {value!r}")
        if self.rgb_normalization not in RGB_NORMALIZATIONS:
            raise ValueError(
                f"DeepIPCConfig.rgb_normalization must be one of {RGB_NORMALIZATIONS}, got {self.rgb_normalization!r}"
            )
        if not isinstance(self.rgb_encoder, EfficientNetSpec) or not isinstance(self.bev_encoder, EfficientNetSpec):
            raise ValueError("DeepIPCConfig.rgb_encoder and bev_encoder must be EfficientNetSpec instances")

    @property
    def input_channel_order(self) -> str:
        """'rgb' or 'bgr': the channel order the network's first layer expects."""
        return "bgr" if self.rgb_normalization == "deepipc_code_bgr255" else "rgb"

    @property
    def bev_cell_size_m(self) -> tuple[float, float]:
        """(forward, lateral) size of one BEV cell in metres."""
        return (
            self.bev_forward_range_m / (self.bev_height - 1),
            2 * self.bev_lateral_range_m / (self.bev_width - 1),
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (nested dicts of str/int/float), safe for ``torch.load(weights_only=True)`` and JSON."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "DeepIPCConfig":
        """Inverse of :meth:`to_dict`. Strict: unknown or missing fields raise ValueError naming them, so a
        checkpoint written by another version of this code cannot silently pick up changed defaults."""
        if not isinstance(data, Mapping):
            raise ValueError(f"config must be a mapping, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        missing = sorted(names - set(data))
        if unknown or missing:
            raise ValueError(f"config fields do not match DeepIPCConfig: unknown {unknown}, missing {missing}")
        kwargs = dict(data)
        for enc in ("rgb_encoder", "bev_encoder"):
            spec = kwargs[enc]
            if isinstance(spec, EfficientNetSpec):
                continue
            if not isinstance(spec, Mapping):
                raise ValueError(f"config field {enc} must be a mapping, got {type(spec).__name__}")
            spec_names = {f.name for f in dataclasses.fields(EfficientNetSpec)}
            if set(spec) != spec_names:
                raise ValueError(
                    f"config field {enc} has fields {sorted(spec)}, expected {sorted(spec_names)}"
                )
            kwargs[enc] = EfficientNetSpec(**spec)
        return cls(**kwargs)

    def differences(self, other: "DeepIPCConfig") -> list[str]:
        """Human-readable list of the fields that differ ("field: self_value != other_value")."""
        mine, theirs = self.to_dict(), other.to_dict()
        out = []
        for key in mine:
            if mine[key] != theirs[key]:
                out.append(f"{key}: {mine[key]!r} != {theirs[key]!r}")
        return out


PAPER = DeepIPCConfig(name="paper")

# Lite: see LITE_CHOICE_NOTE for the measurements behind it.
LITE = DeepIPCConfig(
    name="lite",
    input_height=128,
    input_width=256,
    rgb_encoder=EFFICIENTNET_B0,
    bev_encoder=EfficientNetSpec(0.5, 0.5),
    bev_height=128,
    bev_width=256,
    fusion_channels=320,  # EfficientNet-B0 stage 7 width (paper: B3 stage 7 = 384)
    gru_hidden=192,  # B0 stage 6 width (paper: 232)
    mlp_hidden=112,  # B0 stage 5 width (paper: 136)
)

TINY = DeepIPCConfig(
    name="tiny",
    input_height=64,
    input_width=128,
    rgb_encoder=EfficientNetSpec(0.25, 0.25),
    bev_encoder=EfficientNetSpec(0.25, 0.25),
    bev_height=64,
    bev_width=128,
    fusion_channels=80,
    gru_hidden=48,
    mlp_hidden=32,
)

PRESETS: dict[str, DeepIPCConfig] = {c.name: c for c in (PAPER, LITE, TINY)}

LITE_CHOICE_NOTE = """
Measured on this project's 2-core CPU (torch 2.13 CPU, fp32), one AdamW step (forward, the four losses, backward,
step) at batch 8, median of 7 steps after one warm-up, two runs (the machine is shared, so ranges):

    RGB / BEV encoder, input            params   samples/s   10k samples (one epoch of the paper's train split)
    B3 / B1 (paper encoders), 128x256   21.0 M     2.7        ~62 min
    B0 / half-width B, 128x256 (lite)    7.1 M     5.7-7.2    ~25 min
    B0 / half-width B, 96x192            7.1 M     9.9        ~17 min
    half / half-width B, 128x256         2.0 M    11.5-14.2   ~13 min
    B0 / half-width B, 64x128            7.1 M    19.8-22.8    ~8 min

Lite takes the B0 RGB encoder because it is the only small choice that loads ImageNet weights (torchvision's
efficientnet_b0), which the paper relies on for segmentation from ~10k real images, and 128x256 because that keeps a
0.19 m BEV cell and a 4x4-pixel footprint per input pixel of the crop; 64x128 trains 3x faster but halves both
resolutions. The BEV encoder is never pretrained, so it is shrunk to half width and depth (0.66 M parameters,
~10x fewer than B1). For a faster CPU loop without pretrained weights, use
``dataclasses.replace(LITE, rgb_encoder=EfficientNetSpec(0.5, 0.5), fusion_channels=160, gru_hidden=96,
mlp_hidden=56)`` (2.0 M parameters, ~2x faster).
"""


def get_config(name: str) -> DeepIPCConfig:
    """Return the preset called ``name`` ('paper', 'lite', 'tiny')."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown config {name!r}; presets are {sorted(PRESETS)}") from None


__all__ = [
    "DeepIPCConfig",
    "EfficientNetSpec",
    "EFFICIENTNET_B0",
    "EFFICIENTNET_B1",
    "EFFICIENTNET_B2",
    "EFFICIENTNET_B3",
    "PAPER",
    "LITE",
    "TINY",
    "PRESETS",
    "get_config",
    "RGB_NORMALIZATIONS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
]
