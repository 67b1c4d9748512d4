"""Exact rewrites of the network for the exported (fast) graphs. The eager model is never changed.

Low-resolution taps for the first U-Net block. The block computes ``conv3x3(concat(up2x(x), skip))``; its
upsampled part is ``conv3x3(up2x(x))`` over all 1536 channels of f8 at 16x32 (paper), 1.9 GFLOP. Bilinear
upsampling acts on each channel separately and a conv tap mixes channels at one pixel, so the two commute:

    conv3x3(up(x))[o](p) = sum_k (W_k up(x))[o](p + d_k) = sum_k up(W_k x)[o](p + d_k)

with W_k the 1x1 weight of tap k (d_k its offset). So we apply all nine taps as one 1x1 conv at the *low*
resolution (8x16, 4x fewer pixels: 0.48 GFLOP), upsample the 9 x 136 tap maps, and add each tap's map shifted by
its offset with a grouped 3x3 conv whose kernels are fixed one-hot selectors (zero padding is the same as the
original conv's). The skip part keeps its ordinary 3x3 conv. The results equal the original up to float summation
order (the fp32 backends are tested against eager at 1e-4 m). Worth it only where the bottleneck is wide and
low-resolution: the first block (1536 -> 136 for paper, 1280 -> 112 for lite), not the later ones, where 9x more
channels would have to be upsampled to a larger map.

BEV scatter from precomputed cells, channels last. :class:`CellBEVScatter` takes each pixel's flat BEV cell from
:func:`deepipc.bev.bev_cell_index` (computed in NumPy, bit-identical to the eager projection; a runtime's own
arithmetic is not, see there) and writes the class channel of that cell in (H, W, C) order, the layout the BEV
encoder's first conv reads, so no reorder of the 20 x 256 x 512 map is needed; an add-reduction with a 0/1 update
per pixel, clamped to 1, replaces the eager projection's spare "dump" slot and the slice that removes it. The map is
the same 0/1 map. Measured on paper (OpenVINO bf16): ~1.5 ms less per frame than the dump-slot scatter in NCHW.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .unet import UpBlock, upsample2x


class LowResTapUpBlock(nn.Module):
    """Drop-in, numerically equivalent replacement of an :class:`UpBlock` (see the module docstring)."""

    def __init__(self, block: UpBlock, in_channels: int) -> None:
        super().__init__()
        conv: nn.Conv2d = block.convs[0][0]
        if conv.kernel_size != (3, 3) or conv.padding != (1, 1) or conv.stride != (1, 1) or conv.groups != 1:
            raise ValueError("LowResTapUpBlock expects the U-Net block's 3x3, stride 1, padding 1 conv")
        cout = conv.out_channels
        skip_channels = conv.in_channels - in_channels
        w = conv.weight.detach()
        w_up, w_skip = w[:, :in_channels], w[:, in_channels:]
        # Tap conv: output channel o * 9 + k holds tap k (ky * 3 + kx) of output o.
        self.taps = nn.Conv2d(in_channels, cout * 9, 1, bias=False)
        self.taps.weight.data.copy_(w_up.permute(0, 2, 3, 1).reshape(cout * 9, in_channels, 1, 1))
        # One-hot selectors: group o sums its nine tap maps, each shifted by its offset.
        self.combine = nn.Conv2d(cout * 9, cout, 3, padding=1, groups=cout, bias=False)
        selector = torch.zeros(cout, 9, 3, 3)
        for k in range(9):
            selector[:, k, k // 3, k % 3] = 1.0
        self.combine.weight.data.copy_(selector)
        self.skip = nn.Conv2d(skip_channels, cout, 3, padding=1, bias=True)
        self.skip.weight.data.copy_(w_skip)
        self.skip.bias.data.copy_(conv.bias.detach())
        self.rest = nn.Sequential(*list(block.convs[0])[1:], block.convs[1])
        for p in self.parameters():
            p.requires_grad_(False)

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        return self.rest(self.combine(upsample2x(self.taps(x))) + self.skip(skip))


class FastSegDecoder(nn.Module):
    """The model's U-Net decoder with its first block rewritten; same inputs and outputs."""

    def __init__(self, decoder: nn.Module, bottleneck_channels: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([LowResTapUpBlock(decoder.blocks[0], bottleneck_channels),
                                     *list(decoder.blocks)[1:]])
        self.head = decoder.head

    def forward(self, bottleneck: Tensor, skips) -> Tensor:
        x = bottleneck
        for block, skip in zip(self.blocks, skips):
            x = block(x, skip)
        return self.head(upsample2x(x))


class CellBEVScatter(nn.Module):
    """(class map (B, H, W) int64, flat cells (B, H, W) int32 or int64, -1 = dropped) -> the multi-hot BEV map
    (B, C, Hb, Wb), equal to :class:`deepipc.bev.BEVProjection` of the same pixels (see the module docstring)."""

    def __init__(self, num_classes: int, height: int, width: int) -> None:
        super().__init__()
        self.num_classes, self.height, self.width = num_classes, height, width

    def forward(self, class_map: Tensor, cells: Tensor) -> Tensor:
        batch = class_map.shape[0]
        cells = cells.long()
        inside = cells >= 0
        flat = torch.where(inside, cells * self.num_classes + class_map, torch.zeros_like(cells)).reshape(batch, -1)
        hits = torch.zeros(batch, self.height * self.width * self.num_classes)
        hits = hits.scatter_add(1, flat, inside.reshape(batch, -1).to(hits.dtype))
        bev = torch.clamp(hits, max=1.0).reshape(batch, self.height, self.width, self.num_classes)
        return bev.permute(0, 3, 1, 2)


class PooledFusion(nn.Module):
    """The fusion block with its global average pool moved in front of its 1x1 conv; same inputs and output.

    ``mean_p(W x_p + b) = W mean_p(x_p) + b``: a 1x1 conv is the same affine map at every pixel, so it commutes with
    the mean over pixels, and the conv becomes one matrix-vector product on the pooled (RGB f8, BEV f8) channels
    instead of one per pixel (paper: 2816 -> 384 channels at 8x16, 128x fewer multiply-adds; OpenVINO ran the
    driving graph in 1.5 ms before, 0.5 ms after). Equal up to float summation order."""

    def __init__(self, fusion: nn.Module) -> None:
        super().__init__()
        conv: nn.Conv2d = fusion.conv
        if conv.kernel_size != (1, 1) or conv.groups != 1 or conv.stride != (1, 1) or conv.padding != (0, 0):
            raise ValueError("PooledFusion expects the fusion block's plain 1x1 conv")
        self.conv = nn.Linear(conv.in_channels, conv.out_channels)
        self.conv.weight.data.copy_(conv.weight.detach().flatten(1))
        self.conv.bias.data.copy_(conv.bias.detach())
        self.linear = fusion.linear
        for p in self.conv.parameters():
            p.requires_grad_(False)

    def forward(self, rgb_features: Tensor, bev_features: Tensor) -> Tensor:
        pooled = torch.cat([rgb_features.mean(dim=(2, 3)), bev_features.mean(dim=(2, 3))], dim=1)
        return self.linear(self.conv(pooled))
