"""``deepipc authors-parity`` (study.authors_parity): our paper-size AIM-MT and Huang et al. against the authors' code.

The authors' code is not part of this repository (and CI reaches no other), so the comparison itself runs only where
``DEEPIPC_AUTHORS_REPO`` names a checkout of github.com/oskarnatan/DeepIPC and torchvision is installed (the
``parity`` extra); the rest checks the tool's own parts and its refusals everywhere.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import types
from pathlib import Path

import pytest
import torch
from torch import nn

from study import authors_parity as ap

AUTHORS = os.environ.get("DEEPIPC_AUTHORS_REPO")


def test_differences_are_relative_to_the_outputs_scale_above_one():
    assert ap.Difference("m", "o", 9e-6, 0.5).within(1e-5)
    assert not ap.Difference("m", "o", 2e-5, 0.5).within(1e-5)
    assert ap.Difference("m", "o", 9e-4, 100.0).within(1e-5)
    assert not ap.Difference("m", "o", 2e-3, 100.0).within(1e-5)
    assert not ap.Difference("m", "o", float("nan"), 1.0).within(1e-5)


def test_no_download_builds_without_weights_whatever_pretrained_says():
    calls = []
    fake = types.SimpleNamespace(resnet34=lambda *a, **kw: calls.append(kw) or "net")
    models = ap._NoDownload(fake)
    assert models.resnet34(pretrained=True) == "net"
    assert models.resnet34(weights="IMAGENET1K_V1") == "net"
    assert calls == [{"weights": None}, {"weights": None}]


def test_settle_batchnorm_keeps_activations_of_order_one_and_eval_mode():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.BatchNorm2d(8), nn.ReLU(),
                        nn.Conv2d(8, 8, 3, padding=1), nn.BatchNorm2d(8))
    x = torch.rand(2, 3, 16, 16) * 255.0
    ap.settle_batchnorm(net, lambda: net(x), seed=0)
    assert not net.training
    bn = net[4]
    assert bn.momentum == 0.1 and bool((bn.running_var > 0).all())
    with torch.no_grad():
        y = net(x)
    assert 0.1 < float(y.abs().max()) < 20.0  # raw 0..255 through random kernels would be in the hundreds


def test_the_captured_outputs_are_the_modules_and_the_hook_is_removed():
    lin = nn.Linear(2, 2)
    with ap._captured(lin) as outs:
        y = lin(torch.ones(1, 2))
    lin(torch.ones(1, 2))
    assert len(outs) == 1 and torch.equal(outs[0], y.detach()) and not lin._forward_hooks


def test_refusals_name_what_is_wrong(tmp_path, capsys):
    assert ap.main(["--authors", str(tmp_path / "nowhere")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert ap.main(["--authors", str(tmp_path), "--models", "xr99"]) == 2
    assert "not of deepipc, aim-mt, huang" in capsys.readouterr().err
    if importlib.util.find_spec("torchvision") is not None:
        with pytest.raises(ap.ParityError, match="aim_mt/config.py: not found"):
            ap.authors_model(tmp_path, "aim-mt", 0)


def test_without_torchvision_the_tool_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    # torchvision made unimportable, as on a machine without the parity extra
    monkeypatch.setitem(sys.modules, "torchvision", None)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torchvision" else
                        importlib.machinery.PathFinder.find_spec(name))
    (tmp_path / "aim_mt").mkdir()
    assert ap.main(["--authors", str(tmp_path), "--models", "aim-mt"]) == 2
    assert "torchvision, which is not installed" in capsys.readouterr().err


def test_the_command_line_lists_it():
    from nodes.cli import build_parser

    args = build_parser("authors-parity").parse_args(["authors-parity", "--authors", "x", "--models", "huang"])
    assert (args.authors, args.models, args.tol) == ("x", "huang", ap.DEFAULT_TOL)


@pytest.mark.skipif(not AUTHORS, reason="DEEPIPC_AUTHORS_REPO does not name a checkout of the authors' repository")
def test_paper_configs_load_the_authors_state_dicts_strictly_and_match_their_outputs():
    if importlib.util.find_spec("torchvision") is None:
        pytest.skip("torchvision is not installed (pip install -e .[parity])")
    root = Path(AUTHORS)
    diffs = ap.compare_deepipc(root, seed=0) + ap.compare_aim_mt(root, seed=0) + ap.compare_huang(root, seed=0)
    assert {d.output for d in diffs} >= {"seg logits", "BEV map", "depth", "waypoints", "policy steering",
                                         "pid steering", "steering", "throttle"}
    bad = [d for d in diffs if not d.within(ap.DEFAULT_TOL)]
    assert not bad, bad


def test_the_authors_xr14_names_map_onto_our_deepipc():
    """Their xr14 parameter names (one of each kind) land on ours; an unknown one is refused by name."""
    from deepipc import config as dc
    from deepipc import model

    ours = model.DeepIPC(dc.PAPER).state_dict()
    theirs = ["RGB_encoder.features.0.0.weight", "RGB_encoder.features.8.1.running_var",
              "SC_encoder.features.0.0.weight", "SC_encoder.features.4.2.block.1.0.weight",
              "conv3_ss_f.conv_block0.conv.weight", "conv0_ss_f.conv_block1.bn.running_mean",
              "final_ss_f.conv_block0.bn.weight", "final_ss_f.conv_block1.0.bias", "necks_net.0.weight",
              "necks_net.3.bias", "gru.weight_hh", "pred_dwp.weight", "controller.0.bias", "controller.1.weight"]
    converted = model.convert_authors_state_dict({k: torch.zeros(1) for k in theirs})
    assert set(converted) <= set(ours), set(converted) - set(ours)
    assert converted.keys() >= {"seg_decoder.blocks.0.convs.0.0.weight", "seg_decoder.blocks.3.convs.1.1.running_mean",
                                "seg_decoder.head.1.bias", "fusion.linear.bias", "control_head.fc2.weight"}
    with pytest.raises(ValueError, match="unknown.weight"):
        model.convert_authors_state_dict({"unknown.weight": torch.zeros(1)})
