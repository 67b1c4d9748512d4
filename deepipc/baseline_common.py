"""Pieces shared by the two baselines (:mod:`deepipc.aim_mt`, :mod:`deepipc.huang`).

- :func:`resnet_unet_decoder`: the U-Net decoder the DeepIPC authors put on a ResNet in both baselines:
  up(f4) + f3 -> f3 width, + f2 -> f2 width, + f1 -> f1 width, + f0 -> f0 width, then up, 3x3 conv-BN-ReLU at the
  f0 width and a 1x1 conv to the outputs (:class:`deepipc.unet.UNetDecoder`, same blocks as DeepIPC's).
- :func:`unit_depth`: depth in metres with the ZED's invalid codes -> [0, 1], as their data loader does
  (NaN -> 0, +inf -> 39.99999, -inf -> 0.2, then / 39.99999).
- :func:`convert_authors_state_dict`: renames the authors' parameter names to ours (a pure rename: every key must
  be matched by a rule, so the result then loads with ``strict=True`` or fails loudly).
"""

from __future__ import annotations

import re
from typing import Mapping, Sequence

import torch
from torch import Tensor

from .geometry import NAN_REPLACEMENT_M, NEGINF_REPLACEMENT_M, POSINF_REPLACEMENT_M
from .unet import UNetDecoder

# The depth the authors' loaders divide by (the ZED's 40 m range, as the +inf replacement).
MAX_DEPTH_M = POSINF_REPLACEMENT_M


def resnet_unet_decoder(stage_channels: Sequence[int], num_outputs: int,
                        block_channels: Sequence[int] | None = None) -> UNetDecoder:
    """U-Net over ResNet stages f0..f4 (widths ``stage_channels``), skips f3, f2, f1, f0. The four blocks' widths
    are the skips' widths (the authors' choice) unless ``block_channels`` is given."""
    f = tuple(stage_channels)
    if len(f) != 5:
        raise ValueError(f"expected 5 stage widths (f0..f4), got {f}")
    blocks = [f[3], f[2], f[1], f[0]] if block_channels is None else list(block_channels)
    return UNetDecoder(in_channels=f[4], skip_channels=[f[3], f[2], f[1], f[0]], block_channels=blocks,
                       num_outputs=num_outputs)


def unit_depth(depth_m: Tensor, max_depth_m: float = MAX_DEPTH_M) -> Tensor:
    """Depth (metres, NaN/+inf/-inf allowed) -> depth / max_depth_m after the paper's invalid-value replacement."""
    depth = torch.nan_to_num(depth_m.to(torch.float32), nan=NAN_REPLACEMENT_M, posinf=POSINF_REPLACEMENT_M,
                             neginf=NEGINF_REPLACEMENT_M)
    return depth / max_depth_m


def authors_unet_rules(theirs: str, ours: str) -> list[tuple[str, str]]:
    """Rename rules from the authors' decoder (``conv3_<x>`` .. ``conv0_<x>``, ``final_<x>``; each a ConvBlock of
    ``conv_block0/1`` = ConvBNRelu(conv, bn), the final one's ``conv_block1`` = Sequential(1x1 conv[, sigmoid]))
    to a :class:`~deepipc.unet.UNetDecoder` at ``ours``."""
    rules = []
    for k in range(4):
        block = 3 - k  # their conv3 is the deepest block, our blocks.0
        for j in range(2):
            rules.append((rf"conv{k}_{theirs}\.conv_block{j}\.conv\.", f"{ours}.blocks.{block}.convs.{j}.0."))
            rules.append((rf"conv{k}_{theirs}\.conv_block{j}\.bn\.", f"{ours}.blocks.{block}.convs.{j}.1."))
    rules += [
        (rf"final_{theirs}\.conv_block0\.conv\.", f"{ours}.head.0.0."),
        (rf"final_{theirs}\.conv_block0\.bn\.", f"{ours}.head.0.1."),
        (rf"final_{theirs}\.conv_block1\.0\.", f"{ours}.head.1."),
    ]
    return rules


def convert_authors_state_dict(state: Mapping[str, Tensor], rules: Sequence[tuple[str, str]]) -> dict[str, Tensor]:
    """Rename every key by the first rule whose pattern matches its start (``re.match``); ValueError naming the
    keys no rule matches. The order of entries is kept."""
    out: dict[str, Tensor] = {}
    unmatched = []
    for key, value in state.items():
        key = key[len("module."):] if key.startswith("module.") else key
        for pattern, replacement in rules:
            m = re.match(pattern, key)
            if m:
                out[replacement + key[m.end():]] = value
                break
        else:
            unmatched.append(key)
    if unmatched:
        raise ValueError(f"{len(unmatched)} keys of the authors' state dict have no counterpart: {unmatched[:5]}")
    return out
