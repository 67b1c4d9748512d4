"""AIM-MT (Chitta et al., ICCV 2021) as the DeepIPC authors adapted it for their comparison (folder ``aim_mt/`` of
their repository): RGB only, multi-task supervision, waypoints driven by PID only.

Data flow (``paper`` configuration, batch B):

    rgb (B,3,256,512) 0..255 --normalise--> ResNet-34 (ImageNet-pretrained) --> f0 64@/2, f1 64@/4, f2 128@/8,
        f3 256@/16, f4 512@/32
    segmentation U-Net on (f4; f3, f2, f1, f0) --> logits (B,20,256,512); probabilities = sigmoid
    depth U-Net, same shape, own weights --> ReLU --> (B,1,256,512) depth / 39.99999 m
    neck: global average pool(f4) -> Linear 512->256 -> Linear 256->128 -> Linear 128->64 (no activations) = h0
    GRUCell(6, 64), 4 steps; input [previous cumulative waypoint (x, y), route point 1 (x, y), route point 2 (x, y)];
        Linear(64, 2) gives the offset, wp_k = wp_{k-1} + offset (x right, y forward, metres; +1..+4 s)
    control: the lateral and longitudinal PIDs of DeepIPC (same gains, :mod:`deepipc.control`) on wp1, wp2;
        if the PID throttle is below 0.1 the vehicle stops (steering 0, throttle 0).

27,967,063 parameters: encoder 21,284,672; segmentation decoder 3,248,596; depth decoder 3,247,361; neck 172,480;
GRU 13,824; offset head 130.

Loss (their train.py): BCE(seg) + L1(depth in 0..1 units) + L1(waypoints), equal weights, each a plain mean.

Presets: ``paper`` (the above), ``lite`` (ResNet-18, half-width decoders, 128x256: trains on the 2-core CPU in about
DeepIPC lite's time, see :data:`LITE_CHOICE_NOTE`), ``tiny`` (tests).

Choices beyond the authors' code: the RGB normalisation is switchable like DeepIPC's (their code applies the ImageNet
mean/std to raw 0..255 BGR values, ``deepipc_code_bgr255``; the default ``imagenet_rgb`` is what the ImageNet weights
expect); the decoders' conv biases start at zero (theirs keep PyTorch's default uniform init).
The measured speed for the PID is the mean of the wheels' absolute speeds (``deepipc.control.measured_speed``), as
in the authors' code (their loader takes ``abs()`` first). Parameter names: ``encoder.*`` follow torchvision's
ResNet; :func:`convert_authors_state_dict` maps theirs to ours.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .baseline_common import MAX_DEPTH_M, authors_unet_rules, resnet_unet_decoder, unit_depth
from .baseline_common import convert_authors_state_dict as _convert
from .config import RGB_NORMALIZATIONS, CameraInputConfig
from .control import PIDAgents
from .losses import l1_loss, one_hot_target
from .model import RGBNormalization, count_parameters
from .resnet import RESNET18, RESNET34, ResNetFeatures, ResNetSpec, load_torchvision_resnet


@dataclass(frozen=True)
class AIMMTConfig(CameraInputConfig):
    """Every size of an AIM-MT network. The decoder widths, the neck (f4 -> f3 -> f2 -> f1 widths) and the GRU hidden
    size (the f1 width) follow the encoder's stage widths, as in the authors' code."""

    encoder: ResNetSpec = RESNET34
    num_waypoints: int = 4
    rgb_normalization: str = "imagenet_rgb"
    max_depth_m: float = MAX_DEPTH_M
    # Widths of the four up blocks of both decoders; None = the skips' widths f3, f2, f1, f0 (the authors' code).
    decoder_channels: tuple[int, int, int, int] | None = None

    def __post_init__(self) -> None:
        self._check_camera_input(positive=("num_waypoints",))
        if self.num_waypoints < 2:
            raise ValueError("AIMMTConfig.num_waypoints must be >= 2 (the PIDs use wp1 and wp2)")
        if self.rgb_normalization not in RGB_NORMALIZATIONS:
            raise ValueError(f"AIMMTConfig.rgb_normalization must be one of {RGB_NORMALIZATIONS}, "
                             f"got {self.rgb_normalization!r}")
        if not isinstance(self.encoder, ResNetSpec):
            raise ValueError("AIMMTConfig.encoder must be a ResNetSpec")
        if not (math.isfinite(self.max_depth_m) and self.max_depth_m > 0):
            raise ValueError(f"AIMMTConfig.max_depth_m must be a positive number, got {self.max_depth_m!r}")
        if self.decoder_channels is not None and (
                not isinstance(self.decoder_channels, tuple) or len(self.decoder_channels) != 4
                or not all(isinstance(n, int) and n > 0 for n in self.decoder_channels)):
            raise ValueError(f"AIMMTConfig.decoder_channels must be None or 4 positive integers, "
                             f"got {self.decoder_channels!r}")

    @property
    def input_channel_order(self) -> str:
        return "bgr" if self.rgb_normalization == "deepipc_code_bgr255" else "rgb"

    @property
    def gru_hidden(self) -> int:
        return self.encoder.stage_channels[1]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# The authors' model: ResNet-34, 256x512, 4 waypoints. 27,967,063 parameters.
PAPER = AIMMTConfig(name="paper")
# lite and tiny predict 3 waypoints (+1..+3 s), the horizons the data set records (deepipc.dataset.HORIZONS_S), so
# they train on the same data as DeepIPC; the GRU and its head do not depend on the count.
# CPU-trainable: ResNet-18 (torchvision's resnet18 ImageNet weights load into it) at DeepIPC lite's 128x256, both
# decoders at half the skips' widths. See LITE_CHOICE_NOTE.
LITE = AIMMTConfig(name="lite", input_height=128, input_width=256, encoder=RESNET18,
                   decoder_channels=(128, 64, 32, 32), num_waypoints=3)
# Unit tests: 64x128, a ResNet-18 layout at a quarter of the width.
TINY = AIMMTConfig(name="tiny", input_height=64, input_width=128,
                   encoder=ResNetSpec("basic", (1, 1, 1, 1), base_width=16), num_waypoints=3)
PRESETS: dict[str, AIMMTConfig] = {c.name: c for c in (PAPER, LITE, TINY)}

LITE_CHOICE_NOTE = """
One AdamW step (forward, the three losses, backward, step) at batch 8 on this project's shared 2-core CPU, one torch
thread, the candidates interleaved so they see the same load, median of 3 steps, as a ratio to DeepIPC lite's step:

    encoder, decoders, input                         params   step / DeepIPC lite step
    ResNet-18, full-width decoders, 128x256          17.9 M   2.0
    ResNet-18, half-width decoders, 128x256 (lite)   14.0 M   0.7-1.0
    ResNet-18, quarter-width decoders, 128x256       12.5 M   0.66
    half-width ResNet-18 (so half decoders), 128x256  4.5 M   0.63

The two full-resolution decoders cost most of AIM-MT's arithmetic (about 12 of its 14.5 GFLOP per frame with
full-width decoders at 128x256; 3.7 of 6.1 in lite), so lite narrows them and keeps a full ResNet-18, the smallest
encoder with ImageNet weights in torchvision, which an RGB-only model relies on.
"""


def get_config(name: str) -> AIMMTConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown AIM-MT config {name!r}; presets are {sorted(PRESETS)}") from None


class Neck(nn.Module):
    """Global average pool of f4 and three linears without activations (f4 -> f3 -> f2 -> f1 widths)."""

    def __init__(self, widths) -> None:
        super().__init__()
        self.linears = nn.Sequential(*[nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:])])

    def forward(self, f4: Tensor) -> Tensor:
        return self.linears(torch.flatten(F.adaptive_avg_pool2d(f4, 1), 1))


class WaypointGRU(nn.Module):
    """GRUCell over [previous cumulative waypoint, route point 1, route point 2] (input 6)."""

    INPUT_SIZE = 6

    def __init__(self, hidden: int, num_waypoints: int) -> None:
        super().__init__()
        self.gru = nn.GRUCell(self.INPUT_SIZE, hidden)
        self.offset = nn.Linear(hidden, 2)
        self.num_waypoints = num_waypoints

    def forward(self, h: Tensor, route_points: Tensor) -> Tensor:
        batch = h.shape[0]
        rp = route_points.reshape(batch, 4).to(h.dtype)
        wp = torch.zeros(batch, 2, dtype=h.dtype, device=h.device)
        out = []
        for _ in range(self.num_waypoints):
            h = self.gru(torch.cat([wp, rp], dim=1), h)
            wp = wp + self.offset(h)
            out.append(wp)
        return torch.stack(out, dim=1)


@dataclass
class AIMMTOutput:
    seg_logits: Tensor  # (B, C, H, W); sigmoid gives the per-class probabilities
    depth: Tensor  # (B, 1, H, W) ReLU output, depth / max_depth_m
    waypoints: Tensor  # (B, N, 2) metres, x right / y forward, +1..+N s

    @property
    def seg_probs(self) -> Tensor:
        return torch.sigmoid(self.seg_logits)

    def depth_m(self, max_depth_m: float = MAX_DEPTH_M) -> Tensor:
        return self.depth * max_depth_m


class AIMMT(nn.Module):
    """``forward(rgb, route_points)``: ``rgb`` (B, 3, H, W) float 0..255 in ``config.input_channel_order``;
    ``route_points`` (B, 2, 2) the next two route points in the local frame (x right, y forward, metres)."""

    def __init__(self, config: AIMMTConfig) -> None:
        super().__init__()
        self.config = config
        self.rgb_normalization = RGBNormalization(config.rgb_normalization)
        self.encoder = ResNetFeatures(config.encoder, in_channels=3)
        ch = self.encoder.stage_channels
        self.seg_decoder = resnet_unet_decoder(ch, config.num_classes, config.decoder_channels)
        self.depth_decoder = resnet_unet_decoder(ch, 1, config.decoder_channels)
        self.neck = Neck([ch[4], ch[3], ch[2], ch[1]])
        self.waypoint_decoder = WaypointGRU(config.gru_hidden, config.num_waypoints)

    def check_inputs(self, rgb: Tensor, route_points: Tensor) -> None:
        c = self.config
        b = rgb.shape[0] if rgb.ndim == 4 else None
        if tuple(rgb.shape) != (b, 3, c.input_height, c.input_width):
            raise ValueError(f"rgb must have shape {(b, 3, c.input_height, c.input_width)} for config {c.name!r}, "
                             f"got {tuple(rgb.shape)}")
        if tuple(route_points.shape) != (b, 2, 2):
            raise ValueError(f"route_points must have shape {(b, 2, 2)}, got {tuple(route_points.shape)}")

    def forward(self, rgb: Tensor, route_points: Tensor) -> AIMMTOutput:
        self.check_inputs(rgb, route_points)
        f = self.encoder(self.rgb_normalization(rgb))
        skips = [f[3], f[2], f[1], f[0]]
        seg_logits = self.seg_decoder(f[4], skips)
        depth = torch.relu(self.depth_decoder(f[4], skips))
        waypoints = self.waypoint_decoder(self.neck(f[4]), route_points)
        return AIMMTOutput(seg_logits, depth, waypoints)

    def load_imagenet_encoder(self, path) -> None:
        """Initialise the encoder from a local torchvision ImageNet checkpoint (``resnet34`` for ``paper``,
        ``resnet18`` for ``lite``), as the authors do. Nothing is downloaded."""
        load_torchvision_resnet(self.encoder, path)


def parameter_breakdown(model: AIMMT) -> dict[str, int]:
    return {
        "encoder": count_parameters(model.encoder),
        "seg_decoder": count_parameters(model.seg_decoder),
        "depth_decoder": count_parameters(model.depth_decoder),
        "neck": count_parameters(model.neck),
        "gru": count_parameters(model.waypoint_decoder.gru),
        "offset_head": count_parameters(model.waypoint_decoder.offset),
        "total": count_parameters(model),
    }


# --- losses --------------------------------------------------------------------------------------------------------

@dataclass
class AIMMTTargets:
    seg: Tensor  # (B, H, W) class indices or (B, C, H, W) one-hot
    depth_m: Tensor  # (B, 1, H, W) or (B, H, W) metres; NaN/inf codes allowed
    waypoints: Tensor  # (B, N, 2) metres


def aim_mt_losses(output: AIMMTOutput, targets: AIMMTTargets,
                  max_depth_m: float = MAX_DEPTH_M) -> dict[str, Tensor]:
    """'seg' BCE over all pixels and channels (from the logits), 'depth' L1 in depth / max_depth_m units,
    'wp' L1 over all coordinates, and 'total' = their plain sum (the authors' weights are all 1)."""
    y = one_hot_target(targets.seg, output.seg_logits.shape[1])
    if y.shape != output.seg_logits.shape:
        raise ValueError(f"segmentation target {tuple(y.shape)} does not match {tuple(output.seg_logits.shape)}")
    depth = targets.depth_m if targets.depth_m.ndim == 4 else targets.depth_m.unsqueeze(1)
    losses = {
        "seg": F.binary_cross_entropy_with_logits(output.seg_logits, y),
        "depth": l1_loss(output.depth, unit_depth(depth, max_depth_m)),
        "wp": l1_loss(output.waypoints, targets.waypoints),
    }
    losses["total"] = losses["seg"] + losses["depth"] + losses["wp"]
    return losses


# --- control -------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PIDDecision:
    steering: float  # [-1, 1], positive = left (deepipc.control's convention)
    throttle: float  # [0, 1]
    stopped: bool  # the PID throttle was below the threshold, so both commands are 0
    pid_steering: float
    pid_throttle: float
    aim_point: tuple[float, float]
    heading_deg: float
    lateral_error: float
    desired_speed_mps: float
    measured_speed_mps: float


class AIMMTController(PIDAgents):
    """PID only: DeepIPC's lateral and longitudinal PIDs (same gains and windows) on the first two waypoints; a
    PID throttle below ``config.agent_threshold`` (0.1) stops the vehicle. Stateful like DeepIPC's controller."""

    def step(self, waypoints, wheel_speeds) -> PIDDecision:
        pid = self.pid_step(waypoints, wheel_speeds)
        stopped = pid.pid_throttle < self.config.agent_threshold
        return PIDDecision(steering=0.0 if stopped else pid.pid_steering,
                           throttle=0.0 if stopped else pid.pid_throttle, stopped=stopped, **vars(pid))


# --- the authors' parameter names ----------------------------------------------------------------------------------

AUTHORS_RULES = [
    (r"RGB_encoder\.", "encoder."),
    *authors_unet_rules("ss_f", "seg_decoder"),
    *authors_unet_rules("dep_f", "depth_decoder"),
    (r"necks_net\.2\.", "neck.linears.0."),
    (r"necks_net\.3\.", "neck.linears.1."),
    (r"necks_net\.4\.", "neck.linears.2."),
    (r"gru\.", "waypoint_decoder.gru."),
    (r"pred_dwp\.", "waypoint_decoder.offset."),
]


def convert_authors_state_dict(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The state dict of the authors' ``aim_mt`` model renamed to :class:`AIMMT`'s names (then load it with
    ``strict=True``)."""
    return _convert(state, AUTHORS_RULES)
