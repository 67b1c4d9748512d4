"""U-Net style decoder over an encoder's stage outputs; shared by DeepIPC's segmentation head and the baselines.

Each up block: bilinear x2 (align_corners=True), concatenate the skip feature map, then two
(3x3 conv with bias + BatchNorm + ReLU). After the last block: bilinear x2, one 3x3 conv-BN-ReLU, and a 1x1 conv to
``num_outputs`` channels. The decoder returns logits; the caller applies the output activation (sigmoid for
DeepIPC's 20-class segmentation), because losses are computed more stably from logits and the BEV argmax does not
need the sigmoid.

For DeepIPC-paper (EfficientNet-B3 at 256x512): up(f8 1536) + f5 136 -> 136; + f3 48 -> 48; + f2 32 -> 32;
+ f1 24 -> 40; up, 40 -> 40, 1x1 40 -> 20: 2,396,908 parameters. Kaiming-normal init.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def upsample2x(x: Tensor) -> Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


class UpBlock(nn.Module):
    def __init__(self, in_channels: int, skip_channels: int, out_channels: int) -> None:
        super().__init__()
        self.convs = nn.Sequential(conv_bn_relu(in_channels + skip_channels, out_channels),
                                   conv_bn_relu(out_channels, out_channels))

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        x = upsample2x(x)
        if x.shape[-2:] != skip.shape[-2:]:
            raise ValueError(f"U-Net skip of size {tuple(skip.shape[-2:])} does not match upsampled "
                             f"{tuple(x.shape[-2:])}; input sizes must be multiples of 32")
        return self.convs(torch.cat([x, skip], dim=1))


class UNetDecoder(nn.Module):
    """Decoder from a bottleneck plus skips (deepest first) to full-resolution logits.

    Args:
        in_channels: channels of the bottleneck feature map (e.g. EfficientNet ``features[8]``).
        skip_channels: channels of each skip, deepest first (DeepIPC: f5, f3, f2, f1).
        block_channels: output channels of each up block (DeepIPC: 136, 48, 32, 40).
        num_outputs: channels of the final 1x1 conv (20 classes).
    """

    def __init__(self, in_channels: int, skip_channels: Sequence[int], block_channels: Sequence[int],
                 num_outputs: int) -> None:
        super().__init__()
        if len(skip_channels) != len(block_channels) or not skip_channels:
            raise ValueError("skip_channels and block_channels must be non-empty and of equal length")
        blocks = []
        cin = in_channels
        for skip, cout in zip(skip_channels, block_channels):
            blocks.append(UpBlock(cin, skip, cout))
            cin = cout
        self.blocks = nn.ModuleList(blocks)
        self.head = nn.Sequential(conv_bn_relu(cin, cin), nn.Conv2d(cin, num_outputs, 1))
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, bottleneck: Tensor, skips: Sequence[Tensor]) -> Tensor:
        if len(skips) != len(self.blocks):
            raise ValueError(f"UNetDecoder expects {len(self.blocks)} skips, got {len(skips)}")
        x = bottleneck
        for block, skip in zip(self.blocks, skips):
            x = block(x, skip)
        return self.head(upsample2x(x))
