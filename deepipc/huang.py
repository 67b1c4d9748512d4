"""Huang et al. (IEEE TIE 2020, "Multi-modal sensor fusion-based deep neural network for end-to-end autonomous
driving with scene understanding") as the DeepIPC authors implemented it for their comparison (folder ``huang/`` of
their repository): RGB and depth fused at the input, segmentation as auxiliary task, command-conditional control.

Data flow (``paper`` configuration, batch B):

    rgb (B,3,256,512) 0..255 / 255 and depth (B,1,256,512) metres -> invalid codes replaced -> / 39.99999,
        concatenated to (B,4,256,512)
    ResNet-50 (not pretrained) with a 4-channel stem Conv2d(4, 64, 7, 2, 3, bias=False) --> f0 64@/2, f1 256@/4,
        f2 512@/8, f3 1024@/16, f4 2048@/32
    segmentation U-Net on (f4; f3, f2, f1, f0) --> logits (B,20,256,512); probabilities = sigmoid
    global average pool(f4) -> 2048 -> one of 3 command branches, each Linear 2048->256->64->16->2 with no
        activations; branch 0 = straight, 1 = left, 2 = right, chosen per sample from the route points by
        Algorithm 2 (:func:`deepipc.control.route_command`, see :func:`commands_from_route_points`)
    steering = 2*out0 - 1 (positive = left), throttle = out1 * max_throttle (1.0); not clipped by the model

74,953,258 parameters: encoder 23,511,168; segmentation decoder 49,815,892; branches 3 x 542,066.

Loss (their train.py, weights from Huang et al.): 2*BCE(seg) + 10*MSE(steering) + MSE(throttle).

Presets: ``paper`` (the above), ``lite`` (ResNet-18 with the 4-channel stem, 128x256), ``tiny`` (tests).

Notes. Algorithm 2 is applied as the paper writes it (left tested first); the authors' data loader tests right
first, which differs only when rp1 and rp2 point to opposite sides beyond the thresholds (e.g. rp1.x >= 4 m and
rp2.x <= -8 m: left here, right there). Their loader reads images with OpenCV, so a model trained by their code expects
BGR order: :class:`HuangConfig.input_channel_order` says which order a config's weights expect; the network itself
only scales by 1/255. Parameter names: ``encoder.*`` follow torchvision's ResNet; :func:`convert_authors_state_dict`
maps theirs to ours.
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
from .config import CameraInputConfig
from .control import RouteCommand, route_command
from .losses import one_hot_target
from .model import count_parameters
from .resnet import RESNET18, RESNET50, ResNetFeatures, ResNetSpec, load_torchvision_resnet

# Branch index of each high-level command, as in the authors' code (0 straight, 1 left, 2 right).
COMMAND_INDEX: dict[RouteCommand, int] = {RouteCommand.STRAIGHT: 0, RouteCommand.LEFT: 1, RouteCommand.RIGHT: 2}
NUM_COMMANDS = len(COMMAND_INDEX)

# Huang et al.'s loss weights: segmentation, steering, throttle.
LOSS_WEIGHTS = {"seg": 2.0, "st": 10.0, "th": 1.0}


@dataclass(frozen=True)
class HuangConfig(CameraInputConfig):
    encoder: ResNetSpec = RESNET50
    branch_hidden: tuple[int, ...] = (256, 64, 16)
    max_throttle: float = 1.0
    max_depth_m: float = MAX_DEPTH_M
    input_channel_order: str = "rgb"  # "bgr" for weights trained by the authors' code

    def __post_init__(self) -> None:
        self._check_camera_input()
        if not isinstance(self.encoder, ResNetSpec):
            raise ValueError("HuangConfig.encoder must be a ResNetSpec")
        if (not isinstance(self.branch_hidden, tuple)
                or not all(isinstance(n, int) and n > 0 for n in self.branch_hidden)):
            raise ValueError(f"HuangConfig.branch_hidden must be a tuple of positive integers, "
                             f"got {self.branch_hidden!r}")
        for fname in ("max_throttle", "max_depth_m"):
            value = getattr(self, fname)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"HuangConfig.{fname} must be a positive number, got {value!r}")
        if self.input_channel_order not in ("rgb", "bgr"):
            raise ValueError(f"HuangConfig.input_channel_order must be 'rgb' or 'bgr', "
                             f"got {self.input_channel_order!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# The authors' model: ResNet-50 (4-channel stem), 256x512. 74,953,258 parameters.
PAPER = HuangConfig(name="paper")
# CPU-trainable: a ResNet-18 (4-channel stem) at 128x256 with the same branch sizes from its 512-wide pool. One AdamW
# step at batch 8 takes 1.0-1.2x DeepIPC lite's on this project's 2-core CPU (measured interleaved, one thread).
LITE = HuangConfig(name="lite", input_height=128, input_width=256, encoder=RESNET18)
# Unit tests.
TINY = HuangConfig(name="tiny", input_height=64, input_width=128,
                   encoder=ResNetSpec("basic", (1, 1, 1, 1), base_width=16), branch_hidden=(32, 16, 8))
PRESETS: dict[str, HuangConfig] = {c.name: c for c in (PAPER, LITE, TINY)}


def get_config(name: str) -> HuangConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown Huang config {name!r}; presets are {sorted(PRESETS)}") from None


def commands_from_route_points(route_points) -> Tensor:
    """Algorithm 2 per sample: (B, 2, 2) local route points (x right, y forward, metres) -> (B,) int64 branch
    indices (0 straight, 1 left, 2 right)."""
    rp = torch.as_tensor(route_points).detach().to("cpu", torch.float64)
    if rp.ndim != 3 or tuple(rp.shape[1:]) != (2, 2):
        raise ValueError(f"route_points must be (B, 2, 2), got {tuple(rp.shape)}")
    return torch.tensor([COMMAND_INDEX[route_command(sample.numpy())] for sample in rp], dtype=torch.int64)


class CommandBranches(nn.Module):
    """``num_commands`` MLPs of linears without activations; each sample goes through the one its command names."""

    def __init__(self, in_features: int, hidden: tuple[int, ...], num_commands: int = NUM_COMMANDS) -> None:
        super().__init__()
        widths = (in_features, *hidden, 2)
        self.branches = nn.ModuleList(
            nn.Sequential(*[nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:])]) for _ in range(num_commands))

    def forward(self, features: Tensor, command: Tensor) -> Tensor:
        command = command.to(device=features.device, dtype=torch.int64).reshape(-1)
        if command.shape[0] != features.shape[0]:
            raise ValueError(f"{command.shape[0]} commands for a batch of {features.shape[0]}")
        if command.numel() and (int(command.min()) < 0 or int(command.max()) >= len(self.branches)):
            raise ValueError(f"commands must be in [0, {len(self.branches)}), got {command.tolist()}")
        # Every branch on every sample (they are tiny), then each sample keeps its own: the same values and
        # gradients as running each sample through its branch alone (linears only, no batch statistics).
        every = torch.stack([branch(features) for branch in self.branches], dim=1)  # (B, K, 2)
        return every[torch.arange(features.shape[0], device=features.device), command]


@dataclass
class HuangOutput:
    seg_logits: Tensor  # (B, C, H, W)
    control_raw: Tensor  # (B, 2) output of the selected branch
    command: Tensor  # (B,) the branch each sample used
    max_throttle: float = 1.0

    @property
    def seg_probs(self) -> Tensor:
        return torch.sigmoid(self.seg_logits)

    @property
    def steering(self) -> Tensor:
        """2*out0 - 1, unclipped (what the loss and the authors' MAE use)."""
        return 2.0 * self.control_raw[:, 0] - 1.0

    @property
    def throttle(self) -> Tensor:
        return self.control_raw[:, 1] * self.max_throttle

    def clipped_controls(self) -> tuple[Tensor, Tensor]:
        """(steering in [-1, 1], throttle in [0, max_throttle]) to drive with."""
        return self.steering.clamp(-1.0, 1.0), self.throttle.clamp(0.0, self.max_throttle)


class Huang(nn.Module):
    """``forward(rgb, depth, command)``: ``rgb`` (B, 3, H, W) float 0..255 in ``config.input_channel_order``;
    ``depth`` (B, 1, H, W) metres, pixel-aligned, NaN/inf codes allowed; ``command`` (B,) int64 branch indices
    (:func:`commands_from_route_points`)."""

    def __init__(self, config: HuangConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ResNetFeatures(config.encoder, in_channels=4)
        ch = self.encoder.stage_channels
        self.seg_decoder = resnet_unet_decoder(ch, config.num_classes)
        self.control = CommandBranches(ch[4], config.branch_hidden)

    def check_inputs(self, rgb: Tensor, depth: Tensor, command: Tensor) -> None:
        c = self.config
        b = rgb.shape[0] if rgb.ndim == 4 else None
        for name, tensor, shape in (("rgb", rgb, (b, 3, c.input_height, c.input_width)),
                                    ("depth", depth, (b, 1, c.input_height, c.input_width)),
                                    ("command", command, (b,))):
            if tuple(tensor.shape) != shape:
                raise ValueError(f"{name} must have shape {shape} for config {c.name!r}, got {tuple(tensor.shape)}")

    def fuse_inputs(self, rgb: Tensor, depth: Tensor) -> Tensor:
        """(B, 4, H, W): rgb / 255 and depth / max_depth_m after the invalid-value replacement."""
        return torch.cat([rgb / 255.0, unit_depth(depth, self.config.max_depth_m).to(rgb.dtype)], dim=1)

    def forward(self, rgb: Tensor, depth: Tensor, command: Tensor) -> HuangOutput:
        command = torch.as_tensor(command)
        self.check_inputs(rgb, depth, command)
        f = self.encoder(self.fuse_inputs(rgb, depth))
        seg_logits = self.seg_decoder(f[4], [f[3], f[2], f[1], f[0]])
        pooled = torch.flatten(F.adaptive_avg_pool2d(f[4], 1), 1)
        return HuangOutput(seg_logits, self.control(pooled, command), command, self.config.max_throttle)

    def load_imagenet_encoder(self, path) -> list[str]:
        """Initialise all but the 4-channel stem from a local torchvision ImageNet ResNet (the authors train from
        scratch; offered for the CPU presets). Returns the skipped keys (``conv1.weight``)."""
        return load_torchvision_resnet(self.encoder, path)


def parameter_breakdown(model: Huang) -> dict[str, int]:
    return {
        "encoder": count_parameters(model.encoder),
        "seg_decoder": count_parameters(model.seg_decoder),
        "branches": count_parameters(model.control),
        "total": count_parameters(model),
    }


@dataclass
class HuangTargets:
    seg: Tensor  # (B, H, W) class indices or (B, C, H, W) one-hot
    steering: Tensor  # (B,) [-1, 1]
    throttle: Tensor  # (B,) [0, 1]


def huang_losses(output: HuangOutput, targets: HuangTargets) -> dict[str, Tensor]:
    """'seg' BCE (from the logits), 'st' and 'th' MSE, and 'total' = 2*seg + 10*st + th."""
    y = one_hot_target(targets.seg, output.seg_logits.shape[1])
    if y.shape != output.seg_logits.shape:
        raise ValueError(f"segmentation target {tuple(y.shape)} does not match {tuple(output.seg_logits.shape)}")
    for name, pred, target in (("steering", output.steering, targets.steering),
                               ("throttle", output.throttle, targets.throttle)):
        if pred.shape != target.shape:
            raise ValueError(f"{name} target {tuple(target.shape)} does not match {tuple(pred.shape)}")
    losses = {
        "seg": F.binary_cross_entropy_with_logits(output.seg_logits, y),
        "st": F.mse_loss(output.steering, targets.steering.to(output.steering.dtype)),
        "th": F.mse_loss(output.throttle, targets.throttle.to(output.throttle.dtype)),
    }
    losses["total"] = sum(LOSS_WEIGHTS[k] * losses[k] for k in ("seg", "st", "th"))
    return losses


AUTHORS_RULES = [
    (r"RGBD_encoder\.", "encoder."),
    *authors_unet_rules("ss_f", "seg_decoder"),
    (r"ctrl_branch\.", "control.branches."),
]


def convert_authors_state_dict(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The state dict of the authors' ``huang`` model renamed to :class:`Huang`'s names (load with
    ``strict=True``)."""
    return _convert(state, AUTHORS_RULES)
