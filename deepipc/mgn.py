"""MGN: modified gradient normalisation (a GradNorm variant) for DeepIPC's four loss weights.

For each task i with loss L_i and weight w_i (tasks 'seg', 'wp', 'st', 'th'):

    g_i   = || d L_i / d W_i ||             gradient norm at task i's shared layer, a constant (no graph is kept:
                                            ``autograd.grad`` without ``create_graph``). DeepIPC measures 'seg' at
                                            the RGB encoder's last 1x1 conv and the three driving tasks at the
                                            fusion 1x1 conv (``DeepIPC.mgn_shared_parameters``).
    G_i   = w_i * g_i                       the weighted loss's gradient norm (w enters linearly, so no
                                            second-order graph is needed)
    r_i   = (L_i / L_i(0)) / mean_j (L_j / L_j(0))      relative inverse training rate
    T_i   = mean_j(G_j) * r_i ** alpha      target, treated as a constant (alpha = 1.5)
    L_gn  = sum_i | G_i - T_i |             minimised w.r.t. w only (its own Adam), then w is clamped positive
                                            and renormalised to sum to 4 (the number of tasks).

A task whose loss falls more slowly than the others has r_i > 1, a target above its current G_i, and its weight
grows. L_gn's gradient reaches w only: the network's parameters get no term from it (no second-order gradient),
as in GradNorm, where L_grad is differentiated with respect to the weights alone.

The authors' public code (xr14/train.py, ``train``, last batch of each epoch) differs, and we do not follow it
(docs/parity.md): its norms are of the *unweighted* losses, ``G0 = torch.norm(torch.autograd.grad(loss_seg,
params[config.bottleneck[0]], retain_graph=True, create_graph=True)[0])``, and not detached, so ``Lgrad.backward()``
has no path to w but adds second-order terms to the network's own gradients before ``optimizer.step()``. Their
weights move only through ``total_loss.backward()`` (d total / d w_i = L_i, one SGD step of the model's lr) and
the renormalisation to sum 4 (``renormalize_params_lw``): by about lr * (L_i - mean L) per epoch (lr 1e-4), a
few thousandths over a training, so every policy beta stays about 0.5; a task with a larger loss even loses weight.

L_i(0) is the first loss seen by :meth:`MGN.update` unless given explicitly (e.g. the first epoch's mean). The model
itself is trained on :meth:`MGN.weighted_loss`, which uses the weights as constants.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import torch
from torch import Tensor

from .control import PolicyWeights
from .losses import TASKS


@dataclass(frozen=True)
class MGNStep:
    """What one :meth:`MGN.update` did (for logging)."""

    weights: dict[str, float]
    grad_norms: dict[str, float]  # g_i, unweighted
    targets: dict[str, float]  # T_i
    inverse_rates: dict[str, float]  # r_i
    gradnorm_loss: float


class MGN:
    def __init__(self, tasks: Sequence[str] = TASKS, alpha: float = 1.5, lr: float = 1e-4,
                 total: float | None = None, min_weight: float = 1e-3) -> None:
        """``lr`` is the weights' Adam learning rate (each step moves a weight by at most ~lr before
        renormalisation; the default equals the model's AdamW lr in the paper). ``total`` defaults to the number
        of tasks (4 for DeepIPC)."""
        if len(set(tasks)) != len(tasks) or not tasks:
            raise ValueError(f"tasks must be distinct and non-empty, got {tasks}")
        if not alpha >= 0:
            raise ValueError(f"alpha must be >= 0, got {alpha}")
        self.tasks = tuple(tasks)
        self.alpha = float(alpha)
        self.total = float(len(tasks) if total is None else total)
        self.min_weight = float(min_weight)
        self.weights = torch.nn.Parameter(torch.full((len(tasks),), self.total / len(tasks), dtype=torch.float64))
        self.optimizer = torch.optim.Adam([self.weights], lr=lr)
        self.initial_losses: Tensor | None = None

    # --- using the weights ------------------------------------------------------------------------------------

    @property
    def loss_weights(self) -> dict[str, float]:
        return {t: float(w) for t, w in zip(self.tasks, self.weights.detach())}

    def weighted_loss(self, losses: Mapping[str, Tensor]) -> Tensor:
        """sum_i w_i L_i with the weights as constants: the loss the model's optimiser minimises."""
        self._check_tasks(losses)
        w = self.weights.detach()
        return sum(w[i].to(losses[t].dtype) * losses[t] for i, t in enumerate(self.tasks))

    def policy_weights(self) -> PolicyWeights:
        """Algorithm 1's betas from the current weights (needs the 'wp', 'st' and 'th' tasks)."""
        w = self.loss_weights
        return PolicyWeights.from_loss_weights(w["wp"], w["st"], w["th"])

    # --- adapting them ------------------------------------------------------------------------------------------

    def set_initial_losses(self, losses: Mapping[str, float | Tensor]) -> None:
        self._check_tasks(losses)
        values = torch.tensor([float(losses[t].detach()) if isinstance(losses[t], Tensor) else float(losses[t])
                               for t in self.tasks], dtype=torch.float64)
        if not torch.all(values > 0):
            raise ValueError(f"initial losses must be positive, got {dict(zip(self.tasks, values.tolist()))}")
        self.initial_losses = values

    def update(self, losses: Mapping[str, Tensor], shared_parameters: Mapping[str, Tensor]) -> MGNStep:
        """One weight update from this batch's losses (graphs must be alive: call before ``backward`` of the model
        loss, which then needs no ``retain_graph``; this call retains the graph for it)."""
        self._check_tasks(losses)
        missing = [t for t in self.tasks if t not in shared_parameters]
        if missing:
            raise ValueError(f"no shared parameter given for tasks {missing}")
        current = torch.stack([losses[t].detach().to(torch.float64) for t in self.tasks])
        if not torch.all(torch.isfinite(current)):
            raise ValueError(f"non-finite losses: {dict(zip(self.tasks, current.tolist()))}")
        if self.initial_losses is None:
            self.set_initial_losses({t: float(v) for t, v in zip(self.tasks, current)})

        norms = []
        for t in self.tasks:
            (grad,) = torch.autograd.grad(losses[t], shared_parameters[t], retain_graph=True, allow_unused=True)
            if grad is None:
                raise ValueError(f"loss {t!r} does not depend on its shared parameter; wrong parameter given")
            norms.append(grad.detach().to(torch.float64).norm())
        g = torch.stack(norms)

        weighted_norms = self.weights * g  # G_i: differentiable in w
        ratios = current / self.initial_losses
        inverse_rates = ratios / ratios.mean()
        targets = (weighted_norms.detach().mean() * inverse_rates ** self.alpha).detach()
        gradnorm_loss = (weighted_norms - targets).abs().sum()

        self.optimizer.zero_grad(set_to_none=True)
        gradnorm_loss.backward()
        self.optimizer.step()
        with torch.no_grad():
            self.weights.clamp_(min=self.min_weight)
            self.weights.mul_(self.total / self.weights.sum())

        return MGNStep(
            weights=self.loss_weights,
            grad_norms={t: float(v) for t, v in zip(self.tasks, g)},
            targets={t: float(v) for t, v in zip(self.tasks, targets)},
            inverse_rates={t: float(v) for t, v in zip(self.tasks, inverse_rates)},
            gradnorm_loss=float(gradnorm_loss.detach()),
        )

    # --- persistence (resume training) ----------------------------------------------------------------------

    def state_dict(self) -> dict:
        return {
            "tasks": list(self.tasks),
            "weights": self.weights.detach().clone(),
            "initial_losses": None if self.initial_losses is None else self.initial_losses.clone(),
            "optimizer": self.optimizer.state_dict(),
        }

    def load_state_dict(self, state: Mapping) -> None:
        if list(state.get("tasks", [])) != list(self.tasks):
            raise ValueError(f"MGN state is for tasks {state.get('tasks')}, this MGN has {list(self.tasks)}")
        with torch.no_grad():
            self.weights.copy_(torch.as_tensor(state["weights"], dtype=torch.float64))
        init = state.get("initial_losses")
        self.initial_losses = None if init is None else torch.as_tensor(init, dtype=torch.float64).clone()
        self.optimizer.load_state_dict(state["optimizer"])

    def _check_tasks(self, mapping: Mapping) -> None:
        missing = [t for t in self.tasks if t not in mapping]
        if missing:
            raise ValueError(f"missing losses for tasks {missing} (have {sorted(mapping)})")
