"""EfficientNet-B* feature extractor, written here because torchvision does not load beside this CPU torch build.

Module names, parameter names and shapes match torchvision's ``efficientnet_b*`` ``features`` exactly
(``features.0.0.weight``, ``features.1.0.block.0.0.weight``, ``features.8.1.running_var`` ...), so the state dict of
a torchvision ImageNet checkpoint loads with :func:`load_torchvision_efficientnet` (the ``classifier.*`` keys are
dropped). Stochastic depth follows torchvision: "row" mode, probability ``0.2 * block_index / total_blocks``, active
only in training mode. Initialisation follows torchvision (Kaiming-normal fan-out for convs, ones/zeros for BN).

Shared by DeepIPC and the baselines (AIM-MT): the encoder returns all nine stage outputs so any decoder can pick
its skips.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from .config import EfficientNetSpec

# EfficientNet-B0 stage table (expand ratio, kernel, stride, in channels, out channels, blocks), as in torchvision.
_B0_STAGES = (
    (1, 3, 1, 32, 16, 1),
    (6, 3, 2, 16, 24, 2),
    (6, 5, 2, 24, 40, 2),
    (6, 3, 2, 40, 80, 3),
    (6, 5, 1, 80, 112, 3),
    (6, 5, 2, 112, 192, 4),
    (6, 3, 1, 192, 320, 1),
)


def make_divisible(value: float, divisor: int = 8) -> int:
    """torchvision's ``_make_divisible``: round to a multiple of ``divisor``, never more than 10% below ``value``."""
    new_value = max(divisor, int(value + divisor / 2) // divisor * divisor)
    if new_value < 0.9 * value:
        new_value += divisor
    return new_value


@dataclass(frozen=True)
class StagePlan:
    expand_ratio: int
    kernel: int
    stride: int
    in_channels: int
    out_channels: int
    num_blocks: int


def stage_plan(spec: EfficientNetSpec) -> list[StagePlan]:
    """The seven MBConv stages of an EfficientNet with ``spec``'s width/depth multipliers."""
    plans = []
    for expand, kernel, stride, cin, cout, blocks in _B0_STAGES:
        plans.append(
            StagePlan(
                expand_ratio=expand,
                kernel=kernel,
                stride=stride,
                in_channels=make_divisible(cin * spec.width_mult),
                out_channels=make_divisible(cout * spec.width_mult),
                num_blocks=int(math.ceil(blocks * spec.depth_mult)),
            )
        )
    return plans


def stage_channels(spec: EfficientNetSpec) -> tuple[int, ...]:
    """Output channels of ``features[0..8]`` (stem, seven stages, 1x1 head conv with 4x the last stage width)."""
    plans = stage_plan(spec)
    return (plans[0].in_channels,) + tuple(p.out_channels for p in plans) + (4 * plans[-1].out_channels,)


class ConvBNAct(nn.Sequential):
    """Conv2d(bias=False) + BatchNorm2d (+ SiLU): torchvision's ``Conv2dNormActivation`` layout (keys .0 / .1)."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, groups: int = 1,
                 activation: bool = True, bn_eps: float = 1e-5) -> None:
        layers: list[nn.Module] = [
            nn.Conv2d(cin, cout, kernel, stride, padding=(kernel - 1) // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout, eps=bn_eps),
        ]
        if activation:
            layers.append(nn.SiLU(inplace=True))
        super().__init__(*layers)


class SqueezeExcitation(nn.Module):
    """torchvision.ops.SqueezeExcitation with SiLU: x * sigmoid(fc2(silu(fc1(avgpool(x)))))."""

    def __init__(self, channels: int, squeeze_channels: int) -> None:
        super().__init__()
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc1 = nn.Conv2d(channels, squeeze_channels, 1)
        self.fc2 = nn.Conv2d(squeeze_channels, channels, 1)
        self.activation = nn.SiLU(inplace=True)
        self.scale_activation = nn.Sigmoid()

    def forward(self, x: Tensor) -> Tensor:
        scale = self.scale_activation(self.fc2(self.activation(self.fc1(self.avgpool(x)))))
        return x * scale


class StochasticDepth(nn.Module):
    """Drop the whole residual branch per sample ("row" mode) with probability p, rescaling survivors by 1/(1-p).

    Identity in eval mode, so inference and export are unaffected."""

    def __init__(self, p: float) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"stochastic depth probability must be in [0, 1), got {p}")
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        survival = 1.0 - self.p
        noise = torch.empty((x.shape[0],) + (1,) * (x.ndim - 1), dtype=x.dtype, device=x.device)
        noise.bernoulli_(survival).div_(survival)
        return x * noise

    def extra_repr(self) -> str:
        return f"p={self.p}"


class MBConv(nn.Module):
    """Inverted residual block: [1x1 expand] -> kxk depthwise -> squeeze-excite -> 1x1 project (+ residual)."""

    def __init__(self, cin: int, cout: int, expand_ratio: int, kernel: int, stride: int,
                 stochastic_depth_prob: float, bn_eps: float) -> None:
        super().__init__()
        self.use_res_connect = stride == 1 and cin == cout
        expanded = make_divisible(cin * expand_ratio)
        layers: list[nn.Module] = []
        if expanded != cin:
            layers.append(ConvBNAct(cin, expanded, 1, bn_eps=bn_eps))
        layers.append(ConvBNAct(expanded, expanded, kernel, stride, groups=expanded, bn_eps=bn_eps))
        layers.append(SqueezeExcitation(expanded, max(1, cin // 4)))
        layers.append(ConvBNAct(expanded, cout, 1, activation=False, bn_eps=bn_eps))
        self.block = nn.Sequential(*layers)
        self.stochastic_depth = StochasticDepth(stochastic_depth_prob)
        self.out_channels = cout

    def forward(self, x: Tensor) -> Tensor:
        out = self.block(x)
        if self.use_res_connect:
            out = self.stochastic_depth(out) + x
        return out


class EfficientNetFeatures(nn.Module):
    """``features[0..8]`` of an EfficientNet; ``forward`` returns the list of all nine stage outputs.

    ``in_channels`` other than 3 replaces the stem conv (DeepIPC's BEV encoder: 20 -> 32). Strides: the stem,
    stages 2, 3, 4 and 6 halve the resolution (total /32); stage outputs at 256x512 input for B3 are
    40@128x256, 24@128x256, 32@64x128, 48@32x64, 96@16x32, 136@16x32, 232@8x16, 384@8x16, 1536@8x16.
    """

    def __init__(self, spec: EfficientNetSpec, in_channels: int = 3) -> None:
        super().__init__()
        self.spec = spec
        self.in_channels = in_channels
        plans = stage_plan(spec)
        total_blocks = sum(p.num_blocks for p in plans)
        layers: list[nn.Module] = [ConvBNAct(in_channels, plans[0].in_channels, 3, stride=2, bn_eps=spec.bn_eps)]
        block_id = 0
        for plan in plans:
            blocks = []
            for i in range(plan.num_blocks):
                cin = plan.in_channels if i == 0 else plan.out_channels
                stride = plan.stride if i == 0 else 1
                sd_prob = spec.stochastic_depth_prob * block_id / total_blocks
                blocks.append(MBConv(cin, plan.out_channels, plan.expand_ratio, plan.kernel, stride, sd_prob,
                                     spec.bn_eps))
                block_id += 1
            layers.append(nn.Sequential(*blocks))
        last = plans[-1].out_channels
        layers.append(ConvBNAct(last, 4 * last, 1, bn_eps=spec.bn_eps))
        self.features = nn.Sequential(*layers)
        self.stage_channels: tuple[int, ...] = stage_channels(spec)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    @property
    def head_conv(self) -> nn.Conv2d:
        """The last 1x1 conv (``features.8.0``): MGN measures the segmentation gradient norm here."""
        return self.features[-1][0]

    def forward(self, x: Tensor) -> list[Tensor]:
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"EfficientNetFeatures expects (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        outs = []
        for stage in self.features:
            x = stage(x)
            outs.append(x)
        return outs


def load_torchvision_efficientnet(encoder: EfficientNetFeatures, path: str | Path,
                                  skip_stem: bool | None = None) -> list[str]:
    """Load a local torchvision EfficientNet state dict (e.g. ``efficientnet_b3_rwightman-*.pth``) into ``encoder``.

    Accepts a bare state dict or a dict with a ``state_dict``/``model`` entry, with or without a ``module.`` prefix.
    ``classifier.*`` keys are ignored. If the encoder's stem takes other than 3 channels (the BEV encoder), the stem
    conv is skipped unless ``skip_stem`` is False. Every other key must match in name and shape; otherwise a
    ValueError lists what is missing, unexpected or mis-shaped. Returns the list of keys left at their
    initialisation (empty for a full RGB load).
    """
    from .pretrained import load_checked, read_state_dict

    state = {k: v for k, v in read_state_dict(path).items() if not k.startswith("classifier.")}
    if skip_stem is None:
        skip_stem = encoder.in_channels != 3
    skipped = [k for k in encoder.state_dict() if k.startswith("features.0.0.")] if skip_stem else []
    expected = encoder.spec.torchvision_name or f"width {encoder.spec.width_mult}/depth {encoder.spec.depth_mult}"
    load_checked(encoder, state, skipped, path, f"an {expected} encoder")
    return skipped

