"""Training DeepIPC (paper section "Training"): AdamW, MGN loss weights, plateau lr halving, early stop.

Any registered model (:mod:`deepipc.models`, ``TrainOptions.model``: ``deepipc``, ``aim-mt``, ``huang``) trains with
the same loop, data, optimiser and schedule; each with its own losses. DeepIPC's loss weights are adapted by MGN,
the baselines' stay at their authors' fixed weights (:class:`FixedLossWeights`).

    trainer = Trainer(TrainOptions(config="lite", out="runs/train_lite"), train_set, val_set)
    trainer.fit()

- loss = sum_i w_i L_i over seg (BCE + Dice), waypoints, steering, throttle (L1); the weights w_i by MGN
  (``deepipc.mgn``), updated every ``mgn_every`` steps, renormalised to sum to 4;
- AdamW lr 1e-4, weight decay 1e-3, batch 8 (the last incomplete batch of an epoch is dropped: no batch of 1
  reaches BatchNorm);
- after each epoch the validation loss (the same weighted sum, with the current weights) drives
  ``ReduceLROnPlateau`` (factor 0.5, patience 5 epochs as in the paper, min lr 1e-6) and early stopping (30 epochs
  without improvement); the best epoch is saved as ``best.pt`` (a ``deepipc.checkpoint`` file with the MGN weights
  and the policy betas derived from them, which is what the predictor drives with);
- resumable: ``state.pt`` holds everything (model, optimiser, scheduler, MGN, RNG, epoch and batch position, the
  history) and is written every ``save_every_s`` seconds, at each epoch end and on SIGINT/SIGTERM; ``resume=True``
  continues from it, mid-epoch, with the same sample order (the order of an epoch depends only on seed and epoch);
- ``log.csv`` (one row per epoch), ``steps.csv`` (every ``log_every`` steps), ``loss_curve.png`` (matplotlib, when
  installed), a one-line progress bar on stderr with the losses and weights;
- ``epoch_samples``: an "epoch" of that many samples (a seeded random subset of the training set, new each epoch)
  instead of the whole set, for short CPU runs that still validate, adjust lr and checkpoint regularly;
- torch's distributed data parallel when started with ``torchrun`` (``WORLD_SIZE`` > 1): each rank takes every
  world-th sample of the epoch's order, gradients are averaged by DDP, the MGN weights are averaged across ranks
  after each update, and rank 0 alone logs and saves.
"""

from __future__ import annotations

import csv
import math
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from atomic_file import write_file_atomic

from .checkpoint import TrainingMetadata, save_checkpoint
from .dataset import START_S
from .losses import DrivingTargets
from .mgn import MGN
from .model import DeepIPC, count_parameters
from .models import get_spec

STATE_FORMAT = "deepipc-train-state"


@dataclass
class TrainOptions:
    model: str = "deepipc"  # a registry name (deepipc.models)
    config: str = "lite"
    out: str = "runs/train"
    epochs: int = 200
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 1e-3
    plateau_patience: int = 5
    lr_factor: float = 0.5
    min_lr: float = 1e-6
    early_stop: int = 30
    seed: int = 0
    mgn_every: int = 1
    mgn_lr: float = 1e-4
    mgn_alpha: float = 1.5
    epoch_samples: int | None = None
    # Draw manoeuvre samples (turns, swerves round obstacles: DrivingDataset.manoeuvre_mask) this many times as
    # often as cruising ones. 1 = uniform. Straight lane driving is ~3/4 of the expert's data; without this the
    # model learns to follow the route and hardly ever to go round a parked car.
    manoeuvre_oversample: float = 1.0
    # Draw the samples of the first ``start_s`` seconds of each recording (DrivingDataset.start_mask) this many
    # times as often again (on top of manoeuvre_oversample). A drive starting behind a parked car must swerve at
    # once, from standstill; each recording shows that in a handful of frames only.
    start_oversample: float = 1.0
    start_s: float = START_S
    # Draw the samples where the expert slows for or stands before something mid-drive (DrivingDataset.stop_mask:
    # among moving agents, a person stepping out) this many times as often again. They are ~2 % of a drive among
    # moving agents: drawn uniformly, the model hardly ever sees why it should stop.
    stop_oversample: float = 1.0
    val_every: int = 1  # use every k-th validation sample
    max_minutes: float | None = None  # stop (saving state) after this much training time
    stop_after_steps: int | None = None  # stop (saving state) after this many steps in this process (tests)
    save_every_s: float = 300.0
    log_every: int = 10
    num_workers: int = 0
    threads: int | None = None
    imagenet: str | None = None  # torchvision ImageNet weights for the RGB encoder (EfficientNet / ResNet)
    # Fine-tune: start from this checkpoint's weights and MGN loss weights (a fresh optimiser and lr schedule),
    # e.g. the shipped model on new recordings (another day, a real vehicle). A resumed state.pt takes precedence.
    init: str | None = None
    device: str = "auto"
    resume: bool = False
    command: str = ""
    data_note: dict = field(default_factory=dict)

    def model_config(self):
        return get_spec(self.model).get_config(self.config)


class FixedLossWeights:
    """The loss weights of a model trained without MGN (the baselines' authors' weights): the part of
    :class:`~deepipc.mgn.MGN`'s interface the trainer uses, constant."""

    def __init__(self, weights: dict[str, float]) -> None:
        self.tasks = tuple(weights)
        self._weights = dict(weights)

    @property
    def loss_weights(self) -> dict[str, float]:
        return dict(self._weights)

    def weighted_loss(self, losses) -> torch.Tensor:
        return sum(self._weights[t] * losses[t] for t in self.tasks)

    def policy_weights(self):
        return None

    def state_dict(self) -> dict:
        return {"fixed_weights": dict(self._weights)}

    def load_state_dict(self, state) -> None:
        if state.get("fixed_weights") != self._weights:
            raise ValueError(f"training state has loss weights {state.get('fixed_weights')}, this model "
                             f"{self._weights}")


def _collate(items: list[dict]) -> dict:
    out = {}
    for k in items[0]:
        v = [it[k] for it in items]
        out[k] = torch.stack(v) if isinstance(v[0], torch.Tensor) else torch.tensor(v)
    return out


class _Progress:
    def __init__(self, total: int, prefix: str, enabled: bool):
        self.total, self.prefix, self.enabled = total, prefix, enabled
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.last_print = 0.0

    def update(self, done: int, text: str, samples: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not self.tty and now - self.last_print < 30 and done < self.total:
            return
        self.last_print = now
        el = now - self.t0
        rate = samples / el if el > 0 else 0.0
        eta = (self.total - done) * (el / max(done, 1))
        n = 20
        fill = int(n * done / max(self.total, 1))
        line = (f"{self.prefix} [{'#' * fill}{'.' * (n - fill)}] {done}/{self.total} {text} "
                f"{rate:.1f} samples/s eta {eta / 60:.1f} min")
        sys.stderr.write(("\r" + line + "\033[K") if self.tty else line + "\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")


class Trainer:
    def __init__(self, opt: TrainOptions, train_set, val_set):
        self.opt = opt
        self.train_set, self.val_set = train_set, val_set
        self.out = Path(opt.out)
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.distributed = self.world > 1
        if opt.threads:
            torch.set_num_threads(int(opt.threads))
        if opt.device == "auto":
            dev = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}" if torch.cuda.is_available() else "cpu"
        else:
            dev = opt.device
        self.device = torch.device(dev)
        if self.distributed and not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        if len(train_set) < opt.batch_size * self.world:
            raise ValueError(f"training set has {len(train_set)} samples, fewer than one batch of "
                             f"{opt.batch_size} per rank")
        torch.manual_seed(opt.seed)
        self.spec = get_spec(opt.model)
        self.tasks = self.spec.tasks
        self.config = opt.model_config()
        self.model = self.spec.build(self.config)
        if opt.imagenet and opt.init:
            raise ValueError("init and imagenet exclude each other: the init checkpoint replaces every weight, the "
                             "ImageNet RGB encoder included")
        if opt.imagenet:
            self.spec.load_imagenet(self.model, opt.imagenet)
        init_loss_weights = self._load_init(opt.init) if opt.init else None
        self.model.to(self.device)
        self.net = self.model
        if self.distributed:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.optim = torch.optim.AdamW(self.model.parameters(), lr=opt.lr, weight_decay=opt.weight_decay)
        self.sched = torch.optim.lr_scheduler.ReduceLROnPlateau(self.optim, mode="min", factor=opt.lr_factor,
                                                                patience=opt.plateau_patience, min_lr=opt.min_lr)
        # self.mgn: DeepIPC's adaptive weights, or a model's fixed ones behind the same interface
        self.mgn = MGN(self.tasks, alpha=opt.mgn_alpha, lr=opt.mgn_lr) if self.spec.adaptive_loss_weights else \
            FixedLossWeights(dict(self.spec.loss_weights))
        if init_loss_weights and self.spec.adaptive_loss_weights:
            with torch.no_grad():  # the weights the checkpoint was trained to (renormalised as MGN keeps them)
                w = torch.tensor([init_loss_weights[t] for t in self.tasks], dtype=torch.float64)
                self.mgn.weights.copy_(w * (self.mgn.total / w.sum()))
        self.epoch = 0
        self.batch_pos = 0  # batches done in the current epoch
        self.step = 0
        self.best_val = math.inf
        self.best_epoch = None
        self.bad_epochs = 0
        self.history: list[dict] = []
        self.train_time_s = 0.0
        self.stop_reason = ""
        self._interrupted = False
        self.main = self.rank == 0
        # Called at each epoch end; may return (train_set, val_set) to train on from then on (a data set that grows
        # while it is being collected). A new validation set restarts the best-loss bookkeeping.
        self.refresh = None
        self._head_checked = False

    def _load_init(self, path: str) -> dict[str, float] | None:
        """Loads the weights of checkpoint ``path`` (which must be for this config) into the model; returns its
        MGN loss weights (None when it has none, e.g. an untrained export)."""
        from .checkpoint import load_checkpoint

        # a clear CheckpointError on a wrong file; its metadata's loss weights are checked positive and finite there
        ck = load_checkpoint(path, expected_config=self.config, expected_model=self.spec.name)
        self.model.load_state_dict(ck.model.state_dict())
        lw = ck.metadata.loss_weights or None
        if lw is not None and set(lw) != set(self.tasks):
            raise ValueError(f"{path}: loss weights {lw} are not weights of the tasks {list(self.tasks)}")
        if self.rank == 0:
            print(f"initialised from {path}" + (f" (loss weights {', '.join(f'{k} {v:.2f}' for k, v in lw.items())})"
                                                  if lw else ""), file=sys.stderr)
        return lw

    # -- persistence -----------------------------------------------------------------------------------------
    @property
    def state_path(self) -> Path:
        return self.out / "state.pt"

    def save_state(self) -> None:
        if not self.main:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        state = {
            "format": STATE_FORMAT, "options": asdict(self.opt), "model_name": self.spec.name,
            "config": self.config.to_dict(),
            "model": self.model.state_dict(), "optim": self.optim.state_dict(), "sched": self.sched.state_dict(),
            "mgn": self.mgn.state_dict(), "epoch": self.epoch, "batch_pos": self.batch_pos, "step": self.step,
            "best_val": self.best_val, "best_epoch": self.best_epoch, "bad_epochs": self.bad_epochs,
            "history": self.history, "train_time_s": self.train_time_s,
            "torch_rng": torch.get_rng_state(), "val_samples": len(self.val_set),
        }
        write_file_atomic(self.state_path, lambda f: torch.save(state, f), binary=True)

    def load_state(self) -> bool:
        if not self.state_path.is_file():
            return False
        s = torch.load(self.state_path, map_location="cpu", weights_only=False)
        if s.get("format") != STATE_FORMAT:
            raise ValueError(f"{self.state_path} is not a training state file")
        if s.get("model_name", "deepipc") != self.spec.name:  # states before the registry hold DeepIPC
            raise ValueError(f"{self.state_path} was written for model {s.get('model_name', 'deepipc')!r}, "
                             f"not {self.spec.name!r}")
        if s["config"] != self.config.to_dict():
            raise ValueError(f"{self.state_path} was written for config {s['config'].get('name')!r}, "
                             f"not {self.config.name!r}")
        self.model.load_state_dict(s["model"])
        self.optim.load_state_dict(s["optim"])
        self.sched.load_state_dict(s["sched"])
        self.mgn.load_state_dict(s["mgn"])
        self.epoch, self.batch_pos, self.step = s["epoch"], s["batch_pos"], s["step"]
        self.best_val, self.best_epoch, self.bad_epochs = s["best_val"], s["best_epoch"], s["bad_epochs"]
        self.history, self.train_time_s = s["history"], s["train_time_s"]
        torch.set_rng_state(s["torch_rng"])
        if s.get("val_samples") != len(self.val_set):  # resumed on other data (more recordings)
            self.restart_validation_bookkeeping(s.get("val_samples"), len(self.val_set))
        return True

    def restart_validation_bookkeeping(self, old_samples, new_samples: int) -> None:
        """A best validation loss measured on another validation set says nothing about this one: the best
        checkpoint and the plateau / early-stop counters start over."""
        self.best_val, self.bad_epochs = math.inf, 0
        self.sched.best, self.sched.num_bad_epochs = self.sched.mode_worse, 0
        if self.main:
            print(f"the validation set changed ({old_samples} -> {new_samples} samples): best checkpoint, plateau "
                  f"and early-stop counters start over", file=sys.stderr)

    def metadata(self, epoch: int, val_loss: float) -> TrainingMetadata:
        return TrainingMetadata(
            epoch=epoch, best_val_loss=float(val_loss), loss_weights=self.mgn.loss_weights,
            policy_weights=self.mgn.policy_weights().to_dict() if self.spec.adaptive_loss_weights else None,
            extra={"step": self.step, "train_time_s": round(self.train_time_s, 1),
                   "train_samples": len(self.train_set), "val_samples": len(self.val_set),
                   "seed": self.opt.seed, "command": self.opt.command, "data": self.opt.data_note,
                   "options": {k: v for k, v in asdict(self.opt).items() if k not in ("data_note",)},
                   "parameters": count_parameters(self.model)})

    # -- loops -----------------------------------------------------------------------------------------------
    def epoch_order(self, epoch: int) -> list[int]:
        g = torch.Generator().manual_seed(self.opt.seed * 100003 + epoch)
        n = len(self.train_set)
        k = min(n, self.opt.epoch_samples or n)
        weights = self.sample_weights()
        if weights is None:
            order = torch.randperm(n, generator=g).tolist()[:k]
        else:  # a weighted draw without replacement: every sample still comes once per full epoch
            order = torch.multinomial(weights, k, replacement=False, generator=g).tolist()
        per = self.opt.batch_size * self.world
        order = order[: len(order) // per * per]
        return order[self.rank::self.world]

    def sample_weights(self):
        """Per-sample draw weights for ``manoeuvre_oversample``, ``start_oversample`` and ``stop_oversample``
        (None: uniform); a sample in several masks takes the product of their factors. Cached per training set."""
        factors = {"manoeuvre_oversample": float(self.opt.manoeuvre_oversample),
                   "start_oversample": float(self.opt.start_oversample),
                   "stop_oversample": float(self.opt.stop_oversample)}
        for name, factor in factors.items():
            if not factor > 0:  # also refuses NaN
                raise ValueError(f"{name} must be > 0, got {factor}")
        if all(f == 1.0 for f in factors.values()):
            return None
        cached = getattr(self, "_weights", None)
        if cached is not None and cached[0] is self.train_set:
            return cached[1]
        weights = torch.ones(len(self.train_set), dtype=torch.float64)
        start_s = float(self.opt.start_s)
        masks = (("manoeuvre_oversample", "manoeuvre_mask", (), "manoeuvre"),
                 ("start_oversample", "start_mask", (start_s,), f"start (first {start_s:g} s)"),
                 ("stop_oversample", "stop_mask", (), "stop (slowing for something mid-drive)"))
        for name, mask_name, args, what in masks:
            factor = factors[name]
            if factor == 1.0:
                continue
            mask_fn = getattr(self.train_set, mask_name, None)
            if mask_fn is None:
                raise ValueError(f"{name} needs a training set with {mask_name}() (a DrivingDataset)")
            mask = torch.from_numpy(np.asarray(mask_fn(*args), dtype=bool))
            weights = torch.where(mask, weights * factor, weights)
            if self.main:
                print(f"{what} samples: {int(mask.sum())} of {len(mask)} ({100 * float(mask.float().mean()):.0f} %), "
                      f"drawn {factor:g}x as often", file=sys.stderr)
        self._weights = (self.train_set, weights)
        return weights

    def _batch(self, b: dict) -> tuple:
        d = self.device
        return (b["rgb"].to(d), b["point_cloud"].to(d), b["route_points"].to(d), b["wheel_speeds"].to(d)), \
            DrivingTargets(b["seg"].to(d), b["waypoints"].to(d), b["steering"].to(d), b["throttle"].to(d))

    def _on_device(self, b: dict) -> dict:
        return {k: v.to(self.device) if isinstance(v, torch.Tensor) else v for k, v in b.items()}

    def forward_losses(self, b: dict) -> dict:
        """The model's unweighted task losses on batch ``b`` (the data set's layout, on the device)."""
        return self.spec.losses(self.spec.forward(self.net, b), b)

    @torch.no_grad()
    def revive_control_head(self, inputs, targets: DrivingTargets) -> list[str]:
        """The paper's control head ends in a ReLU (steering = 2*out0 - 1, throttle = out1). A unit whose
        pre-activation is <= 0 for every sample gets no gradient ever again (a dead ReLU): steering would stay at
        -1 (full lock) for good. Where a unit is dead on this batch, shift its bias so that its mean
        pre-activation equals the batch's mean target (out0 = (steering + 1) / 2, out1 = throttle). Returns the
        revived units (none for a healthy head; a no-op then)."""
        fc2 = self.model.control_head.fc2
        captured = {}
        hook = fc2.register_forward_hook(lambda m, i, o: captured.__setitem__("z", o.detach()))
        try:
            was = self.model.training
            self.model.eval()
            self.model(*inputs)
            self.model.train(was)
        finally:
            hook.remove()
        z = captured["z"]
        goal = torch.stack([((targets.steering + 1) / 2).mean(), targets.throttle.mean()]).to(z.dtype)
        revived = []
        for j, name in enumerate(("steering", "throttle")):
            if float(z[:, j].max()) <= 0:
                fc2.bias[j] += goal[j] - z[:, j].mean()
                revived.append(name)
        return revived

    def train_step(self, batch: dict) -> dict[str, float]:
        self.net.train()
        if not self._head_checked and isinstance(self.model, DeepIPC):
            inputs, targets = self._batch(batch)
            self._head_checked = True
            revived = self.revive_control_head(inputs, targets)
            if revived and self.distributed:
                torch.distributed.all_reduce(self.model.control_head.fc2.bias.data)
                self.model.control_head.fc2.bias.data /= self.world
            if revived and self.main:
                print(f"control head: revived dead ReLU unit(s) {revived} (bias set to the batch's mean target)",
                      file=sys.stderr)
        losses = self.forward_losses(self._on_device(batch))
        if self.spec.adaptive_loss_weights and self.step % max(1, self.opt.mgn_every) == 0:
            self.mgn.update(losses, self.model.mgn_shared_parameters())
            if self.distributed:
                with torch.no_grad():
                    w = self.mgn.weights.detach().to(self.device, torch.float64)
                    torch.distributed.all_reduce(w)
                    self.mgn.weights.copy_((w / self.world).cpu())
        loss = self.mgn.weighted_loss(losses)
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        self.step += 1
        vals = {k: float(v.detach()) for k, v in losses.items()}
        vals["total"] = float(loss.detach())
        return vals

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        self.model.eval()
        idx = list(range(0, len(self.val_set), max(1, self.opt.val_every)))[self.rank::self.world]
        tasks = self.tasks
        sums = {t: 0.0 for t in tasks}
        n = 0
        bs = self.opt.batch_size
        for i in range(0, len(idx), bs):
            b = self._on_device(_collate([self.val_set[j] for j in idx[i:i + bs]]))
            losses = self.spec.losses(self.spec.forward(self.model, b), b)
            k = len(b["steering"])
            for t in tasks:
                sums[t] += float(losses[t]) * k
            n += k
        if self.distributed:
            v = torch.tensor([sums[t] for t in tasks] + [n], dtype=torch.float64, device=self.device)
            torch.distributed.all_reduce(v)
            sums = {t: float(v[i]) for i, t in enumerate(tasks)}
            n = int(v[-1])
        means = {t: sums[t] / max(n, 1) for t in tasks}
        w = self.mgn.loss_weights
        means["total"] = sum(w[t] * means[t] for t in tasks)
        means["samples"] = n
        return means

    def _on_signal(self, signum, frame) -> None:
        self._interrupted = True

    def fit(self) -> dict:
        opt = self.opt
        if opt.resume and self.load_state() and self.main:
            print(f"resumed from {self.state_path}: epoch {self.epoch}, batch {self.batch_pos}, step {self.step}",
                  file=sys.stderr)
        self.out.mkdir(parents=True, exist_ok=True)
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            for s in old:
                signal.signal(s, self._on_signal)
        except ValueError:  # not the main thread
            old = {}
        if self.main:
            print(f"training {self.spec.name} {self.config.name} ({count_parameters(self.model):,} parameters) on "
                  f"{self.device}: "
                  f"{len(self.train_set)} train / {len(self.val_set)} val samples, batch {opt.batch_size}"
                  f"{f' x {self.world} ranks' if self.distributed else ''}", file=sys.stderr)
        steps_started = self.step
        last_save = time.perf_counter()
        try:
            while self.epoch < opt.epochs and not self.stop_reason:
                order = self.epoch_order(self.epoch)
                nb = len(order) // opt.batch_size
                sampler = order[self.batch_pos * opt.batch_size: nb * opt.batch_size]
                loader = torch.utils.data.DataLoader(self.train_set, batch_size=opt.batch_size, sampler=sampler,
                                                     collate_fn=_collate, num_workers=opt.num_workers,
                                                     drop_last=True)
                bar = _Progress(nb, f"epoch {self.epoch + 1}", self.main)
                sums = {t: 0.0 for t in (*self.tasks, "total")}
                count = 0
                t_epoch = time.perf_counter()
                for batch in loader:
                    t0 = time.perf_counter()
                    vals = self.train_step(batch)
                    self.train_time_s += time.perf_counter() - t0
                    self.batch_pos += 1
                    for k in sums:
                        sums[k] += vals[k]
                    count += 1
                    w = self.mgn.loss_weights
                    bar.update(self.batch_pos, f"loss {vals['total']:.3f} ("
                               + " ".join(f"{t} {vals[t]:.3f}" for t in self.tasks) + ") w "
                               + "/".join(f"{w[t]:.2f}" for t in self.tasks), count * opt.batch_size * self.world)
                    if self.main and self.step % max(1, opt.log_every) == 0:
                        self._append_csv(self.out / "steps.csv", {
                            "step": self.step, "epoch": self.epoch + 1, "lr": self.optim.param_groups[0]["lr"],
                            **{f"loss_{k}": round(v, 6) for k, v in vals.items()},
                            **{f"w_{t}": round(w[t], 5) for t in self.tasks},
                            "train_time_s": round(self.train_time_s, 1)})
                    if time.perf_counter() - last_save > opt.save_every_s:
                        self.save_state()
                        last_save = time.perf_counter()
                    if self._interrupted:
                        self.stop_reason = "interrupted"
                    elif opt.stop_after_steps is not None and self.step - steps_started >= opt.stop_after_steps:
                        self.stop_reason = "stop_after_steps"
                    elif opt.max_minutes is not None and self.train_time_s > opt.max_minutes * 60:
                        self.stop_reason = "max_minutes"
                    if self.stop_reason:
                        break
                bar.close()
                if self.stop_reason and self.batch_pos < nb:
                    if self.stop_reason == "max_minutes":  # validate the partial epoch so its best is kept
                        self._end_epoch(sums, count, t_epoch, partial=True)
                    self.save_state()
                    break
                self._end_epoch(sums, count, t_epoch)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        self.save_state()
        if self.main:
            self.plot()
        return {"epochs": self.epoch, "step": self.step, "best_val": self.best_val, "best_epoch": self.best_epoch,
                "stop_reason": self.stop_reason or "done", "train_time_s": self.train_time_s,
                "weights": self.mgn.loss_weights, "history": self.history}

    def _end_epoch(self, sums: dict, count: int, t_epoch: float, partial: bool = False) -> None:
        opt = self.opt
        val = self.validate()
        epoch_no = self.epoch + 1
        lr = self.optim.param_groups[0]["lr"]
        self.sched.step(val["total"])
        improved = val["total"] < self.best_val
        if improved:
            self.best_val, self.best_epoch, self.bad_epochs = val["total"], epoch_no, 0
            if self.main:
                save_checkpoint(self.out / "best.pt", self.model, self.metadata(epoch_no, val["total"]))
        else:
            self.bad_epochs += 1
        if self.main:
            save_checkpoint(self.out / "last.pt", self.model, self.metadata(epoch_no, val["total"]))
        wall = time.perf_counter() - t_epoch
        w = self.mgn.loss_weights
        row = {"epoch": epoch_no, "partial": partial, "step": self.step, "lr": lr,
               **{f"train_{k}": round(v / max(count, 1), 6) for k, v in sums.items()},
               **{f"val_{t}": round(val[t], 6) for t in (*self.tasks, "total")},
               **{f"w_{t}": round(w[t], 5) for t in self.tasks},
               "best": improved, "samples_per_s": round(count * opt.batch_size * self.world / max(wall, 1e-9), 2),
               "train_time_s": round(self.train_time_s, 1)}
        self.history.append(row)
        if self.main:
            self._append_csv(self.out / "log.csv", row)
            self.plot()
            print(f"epoch {epoch_no}{' (partial)' if partial else ''}: train {row['train_total']:.4f} val "
                  f"{val['total']:.4f} (" + " ".join(f"{t} {val[t]:.3f}" for t in self.tasks)
                  + f") lr {lr:.2e} weights " + "/".join(f"{w[t]:.2f}" for t in self.tasks)
                  + (" best" if improved else f" (no improvement for {self.bad_epochs})"), file=sys.stderr)
        self.epoch += 1
        self.batch_pos = 0
        if self.refresh is not None:
            new = self.refresh()
            if new is not None:
                self.train_set, val_set = new
                if len(val_set) != len(self.val_set):
                    self.restart_validation_bookkeeping(len(self.val_set), len(val_set))
                self.val_set = val_set
        if self.bad_epochs >= opt.early_stop:
            self.stop_reason = f"early stop: {self.bad_epochs} epochs without improvement"

    @staticmethod
    def _append_csv(path: Path, row: dict) -> None:
        new = not path.exists()
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            if new:
                w.writeheader()
            w.writerow(row)

    def plot(self) -> Path | None:
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            return None
        steps = _read_csv(self.out / "steps.csv")
        if not steps and not self.history:
            return None
        fig, axes = plt.subplots(1, 3, figsize=(15, 4))
        if steps:
            x = [int(r["step"]) for r in steps]
            for t in (*self.tasks, "total"):
                axes[0].plot(x, [float(r[f"loss_{t}"]) for r in steps], label=t, lw=0.8)
            axes[0].set_yscale("log")
            axes[0].set_title("training losses (per step)")
            axes[0].set_xlabel("step")
            axes[0].legend()
            for t in self.tasks:
                axes[2].plot(x, [float(r[f"w_{t}"]) for r in steps], label=t)
            axes[2].set_title("MGN loss weights" if self.spec.adaptive_loss_weights else "loss weights (fixed)")
            axes[2].set_xlabel("step")
            axes[2].legend()
        if self.history:
            e = [r["epoch"] for r in self.history]
            axes[1].plot(e, [r["train_total"] for r in self.history], "o-", label="train")
            axes[1].plot(e, [r["val_total"] for r in self.history], "o-", label="val")
            axes[1].set_title("weighted loss per epoch")
            axes[1].set_xlabel("epoch")
            axes[1].legend()
        fig.tight_layout()
        path = self.out / "loss_curve.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        return path


def _read_csv(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path) as f:
        return list(csv.DictReader(f))

