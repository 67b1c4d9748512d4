"""The two baselines of the paper's comparison (AIM-MT, Huang et al.): parameter counts, shapes, Algorithm 2, losses.

The paper's parameter counts (Table 2: AIM-MT 27,967,063, Huang et al. 74,953,258) are checked against the built
modules AND recomputed here from the layer formulas of the architecture description, so neither side can pass by
construction.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from deepipc import aim_mt, huang
from deepipc.model import count_parameters
from deepipc.resnet import RESNET18, RESNET34, RESNET50, ResNetFeatures

pytestmark = pytest.mark.usefixtures("single_torch_thread")


# --- parameter formulas, independent of the module code ------------------------------------------------------------

def conv(cin, cout, k, bias=True):
    return cin * cout * k * k + (cout if bias else 0)


def bn(c):
    return 2 * c


def linear(a, b):
    return a * b + b


def gru_cell(inp, hidden):
    return 3 * (inp * hidden + hidden * hidden + 2 * hidden)


def resnet(block, layers, in_channels=3):
    """torchvision ResNet without fc: 7x7 stem, stages of basic (3x3, 3x3) or bottleneck (1x1, 3x3, 1x1 x4)
    blocks, a 1x1 conv + BN shortcut where the shape changes. Convs have no bias."""
    total = conv(in_channels, 64, 7, bias=False) + bn(64)
    cin = 64
    for stage, blocks in enumerate(layers):
        planes = 64 * 2 ** stage
        cout = planes * (4 if block == "bottleneck" else 1)
        for b in range(blocks):
            if block == "basic":
                total += conv(cin, planes, 3, False) + bn(planes) + conv(planes, planes, 3, False) + bn(planes)
            else:
                total += (conv(cin, planes, 1, False) + bn(planes) + conv(planes, planes, 3, False) + bn(planes)
                          + conv(planes, cout, 1, False) + bn(cout))
            if b == 0 and (stage > 0 or cin != cout):
                total += conv(cin, cout, 1, False) + bn(cout)
            cin = cout
    return total


def unet(f, outputs):
    """Blocks (up(x) ++ skip) -> 2 x (3x3 conv + BN) at widths f3, f2, f1, f0; head 3x3 conv + BN at f0, 1x1 conv."""
    total, cin = 0, f[4]
    for skip in (f[3], f[2], f[1], f[0]):
        total += conv(cin + skip, skip, 3) + bn(skip) + conv(skip, skip, 3) + bn(skip)
        cin = skip
    return total + conv(f[0], f[0], 3) + bn(f[0]) + conv(f[0], outputs, 1)


def test_resnet_formula_matches_torchvision_published_sizes():
    # torchvision's resnet18/34/50 have 11,689,512 / 21,797,672 / 25,557,032 parameters, fc included.
    assert resnet("basic", (2, 2, 2, 2)) + linear(512, 1000) == 11_689_512
    assert resnet("basic", (3, 4, 6, 3)) + linear(512, 1000) == 21_797_672
    assert resnet("bottleneck", (3, 4, 6, 3)) + linear(2048, 1000) == 25_557_032
    for spec, block in ((RESNET18, "basic"), (RESNET34, "basic"), (RESNET50, "bottleneck")):
        assert count_parameters(ResNetFeatures(spec)) == resnet(block, spec.layers)


def test_aim_mt_paper_parameter_count():
    f = (64, 64, 128, 256, 512)
    expected = {
        "encoder": resnet("basic", (3, 4, 6, 3)),
        "seg_decoder": unet(f, 20),
        "depth_decoder": unet(f, 1),
        "neck": linear(512, 256) + linear(256, 128) + linear(128, 64),
        "gru": gru_cell(6, 64),
        "offset_head": linear(64, 2),
    }
    expected["total"] = sum(expected.values())
    assert expected["total"] == 27_967_063
    with torch.device("meta"):
        model = aim_mt.AIMMT(aim_mt.PAPER)
    assert aim_mt.parameter_breakdown(model) == expected


def test_huang_paper_parameter_count():
    f = (64, 256, 512, 1024, 2048)
    branch = linear(2048, 256) + linear(256, 64) + linear(64, 16) + linear(16, 2)
    expected = {
        "encoder": resnet("bottleneck", (3, 4, 6, 3), in_channels=4),
        "seg_decoder": unet(f, 20),
        "branches": 3 * branch,
    }
    expected["total"] = sum(expected.values())
    assert expected["total"] == 74_953_258
    with torch.device("meta"):
        model = huang.Huang(huang.PAPER)
    assert huang.parameter_breakdown(model) == expected
    stem = model.encoder.conv1
    assert (stem.in_channels, stem.out_channels, stem.kernel_size, stem.stride, stem.padding, stem.bias) == (
        4, 64, (7, 7), (2, 2), (3, 3), None)


def test_encoders_use_torchvision_names():
    with torch.device("meta"):
        sd = huang.Huang(huang.PAPER).encoder.state_dict()
    expected = {"conv1.weight": (64, 4, 7, 7), "bn1.running_var": (64,), "layer1.0.conv3.weight": (256, 64, 1, 1),
                "layer1.0.downsample.0.weight": (256, 64, 1, 1), "layer3.5.bn2.num_batches_tracked": (),
                "layer4.2.conv3.weight": (2048, 512, 1, 1)}
    for key, shape in expected.items():
        assert tuple(sd[key].shape) == shape, key
    assert "layer3.6.conv1.weight" not in sd and not any(k.startswith(("fc.", "avgpool")) for k in sd)


def test_lite_presets_are_smaller():
    with torch.device("meta"):
        assert count_parameters(aim_mt.AIMMT(aim_mt.LITE)) < 27_967_063
        assert count_parameters(huang.Huang(huang.LITE)) < 74_953_258 / 4


# --- forward shapes ------------------------------------------------------------------------------------------------

def test_aim_mt_tiny_forward_shapes():
    torch.manual_seed(0)
    c = aim_mt.TINY
    model = aim_mt.AIMMT(c).eval()
    rgb = torch.rand(2, 3, c.input_height, c.input_width) * 255
    with torch.no_grad():
        out = model(rgb, torch.tensor([[[1.0, 10.0], [2.0, 20.0]], [[-3.0, 9.0], [-6.0, 18.0]]]))
    assert tuple(out.seg_logits.shape) == (2, 20, 64, 128)
    assert tuple(out.depth.shape) == (2, 1, 64, 128) and float(out.depth.min()) >= 0.0
    # tiny and lite predict the data set's 3 waypoints (+1..+3 s); paper the authors' 4
    assert tuple(out.waypoints.shape) == (2, 3, 2) and aim_mt.PAPER.num_waypoints == 4
    assert torch.all(torch.isfinite(out.waypoints))
    with pytest.raises(ValueError, match="rgb must have shape"):
        model(rgb[:, :, :32], torch.zeros(2, 2, 2))


def test_huang_tiny_forward_shapes_and_branch_selection():
    torch.manual_seed(0)
    c = huang.TINY
    model = huang.Huang(c).eval()
    rgb = torch.rand(3, 3, c.input_height, c.input_width) * 255
    depth = torch.rand(3, 1, c.input_height, c.input_width) * 30
    depth[0, 0, 0, :3] = torch.tensor([float("nan"), float("inf"), float("-inf")])
    with torch.no_grad():
        out = model(rgb, depth, torch.tensor([0, 1, 2]))
        pooled = model.encoder(model.fuse_inputs(rgb, depth))[4].mean(dim=(2, 3))
        alone = torch.stack([model.control.branches[k](pooled[k:k + 1])[0] for k in range(3)])
        other = model(rgb, depth, torch.tensor([2, 2, 2]))
    assert tuple(out.seg_logits.shape) == (3, 20, 64, 128)
    assert tuple(out.control_raw.shape) == (3, 2)
    assert tuple(out.steering.shape) == (3,) and tuple(out.throttle.shape) == (3,)
    assert torch.all(torch.isfinite(out.control_raw))
    torch.testing.assert_close(out.control_raw, alone)  # each sample through its own command's branch
    torch.testing.assert_close(other.control_raw[2], out.control_raw[2])
    assert not torch.allclose(other.control_raw[0], out.control_raw[0])
    st, th = out.clipped_controls()
    assert float(st.abs().max()) <= 1.0 and float(th.min()) >= 0.0


def test_huang_gradient_reaches_only_the_selected_branch():
    torch.manual_seed(0)
    c = huang.TINY
    model = huang.Huang(c).train()
    rgb = torch.rand(2, 3, c.input_height, c.input_width) * 255
    out = model(rgb, torch.rand(2, 1, c.input_height, c.input_width) * 30, torch.tensor([1, 1]))
    (out.steering.sum() + out.throttle.sum()).backward()
    grads = [sum(float(p.grad.abs().sum()) if p.grad is not None else 0.0 for p in b.parameters())
             for b in model.control.branches]
    assert grads[1] > 0 and grads[0] == 0 and grads[2] == 0


# --- Algorithm 2 ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("rp1x, rp2x, command", [
    (0.0, 0.0, 0),
    (-4.0, 0.0, 1), (-3.999, 0.0, 0), (-4.001, 0.0, 1),
    (4.0, 0.0, 2), (3.999, 0.0, 0), (4.001, 0.0, 2),
    (0.0, -8.0, 1), (0.0, -7.999, 0), (0.0, -8.001, 1),
    (0.0, 8.0, 2), (0.0, 7.999, 0), (0.0, 8.001, 2),
    (3.999, 7.999, 0), (-3.999, -7.999, 0), (3.999, -7.999, 0),
    (4.0, -8.0, 1),  # both rules fire: the paper tests left first (the authors' loader: right)
    (-4.0, 8.0, 1),
    (5.0, 9.0, 2), (-5.0, -9.0, 1),
])
def test_algorithm_2_thresholds(rp1x, rp2x, command):
    rp = torch.tensor([[[rp1x, 12.0], [rp2x, 24.0]]])
    assert huang.commands_from_route_points(rp).tolist() == [command]


def test_algorithm_2_batch_and_index_mapping():
    rp = np.array([[[0, 12], [0, 24]], [[-6, 10], [-12, 20]], [[6, 10], [12, 20]]], dtype=np.float32)
    cmd = huang.commands_from_route_points(torch.from_numpy(rp))
    assert cmd.dtype == torch.int64 and cmd.tolist() == [0, 1, 2]
    with pytest.raises(ValueError):
        huang.commands_from_route_points(torch.zeros(2, 3, 2))


# --- losses on hand-made examples ----------------------------------------------------------------------------------

def test_aim_mt_losses_by_hand():
    seg_logits = torch.tensor([[[[0.0, 2.0]], [[-1.0, 0.0]]]])  # (1, 2, 1, 2)
    seg_target = torch.tensor([[[1, 0]]])  # pixel 0 class 1, pixel 1 class 0
    depth = torch.tensor([[[[0.5, 0.25, 0.1]]]])  # (1, 1, 1, 3) in depth / 39.99999 units
    depth_target_m = torch.tensor([[[[float("nan"), float("inf"), 4.0]]]])  # -> 0, 1, 4 / 39.99999
    wp = torch.tensor([[[1.0, 2.0], [0.0, -1.0]]])
    out = aim_mt.AIMMTOutput(seg_logits, depth, wp)
    losses = aim_mt.aim_mt_losses(out, aim_mt.AIMMTTargets(seg_target, depth_target_m, torch.zeros(1, 2, 2)))

    def bce(z, y):
        p = 1 / (1 + math.exp(-z))
        return -(y * math.log(p) + (1 - y) * math.log(1 - p))

    # channel 0 (class 0): pixel 0 target 0, pixel 1 target 1; channel 1: pixel 0 target 1, pixel 1 target 0
    seg = (bce(0.0, 0) + bce(2.0, 1) + bce(-1.0, 1) + bce(0.0, 0)) / 4
    dep = (0.5 + 0.75 + abs(0.1 - 4.0 / 39.99999)) / 3
    wpl = (1 + 2 + 0 + 1) / 4
    assert float(losses["seg"]) == pytest.approx(seg, rel=1e-6)
    assert float(losses["depth"]) == pytest.approx(dep, rel=1e-6)
    assert float(losses["wp"]) == pytest.approx(wpl, rel=1e-6)
    assert float(losses["total"]) == pytest.approx(seg + dep + wpl, rel=1e-6)


def test_huang_losses_by_hand():
    seg_logits = torch.zeros(2, 20, 2, 2)  # sigmoid 0.5 everywhere: BCE = ln 2 for every target
    control_raw = torch.tensor([[0.75, 0.5], [0.25, 0.2]])  # steering 0.5, -0.5; throttle 0.5, 0.2
    out = huang.HuangOutput(seg_logits, control_raw, torch.tensor([0, 1]))
    targets = huang.HuangTargets(torch.zeros(2, 2, 2, dtype=torch.int64), torch.tensor([0.0, -0.5]),
                                 torch.tensor([0.5, 0.0]))
    losses = huang.huang_losses(out, targets)
    assert float(losses["seg"]) == pytest.approx(math.log(2), rel=1e-6)
    assert float(losses["st"]) == pytest.approx(0.125, rel=1e-6)  # (0.5^2 + 0) / 2
    assert float(losses["th"]) == pytest.approx(0.02, rel=1e-6)  # (0 + 0.2^2) / 2
    assert float(losses["total"]) == pytest.approx(2 * math.log(2) + 10 * 0.125 + 0.02, rel=1e-6)


# --- AIM-MT's PID-only control -------------------------------------------------------------------------------------

def test_aim_mt_controller_first_step_and_stop():
    ctrl = aim_mt.AIMMTController()
    d = ctrl.step([[0.0, 1.0], [0.0, 2.0], [0.0, 3.0], [0.0, 4.0]], [0.0, 0.0])
    # straight ahead: heading 90 deg, no lateral error; desired speed 1.75 * 1 m/s, speed 0:
    # 1.5 * 1.75 + 0.25 * 1.75 / 15 + 0.5 * 1.75 = 3.53 -> clipped to 1
    assert (d.steering, d.throttle, d.stopped) == (0.0, 1.0, False)
    assert d.desired_speed_mps == pytest.approx(1.75)

    ctrl.reset()
    left = ctrl.step([[-1.0, 1.0], [-1.0, 2.0], [0, 0], [0, 0]], [0.0, 0.0])
    # aim (-1, 1.5): heading 123.69 deg -> error 2.527; PID 0.5 e + 0.25 e / 15 + 0.15 e = 1.68 -> 1 (left)
    assert left.steering == 1.0 and left.heading_deg == pytest.approx(math.degrees(math.atan2(1.5, -1.0)))

    ctrl.reset()
    # waypoints 0.04 m apart at 1 m/s measured: negative speed error -> throttle 0 < 0.1 -> stop, steering zeroed
    stop = ctrl.step([[0.2, 0.02], [0.2, 0.06], [0, 0], [0, 0]], [1.0 / 0.15, 1.0 / 0.15])
    assert stop.stopped and (stop.steering, stop.throttle) == (0.0, 0.0) and stop.pid_steering != 0.0


# --- the authors' parameter names ----------------------------------------------------------------------------------

def test_authors_names_convert_to_ours_one_to_one():
    """The authors' names as their model.py defines them (listed by hand for the tiny configs' layout) map onto
    every one of our keys."""
    model = aim_mt.AIMMT(aim_mt.TINY)
    ours = model.state_dict()
    theirs = {}
    for key, value in ours.items():
        prefix, rest = key.split(".", 1)
        if prefix == "encoder":
            theirs[f"RGB_encoder.{rest}"] = value
        elif prefix in ("seg_decoder", "depth_decoder"):
            tag = "ss_f" if prefix == "seg_decoder" else "dep_f"
            parts = rest.split(".")
            if parts[0] == "blocks":
                name = f"conv{3 - int(parts[1])}_{tag}.conv_block{parts[3]}.{'conv' if parts[4] == '0' else 'bn'}"
                theirs[f"{name}.{parts[5]}"] = value
            elif parts[1] == "0":
                theirs[f"final_{tag}.conv_block0.{'conv' if parts[2] == '0' else 'bn'}.{parts[3]}"] = value
            else:
                theirs[f"final_{tag}.conv_block1.0.{parts[2]}"] = value
        elif prefix == "neck":
            theirs[f"necks_net.{int(rest.split('.')[1]) + 2}.{rest.split('.')[2]}"] = value
        else:
            theirs[{"waypoint_decoder.gru": "gru", "waypoint_decoder.offset": "pred_dwp"}[
                key.rsplit(".", 1)[0]] + "." + key.rsplit(".", 1)[1]] = value
    assert "conv3_ss_f.conv_block0.conv.weight" in theirs and "necks_net.4.bias" in theirs
    converted = aim_mt.convert_authors_state_dict(theirs)
    assert list(converted) == list(ours)
    model.load_state_dict(converted, strict=True)
    with pytest.raises(ValueError, match="no counterpart"):
        aim_mt.convert_authors_state_dict({"unknown.weight": torch.zeros(1)})
