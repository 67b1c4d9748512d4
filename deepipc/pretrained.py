"""Pretrained encoder weights from a local torchvision file: read, checked against the encoder key by key, loaded.

The EfficientNet (``deepipc.efficientnet``) and ResNet (``deepipc.resnet``) loaders share it: they differ only in
which keys are the classifier head and which the stem. Nothing is downloaded; a file that does not fit is refused
with what is missing, unexpected or mis-shaped, and the encoder is left as it was.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """The tensors of a state-dict file: bare or under ``state_dict``/``model``, a ``module.`` prefix removed."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"torchvision weights file not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt/truncated files
        raise ValueError(f"could not read torchvision weights from {path}: {exc}") from exc
    for wrapper in ("state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(wrapper), dict):
            obj = obj[wrapper]
            break
    if not isinstance(obj, dict) or not all(isinstance(v, Tensor) for v in obj.values()):
        raise ValueError(f"{path} does not hold a state dict of tensors")
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in obj.items()}


def load_checked(encoder: nn.Module, state: dict[str, Tensor], skipped: list[str], path: str | Path,
                 what: str) -> None:
    """Loads ``state`` into ``encoder``, every key but ``skipped`` (left at their initialisation) required in name
    and shape; else a ValueError saying the file does not match ``what`` and how."""
    own = encoder.state_dict()
    state = {k: v for k, v in state.items() if k not in skipped}
    missing = sorted(set(own) - set(state) - set(skipped))
    unexpected = sorted(set(state) - set(own))
    shape_errors = [f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                    for k in sorted(set(state) & set(own)) if state[k].shape != own[k].shape]
    if missing or unexpected or shape_errors:
        raise ValueError(
            f"{path} does not match {what}: {len(missing)} missing (e.g. {missing[:3]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:3]}), {len(shape_errors)} shape mismatches "
            f"(e.g. {shape_errors[:3]})")
    encoder.load_state_dict({**own, **state}, strict=True)
