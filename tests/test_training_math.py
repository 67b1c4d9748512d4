"""Losses (BCE + Dice, L1) and MGN, whose weights must really adapt."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from deepipc.config import TINY
from deepipc.losses import DrivingTargets, bce_dice_loss, l1_loss, one_hot_target, task_losses
from deepipc.mgn import MGN
from deepipc.model import DeepIPC


pytestmark = pytest.mark.usefixtures("single_torch_thread")


def test_bce_dice_hand_computed():
    logits = torch.zeros(1, 2, 2, 2)  # p = 0.5 everywhere
    target = torch.tensor([[[0, 1], [1, 1]]])
    # BCE = ln 2; Dice = 2 * sum(0.5 * y) / (sum 0.5 + sum y) = 2 * 2 / (4 + 4) = 0.5
    assert float(bce_dice_loss(logits, target)) == pytest.approx(math.log(2) + 0.5, abs=1e-6)


def test_bce_dice_near_zero_for_a_confident_correct_prediction_and_accepts_one_hot():
    target = torch.randint(0, 20, (2, 8, 8))
    one_hot = one_hot_target(target, 20)
    logits = (one_hot * 2 - 1) * 30.0
    assert float(bce_dice_loss(logits, target)) < 1e-6
    assert float(bce_dice_loss(logits, one_hot)) == pytest.approx(float(bce_dice_loss(logits, target)))
    assert float(bce_dice_loss(-logits, target)) > 10


def test_loss_inputs_are_checked():
    with pytest.raises(ValueError, match="classes must be in"):
        bce_dice_loss(torch.zeros(1, 20, 2, 2), torch.full((1, 2, 2), 20))
    with pytest.raises(ValueError, match="does not match"):
        bce_dice_loss(torch.zeros(1, 20, 2, 2), torch.zeros(1, 3, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="shapes differ"):
        l1_loss(torch.zeros(2, 3, 2), torch.zeros(2, 2, 2))


def test_l1_is_a_mean_over_the_six_waypoint_coordinates():
    pred = torch.zeros(1, 3, 2)
    target = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [0.0, 3.0]]])
    assert float(l1_loss(pred, target)) == pytest.approx(6.0 / 6)


def test_task_losses_on_the_model_output():
    torch.manual_seed(0)
    model = DeepIPC(TINY)
    b, h, w = 2, TINY.input_height, TINY.input_width
    pc = torch.zeros(b, 3, h, w)
    pc[:, 2] = 5.0
    out = model(torch.rand(b, 3, h, w) * 255, pc, torch.randn(b, 2, 2), torch.randn(b, 2))
    targets = DrivingTargets(seg=torch.randint(0, 20, (b, h, w)), waypoints=torch.zeros(b, 3, 2),
                             steering=torch.tensor([-1.0, 1.0]), throttle=torch.tensor([0.0, 1.0]))
    losses = task_losses(out, targets)
    assert set(losses) == {"seg", "wp", "st", "th"}
    # steering is compared in [-1, 1] units: 2 * out0 - 1
    expected_st = ((2 * out.control_raw[:, 0] - 1) - targets.steering).abs().mean()
    assert float(losses["st"].detach()) == pytest.approx(float(expected_st.detach()))
    assert float(losses["wp"].detach()) == pytest.approx(float(out.waypoints.detach().abs().mean()))
    sum(losses.values()).backward()
    # The driving losses reach the RGB encoder through the fusion block; the BEV map has no gradient path.
    assert model.rgb_encoder.features[0][0].weight.grad.abs().sum() > 0
    assert model.bev_encoder.features[0][0].weight.grad.abs().sum() > 0


def test_mgn_update_raises_the_weight_of_the_slower_task():
    """Two tasks with equal gradient norms; task 'slow' kept 90 % of its initial loss, 'fast' 30 %."""
    shared = nn.Parameter(torch.ones(4))
    mgn = MGN(tasks=("fast", "slow"), alpha=1.5, lr=0.05)
    mgn.set_initial_losses({"fast": 1.0, "slow": 1.0})
    for _ in range(20):
        m = (shared ** 2).mean()  # 1 at the shared point, gradient 0.5 per element
        losses = {"fast": 0.3 * m, "slow": 0.9 * (1 + (m - 1) / 3)}
        # values 0.3 and 0.9; gradients 0.15 and 0.15 per element: equal norms, but 'slow' is behind.
        step = mgn.update(losses, {"fast": shared, "slow": shared})
    assert step.grad_norms["fast"] == pytest.approx(step.grad_norms["slow"])
    assert step.inverse_rates["slow"] > 1 > step.inverse_rates["fast"]
    w = mgn.loss_weights
    assert w["slow"] > 1.3 and w["fast"] < 0.7
    assert sum(w.values()) == pytest.approx(2.0)


def test_mgn_update_reaches_the_weights_only_with_no_second_order_term():
    """d L_gn / d w_i = sign(G_i - T_i) * g_i with T constant; the network's parameters get no gradient at all
    (the authors' ``create_graph=True`` norms would give them second-order terms instead)."""
    shared = nn.Parameter(torch.tensor([1.0, 2.0]))
    mgn = MGN(tasks=("a", "b"), alpha=1.0, lr=0.1)
    mgn.set_initial_losses({"a": 1.0, "b": 1.0})
    # L_a = 3 x0^2 (g_a = 6), L_b = x1^2 / 4 (g_b = 1); ratios 3 and 1 -> r = 1.5, 0.5; mean G 3.5 -> T = 5.25, 1.75
    losses = {"a": 3 * shared[0] ** 2, "b": shared[1] ** 2 / 4}
    seen = []
    mgn.weights.register_hook(lambda grad: seen.append(grad.clone()))
    step = mgn.update(losses, {"a": shared, "b": shared})
    assert step.grad_norms == pytest.approx({"a": 6.0, "b": 1.0})
    assert step.targets == pytest.approx({"a": 5.25, "b": 1.75})
    assert shared.grad is None
    (grad,) = seen
    assert grad.tolist() == pytest.approx([6.0, -1.0])  # G_a = 6 > 5.25: +g_a; G_b = 1 < 1.75: -g_b
    assert step.weights["b"] > 1.0 > step.weights["a"]


def test_mgn_weights_move_toward_the_slower_training_task_in_real_training():
    """Four regression tasks share a layer; task 'th' has a badly scaled head so it learns slowest."""
    torch.manual_seed(0)
    x = torch.randn(256, 8)
    targets = {t: x @ torch.randn(8, 1) for t in ("seg", "wp", "st", "th")}
    shared = nn.Linear(8, 16)
    heads = nn.ModuleDict({t: nn.Linear(16, 1) for t in targets})
    scale = {"seg": 1.0, "wp": 1.0, "st": 1.0, "th": 0.05}  # 'th' sees a 20x smaller gradient
    opt = torch.optim.SGD(list(shared.parameters()) + list(heads.parameters()), lr=0.02)
    mgn = MGN(alpha=1.5, lr=0.01)
    for _ in range(150):
        feats = shared(x)
        losses = {t: ((heads[t](feats) * scale[t] - targets[t]) ** 2).mean() for t in targets}
        mgn.update(losses, {t: shared.weight for t in targets})
        opt.zero_grad()
        mgn.weighted_loss(losses).backward()
        opt.step()
    w = mgn.loss_weights
    assert sum(w.values()) == pytest.approx(4.0)
    assert w["th"] == max(w.values())
    assert w["th"] > 1.2
    assert all(w[t] < 1.0 for t in ("seg", "wp", "st"))


def test_mgn_on_the_model_uses_its_shared_layers_and_moves_the_weights():
    torch.manual_seed(0)
    model = DeepIPC(TINY)
    with torch.no_grad():  # keep the control head's final ReLU active, so steering/throttle have a gradient
        model.control_head.fc2.bias.fill_(0.5)
    b, h, w = 2, TINY.input_height, TINY.input_width
    pc = torch.zeros(b, 3, h, w)
    pc[:, 2] = 5.0
    out = model(torch.rand(b, 3, h, w) * 255, pc, torch.randn(b, 2, 2), torch.randn(b, 2))
    targets = DrivingTargets(torch.randint(0, 20, (b, h, w)), torch.randn(b, 3, 2), torch.zeros(b), torch.ones(b))
    losses = task_losses(out, targets)
    mgn = MGN(lr=0.01)
    initial = {t: float(v.detach()) for t, v in losses.items()}
    mgn.set_initial_losses({**initial, "seg": 2 * initial["seg"]})
    step = mgn.update(losses, model.mgn_shared_parameters())
    assert all(v > 0 for v in step.grad_norms.values())
    assert step.weights != {"seg": 1.0, "wp": 1.0, "st": 1.0, "th": 1.0}
    # Each weight moved by one Adam step toward its target norm (up where w_i * g_i < T_i), then all were
    # renormalised: every "below target" task ends above every "above target" task.
    below = [t for t in step.weights if step.grad_norms[t] < step.targets[t]]
    above = [t for t in step.weights if step.grad_norms[t] > step.targets[t]]
    assert below and above
    assert min(step.weights[t] for t in below) > max(step.weights[t] for t in above)
    assert step.inverse_rates["seg"] < 1  # seg halved its loss: it is ahead, its target is the lowest
    assert sum(step.weights.values()) == pytest.approx(4.0)
    mgn.weighted_loss(losses).backward()  # the graph is still alive for the model's own backward
    betas = mgn.policy_weights()
    assert betas.pid_steering == pytest.approx(step.weights["wp"] / (step.weights["wp"] + step.weights["st"]))


def test_mgn_state_round_trip_and_errors():
    mgn = MGN(lr=0.1)
    p = nn.Parameter(torch.ones(3))
    losses = {t: (p * (i + 1)).sum() for i, t in enumerate(("seg", "wp", "st", "th"))}
    mgn.set_initial_losses({"seg": 1.0, "wp": 1.0, "st": 1.0, "th": 1.0})
    mgn.update(losses, {t: p for t in losses})
    clone = MGN(lr=0.1)
    clone.load_state_dict(mgn.state_dict())
    assert clone.loss_weights == mgn.loss_weights
    with pytest.raises(ValueError, match="missing losses"):
        mgn.update({"seg": losses["seg"]}, {t: p for t in losses})
    with pytest.raises(ValueError, match="does not depend"):
        mgn.update(losses, {**{t: p for t in losses}, "th": nn.Parameter(torch.ones(1))})
    with pytest.raises(ValueError, match="tasks"):
        MGN(tasks=("a", "b")).load_state_dict(mgn.state_dict())
