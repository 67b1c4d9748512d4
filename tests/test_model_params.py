"""The paper configuration: parameter counts, stage shapes, torchvision-compatible EfficientNet names."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from deepipc.config import EFFICIENTNET_B1, EFFICIENTNET_B3, PAPER, TINY
from deepipc.efficientnet import EfficientNetFeatures, MBConv, load_torchvision_efficientnet, stage_channels
from deepipc.model import DeepIPC, count_parameters, parameter_breakdown


pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def paper_model() -> DeepIPC:
    torch.manual_seed(0)
    return DeepIPC(PAPER).eval()


def test_paper_parameter_count_matches_the_paper(paper_model):
    assert count_parameters(paper_model) == 20_983_128


def test_paper_parameter_count_per_part(paper_model):
    assert parameter_breakdown(paper_model) == {
        "rgb_encoder": 10_696_232,
        "seg_decoder": 2_396_908,
        "bev_encoder": 6_518_080,
        "fusion": 1_171_048,
        "gru": 168_432,
        "offset_head": 466,
        "control_mlp": 31_962,
        "total": 20_983_128,
    }


def test_paper_stage_shapes(paper_model):
    """One batch-1 forward at the paper's 256x512, with hooks on every stage."""
    m = paper_model
    shapes: dict[str, tuple] = {}

    def keep(name):
        def hook(_module, _inputs, output):
            shapes[name] = tuple(output.shape[1:])
        return hook

    handles = [stage.register_forward_hook(keep(f"rgb.f{i}")) for i, stage in enumerate(m.rgb_encoder.features)]
    handles += [stage.register_forward_hook(keep(f"bev.f{i}")) for i, stage in enumerate(m.bev_encoder.features)]
    handles += [b.register_forward_hook(keep(f"dec.{i}")) for i, b in enumerate(m.seg_decoder.blocks)]
    handles += [m.fusion.conv.register_forward_hook(keep("fusion.conv")),
                m.fusion.register_forward_hook(keep("fusion")),
                m.control_head.register_forward_hook(keep("mlp"))]
    pc = torch.zeros(1, 3, 256, 512)
    pc[:, 2] = 5.0
    try:
        with torch.no_grad():
            out = m(torch.rand(1, 3, 256, 512) * 255, pc, torch.zeros(1, 2, 2), torch.zeros(1, 2))
    finally:
        for h in handles:
            h.remove()
    assert [shapes[f"rgb.f{i}"] for i in range(9)] == [
        (40, 128, 256), (24, 128, 256), (32, 64, 128), (48, 32, 64), (96, 16, 32), (136, 16, 32),
        (232, 8, 16), (384, 8, 16), (1536, 8, 16)]
    assert [shapes[f"dec.{i}"] for i in range(4)] == [(136, 16, 32), (48, 32, 64), (32, 64, 128), (40, 128, 256)]
    assert shapes["bev.f0"] == (32, 128, 256)
    assert shapes["bev.f8"] == (1280, 8, 16)
    assert shapes["fusion.conv"] == (384, 8, 16)
    assert shapes["fusion"] == (232,)
    assert shapes["mlp"] == (2,)
    assert tuple(out.seg_logits.shape) == (1, 20, 256, 512)
    assert tuple(out.bev.shape) == (1, 20, 256, 512)
    assert tuple(out.waypoints.shape) == (1, 3, 2)


def test_paper_bev_encoder_stem_takes_20_channels(paper_model):
    stem = paper_model.bev_encoder.features[0][0]
    assert (stem.in_channels, stem.out_channels, stem.kernel_size, stem.stride, stem.padding, stem.bias) == (
        20, 32, (3, 3), (2, 2), (1, 1), None)


# Names and shapes of torchvision's efficientnet_b3 state dict (features part).
TORCHVISION_B3_KEYS = {
    "features.0.0.weight": (40, 3, 3, 3),
    "features.0.1.weight": (40,),
    "features.0.1.running_var": (40,),
    "features.0.1.num_batches_tracked": (),
    "features.1.0.block.0.0.weight": (40, 1, 3, 3),
    "features.1.0.block.1.fc1.weight": (10, 40, 1, 1),
    "features.1.0.block.1.fc1.bias": (10,),
    "features.1.0.block.1.fc2.weight": (40, 10, 1, 1),
    "features.1.0.block.2.0.weight": (24, 40, 1, 1),
    "features.1.1.block.0.0.weight": (24, 1, 3, 3),
    "features.2.0.block.0.0.weight": (144, 24, 1, 1),
    "features.2.0.block.1.0.weight": (144, 1, 3, 3),
    "features.2.0.block.2.fc1.weight": (6, 144, 1, 1),
    "features.2.0.block.3.0.weight": (32, 144, 1, 1),
    "features.3.0.block.1.0.weight": (192, 1, 5, 5),
    "features.6.5.block.3.1.running_mean": (232,),
    "features.7.0.block.0.0.weight": (1392, 232, 1, 1),
    "features.7.1.block.3.0.weight": (384, 2304, 1, 1),
    "features.8.0.weight": (1536, 384, 1, 1),
    "features.8.1.bias": (1536,),
}


def test_rgb_encoder_state_dict_uses_torchvision_names(paper_model):
    sd = paper_model.rgb_encoder.state_dict()
    for key, shape in TORCHVISION_B3_KEYS.items():
        assert key in sd, key
        assert tuple(sd[key].shape) == shape, key
    # Stage depths of B3 (2, 3, 3, 5, 5, 6, 2): the last block of each stage exists, the next does not.
    for stage, blocks in zip(range(1, 8), (2, 3, 3, 5, 5, 6, 2)):
        assert f"features.{stage}.{blocks - 1}.block.0.0.weight" in sd
        assert f"features.{stage}.{blocks}.block.0.0.weight" not in sd
    assert not any(k.startswith("features.9") or k.startswith("classifier") for k in sd)
    assert len(sd) == len(EfficientNetFeatures(EFFICIENTNET_B3).state_dict())


def test_stage_channels_of_b1_and_b3():
    assert stage_channels(EFFICIENTNET_B3) == (40, 24, 32, 48, 96, 136, 232, 384, 1536)
    assert stage_channels(EFFICIENTNET_B1) == (32, 16, 24, 40, 80, 112, 192, 320, 1280)


def test_stochastic_depth_probabilities_follow_torchvision():
    enc = EfficientNetFeatures(EFFICIENTNET_B3)
    blocks = [m for m in enc.modules() if isinstance(m, MBConv)]
    assert len(blocks) == 26
    probs = [b.stochastic_depth.p for b in blocks]
    assert probs == pytest.approx([0.2 * i / 26 for i in range(26)])


def test_stochastic_depth_only_in_training():
    torch.manual_seed(0)
    enc = EfficientNetFeatures(EFFICIENTNET_B1)
    block = enc.features[7][1]  # a residual block with p > 0
    assert block.use_res_connect and block.stochastic_depth.p > 0
    x = torch.randn(64, block.out_channels, 4, 4)
    block.eval()
    with torch.no_grad():
        a, b = block(x), block(x)
    assert torch.equal(a, b)
    block.train()
    block.stochastic_depth.p = 0.5
    with torch.no_grad():
        out = block(x)
    dropped = [(out[i] - x[i]).abs().max() == 0 for i in range(64)]
    assert 5 < sum(dropped) < 59  # about half the samples keep only the identity path


def test_torchvision_loader_round_trip_and_mismatch(tmp_path):
    torch.manual_seed(1)
    src = EfficientNetFeatures(EFFICIENTNET_B1)
    state = {f"module.{k}": v for k, v in src.state_dict().items()}
    state["classifier.1.weight"] = torch.zeros(1000, 1280)
    state["classifier.1.bias"] = torch.zeros(1000)
    path = tmp_path / "efficientnet_b1.pth"
    torch.save(state, path)

    dst = EfficientNetFeatures(EFFICIENTNET_B1)
    assert load_torchvision_efficientnet(dst, path) == []
    for k, v in src.state_dict().items():
        assert torch.equal(dst.state_dict()[k], v), k

    bev = EfficientNetFeatures(EFFICIENTNET_B1, in_channels=20)  # the stem is skipped, the rest loads
    skipped = load_torchvision_efficientnet(bev, path)
    assert skipped == ["features.0.0.weight"]
    assert torch.equal(bev.state_dict()["features.8.0.weight"], src.state_dict()["features.8.0.weight"])

    lite_like = DeepIPC(dataclasses.replace(TINY, rgb_encoder=EFFICIENTNET_B1))
    lite_like.load_imagenet_rgb_encoder(path)
    assert torch.equal(lite_like.rgb_encoder.state_dict()["features.0.0.weight"], src.state_dict()["features.0.0.weight"])

    with pytest.raises(ValueError, match="efficientnet_b3.*shape mismatches"):
        load_torchvision_efficientnet(EfficientNetFeatures(EFFICIENTNET_B3), path)
    with pytest.raises(ValueError, match="not found"):
        load_torchvision_efficientnet(dst, tmp_path / "missing.pth")
