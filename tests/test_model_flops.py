"""FLOP counting used by the benchmark."""

from __future__ import annotations

import pytest
import torch

from deepipc.config import PAPER, TINY
from deepipc.flops import count_flops
from deepipc.model import DeepIPC


pytestmark = pytest.mark.usefixtures("single_torch_thread")


def test_flops_hand_computed_for_the_driving_head():
    f = count_flops(DeepIPC(TINY))
    c = TINY
    # fusion: 1x1 conv (rgb 320 + bev 320 channels -> 80) on 2x4 cells, then Linear(80, 48)
    rgb_c = DeepIPC(TINY).rgb_encoder.stage_channels[8]
    bev_c = DeepIPC(TINY).bev_encoder.stage_channels[8]
    cells = (c.input_height // 32) * (c.input_width // 32)
    assert f["fusion"] == 2 * (rgb_c + bev_c) * c.fusion_channels * cells + 2 * c.fusion_channels * c.gru_hidden
    # GRU: 3 steps of 3 gates x hidden x (8 + hidden) MACs, plus the 3 offset heads (hidden -> 2)
    h = c.gru_hidden
    assert f["waypoint_decoder"] == 3 * (2 * 3 * h * (8 + h) + 2 * h * 2)
    assert f["control_head"] == 2 * (h * c.mlp_hidden + c.mlp_hidden * 2)
    assert f["total"] == sum(v for k, v in f.items() if k != "total")


def test_paper_model_is_about_18_gflop_per_frame():
    torch.manual_seed(0)
    f = count_flops(DeepIPC(PAPER))
    assert f["total"] / 1e9 == pytest.approx(18.0, abs=0.3)
    # the 3x3 conv 40 -> 40 at 256x512 in the segmentation head alone
    assert f["seg_decoder"] > 2 * 40 * 40 * 9 * 256 * 512
