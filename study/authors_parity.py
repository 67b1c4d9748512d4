"""``deepipc authors-parity``: our ``paper`` DeepIPC, AIM-MT and Huang et al. against the authors' own model code.

    git clone https://github.com/oskarnatan/DeepIPC /path/DeepIPC      # their repository (nothing here fetches it)
    deepipc authors-parity --authors /path/DeepIPC [--models deepipc,aim-mt,huang] [--seed 0] [--json]

For each model, the authors' class (``xr14/model.py`` ``xr14``, ``aim_mt/model.py`` ``aim_mt``, ``huang/model.py``
``huang``) is built with their ``config.GlobalConfig`` and random weights: their ``pretrained=True`` is turned into
``weights=None``, so nothing downloads, and the BatchNorm statistics are taken from one pass of the test input so the
activations stay of order 1.
Its state dict is renamed by our ``convert_authors_state_dict`` and loaded into our ``paper`` config with
``strict=True``: every one of their tensors has exactly one place in ours, with the same shape. Both then run in
eval mode on the same input, and every output is compared:

- DeepIPC (their ``xr14``, with their config's frame buffer and waypoint count set to the paper's one frame and 3
  waypoints), 256x512 RGB 0..255 (``rgb_normalization="deepipc_code_bgr255"``), a point cloud with NaN/+inf/-inf
  codes (theirs as their loader makes it, ``nan_to_num(nan=0, posinf=39.99999, neginf=0.2)``, ours raw), two route
  points and wheel speeds (theirs as magnitudes, as their loader stores them): segmentation logits and
  probabilities, the BEV semantic map, the waypoints, the MLP's steering and throttle; then their
  ``mlp_pid_control`` and our :class:`~deepipc.control.DeepIPCController` (Algorithm 1, with their config's policy
  weights and wheel radius) through the same 30 steps. Their segmentation head is scaled to logits within +-8 first:
  at random weights' logits in the hundreds, float32's sigmoid ties several classes at exactly 1, and their class
  map (the argmax of those probabilities) then differs from ours (the argmax of the logits) by tie-breaking alone.
- AIM-MT, 256x512 RGB 0..255 (their normaliser takes raw values, so ours runs ``rgb_normalization=
  "deepipc_code_bgr255"``) and two route points: segmentation probabilities, depth (0..1 units), the 4 waypoints.
  Then their ``pid_control`` and our :class:`~deepipc.aim_mt.AIMMTController` are stepped through the same
  sequence of waypoints and speeds (both are stateful): steering and throttle.
- Huang et al., RGB and a depth map in metres with NaN/+inf/-inf codes: theirs gets the depth as their loader makes
  it (``huang/data.py``: ``nan_to_num(nan=0, posinf=39.99999, neginf=0.2) / max_depth``), ours the metres, so our
  replacement of invalid values is checked too; one sample per command (straight, left, right): segmentation
  probabilities, steering and throttle.

Prints the largest absolute difference of each output and exits 1 when one exceeds ``--tol`` (relative to the
output's largest value where that is above 1), 2 when the comparison cannot be made (the folder, a file or
torchvision missing), with the reason in one line.

Their code imports torchvision (its ResNets and ``Normalize``); this project does not depend on it (see
:mod:`deepipc.resnet`). Install the build made for the installed torch. A wheel built for another torch fails in its
package ``__init__`` (registering its C operators); ``models`` and ``transforms`` are pure Python and need none of
them, so that case falls back to importing those two subpackages without the package ``__init__`` (said on stderr).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import sys
import types
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

MODELS = ("deepipc", "aim-mt", "huang")
# Their folder and class name per model.
AUTHORS_CLASS = {"deepipc": ("xr14", "xr14"), "aim-mt": ("aim_mt", "aim_mt"), "huang": ("huang", "huang")}
DEFAULT_TOL = 1e-5  # float32 through ~100 layers: a few 1e-7 relative here; a misplaced tensor is off by far more


class ParityError(RuntimeError):
    """The comparison cannot be made; the message says what is missing."""


@dataclass(frozen=True)
class Difference:
    model: str
    output: str
    max_abs: float
    scale: float  # the largest absolute value of the authors' output

    def within(self, tol: float) -> bool:
        """|theirs - ours| <= tol, relative to the output's scale where that is above 1 (float32 rounds relative)."""
        return self.max_abs <= tol * max(1.0, self.scale)


# --- the authors' code ---------------------------------------------------------------------------------------------

def import_torchvision() -> tuple[types.ModuleType, types.ModuleType]:
    """(torchvision.models, torchvision.transforms); ParityError when torchvision is not installed."""
    try:
        import torchvision.models as models
        import torchvision.transforms as transforms
        return models, transforms
    except ImportError as e:
        if importlib.util.find_spec("torchvision") is None:
            raise ParityError("the authors' models import torchvision, which is not installed: install the build "
                              "made for this torch (e.g. pip install --no-deps torchvision==<its pair>)") from e
        first = e
    except RuntimeError as e:  # the C operators of a wheel built for another torch
        first = e
    spec = importlib.util.find_spec("torchvision")
    for name in [n for n in sys.modules if n == "torchvision" or n.startswith("torchvision.")]:
        del sys.modules[name]
    sys.modules["torchvision"] = importlib.util.module_from_spec(spec)  # its __path__ and __spec__, not executed
    print(f"torchvision's package __init__ failed ({type(first).__name__}: {str(first)[:120]}); using its "
          f"pure-Python models and transforms without it", file=sys.stderr)
    import torchvision.models as models
    import torchvision.transforms as transforms
    return models, transforms


class _NoDownload:
    """Stands for ``torchvision.models`` in the authors' module: every builder gets ``weights=None`` whatever
    ``pretrained`` says, so their ``resnet34(pretrained=True)`` builds the architecture and downloads nothing."""

    def __init__(self, models: types.ModuleType) -> None:
        self._models = models

    def __getattr__(self, name: str):
        build = getattr(self._models, name)

        def without_weights(*args, pretrained: bool = False, **kwargs):
            kwargs.pop("weights", None)
            return build(*args, weights=None, **kwargs)

        return without_weights


def _load_module(path: Path, name: str) -> types.ModuleType:
    if not path.is_file():
        raise ParityError(f"{path}: not found (is --authors the root of the authors' DeepIPC repository?)")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def authors_model(root: Path, model: str, seed: int):
    """(their nn.Module in eval mode with random weights and BatchNorm statistics, their GlobalConfig)."""
    import torch

    folder, cls = AUTHORS_CLASS[model]
    tv_models, _ = import_torchvision()
    config = _load_module(root / folder / "config.py", f"authors_{folder}_config").GlobalConfig()
    module = _load_module(root / folder / "model.py", f"authors_{folder}_model")
    module.models = _NoDownload(tv_models)
    torch.manual_seed(seed)
    return getattr(module, cls)(config, "cpu").eval(), config


def settle_batchnorm(net, forward, seed: int, spread: float = 1.0) -> None:
    """BatchNorm statistics from one pass of ``forward()`` in train mode, then scales, shifts, means and variances
    moved at random, so eval mode is neither the identity nor the exact batch statistics, and the activations stay
    of order 1 (random kernels on raw 0..255 inputs otherwise grow to ~1e5, where a sigmoid hides any difference).
    ``spread`` scales the moves: a deep EfficientNet compounds them over its ~80 BatchNorms."""
    import torch
    from torch import nn

    norms = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # the cumulative average: after one pass, that batch's statistics
    net.train()
    with torch.no_grad():
        forward()
    net.eval()
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for m in norms:
            n = m.num_features
            m.weight.copy_(1.0 + spread * (torch.rand(n, generator=g) - 0.5))
            m.bias.copy_(spread * 0.1 * torch.randn(n, generator=g))
            m.running_mean.add_(spread * 0.1 * m.running_var.sqrt() * torch.randn(n, generator=g))
            m.running_var.mul_(1.0 + spread * 0.4 * (torch.rand(n, generator=g) - 0.5))
            m.momentum = 0.1


# --- the comparisons -----------------------------------------------------------------------------------------------

def _diff(model: str, output: str, theirs, ours) -> Difference:
    import torch

    a = torch.as_tensor(theirs, dtype=torch.float64)
    b = torch.as_tensor(ours, dtype=torch.float64)
    if a.shape != b.shape:
        raise AssertionError(f"{model} {output}: their shape {tuple(a.shape)} against our {tuple(b.shape)}")
    return Difference(model, output, float((a - b).abs().max()), float(a.abs().max()))


@contextlib.contextmanager
def _captured(module):
    """The outputs ``module`` gives while the block runs (a forward hook, removed after)."""
    outputs = []
    handle = module.register_forward_hook(lambda _m, _i, out: outputs.append(out.detach()))
    try:
        yield outputs
    finally:
        handle.remove()


def compare_aim_mt(root: Path, seed: int) -> list[Difference]:
    import torch

    from deepipc import aim_mt

    theirs, their_config = authors_model(root, "aim-mt", seed)
    ours = aim_mt.AIMMT(replace(aim_mt.PAPER, rgb_normalization="deepipc_code_bgr255"))
    c = ours.config
    g = torch.Generator().manual_seed(seed + 2)
    rgb = torch.rand(2, 3, c.input_height, c.input_width, generator=g) * 255.0
    route = (torch.rand(2, 2, 2, generator=g) - 0.5) * 20.0
    settle_batchnorm(theirs, lambda: theirs([rgb], route[:, 0], route[:, 1]), seed)
    ours.load_state_dict(aim_mt.convert_authors_state_dict(theirs.state_dict()), strict=True)
    ours.eval()
    with torch.no_grad(), _captured(theirs.final_ss_f) as logits:
        segs, deps, wps = theirs([rgb], route[:, 0], route[:, 1])
        out = ours(rgb, route)
    diffs = [_diff("aim-mt", "seg logits", logits[0], out.seg_logits),
             _diff("aim-mt", "seg probs", segs[0], out.seg_probs), _diff("aim-mt", "depth", deps[0], out.depth),
             _diff("aim-mt", "waypoints", wps, out.waypoints)]

    # The controllers, stepped through the same 30 waypoint sets and wheel speeds (their PIDs keep a history).
    controller = aim_mt.AIMMTController()
    rng = np.random.default_rng(seed + 3)
    st_theirs, st_ours = [], []
    for _ in range(30):
        waypoints = np.cumsum(rng.normal([0.0, 0.8], [0.4, 0.4], size=(4, 2)), axis=0).astype(np.float32)
        wheels = rng.uniform(-2.0, 8.0, size=2)
        # their linear_velo is what their test.py passes: the mean of |left| and |right| times the wheel radius
        steering, throttle, _ = theirs.pid_control(torch.from_numpy(waypoints)[None],
                                                   float(np.mean(np.abs(wheels)) * their_config.wheel_radius))
        d = controller.step(waypoints, wheels)
        st_theirs.append((steering, throttle))
        st_ours.append((d.steering, d.throttle))
    st_theirs, st_ours = np.array(st_theirs), np.array(st_ours)
    diffs += [_diff("aim-mt", "pid steering", st_theirs[:, 0], st_ours[:, 0]),
              _diff("aim-mt", "pid throttle", st_theirs[:, 1], st_ours[:, 1])]
    return diffs


def compare_huang(root: Path, seed: int) -> list[Difference]:
    import torch

    from deepipc import huang

    theirs, their_config = authors_model(root, "huang", seed)
    ours = huang.Huang(huang.PAPER)
    c = ours.config
    g = torch.Generator().manual_seed(seed + 2)
    rgb = torch.rand(3, 3, c.input_height, c.input_width, generator=g) * 255.0
    depth = 0.2 + torch.rand(3, 1, c.input_height, c.input_width, generator=g) * 39.7
    codes = torch.rand(depth.shape, generator=g)
    depth[codes < 0.02] = float("nan")
    depth[(codes >= 0.02) & (codes < 0.04)] = float("inf")
    depth[(codes >= 0.04) & (codes < 0.05)] = float("-inf")
    # huang/data.py's depth: nan -> 0, +inf -> 39.99999, -inf -> 0.2, then / max_depth
    their_depth = torch.from_numpy(np.nan_to_num(depth.numpy(), nan=0.0, posinf=39.99999, neginf=0.2)
                                   / their_config.max_depth).to(torch.float32)
    command = torch.tensor([0, 1, 2])  # straight, left, right: every branch
    settle_batchnorm(theirs, lambda: theirs([rgb], [their_depth], command), seed)
    ours.load_state_dict(huang.convert_authors_state_dict(theirs.state_dict()), strict=True)
    ours.eval()
    # their last ConvBlock ends in a Sigmoid: the logits are what its 1x1 conv gives
    with torch.no_grad(), _captured(theirs.final_ss_f.conv_block1[0]) as logits:
        segs, steering, throttle = theirs([rgb], [their_depth], command)
        out = ours(rgb, depth, command)
    return [_diff("huang", "seg logits", logits[0], out.seg_logits),
            _diff("huang", "seg probs", segs[0], out.seg_probs), _diff("huang", "steering", steering, out.steering),
            _diff("huang", "throttle", throttle, out.throttle)]


def compare_deepipc(root: Path, seed: int) -> list[Difference]:
    import torch

    from deepipc import config as dc
    from deepipc import control, model

    theirs, their_config = authors_model(root, "deepipc", seed)
    ours = model.DeepIPC(replace(dc.PAPER, rgb_normalization="deepipc_code_bgr255"))
    c = ours.config
    # their config.py drives with a buffer of 3 frames and 3 waypoints; the paper's model (and ours) takes one frame
    their_config.seq_len, their_config.pred_len = 1, c.num_waypoints
    g = torch.Generator().manual_seed(seed + 2)
    n, h, w = 2, c.input_height, c.input_width
    rgb = torch.rand(n, 3, h, w, generator=g) * 255.0
    # a point cloud (X right, Y down, Z forward, metres) reaching past the BEV's 24 m, with the ZED's NaN/inf codes
    cloud = torch.stack([(torch.rand(n, h, w, generator=g) - 0.5) * 60.0, torch.rand(n, h, w, generator=g),
                         0.2 + torch.rand(n, h, w, generator=g) * 39.7], dim=1)
    codes = torch.rand(n, 1, h, w, generator=g).expand(n, 3, h, w)
    cloud[codes < 0.02] = float("nan")
    cloud[(codes >= 0.02) & (codes < 0.04)] = float("inf")
    cloud[(codes >= 0.04) & (codes < 0.05)] = float("-inf")
    # xr14/data.py's point cloud: nan -> 0, +inf -> 39.99999, -inf -> 0.2; x and z as (B, 1, H, W)
    their_cloud = torch.from_numpy(np.nan_to_num(cloud.numpy(), nan=0.0, posinf=39.99999, neginf=0.2))
    xs, zs = their_cloud[:, 0:1], their_cloud[:, 2:3]
    route = (torch.rand(n, 2, 2, generator=g) - 0.5) * 20.0
    wheels = (torch.rand(n, 2, generator=g) - 0.3) * 8.0  # some negative: their loader stores magnitudes
    args = ([rgb], [xs], [zs], route[:, 0], route[:, 1], wheels.abs())
    settle_batchnorm(theirs, lambda: theirs(*args), seed, spread=0.2)
    # Random weights give logits in the hundreds, where float32's sigmoid is exactly 1 for several classes at once:
    # their class map, the argmax of those probabilities, then breaks the ties by class index and ours (the
    # argmax of the logits) does not (docs/parity.md). A trained network is rarely that sure of two classes, so
    # the head is scaled to logits within +-8, where the two argmaxes agree unless the network's outputs differ.
    head = theirs.final_ss_f.conv_block1[0]
    with torch.no_grad(), _captured(head) as logits:
        theirs(*args)
    k = 8.0 / float(logits[0].abs().max())
    with torch.no_grad():
        head.weight.mul_(k)
        head.bias.mul_(k)
    ours.load_state_dict(model.convert_authors_state_dict(theirs.state_dict()), strict=True)
    ours.eval()
    with torch.no_grad(), _captured(theirs.final_ss_f.conv_block1[0]) as logits:
        segs, wps, steering, throttle, bevs = theirs(*args)
        out = ours(rgb, cloud, route, wheels)
    mlp_steering, mlp_throttle = model.mlp_controls(out.control_raw)
    diffs = [_diff("deepipc", "seg logits", logits[0], out.seg_logits),
             _diff("deepipc", "seg probs", segs[0], torch.sigmoid(out.seg_logits)),
             _diff("deepipc", "BEV map", bevs[0], out.bev), _diff("deepipc", "waypoints", wps, out.waypoints),
             _diff("deepipc", "mlp steering", steering.clamp(-1, 1), mlp_steering),
             _diff("deepipc", "mlp throttle", throttle.clamp(0, 1), mlp_throttle)]

    # Algorithm 1, stepped through the same 30 waypoint sets, MLP commands and wheel speeds (the PIDs keep a
    # history), with their config's constants: its policy weights and wheel radius
    cw_pid, cw_mlp = their_config.cw_pid, their_config.cw_mlp
    controller = control.DeepIPCController(
        replace(control.ControlConfig(), wheel_radius_m=their_config.wheel_radius),
        control.PolicyWeights(mlp_steering=cw_mlp[0], pid_steering=cw_pid[0], mlp_throttle=cw_mlp[1],
                              pid_throttle=cw_pid[1]))
    rng = np.random.default_rng(seed + 3)
    st_theirs, st_ours = [], []
    for _ in range(30):
        waypoints = np.cumsum(rng.normal([0.0, 0.8], [0.4, 0.4], size=(3, 2)), axis=0).astype(np.float32)
        wheels_np = np.abs(rng.uniform(-2.0, 8.0, size=2))
        mlp = (float(rng.uniform(-1, 1)), float(rng.uniform(0, 1)))
        s_t, t_t, _ = theirs.mlp_pid_control(torch.from_numpy(waypoints)[None], wheels_np, torch.tensor(mlp[0]),
                                             torch.tensor(mlp[1]))
        d = controller.step(waypoints, mlp[0], mlp[1], wheels_np)
        st_theirs.append((s_t, t_t))
        st_ours.append((d.steering, d.throttle))
    st_theirs, st_ours = np.array(st_theirs), np.array(st_ours)
    return diffs + [_diff("deepipc", "policy steering", st_theirs[:, 0], st_ours[:, 0]),
                    _diff("deepipc", "policy throttle", st_theirs[:, 1], st_ours[:, 1])]


COMPARISONS = {"deepipc": compare_deepipc, "aim-mt": compare_aim_mt, "huang": compare_huang}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--authors", required=True,
                   help="root of the authors' DeepIPC repository (xr14/, aim_mt/, huang/ in it)")
    p.add_argument("--models", default=",".join(MODELS), help=f"comma-separated, of {', '.join(MODELS)}")
    p.add_argument("--seed", type=int, default=0, help="seed of the weights and inputs")
    p.add_argument("--tol", type=float, default=DEFAULT_TOL,
                   help="largest difference allowed, relative to the output's largest value where that is above 1")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default torch's)")
    p.add_argument("--json", action="store_true", help="print the differences as one JSON line, last")


def run(args: argparse.Namespace) -> int:
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    unknown = sorted(set(models) - set(MODELS))
    if unknown or not models:
        print(f"--models: {unknown or 'none given'} not of {', '.join(MODELS)}", file=sys.stderr)
        return 2
    root = Path(args.authors)
    if not root.is_dir():
        print(f"--authors {root}: not a folder", file=sys.stderr)
        return 2
    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
    try:
        diffs = [d for m in models for d in COMPARISONS[m](root, args.seed)]
    except ParityError as e:
        print(e, file=sys.stderr)
        return 2
    failed = [d for d in diffs if not d.within(args.tol)]
    for d in diffs:
        print(f"{d.model:7s} {d.output:12s} max |theirs - ours| {d.max_abs:.3g} (their largest {d.scale:.3g})"
              f"{'  > --tol' if d in failed else ''}")
    print(f"{'FAILED' if failed else 'ok'}: {len(diffs) - len(failed)} of {len(diffs)} outputs within {args.tol:g}",
          file=sys.stderr)
    if args.json:
        print(json.dumps({"tol": args.tol, "seed": args.seed, "ok": not failed,
                          "differences": [vars(d) for d in diffs]}))
    return 1 if failed else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="deepipc authors-parity", description=__doc__.split("\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
