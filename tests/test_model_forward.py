"""Forward-pass behaviour of the network (tiny/lite configs) and the config object."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from deepipc.config import LITE, PAPER, TINY, DeepIPCConfig, EfficientNetSpec, get_config
from deepipc.model import DeepIPC, RGBNormalization, count_parameters


pytestmark = pytest.mark.usefixtures("single_torch_thread")


def _inputs(cfg: DeepIPCConfig, batch: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.input_height, cfg.input_width
    rgb = torch.rand(batch, 3, h, w, generator=g) * 255
    pc = torch.randn(batch, 3, h, w, generator=g) * 6
    pc[:, 2] = pc[:, 2].abs() + 1
    return rgb, pc, torch.randn(batch, 2, 2, generator=g) * 5, torch.randn(batch, 2, generator=g) * 4


@pytest.fixture(scope="module")
def tiny() -> DeepIPC:
    torch.manual_seed(0)
    return DeepIPC(TINY).eval()


def test_tiny_forward_shapes_and_bev_consistency(tiny):
    rgb, pc, rp, ws = _inputs(TINY)
    with torch.no_grad():
        out = tiny(rgb, pc, rp, ws)
    assert out.seg_logits.shape == (2, 20, 64, 128)
    assert out.seg_class_map.shape == (2, 64, 128)
    assert torch.equal(out.seg_class_map, out.seg_logits.argmax(1))
    assert out.bev.shape == (2, 20, 64, 128)
    assert torch.equal(out.bev, tiny.bev_projection(out.seg_class_map, pc))
    assert out.waypoints.shape == (2, 3, 2)
    assert out.control_raw.shape == (2, 2) and bool((out.control_raw >= 0).all())


def test_waypoints_are_cumulative_offsets(tiny):
    rgb, pc, rp, ws = _inputs(TINY)
    with torch.no_grad():
        logits, f8 = tiny.segment(rgb)
        bev = tiny.bev_projection(logits.max(1).indices, pc)
        h = tiny.fusion(f8, tiny.bev_encoder(bev)[8])
        dec = tiny.waypoint_decoder
        wp = torch.zeros(2, 2)
        expected = []
        for _ in range(3):
            h = dec.gru(torch.cat([wp, rp.reshape(2, 4), ws.abs()], 1), h)
            wp = wp + dec.offset(h)
            expected.append(wp)
        out = tiny(rgb, pc, rp, ws)
    torch.testing.assert_close(out.waypoints, torch.stack(expected, 1))
    torch.testing.assert_close(out.control_raw, tiny.control_head(h))


def test_wheel_speed_sign_does_not_matter_but_route_points_do(tiny):
    rgb, pc, rp, ws = _inputs(TINY)
    with torch.no_grad():
        base = tiny(rgb, pc, rp, ws).waypoints
        flipped = tiny(rgb, pc, rp, -ws).waypoints
        moved = tiny(rgb, pc, rp + 3.0, ws).waypoints
    torch.testing.assert_close(base, flipped)  # the GRU sees |wheel speeds|
    assert not torch.allclose(base, moved)


def test_bev_carries_no_gradient_but_every_part_trains(tiny):
    model = DeepIPC(TINY).train()
    model.load_state_dict(tiny.state_dict())
    with torch.no_grad():
        model.control_head.fc2.bias.fill_(0.5)  # keep the final ReLU active
    rgb, pc, rp, ws = _inputs(TINY)
    out = model(rgb, pc, rp, ws)
    assert not out.bev.requires_grad
    (out.seg_logits.mean() + out.waypoints.sum() + out.control_raw.sum()).backward()
    for name, part in model.named_children():
        grads = [p.grad for p in part.parameters()]
        if grads:
            assert all(g is not None for g in grads), name
            assert sum(float(g.abs().sum()) for g in grads) > 0, name


def test_forward_rejects_wrong_shapes(tiny):
    rgb, pc, rp, ws = _inputs(TINY)
    with pytest.raises(ValueError, match="rgb must have shape"):
        tiny(rgb[:, :, :32], pc, rp, ws)
    with pytest.raises(ValueError, match="route_points"):
        tiny(rgb, pc, rp[:, :1], ws)
    with pytest.raises(ValueError, match="wheel_speeds"):
        tiny(rgb, pc, rp, ws[:1])


def test_rgb_normalizations():
    x = torch.tensor([0.0, 127.5, 255.0]).view(1, 3, 1, 1)
    imagenet = RGBNormalization("imagenet_rgb")(x).flatten()
    torch.testing.assert_close(imagenet, torch.tensor([(0 - 0.485) / 0.229, (0.5 - 0.456) / 0.224,
                                                       (1 - 0.406) / 0.225]))
    code = RGBNormalization("deepipc_code_bgr255")(x).flatten()
    torch.testing.assert_close(code, torch.tensor([(0 - 0.485) / 0.229, (127.5 - 0.456) / 0.224,
                                                   (255 - 0.406) / 0.225]))
    with pytest.raises(ValueError, match="rgb normalization 'bgr'"):
        RGBNormalization("bgr")


def test_rgb_normalizations_are_torchvisions_floats_exactly():
    # torchvision's ToTensor divides by 255, then Normalize subtracts the mean and divides by std: the authors'
    # float32 values bit for bit over every pixel value (the folded x * (1 / std) - mean / std was up to 2.4e-4
    # off at the 0..255 scale of the authors' BGR mode).
    x = torch.arange(256, dtype=torch.float32).view(1, 1, 1, 256).expand(2, 3, 1, 256)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    assert torch.equal(RGBNormalization("imagenet_rgb")(x), (x / 255.0 - mean) / std)
    assert torch.equal(RGBNormalization("deepipc_code_bgr255")(x), (x - mean) / std)
    assert torch.equal(x, torch.arange(256, dtype=torch.float32).view(1, 1, 1, 256).expand(2, 3, 1, 256))  # input kept
    assert dataclasses.replace(TINY, rgb_normalization="deepipc_code_bgr255").input_channel_order == "bgr"
    assert TINY.input_channel_order == "rgb"


def test_lite_preset_builds_and_runs():
    model = DeepIPC(LITE).eval()
    assert 6_000_000 < count_parameters(model) < 8_000_000
    assert LITE.rgb_encoder.torchvision_name == "efficientnet_b0"
    with torch.no_grad():
        out = model(*_inputs(LITE, batch=1))
    assert out.seg_logits.shape == (1, 20, 128, 256)
    assert out.bev.shape == (1, 20, 128, 256)


def test_config_round_trip_and_strictness():
    for cfg in (PAPER, LITE, TINY):
        assert DeepIPCConfig.from_dict(cfg.to_dict()) == cfg
    data = TINY.to_dict()
    with pytest.raises(ValueError, match="unknown \\['extra'\\]"):
        DeepIPCConfig.from_dict({**data, "extra": 1})
    del data["gru_hidden"]
    with pytest.raises(ValueError, match="missing \\['gru_hidden'\\]"):
        DeepIPCConfig.from_dict(data)
    assert TINY.differences(LITE)[0].startswith("name")
    with pytest.raises(ValueError, match="unknown config"):
        get_config("huge")


@pytest.mark.parametrize("change, message", [
    (dict(input_height=100), "multiple of 32"),
    (dict(bev_height=128), "same feature-map size"),
    (dict(crop_height=32), "smaller than the input"),
    (dict(rgb_normalization="bgr"), "rgb_normalization"),
    (dict(bev_lateral_range_m=float("nan")), "metres"),
    (dict(num_waypoints=0), "num_waypoints"),
])
def test_config_validation(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(TINY, **change)


def test_efficientnet_spec_validation():
    with pytest.raises(ValueError, match="stochastic_depth_prob"):
        EfficientNetSpec(1.0, 1.0, stochastic_depth_prob=1.5)
    with pytest.raises(ValueError, match="width_mult"):
        EfficientNetSpec(0.0, 1.0)
