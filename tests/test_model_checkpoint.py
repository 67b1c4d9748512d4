"""Checkpoint round trip, and every way a wrong file must fail with a clear message."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from deepipc.checkpoint import (
    CheckpointError,
    TrainingMetadata,
    load_checkpoint,
    read_checkpoint_file,
    save_checkpoint,
)
from deepipc.config import LITE, TINY
from deepipc.control import PolicyWeights
from deepipc.model import DeepIPC


pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def tiny() -> DeepIPC:
    torch.manual_seed(0)
    return DeepIPC(TINY).eval()


@pytest.fixture()
def saved(tmp_path, tiny):
    meta = TrainingMetadata(epoch=7, best_val_loss=0.42, loss_weights={"seg": 0.5, "wp": 2.0, "st": 1.0, "th": 0.5},
                            extra={"dataset": "sim-v1", "lr": 1e-4})
    return save_checkpoint(tmp_path / "ckpt.pt", tiny, meta)


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    pc = torch.randn(1, 3, 64, 128, generator=g) * 5
    return torch.rand(1, 3, 64, 128, generator=g) * 255, pc, torch.randn(1, 2, 2, generator=g), torch.rand(1, 2, generator=g)


def test_round_trip_keeps_weights_config_and_metadata(saved, tiny):
    ckpt = load_checkpoint(saved)
    assert ckpt.config == TINY
    assert ckpt.metadata.epoch == 7 and ckpt.metadata.extra == {"dataset": "sim-v1", "lr": 1e-4}
    assert not ckpt.model.training
    with torch.no_grad():
        a, b = tiny(*_inputs()), ckpt.model(*_inputs())
    assert torch.equal(a.waypoints, b.waypoints) and torch.equal(a.seg_logits, b.seg_logits)
    weights, origin = ckpt.metadata.resolved_policy_weights()
    assert origin == "checkpoint MGN loss_weights"
    assert weights == PolicyWeights.from_loss_weights(2.0, 1.0, 0.5)
    assert not list(saved.parent.glob("*.tmp"))  # atomic save left nothing behind


def test_stored_betas_take_precedence(tmp_path, tiny):
    betas = PolicyWeights(0.1, 0.9, 0.3, 0.7)
    path = save_checkpoint(tmp_path / "b.pt", tiny, TrainingMetadata(policy_weights=betas.to_dict()))
    weights, origin = load_checkpoint(path).metadata.resolved_policy_weights()
    assert (weights, origin) == (betas, "checkpoint policy_weights")


def test_expected_config_mismatch_names_the_fields(saved):
    with pytest.raises(CheckpointError, match=r"saved for config 'tiny', expected 'lite'.*input_height: 128 != 64"):
        load_checkpoint(saved, expected_config=LITE)
    load_checkpoint(saved, expected_config=TINY)  # the right one loads


def _rewrite(path, mutate):
    payload = torch.load(path, weights_only=True)
    mutate(payload)
    torch.save(payload, path)
    return path


def test_missing_key(saved):
    _rewrite(saved, lambda p: p["state_dict"].pop("fusion.conv.weight"))
    with pytest.raises(CheckpointError, match=r"1 missing keys \['fusion.conv.weight'\]"):
        load_checkpoint(saved)


def test_extra_key(saved):
    _rewrite(saved, lambda p: p["state_dict"].__setitem__("head.extra", torch.zeros(3)))
    with pytest.raises(CheckpointError, match=r"1 unexpected keys \['head.extra'\]"):
        load_checkpoint(saved)


def test_wrong_shape(saved):
    _rewrite(saved, lambda p: p["state_dict"].__setitem__("control_head.fc2.bias", torch.zeros(3)))
    with pytest.raises(CheckpointError, match=r"control_head.fc2.bias: checkpoint \(3,\) vs model \(2,\)"):
        load_checkpoint(saved)


def test_config_that_does_not_fit_the_weights(saved):
    lite_like = dataclasses.replace(TINY, gru_hidden=64)
    _rewrite(saved, lambda p: p.__setitem__("config", lite_like.to_dict()))
    with pytest.raises(CheckpointError, match="wrong shape.*waypoint_decoder.gru"):
        load_checkpoint(saved)


def test_invalid_config_and_metadata(saved, tmp_path):
    _rewrite(saved, lambda p: p["config"].__setitem__("input_height", 100))
    with pytest.raises(CheckpointError, match="invalid config.*multiple of 32"):
        load_checkpoint(saved)
    other = save_checkpoint(tmp_path / "m.pt", DeepIPC(TINY))
    _rewrite(other, lambda p: p["metadata"].__setitem__("loss_weights", {"wp": -1.0}))
    with pytest.raises(CheckpointError, match="invalid metadata"):
        load_checkpoint(other)


def test_nan_weights(saved):
    def poison(p):
        p["state_dict"]["fusion.linear.bias"][0] = float("nan")
    _rewrite(saved, poison)
    with pytest.raises(CheckpointError, match="NaN/inf weights in \\['fusion.linear.bias'\\]"):
        load_checkpoint(saved)


def test_not_a_checkpoint(tmp_path):
    plain = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(2)}, plain)
    with pytest.raises(CheckpointError, match="not a DeepIPC checkpoint"):
        load_checkpoint(plain)
    bare_state = tmp_path / "state.pt"
    torch.save(DeepIPC(TINY).state_dict(), bare_state)
    with pytest.raises(CheckpointError, match="not a DeepIPC checkpoint"):
        load_checkpoint(bare_state)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"this is not a torch file at all")
    with pytest.raises(CheckpointError, match="not a readable torch file"):
        load_checkpoint(junk)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")


def test_truncated_file(saved):
    data = saved.read_bytes()
    saved.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupted"):
        load_checkpoint(saved)


def test_future_format_version(saved):
    _rewrite(saved, lambda p: p.__setitem__("format_version", 99))
    with pytest.raises(CheckpointError, match="format_version 99"):
        read_checkpoint_file(saved)


def test_checkpoint_errors_are_value_errors():
    assert issubclass(CheckpointError, ValueError)
