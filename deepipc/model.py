"""The DeepIPC network (Natan & Miura, IEEE Access 2024), sized by a :class:`~deepipc.config.DeepIPCConfig`.

Data flow (paper configuration, batch B):

    rgb (B,3,256,512) 0..255 --normalise--> EfficientNet-B3 --> f0..f8 (f8 = 1536@8x16)
        U-Net decoder (f8 + f5, f3, f2, f1) --> seg logits (B,20,256,512); probabilities = sigmoid(logits)
    argmax(seg) + point cloud (B,3,256,512) --> BEV projection --> (B,20,256,512) 0/1 (no gradient)
        EfficientNet-B1 with a 20-channel stem --> 1280@8x16
    fusion: concat(1536 + 1280) -> 1x1 conv 384 -> global average pool -> Linear 232 = GRU hidden h0
    GRUCell(8, 232), 3 steps; input [previous waypoint, route point 1, route point 2, |wheel speeds|];
        Linear(232, 2) gives the offset, wp_k = wp_{k-1} + offset (x right, y forward, metres; +1/+2/+3 s)
    control MLP on h after step 3: Linear(232,136) -> Linear(136,2) -> ReLU (no activation between them);
        steering = 2*out0 - 1 (positive = left, see deepipc.control), throttle = out1.

Parameter names: ``rgb_encoder.features.*`` and ``bev_encoder.features.*`` follow torchvision's EfficientNet.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .baseline_common import authors_unet_rules
from .baseline_common import convert_authors_state_dict as _convert
from .bev import BEVProjection, class_map_from_logits
from .config import IMAGENET_MEAN, IMAGENET_STD, RGB_NORMALIZATIONS, DeepIPCConfig
from .efficientnet import EfficientNetFeatures, load_torchvision_efficientnet
from .unet import UNetDecoder

# Encoder stages used as U-Net skips, deepest first (f5, f3, f2, f1), and the stage whose width the last up block
# takes (f0), as in the paper.
SKIP_STAGES = (5, 3, 2, 1)
LAST_BLOCK_WIDTH_STAGE = 0


class RGBNormalization(nn.Module):
    """Scales 0..255 pixels for the encoder, in torchvision's own order of operations. The constants are
    non-persistent buffers: they are set by the config, not learned, and stay out of checkpoints.

    ``imagenet_rgb``: ``ToTensor``'s ``x / 255``, then ``Normalize``'s ``(x - mean) / std``. ``deepipc_code_bgr255``:
    the authors' quirk, raw 0..255 BGR values straight into ``Normalize`` (xr14/model.py: ``self.rgb_normalizer =
    transforms.Normalize(mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225])`` on the uint8 image cast to float),
    i.e. ``(x - mean) / std`` with RGB-ordered 0..1 means. The folded ``x * (1 / std) - mean / std`` is the same
    map but not the same floats: it is up to 2.4e-4 off at the 0..255 scale."""

    def __init__(self, mode: str) -> None:
        super().__init__()
        if mode not in RGB_NORMALIZATIONS:
            raise ValueError(f"unknown rgb normalization {mode!r}, expected one of {RGB_NORMALIZATIONS}")
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.mode = mode

    def forward(self, rgb: Tensor) -> Tensor:
        # The first operation makes a fresh tensor, so the rest work in place: the exact form then costs what the
        # folded multiply-add did (0.22 ms at 256x512 on one core, against 0.39 ms with two more temporaries).
        if self.mode == "imagenet_rgb":
            x = (rgb / 255.0).sub_(self.mean)
        else:
            x = rgb - self.mean
        return x.div_(self.std)


class FusionBlock(nn.Module):
    """concat(RGB f8, BEV f8) -> 1x1 conv -> global average pool -> Linear = GRU initial hidden state."""

    def __init__(self, rgb_channels: int, bev_channels: int, fusion_channels: int, hidden: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(rgb_channels + bev_channels, fusion_channels, 1)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.linear = nn.Linear(fusion_channels, hidden)

    def forward(self, rgb_features: Tensor, bev_features: Tensor) -> Tensor:
        x = self.conv(torch.cat([rgb_features, bev_features], dim=1))
        return self.linear(torch.flatten(self.pool(x), 1))


class WaypointDecoder(nn.Module):
    """Auto-regressive GRU over ``num_waypoints`` steps. Input per step: [previous cumulative waypoint (x, y),
    route point 1 (x, y), route point 2 (x, y), |left wheel|, |right wheel| rad/s]."""

    INPUT_SIZE = 8

    def __init__(self, hidden: int, num_waypoints: int) -> None:
        super().__init__()
        self.gru = nn.GRUCell(self.INPUT_SIZE, hidden)
        self.offset = nn.Linear(hidden, 2)
        self.num_waypoints = num_waypoints

    def forward(self, h: Tensor, route_points: Tensor, wheel_speeds: Tensor) -> tuple[Tensor, Tensor]:
        """Returns (waypoints (B, N, 2), final hidden state (B, hidden))."""
        batch = h.shape[0]
        context = torch.cat([route_points.reshape(batch, 4), wheel_speeds.abs()], dim=1)
        wp = torch.zeros(batch, 2, dtype=h.dtype, device=h.device)
        out = []
        for _ in range(self.num_waypoints):
            h = self.gru(torch.cat([wp, context], dim=1), h)
            wp = wp + self.offset(h)
            out.append(wp)
        return torch.stack(out, dim=1), h


class ControlHead(nn.Module):
    """Linear -> Linear -> ReLU, as in the paper (no activation between the two linears)."""

    def __init__(self, hidden: int, mlp_hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(hidden, mlp_hidden)
        self.fc2 = nn.Linear(mlp_hidden, 2)

    def forward(self, h: Tensor) -> Tensor:
        return torch.relu(self.fc2(self.fc1(h)))


def mlp_controls(raw: Tensor) -> tuple[Tensor, Tensor]:
    """(steering in [-1, 1], throttle in [0, 1]) from the control head's raw (B, 2) output."""
    return (2.0 * raw[:, 0] - 1.0).clamp(-1.0, 1.0), raw[:, 1].clamp(0.0, 1.0)


@dataclass
class DeepIPCOutput:
    """Outputs of one forward pass (batch-first tensors)."""

    seg_logits: Tensor  # (B, C, H, W); sigmoid gives the per-class probabilities
    seg_class_map: Tensor  # (B, H, W) int64, argmax used for the BEV
    bev: Tensor  # (B, C, Hb, Wb) 0/1
    waypoints: Tensor  # (B, N, 2) metres, x right / y forward
    control_raw: Tensor  # (B, 2) ReLU output of the control head

    @property
    def seg_probs(self) -> Tensor:
        return torch.sigmoid(self.seg_logits)

    @property
    def mlp_steering(self) -> Tensor:
        """Unclipped 2*out0 - 1 (what the steering loss compares)."""
        return 2.0 * self.control_raw[:, 0] - 1.0

    @property
    def mlp_throttle(self) -> Tensor:
        return self.control_raw[:, 1]


class DeepIPC(nn.Module):
    """DeepIPC. ``forward(rgb, point_cloud, route_points, wheel_speeds)``:

    - ``rgb``: (B, 3, H, W) float 0..255 in ``config.input_channel_order`` (RGB unless the code-quirk normalisation)
    - ``point_cloud``: (B, 3, H, W) float X right / Y down / Z forward metres, pixel-aligned with ``rgb``; NaN/inf
      codes allowed
    - ``route_points``: (B, 2, 2) the next two route points in the local frame (x right, y forward, metres)
    - ``wheel_speeds``: (B, 2) left, right wheel angular speed, rad/s
    """

    def __init__(self, config: DeepIPCConfig) -> None:
        super().__init__()
        self.config = config
        self.rgb_normalization = RGBNormalization(config.rgb_normalization)
        self.rgb_encoder = EfficientNetFeatures(config.rgb_encoder, in_channels=3)
        ch = self.rgb_encoder.stage_channels
        self.seg_decoder = UNetDecoder(
            in_channels=ch[8],
            skip_channels=[ch[i] for i in SKIP_STAGES],
            block_channels=[ch[i] for i in SKIP_STAGES[:-1]] + [ch[LAST_BLOCK_WIDTH_STAGE]],
            num_outputs=config.num_classes,
        )
        self.bev_projection = BEVProjection(config.num_classes, config.bev_height, config.bev_width,
                                            config.bev_lateral_range_m, config.bev_forward_range_m)
        self.bev_encoder = EfficientNetFeatures(config.bev_encoder, in_channels=config.num_classes)
        self.fusion = FusionBlock(ch[8], self.bev_encoder.stage_channels[8], config.fusion_channels,
                                  config.gru_hidden)
        self.waypoint_decoder = WaypointDecoder(config.gru_hidden, config.num_waypoints)
        self.control_head = ControlHead(config.gru_hidden, config.mlp_hidden)

    # --- parts, exposed so tools (training, MGN, export, FLOP counts) need not know the internals -----------------

    def segment(self, rgb: Tensor) -> tuple[Tensor, Tensor]:
        """(seg logits, RGB bottleneck features f8)."""
        feats = self.rgb_encoder(self.rgb_normalization(rgb))
        logits = self.seg_decoder(feats[8], [feats[i] for i in SKIP_STAGES])
        return logits, feats[8]

    def drive(self, rgb_features: Tensor, bev: Tensor, route_points: Tensor,
              wheel_speeds: Tensor) -> tuple[Tensor, Tensor]:
        """(waypoints, control head raw output) from RGB f8 and the BEV map."""
        bev_features = self.bev_encoder(bev)[8]
        h0 = self.fusion(rgb_features, bev_features)
        waypoints, h = self.waypoint_decoder(h0, route_points, wheel_speeds)
        return waypoints, self.control_head(h)

    def load_imagenet_rgb_encoder(self, path) -> None:
        """Initialise the RGB encoder from a local torchvision ImageNet checkpoint of the matching EfficientNet
        (``efficientnet_b3`` for ``paper``, ``efficientnet_b0`` for ``lite``), as the paper does. Nothing is
        downloaded; get the file with torchvision elsewhere. Raises ValueError if the file does not fit."""
        load_torchvision_efficientnet(self.rgb_encoder, path)

    def mgn_shared_parameters(self) -> dict[str, nn.Parameter]:
        """Where MGN measures gradient norms: segmentation at the RGB encoder's last 1x1 conv, the driving tasks
        at the fusion 1x1 conv."""
        return {
            "seg": self.rgb_encoder.head_conv.weight,
            "wp": self.fusion.conv.weight,
            "st": self.fusion.conv.weight,
            "th": self.fusion.conv.weight,
        }

    def check_inputs(self, rgb: Tensor, point_cloud: Tensor, route_points: Tensor, wheel_speeds: Tensor) -> None:
        c = self.config
        b = rgb.shape[0] if rgb.ndim == 4 else None
        expected = {
            "rgb": (rgb, (b, 3, c.input_height, c.input_width)),
            "point_cloud": (point_cloud, (b, 3, c.input_height, c.input_width)),
            "route_points": (route_points, (b, 2, 2)),
            "wheel_speeds": (wheel_speeds, (b, 2)),
        }
        for name, (tensor, shape) in expected.items():
            if tuple(tensor.shape) != shape:
                raise ValueError(f"{name} must have shape {shape} for config {c.name!r}, got {tuple(tensor.shape)}")

    def forward(self, rgb: Tensor, point_cloud: Tensor, route_points: Tensor, wheel_speeds: Tensor) -> DeepIPCOutput:
        self.check_inputs(rgb, point_cloud, route_points, wheel_speeds)
        seg_logits, rgb_features = self.segment(rgb)
        with torch.no_grad():  # the argmax has no gradient; the BEV is a hard map
            class_map = class_map_from_logits(seg_logits)
            bev = self.bev_projection(class_map, point_cloud)
        waypoints, control_raw = self.drive(rgb_features, bev, route_points, wheel_speeds)
        return DeepIPCOutput(seg_logits, class_map, bev, waypoints, control_raw)


# The authors' xr14 (github.com/oskarnatan/DeepIPC, xr14/model.py) names -> ours: their torchvision EfficientNets
# keep the ``features`` layout (deepipc.efficientnet matches it), the rest is a rename.
AUTHORS_RULES = [
    (r"RGB_encoder\.features\.", "rgb_encoder.features."),
    (r"SC_encoder\.features\.", "bev_encoder.features."),
    *authors_unet_rules("ss_f", "seg_decoder"),
    (r"necks_net\.0\.", "fusion.conv."),
    (r"necks_net\.3\.", "fusion.linear."),
    (r"gru\.", "waypoint_decoder.gru."),
    (r"pred_dwp\.", "waypoint_decoder.offset."),
    (r"controller\.0\.", "control_head.fc1."),
    (r"controller\.1\.", "control_head.fc2."),
]


def convert_authors_state_dict(state) -> dict[str, Tensor]:
    """The state dict of the authors' ``xr14`` renamed to this model's (a pure rename: every key must match)."""
    return _convert(state, AUTHORS_RULES)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_breakdown(model: DeepIPC) -> dict[str, int]:
    """Parameters per part, named as in REFERENCE.md."""
    return {
        "rgb_encoder": count_parameters(model.rgb_encoder),
        "seg_decoder": count_parameters(model.seg_decoder),
        "bev_encoder": count_parameters(model.bev_encoder),
        "fusion": count_parameters(model.fusion),
        "gru": count_parameters(model.waypoint_decoder.gru),
        "offset_head": count_parameters(model.waypoint_decoder.offset),
        "control_mlp": count_parameters(model.control_head),
        "total": count_parameters(model),
    }
