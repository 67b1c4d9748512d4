"""Checkpoints: weights + the config that shapes them + training metadata, in one torch file.

Format (a dict, loadable with ``torch.load(weights_only=True)``, so opening a checkpoint never runs pickled code):

    {"format": "deepipc-checkpoint", "format_version": 1, "model": "deepipc" | "aim-mt" | "huang",
     "config": <the model's config>.to_dict(), "state_dict": {...}, "metadata": TrainingMetadata.to_dict()}

``model`` names the registry entry (:mod:`deepipc.models`) that builds the network, so a checkpoint alone says what
it is. Checkpoints written before there was a registry have no ``model`` entry; they hold DeepIPC and load as
``deepipc`` (hence the format version stayed 1: every old file is still a valid one).

Loading checks, in order, and raises :class:`CheckpointError` (a ValueError) naming the problem: file missing,
unreadable or truncated; not a DeepIPC checkpoint; unsupported format version; unknown model name; model other than
the one the caller expects; config not valid; config different from the one the caller expects (listing the
differing fields); state-dict keys missing or unexpected; tensor shapes that do not fit the config. Saving is atomic
(write to a temporary file, then rename), so a crash mid-save never leaves a truncated checkpoint under the final
name.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch

from atomic_file import write_file_atomic

from .control import PolicyWeights
from .models import DEFAULT_MODEL, UnknownModelError, config_differences, get_spec, spec_of

FORMAT_NAME = "deepipc-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint could not be loaded; the message says why."""


@dataclass
class TrainingMetadata:
    """What training knew when it saved. All fields optional; ``extra`` holds any further plain data
    (str/int/float/bool/None, lists and dicts of those)."""

    epoch: int | None = None
    best_val_loss: float | None = None
    loss_weights: dict[str, float] | None = None  # MGN weights, keys 'seg', 'wp', 'st', 'th'
    policy_weights: dict[str, float] | None = None  # Algorithm 1 betas (PolicyWeights.to_dict())
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"epoch": self.epoch, "best_val_loss": self.best_val_loss, "loss_weights": self.loss_weights,
                "policy_weights": self.policy_weights, "extra": dict(self.extra)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "TrainingMetadata":
        known = {"epoch", "best_val_loss", "loss_weights", "policy_weights", "extra"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown metadata fields {unknown}")
        meta = cls(**{k: data.get(k) for k in known if k != "extra"}, extra=dict(data.get("extra") or {}))
        meta.validate()
        return meta

    def validate(self) -> None:
        if self.epoch is not None and (not isinstance(self.epoch, int) or self.epoch < 0):
            raise ValueError(f"metadata epoch must be a non-negative int, got {self.epoch!r}")
        if self.best_val_loss is not None and not isinstance(self.best_val_loss, (int, float)):
            raise ValueError(f"metadata best_val_loss must be a number, got {self.best_val_loss!r}")
        if self.loss_weights is not None:
            if not isinstance(self.loss_weights, Mapping) or not all(
                    isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in self.loss_weights.values()):
                raise ValueError(f"metadata loss_weights must map task names to positive numbers, "
                                 f"got {self.loss_weights!r}")
        if self.policy_weights is not None:
            PolicyWeights(**self.policy_weights)  # raises ValueError if malformed

    def resolved_policy_weights(self) -> tuple[PolicyWeights, str]:
        """The betas to drive with and where they came from: stored betas, else derived from the MGN loss
        weights, else the 0.5 defaults."""
        if self.policy_weights is not None:
            return PolicyWeights(**self.policy_weights), "checkpoint policy_weights"
        if self.loss_weights is not None and all(k in self.loss_weights for k in ("wp", "st", "th")):
            lw = self.loss_weights
            return PolicyWeights.from_loss_weights(lw["wp"], lw["st"], lw["th"]), "checkpoint MGN loss_weights"
        return PolicyWeights(), "default 0.5 (checkpoint has no loss weights)"


@dataclass
class Checkpoint:
    model: torch.nn.Module  # the network of the registry entry ``model_name`` (DeepIPC, AIMMT, Huang)
    config: Any  # that model's config (DeepIPCConfig, AIMMTConfig, HuangConfig)
    metadata: TrainingMetadata
    path: Path | None = None
    model_name: str = DEFAULT_MODEL


def save_checkpoint(path: str | os.PathLike, model: torch.nn.Module, metadata: TrainingMetadata | None = None) -> Path:
    """Write ``model``'s name, weights, config and ``metadata`` to ``path`` atomically; returns the path."""
    path = Path(path)
    metadata = metadata or TrainingMetadata()
    metadata.validate()
    payload = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "model": spec_of(model).name,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "metadata": metadata.to_dict(),
    }
    return write_file_atomic(path, lambda f: torch.save(payload, f), binary=True)


def read_checkpoint_file(path: str | os.PathLike) -> dict[str, Any]:
    """The raw payload, after checking it is a DeepIPC checkpoint of a supported version."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, random bytes, pickles with code...: torch raises many types
        raise CheckpointError(f"{path} is not a readable torch file (truncated or corrupted?): {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        what = type(payload).__name__ if not isinstance(payload, dict) else f"a dict with keys {sorted(payload)[:6]}"
        raise CheckpointError(f"{path} is not a DeepIPC checkpoint (found {what}; expected format {FORMAT_NAME!r})")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format_version {payload.get('format_version')!r}; "
                              f"this code reads version {FORMAT_VERSION}")
    for key in ("config", "state_dict", "metadata"):
        if key not in payload:
            raise CheckpointError(f"{path} lacks the {key!r} entry")
    return payload


def checkpoint_model_name(payload: Mapping[str, Any], path: Path) -> str:
    """The registry name a checkpoint payload holds (``deepipc`` when it names none: the files before the registry)."""
    name = payload.get("model", DEFAULT_MODEL)
    try:
        get_spec(name)
    except UnknownModelError as exc:
        raise CheckpointError(f"{path} holds model {name!r}, which this code does not know: {exc}") from None
    return name


def load_checkpoint(path: str | os.PathLike, expected_config: Any | None = None,
                    expected_model: str | None = None) -> Checkpoint:
    """Build the model the checkpoint names from its config and load its weights (CPU, eval mode).

    ``expected_config``: if given, the checkpoint's config must equal it (e.g. a node configured for ``paper``
    refuses a ``lite`` checkpoint). ``expected_model``: if given, the checkpoint must hold that model."""
    path = Path(path)
    payload = read_checkpoint_file(path)
    model_name = checkpoint_model_name(payload, path)
    if expected_model is not None and model_name != expected_model:
        raise CheckpointError(f"{path} holds model {model_name!r}, expected {expected_model!r}")
    spec = get_spec(model_name)
    try:
        config = spec.config_from_dict(payload["config"])
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path} holds an invalid config ({model_name}): {exc}") from exc
    if expected_config is not None and not isinstance(expected_config, spec.config_class):
        raise CheckpointError(f"{path} holds model {model_name!r}, expected a {type(expected_config).__name__} "
                              f"model")
    if expected_config is not None and config != expected_config:
        diffs = "; ".join(config_differences(expected_config, config))
        raise CheckpointError(f"{path} was saved for config {config.name!r}, expected {expected_config.name!r}: "
                              f"expected != checkpoint for {diffs}")
    try:
        metadata = TrainingMetadata.from_dict(payload["metadata"] or {})
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path} holds invalid metadata: {exc}") from exc

    state = payload["state_dict"]
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: state_dict is a {type(state).__name__}, not a dict")
    model = spec.build(config)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise CheckpointError(
            f"{path} does not fit config {config.name!r}: {len(missing)} missing keys {missing[:5]}"
            f"{' ...' if len(missing) > 5 else ''}, {len(unexpected)} unexpected keys {unexpected[:5]}"
            f"{' ...' if len(unexpected) > 5 else ''}"
        )
    bad_shapes = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                  for k in own if tuple(state[k].shape) != tuple(own[k].shape)]
    if bad_shapes:
        raise CheckpointError(f"{path} does not fit config {config.name!r}: {len(bad_shapes)} tensors have the "
                              f"wrong shape, e.g. {bad_shapes[:3]}")
    non_finite = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if non_finite:
        raise CheckpointError(f"{path} has NaN/inf weights in {non_finite[:5]}")
    model.load_state_dict(state, strict=True)
    model.eval()
    return Checkpoint(model=model, config=config, metadata=metadata, path=path, model_name=model_name)
