"""FLOPs of one forward pass, counted from the layers that do the arithmetic.

Counts 2 x multiply-accumulates of every Conv2d (including depthwise and 1x1), Linear and GRUCell, per module
call, by forward hooks on a real batch-1 pass. Bias adds, BatchNorm (folded away by every fast backend),
activations, pooling, interpolation and the BEV scatter are left out: they are memory traffic, not arithmetic,
and together are well under 1 % of the total here. The paper model at 256x512 is ~18 GFLOP per frame.
"""

from __future__ import annotations

from collections import defaultdict

import torch
from torch import Tensor, nn

from .model import DeepIPC


def _conv_flops(module: nn.Conv2d, output: Tensor) -> int:
    kh, kw = module.kernel_size
    per_output = (module.in_channels // module.groups) * kh * kw
    return 2 * per_output * output.numel()


def _linear_flops(module: nn.Linear, output: Tensor) -> int:
    return 2 * module.in_features * output.numel()


def _gru_cell_flops(module: nn.GRUCell, output: Tensor) -> int:
    batch = output.shape[0] if output.ndim == 2 else 1
    return 2 * 3 * module.hidden_size * (module.input_size + module.hidden_size) * batch


def count_flops(model: DeepIPC) -> dict[str, int]:
    """FLOPs per top-level part of ``model`` for one batch-1 frame of its config, plus 'total'."""
    c = model.config
    counts: dict[str, int] = defaultdict(int)
    handles = []

    def hook_for(part: str, fn):
        def hook(module, inputs, output):
            counts[part] += fn(module, output)
        return hook

    for part_name, part in model.named_children():
        for module in part.modules():
            if isinstance(module, nn.Conv2d):
                handles.append(module.register_forward_hook(hook_for(part_name, _conv_flops)))
            elif isinstance(module, nn.Linear):
                handles.append(module.register_forward_hook(hook_for(part_name, _linear_flops)))
            elif isinstance(module, nn.GRUCell):
                handles.append(module.register_forward_hook(hook_for(part_name, _gru_cell_flops)))
    was_training = model.training
    try:
        model.eval()
        with torch.no_grad():
            model(torch.zeros(1, 3, c.input_height, c.input_width), torch.zeros(1, 3, c.input_height, c.input_width),
                  torch.zeros(1, 2, 2), torch.zeros(1, 2))
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
    result = dict(counts)
    result["total"] = sum(counts.values())
    return result
