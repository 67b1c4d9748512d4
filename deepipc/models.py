"""The model registry: every driving model of this project, chosen by name (``deepipc``, ``aim-mt``, ``huang``).

One entry of :data:`TABLE` says everything the rest of the project needs to know about a model, so that the
inference API, the checkpoints, ``deepipc train``, both evaluations and the inference node work with any of them:

- ``config_class`` and ``presets`` (``paper``, ``lite``, ``tiny``), ``network`` (built from a config);
- ``inputs``: what it reads of a sample, a subset of :data:`INPUTS` (depth is the Z channel of the point cloud, which
  the data set and the preprocessing both carry, so no model needs anything they do not already make);
- ``forward(net, batch)``: runs the network on a batch in the data set's layout (``rgb`` (B,3,H,W) 0..255,
  ``point_cloud`` (B,3,H,W), ``route_points`` (B,2,2), ``wheel_speeds`` (B,2)) and returns its own output;
- ``losses(output, batch)``: its unweighted task losses against the data set's targets, ``loss_weights`` their
  weights (``adaptive_loss_weights``: DeepIPC's are MGN's starting point, adapted during training; the baselines'
  stay fixed), ``load_imagenet(net, path)``;
- ``outputs(output)``: the common :class:`ModelOutputs` (segmentation, waypoints if any, direct steering and throttle
  if any), which the evaluations and the predictor read;
- ``controller(control_config, policy_weights)``: the stateful controller turning one frame's outputs into commands
  (DeepIPC: Algorithm 1's PID+MLP policy; AIM-MT: the PIDs only; Huang: the branch Algorithm 2 chose, clipped);
- ``backends``: the inference backends it has. DeepIPC's ONNX/OpenVINO export (``deepipc.backends``) is its own
  two-graph split (perception with the BEV scatter, then driving; OpenVINO fp32, bf16, int8); the baselines are
  exported whole, as one graph (:mod:`deepipc.single_graph`), to ONNX Runtime (fp32) and OpenVINO (fp32, bf16 where
  the CPU has it), compiled and cached as DeepIPC's graphs are (:class:`deepipc.runtime.OpenVinoCompiled`), and
  ``precision='auto'`` judges them by DeepIPC's rule on the outputs each has (:mod:`deepipc.precision`). Asking
  for a backend a model lacks raises :class:`BackendUnavailableError`; ``fast`` means the fastest one the model
  has: OpenVINO for every model where it is installed.

:func:`build_registry` checks every entry when this module is imported and raises :class:`RegistryError` naming the
model and the missing or malformed piece, so a broken entry never gets as far as a training run.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np
import torch
from torch import Tensor, nn

from . import aim_mt, huang
from . import config as deepipc_config
from .control import ControlConfig, DeepIPCController, PolicyWeights
from .losses import DrivingTargets, task_losses
from .model import DeepIPC
from .resnet import ResNetSpec

INPUTS = ("rgb", "point_cloud", "depth", "route_points", "wheel_speeds")
BACKEND_NAMES = ("eager", "onnxruntime", "openvino")
DEFAULT_MODEL = "deepipc"  # what a checkpoint without a model name holds (every checkpoint before the registry)

REQUIRED = ("config_class", "presets", "network", "inputs", "forward", "losses", "loss_weights",
            "adaptive_loss_weights", "outputs", "controller", "backends", "load_imagenet", "description")


class RegistryError(ValueError):
    """A registry entry lacks a piece or has a malformed one; the message names the model and the piece."""


class UnknownModelError(ValueError):
    """A model name that is not in the registry."""


class BackendUnavailableError(ValueError):
    """A model asked to run on a backend it does not have."""


@dataclass(frozen=True)
class ModelOutputs:
    """The part of every model's output that evaluations and the predictor read (batch first)."""

    seg_logits: Tensor  # (B, C, H, W); sigmoid gives the per-class probabilities
    waypoints: Tensor | None  # (B, N, 2) metres, x right / y forward; None for a model without waypoints
    steering: Tensor | None  # (B,) the network's own steering (DeepIPC's MLP, Huang's branch); None if it has none
    throttle: Tensor | None

    @property
    def seg_probs(self) -> Tensor:
        return torch.sigmoid(self.seg_logits)


@dataclass(frozen=True)
class Decision:
    """A baseline controller's commands, with the fields :class:`deepipc.control.ControlDecision` has for DeepIPC.
    A model without one of the two agents repeats its final command in that agent's fields (``agents`` says which
    it has), so every plan carries the same fields whatever drove it."""

    steering: float
    throttle: float
    mlp_steering: float
    mlp_throttle: float
    pid_steering: float
    pid_throttle: float
    agents: tuple[str, ...]
    detail: Any = None  # the model's own decision (AIM-MT's PIDDecision, Huang's branch index)


@dataclass(frozen=True)
class ModelSpec:
    name: str
    config_class: type
    presets: Mapping[str, Any]
    network: type
    inputs: tuple[str, ...]
    forward: Callable[[nn.Module, Mapping[str, Tensor]], Any]
    losses: Callable[[Any, Mapping[str, Tensor]], dict[str, Tensor]]
    loss_weights: Mapping[str, float]
    adaptive_loss_weights: bool
    outputs: Callable[[Any], ModelOutputs]
    controller: Callable[[ControlConfig | None, PolicyWeights | None], Any]
    backends: tuple[str, ...]
    load_imagenet: Callable[[nn.Module, str], Any]
    description: str

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(self.loss_weights)

    def get_config(self, config):
        """A preset name or a config of this model -> the config."""
        if isinstance(config, self.config_class):
            return config
        if isinstance(config, str):
            try:
                return self.presets[config]
            except KeyError:
                raise ValueError(f"unknown {self.name} config {config!r}; presets are {sorted(self.presets)}") from None
        raise ValueError(f"{self.name} needs a preset name or a {self.config_class.__name__}, got {config!r}")

    def build(self, config) -> nn.Module:
        return self.network(self.get_config(config))

    def config_from_dict(self, data: Mapping[str, Any]):
        if self.config_class is deepipc_config.DeepIPCConfig:
            return deepipc_config.DeepIPCConfig.from_dict(data)
        return dataclass_from_dict(self.config_class, data)

    @property
    def outputs_provided(self) -> tuple[str, ...]:
        return _PROVIDES[self.name]


def dataclass_from_dict(cls, data: Mapping[str, Any]):
    """A frozen config dataclass from its ``to_dict()`` (nested :class:`ResNetSpec` and tuples restored);
    ValueError naming unknown or malformed fields."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{cls.__name__} must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {unknown}")
    kwargs = {}
    for key, value in data.items():
        if key == "encoder" and isinstance(value, Mapping):
            value = ResNetSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ValueError(f"{cls.__name__}: {exc}") from exc


# --- DeepIPC -------------------------------------------------------------------------------------------------------

def _deepipc_forward(net, b):
    return net(b["rgb"], b["point_cloud"], b["route_points"], b["wheel_speeds"])


def _deepipc_losses(out, b):
    return task_losses(out, DrivingTargets(b["seg"], b["waypoints"], b["steering"], b["throttle"]))


def _deepipc_outputs(out) -> ModelOutputs:
    return ModelOutputs(out.seg_logits, out.waypoints, out.mlp_steering, out.mlp_throttle)


# --- AIM-MT --------------------------------------------------------------------------------------------------------

def _depth_m(b) -> Tensor:
    """(B, 1, H, W) depth in metres: the Z channel of the point cloud (the recorded depth, its codes replaced)."""
    return b["point_cloud"][:, 2:3]


def _aim_forward(net, b):
    return net(b["rgb"], b["route_points"])


def _aim_losses(out, b):
    if out.waypoints.shape != b["waypoints"].shape:
        raise ValueError(f"AIM-MT predicts {out.waypoints.shape[1]} waypoints but the data set has "
                         f"{b['waypoints'].shape[1]}: use a config whose num_waypoints matches the data set")
    losses = aim_mt.aim_mt_losses(out, aim_mt.AIMMTTargets(b["seg"], _depth_m(b), b["waypoints"]))
    return {k: losses[k] for k in ("seg", "depth", "wp")}


def _aim_outputs(out) -> ModelOutputs:
    return ModelOutputs(out.seg_logits, out.waypoints, None, None)


class AIMMTDriver:
    """AIM-MT's PID-only controller behind the common ``step(waypoints, steering, throttle, wheel_speeds)``."""

    agents = ("pid",)
    weights = None  # no MLP policy to mix

    def __init__(self, control_config: ControlConfig | None = None, policy_weights: PolicyWeights | None = None):
        self.pid = aim_mt.AIMMTController(control_config)

    def reset(self) -> None:
        self.pid.reset()

    def step(self, waypoints, steering, throttle, wheel_speeds) -> Decision:
        d = self.pid.step(np.asarray(waypoints), wheel_speeds)
        return Decision(d.steering, d.throttle, d.steering, d.throttle, d.pid_steering, d.pid_throttle,
                        self.agents, d)


# --- Huang et al. --------------------------------------------------------------------------------------------------

def _huang_forward(net, b):
    # Algorithm 2 in Python, unless the caller chose the branch already (the exported graph takes it as an input)
    command = b["command"] if "command" in b else huang.commands_from_route_points(b["route_points"])
    return net(b["rgb"], _depth_m(b), command)


def _huang_losses(out, b):
    losses = huang.huang_losses(out, huang.HuangTargets(b["seg"], b["steering"], b["throttle"]))
    return {k: losses[k] for k in ("seg", "st", "th")}


def _huang_outputs(out) -> ModelOutputs:
    return ModelOutputs(out.seg_logits, None, out.steering, out.throttle)


class HuangDriver:
    """Huang et al.: the selected branch's steering and throttle, clipped to the command ranges; no PID."""

    agents = ("mlp",)
    weights = None

    def __init__(self, control_config: ControlConfig | None = None, policy_weights: PolicyWeights | None = None):
        self.max_throttle = 1.0

    def reset(self) -> None:
        pass  # stateless

    def step(self, waypoints, steering, throttle, wheel_speeds) -> Decision:
        if not (math.isfinite(steering) and math.isfinite(throttle)):
            raise ValueError(f"Huang's network gave non-finite controls: steering {steering}, throttle {throttle}")
        st = float(np.clip(steering, -1.0, 1.0))
        th = float(np.clip(throttle, 0.0, self.max_throttle))
        return Decision(st, th, st, th, st, th, self.agents)


# --- the table -----------------------------------------------------------------------------------------------------

TABLE: dict[str, dict[str, Any]] = {
    "deepipc": dict(
        config_class=deepipc_config.DeepIPCConfig, presets=deepipc_config.PRESETS, network=DeepIPC,
        inputs=("rgb", "point_cloud", "route_points", "wheel_speeds"),
        forward=_deepipc_forward, losses=_deepipc_losses,
        loss_weights={"seg": 1.0, "wp": 1.0, "st": 1.0, "th": 1.0}, adaptive_loss_weights=True,
        outputs=_deepipc_outputs, controller=DeepIPCController,
        backends=BACKEND_NAMES, load_imagenet=lambda net, path: net.load_imagenet_rgb_encoder(path),
        description="DeepIPC: RGB + point cloud (BEV), waypoints and MLP controls, PID+MLP policy (Algorithm 1)"),
    "aim-mt": dict(
        config_class=aim_mt.AIMMTConfig, presets=aim_mt.PRESETS, network=aim_mt.AIMMT,
        inputs=("rgb", "route_points", "wheel_speeds"),
        forward=_aim_forward, losses=_aim_losses,
        loss_weights={"seg": 1.0, "depth": 1.0, "wp": 1.0}, adaptive_loss_weights=False,
        outputs=_aim_outputs, controller=AIMMTDriver,
        backends=BACKEND_NAMES, load_imagenet=lambda net, path: net.load_imagenet_encoder(path),
        description="AIM-MT: RGB, segmentation and depth decoders as extra supervision, GRU waypoints, PID only"),
    "huang": dict(
        config_class=huang.HuangConfig, presets=huang.PRESETS, network=huang.Huang,
        inputs=("rgb", "depth", "route_points"),
        forward=_huang_forward, losses=_huang_losses,
        loss_weights=dict(huang.LOSS_WEIGHTS), adaptive_loss_weights=False,
        outputs=_huang_outputs, controller=HuangDriver,
        backends=BACKEND_NAMES, load_imagenet=lambda net, path: net.load_imagenet_encoder(path),
        description="Huang et al.: RGB-D fused at the input, segmentation decoder, command branches (Algorithm 2)"),
}

# Which common outputs each model has (waypoints, controls), for callers that must know before running it.
_PROVIDES = {"deepipc": ("waypoints", "controls"), "aim-mt": ("waypoints",), "huang": ("controls",)}


def build_registry(table: Mapping[str, Mapping[str, Any]]) -> dict[str, ModelSpec]:
    """Check every entry and build the specs; :class:`RegistryError` names the model and the piece wrong."""
    out = {}
    for name, entry in table.items():
        if not isinstance(name, str) or not name:
            raise RegistryError(f"registry: model names must be non-empty strings, got {name!r}")
        missing = [k for k in REQUIRED if entry.get(k) is None]
        if missing:
            raise RegistryError(f"model {name!r}: the registry entry lacks {', '.join(missing)}")
        unknown = sorted(set(entry) - set(REQUIRED))
        if unknown:
            raise RegistryError(f"model {name!r}: unknown registry fields {unknown}")
        for k in ("network", "forward", "losses", "outputs", "controller", "load_imagenet"):
            if not callable(entry[k]):
                raise RegistryError(f"model {name!r}: {k} must be callable, got {entry[k]!r}")
        bad_inputs = sorted(set(entry["inputs"]) - set(INPUTS))
        if not entry["inputs"] or bad_inputs:
            raise RegistryError(f"model {name!r}: inputs must be a non-empty subset of {INPUTS}, got "
                                f"{entry['inputs']!r}")
        if not entry["presets"] or not all(isinstance(c, entry["config_class"]) for c in entry["presets"].values()):
            raise RegistryError(f"model {name!r}: presets must be non-empty and all {entry['config_class'].__name__}")
        lw = entry["loss_weights"]
        if not lw or not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in lw.values()):
            raise RegistryError(f"model {name!r}: loss_weights must map task names to positive numbers, got {lw!r}")
        backends = tuple(entry["backends"])
        if "eager" not in backends or set(backends) - set(BACKEND_NAMES):
            raise RegistryError(f"model {name!r}: backends must include 'eager' and be among {BACKEND_NAMES}, "
                                f"got {backends!r}")
        out[name] = ModelSpec(name=name, **{**entry, "inputs": tuple(entry["inputs"]), "backends": backends})
    return out


REGISTRY: dict[str, ModelSpec] = build_registry(TABLE)
MODEL_NAMES = tuple(REGISTRY)


def get_spec(name: str | None) -> ModelSpec:
    """The spec of model ``name`` (None: the default, DeepIPC)."""
    name = DEFAULT_MODEL if name is None else name
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise UnknownModelError(f"unknown model {name!r}; the registry has {list(MODEL_NAMES)}") from None


def spec_of(network: nn.Module) -> ModelSpec:
    """The spec whose network class ``network`` is."""
    for spec in REGISTRY.values():
        if type(network) is spec.network:
            return spec
    raise UnknownModelError(f"{type(network).__name__} is not the network of any registered model "
                            f"{list(MODEL_NAMES)}")


def config_differences(expected, got) -> list[str]:
    if hasattr(expected, "differences"):
        return list(expected.differences(got))
    a, b = expected.to_dict(), got.to_dict()
    return [f"{k}: {a.get(k)!r} != {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


# --- the eager backend of the models without an export -------------------------------------------------------------

class EagerModelBackend:
    """Runs any registered model eagerly on preprocessed inputs (HWC, batch of one) through its ``forward`` and
    ``outputs``: the backend of the models whose export :mod:`deepipc.backends` does not cover. (DeepIPC keeps its own
    :class:`deepipc.backends.EagerBackend`, the reference its exported graphs are checked against.)"""

    name = "eager"
    precision = "fp32"

    def __init__(self, network: nn.Module) -> None:
        self.spec = spec_of(network)
        self.model = network.eval()
        self.config = network.config

    @torch.no_grad()
    def run(self, inputs):
        from .bev import class_map_from_logits
        from .runtime import RawOutputs

        batch = {"rgb": torch.from_numpy(inputs.rgb).permute(0, 3, 1, 2).to(torch.float32),
                 "point_cloud": torch.from_numpy(inputs.point_cloud).permute(0, 3, 1, 2),
                 "route_points": torch.from_numpy(inputs.route_points),
                 "wheel_speeds": torch.from_numpy(inputs.wheel_speeds)}
        out = self.spec.outputs(self.spec.forward(self.model, batch))
        seg = class_map_from_logits(out.seg_logits)[0].to(torch.uint8).numpy()
        wp = (out.waypoints[0].numpy().astype(np.float32) if out.waypoints is not None
              else np.zeros((0, 2), np.float32))
        return RawOutputs(seg_class=seg, waypoints=wp,
                          mlp_steering=float(out.steering[0]) if out.steering is not None else math.nan,
                          mlp_throttle=float(out.throttle[0]) if out.throttle is not None else math.nan)

    def warmup(self, runs: int = 3) -> None:
        from .observation import NetworkInputs

        c = self.config
        blank = NetworkInputs(rgb=np.zeros((1, c.input_height, c.input_width, 3), np.uint8),
                              point_cloud=np.zeros((1, c.input_height, c.input_width, 3), np.float32),
                              route_points=np.zeros((1, 2, 2), np.float32), wheel_speeds=np.zeros((1, 2), np.float32))
        for _ in range(runs):
            self.run(blank)


def resolve_model_backend(spec: ModelSpec, backend: str) -> str:
    """The backend ``spec``'s model runs on when ``backend`` is asked for: 'fast' is the fastest it has; a named
    backend it lacks raises :class:`BackendUnavailableError`."""
    from .runtime import FAST_BACKEND_PREFERENCE, openvino_available, resolve_backend_name

    if backend == "fast":
        usable = [b for b in FAST_BACKEND_PREFERENCE if b in spec.backends
                  and (b != "openvino" or openvino_available())]
        return usable[0] if usable else "eager"
    name = resolve_backend_name(backend)
    if name not in spec.backends:
        raise BackendUnavailableError(
            f"model {spec.name!r} has the backends {list(spec.backends)} only, not {backend!r}")
    return name
