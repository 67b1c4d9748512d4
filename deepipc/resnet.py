"""ResNet feature extractor for the baselines, written here because torchvision does not load beside this CPU torch.

Module names, parameter names and shapes match torchvision's ``resnet18/34/50`` without ``fc`` (``conv1.weight``,
``bn1.running_var``, ``layer1.0.conv1.weight``, ``layer2.0.downsample.0.weight`` ...), so a torchvision ImageNet
checkpoint loads with :func:`load_torchvision_resnet` (its ``fc.*`` keys are dropped) and so does the ``RGB_encoder.*``
/ ``RGBD_encoder.*`` part of the DeepIPC authors' AIM-MT and Huang et al. models (torchvision ResNets whose ``fc`` and
``avgpool`` were replaced by empty ``nn.Sequential``, which hold no parameters). Bottleneck blocks are torchvision's
"v1.5" (stride in the 3x3 conv). Initialisation follows torchvision (Kaiming-normal fan-out for convs, ones/zeros
for BN, no zero-init of the last BN of a block).

:meth:`ResNetFeatures.forward` returns the five stage outputs the U-Net decoders use:
f0 = relu(bn1(conv1(x))) at /2, f1 = layer1(maxpool(f0)) at /4, f2 = layer2 at /8, f3 = layer3 at /16,
f4 = layer4 at /32. Widths: resnet18/34 (64, 64, 128, 256, 512); resnet50 (64, 256, 512, 1024, 2048).

``ResNetSpec.base_width`` scales every width (64 in torchvision); smaller values give the test-sized encoders.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torch import Tensor, nn

BLOCK_TYPES = ("basic", "bottleneck")


@dataclass(frozen=True)
class ResNetSpec:
    """``block`` "basic" (ResNet-18/34) or "bottleneck" (ResNet-50+), blocks per stage, and the stem width
    (stage widths are base_width * 1, 2, 4, 8, times 4 for bottleneck outputs)."""

    block: str
    layers: tuple[int, int, int, int]
    base_width: int = 64

    def __post_init__(self) -> None:
        if self.block not in BLOCK_TYPES:
            raise ValueError(f"ResNetSpec.block must be one of {BLOCK_TYPES}, got {self.block!r}")
        if (not isinstance(self.layers, tuple) or len(self.layers) != 4
                or not all(isinstance(n, int) and n > 0 for n in self.layers)):
            raise ValueError(f"ResNetSpec.layers must be a tuple of 4 positive integers, got {self.layers!r}")
        if not isinstance(self.base_width, int) or self.base_width <= 0:
            raise ValueError(f"ResNetSpec.base_width must be a positive integer, got {self.base_width!r}")

    @property
    def expansion(self) -> int:
        return 4 if self.block == "bottleneck" else 1

    @property
    def stage_channels(self) -> tuple[int, int, int, int, int]:
        """Channels of f0..f4."""
        w, e = self.base_width, self.expansion
        return (w, w * e, 2 * w * e, 4 * w * e, 8 * w * e)

    @property
    def torchvision_name(self) -> str | None:
        return _TORCHVISION_NAMES.get((self.block, self.layers, self.base_width))


RESNET18 = ResNetSpec("basic", (2, 2, 2, 2))
RESNET34 = ResNetSpec("basic", (3, 4, 6, 3))
RESNET50 = ResNetSpec("bottleneck", (3, 4, 6, 3))
_TORCHVISION_NAMES = {
    ("basic", (2, 2, 2, 2), 64): "resnet18",
    ("basic", (3, 4, 6, 3), 64): "resnet34",
    ("bottleneck", (3, 4, 6, 3), 64): "resnet50",
}


def _downsample(cin: int, cout: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and cin == cout:
        return None
    return nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout))


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = _downsample(cin, planes, stride)

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        cout = planes * self.expansion
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(cin, cout, stride)

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNetFeatures(nn.Module):
    """torchvision's ResNet without ``avgpool`` and ``fc``; ``in_channels`` sets the stem (4 for RGB-D)."""

    def __init__(self, spec: ResNetSpec, in_channels: int = 3) -> None:
        super().__init__()
        self.spec = spec
        self.in_channels = in_channels
        block = Bottleneck if spec.block == "bottleneck" else BasicBlock
        w = spec.base_width
        self.conv1 = nn.Conv2d(in_channels, w, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        cin = w
        for index, (blocks, stride) in enumerate(zip(spec.layers, (1, 2, 2, 2))):
            planes = w * 2 ** index
            layer = [block(cin, planes, stride)]
            cin = planes * block.expansion
            layer += [block(cin, planes) for _ in range(blocks - 1)]
            setattr(self, f"layer{index + 1}", nn.Sequential(*layer))
        self._init_weights()

    @property
    def stage_channels(self) -> tuple[int, int, int, int, int]:
        return self.spec.stage_channels

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> list[Tensor]:
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"ResNetFeatures expects (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]


def load_torchvision_resnet(encoder: ResNetFeatures, path: str | Path, skip_stem: bool | None = None) -> list[str]:
    """Load a local torchvision ResNet state dict (e.g. ``resnet34-b627a593.pth``) into ``encoder``.

    Accepts a bare state dict or one under ``state_dict``/``model``, with or without a ``module.`` prefix; ``fc.*``
    is ignored. If the encoder's stem takes other than 3 channels, ``conv1.weight`` is skipped unless ``skip_stem``
    is False. Every other key must match in name and shape, else ValueError. Returns the keys left at their
    initialisation."""
    from .pretrained import load_checked, read_state_dict

    state = {k: v for k, v in read_state_dict(path).items() if not k.startswith("fc.")}
    if skip_stem is None:
        skip_stem = encoder.in_channels != 3
    skipped = ["conv1.weight"] if skip_stem else []
    load_checked(encoder, state, skipped, path, f"a {encoder.spec.torchvision_name or encoder.spec} encoder")
    return skipped

