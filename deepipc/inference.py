"""One call from a raw observation to driving commands: the API the inference node uses.

    from deepipc.inference import Predictor
    from deepipc.observation import Observation

    predictor = Predictor.load("runs/best.pt", backend="fast")   # or "eager", "onnxruntime", "openvino"
    prediction = predictor(Observation(rgb=frame, depth=depth, intrinsics=K, route_points=rp, wheel_speeds=ws))
    prediction.steering, prediction.throttle, prediction.waypoints

A :class:`Predictor` holds the network (behind a backend), the preprocessing for its config, and the stateful
controller of Algorithm 1 (the PID histories persist across calls; :meth:`Predictor.reset` clears them, e.g. when
the camera generation changes). It is not thread-safe: use one per inference loop.

Threads: on a computer shared with other busy processes (a vehicle runs drivers and nodes beside inference), torch's
OpenMP threads busy-wait for each other and collapse. Measured on this 2-core machine with other work running, lite
eager took ~2000 ms per frame with 2 threads, ~94 ms with 2 threads and ``OMP_WAIT_POLICY=PASSIVE`` in the
environment (it must be set before torch is imported, i.e. by the launcher), and ~57 ms with 1 thread
(``num_threads=1``). OpenVINO did not show the effect (~18-22 ms on the same loaded machine), and the ONNX Runtime
backend disables its spinning.

Start-up: ``Predictor.load`` with a fast backend imports no torch when the checkpoint file was loaded before with
this code (:mod:`deepipc.prepared` records its export): it starts the runtime on the cached graphs, ~1 s here instead
of ~4-6 s, which is most of what a restarted inference node stands still for. ``predictor.model`` (the PyTorch
network) is then loaded from the checkpoint on first use only.

Models: a checkpoint names its model (:mod:`deepipc.models`: ``deepipc``, ``aim-mt``, ``huang``) and
``Predictor.load`` builds that one, with its controller (DeepIPC: Algorithm 1; AIM-MT: the PIDs; Huang: the branch
of Algorithm 2). Every model runs on every backend: the baselines as one exported graph
(:mod:`deepipc.single_graph`) on ONNX Runtime (fp32) and OpenVINO (fp32, bf16 where native, ``auto``; ``fast`` is
OpenVINO for them too); int8 is DeepIPC's only (asked of a baseline it raises
:class:`~deepipc.models.BackendUnavailableError`). A model without waypoints (Huang) gives an
empty (0, 2) ``waypoints``; one without a BEV (both baselines) has ``has_bev`` False.

``Predictor.untrained(config, model=...)`` builds a randomly initialised predictor for pipeline smoke runs; every
:class:`Prediction` it returns has ``untrained=True`` and a ``warning`` string, so nothing downstream can mistake
it for a real model.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import prepared as prepared_cache
from .bev_cells import bev_cell_index, bev_occupancy
from .config import DeepIPCConfig, get_config
from .control import ControlConfig, ControlDecision, DeepIPCController, PolicyWeights
from .observation import FramePreprocessor, Observation
from .runtime import InferenceBackend, OnnxRuntimeBackend, OpenVinoBackend, resolve_backend_name

if TYPE_CHECKING:  # torch-backed types, imported where they are used (see "Start-up" above)
    from .checkpoint import TrainingMetadata
    from .model import DeepIPC

log = logging.getLogger(__name__)

UNTRAINED_WARNING = "UNTRAINED MODEL: randomly initialised weights, outputs are meaningless; never drive with them"


@dataclass(frozen=True)
class Timing:
    preprocess_ms: float
    network_ms: float
    control_ms: float
    total_ms: float


@dataclass
class Prediction:
    """Everything one step produced. Arrays are owned copies.

    ``waypoints``: (N, 2) metres, local frame (x right, y forward), positions +1/+2/+3 s ahead.
    ``steering`` (positive = left) and ``throttle``: the final commands of Algorithm 1; ``control`` has the
    intermediate values (both agents, branch taken, aim point, speeds)."""

    seg_class_map: np.ndarray  # (H, W) uint8 class per pixel of the network input
    waypoints: np.ndarray
    mlp_steering: float
    mlp_throttle: float
    pid_steering: float
    pid_throttle: float
    steering: float
    throttle: float
    control: ControlDecision
    timing: Timing
    backend: str
    precision: str
    config_name: str
    untrained: bool
    warning: str | None = None
    model_name: str = "deepipc"
    # For the lazily computed BEV map.
    _point_cloud: np.ndarray | None = field(default=None, repr=False)
    _bev_grid: DeepIPCConfig | None = field(default=None, repr=False)

    @property
    def has_bev(self) -> bool:
        """Whether this prediction's model has a BEV map (DeepIPC) to show."""
        return self._bev_grid is not None

    def points_of(self, classes) -> tuple[np.ndarray, np.ndarray]:
        """The pixels the network segmented as one of ``classes``, as (N, 2) local points (x right, y forward: the
        camera's X and Z, as the BEV map takes them) with their (N,) class indices; pixels without a finite depth
        or with a depth of 0 are left out (no measurement: NaN, which the BEV map turns into 0)."""
        if self._point_cloud is None:
            raise ValueError(f"this prediction ({self.model_name}) carries no point cloud")
        pc = np.asarray(self._point_cloud)[0]
        seg = self.seg_class_map
        if pc.shape[:2] != seg.shape:
            raise ValueError(f"point cloud {pc.shape[:2]} and class map {seg.shape} differ in size")
        mask = np.isin(seg, np.asarray(classes, dtype=seg.dtype))
        xz = pc[mask][:, (0, 2)]
        ok = np.isfinite(xz).all(axis=1) & (xz[:, 1] > 0.0)
        return xz[ok], seg[mask][ok]

    @cached_property
    def bev_occupancy(self) -> np.ndarray:
        """(C, Hb, Wb) bool: class c seen in cell (row, col). Recomputed from the class map and point cloud with
        the network's projection (NumPy, bit-identical to :class:`~deepipc.bev.BEVProjection`), on first access
        only."""
        if self._point_cloud is None or self._bev_grid is None:
            raise ValueError(f"this prediction ({self.model_name}) carries no BEV grid and point cloud to build "
                             f"the BEV map from")
        c = self._bev_grid
        cells = bev_cell_index(self._point_cloud[0], c.bev_height, c.bev_width, c.bev_lateral_range_m,
                               c.bev_forward_range_m)
        return bev_occupancy(self.seg_class_map, cells, c.num_classes, c.bev_height, c.bev_width)

    @cached_property
    def bev_class_map(self) -> np.ndarray:
        """(Hb, Wb) int16 for display: the highest class index seen in each cell, -1 where no point fell.
        (A cell can hold several classes; :attr:`bev_occupancy` has them all.)"""
        occ = self.bev_occupancy
        num_classes = occ.shape[0]
        # argmax over the reversed class axis finds the highest class present.
        highest = num_classes - 1 - np.argmax(occ[::-1], axis=0)
        return np.where(occ.any(axis=0), highest, -1).astype(np.int16)


@dataclass(frozen=True)
class BackendDeviation:
    """Largest |backend - eager| over a set of observations (network outputs only, no PID state)."""

    backend: str
    precision: str
    frames: int
    waypoints_m: float
    mlp_steering: float
    mlp_throttle: float
    seg_pixel_fraction: float  # fraction of pixels whose class differs (worst frame)

    def within(self, waypoints_m: float, controls: float, seg_pixel_fraction: float = 1.0) -> bool:
        return (self.waypoints_m <= waypoints_m and max(self.mlp_steering, self.mlp_throttle) <= controls
                and self.seg_pixel_fraction <= seg_pixel_fraction)


class Predictor:
    def __init__(self, model: DeepIPC, backend: str = "eager", *, control_config: ControlConfig | None = None,
                 policy_weights: PolicyWeights | None = None, untrained: bool = False,
                 cache_dir: str | os.PathLike | None = None, num_threads: int | None = None,
                 precision: str | None = None, warmup_runs: int = 3, source: str | None = None,
                 metadata: TrainingMetadata | None = None, policy_weights_origin: str | None = None,
                 calibration=None, calibration_samples: int | None = None) -> None:
        """Prefer :meth:`load` or :meth:`untrained`. ``backend``: 'eager' (reference), 'onnxruntime',
        'openvino' or 'fast' (OpenVINO if installed, else ONNX Runtime). ``num_threads`` limits the backend's
        threads (for 'eager' it sets torch's global thread count). ``precision``: 'bf16', 'fp32' or 'int8' for
        OpenVINO (default bf16 where the CPU supports it); 'int8' needs ``calibration``, data-set caches of trainval
        recordings (:mod:`deepipc.int8`). 'auto' takes the fastest native precision that stays close to fp32 on
        this model (:mod:`deepipc.precision`; int8 a candidate only with ``calibration``), fp32 on the other
        backends."""
        import torch

        from .backends import create_backend
        from .models import BackendUnavailableError, EagerModelBackend, resolve_model_backend, spec_of

        spec = spec_of(model)
        if spec.name != "deepipc":
            backend = resolve_model_backend(spec, backend)
            if backend == "openvino" and precision == "int8":
                raise BackendUnavailableError(f"model {spec.name!r} has no int8 (it quantizes DeepIPC's perception "
                                              f"graph only): use 'fp32', 'bf16' or 'auto'")
            if backend != "openvino" and precision not in (None, "fp32", "auto"):  # auto: their only one, fp32
                raise BackendUnavailableError(f"model {spec.name!r} runs in fp32 only on {backend}, not "
                                              f"{precision!r}")
        if num_threads and backend == "eager":
            torch.set_num_threads(int(num_threads))
        self._model = model.eval()
        self._setup(model.config, control_config, policy_weights, untrained, source,
                    metadata.to_dict() if metadata is not None else {}, policy_weights_origin, spec.name)
        self._metadata = metadata
        if spec.name == "deepipc":
            self.backend: InferenceBackend = create_backend(backend, self._model, cache_dir=cache_dir,
                                                            num_threads=num_threads, precision=precision,
                                                            calibration=calibration,
                                                            calibration_samples=calibration_samples,
                                                            warmup_runs=warmup_runs)
        elif backend == "onnxruntime":
            from .single_graph import SingleGraphOnnxBackend

            self.backend = SingleGraphOnnxBackend(self._model, cache_dir, num_threads)
            self.backend.warmup(warmup_runs)
        elif backend == "openvino":
            from .precision import auto_single_graph
            from .single_graph import SingleGraphOpenVinoBackend

            if calibration is not None:  # int8 calibration data: nothing of a baseline uses it
                log.info("%s: --calibration ignored (int8 is DeepIPC's only)", spec.name)
            self.backend = (auto_single_graph(self._model, cache_dir, num_threads) if precision == "auto" else
                            SingleGraphOpenVinoBackend(self._model, cache_dir, num_threads, precision))
            self.backend.warmup(warmup_runs)
        else:
            self.backend = EagerModelBackend(self._model)
            self.backend.warmup(warmup_runs)
        if untrained:
            log.warning("%s (config %r, backend %s)", UNTRAINED_WARNING, self.config.name, self.backend.name)

    def _setup(self, config: DeepIPCConfig, control_config: ControlConfig | None,
               policy_weights: PolicyWeights | None, untrained: bool, source: str | None,
               metadata: dict[str, Any], policy_weights_origin: str | None, model_name: str = "deepipc") -> None:
        self.config: DeepIPCConfig = config
        self.model_name = model_name
        self.untrained_weights = untrained
        self.source = source
        self._metadata_dict = metadata
        self.preprocessor = FramePreprocessor(self.config)
        if model_name == "deepipc":
            self.policy_weights_origin = policy_weights_origin or ("caller" if policy_weights else "default 0.5")
            self.controller = DeepIPCController(control_config, policy_weights)
        else:  # the baselines have no MLP policy to weigh (deepipc.models)
            from .models import get_spec

            self.policy_weights_origin = f"none ({model_name} has no PID+MLP policy)"
            self.controller = get_spec(model_name).controller(control_config, None)

    @property
    def model(self) -> DeepIPC:
        """The PyTorch network. A predictor started from a prepared entry loads it from its checkpoint now."""
        if self._model is None:
            from .checkpoint import load_checkpoint

            self._model = load_checkpoint(self.source, expected_config=self.config,
                                          expected_model=self.model_name).model.eval()
        return self._model

    @property
    def metadata(self) -> TrainingMetadata:
        if self._metadata is None:
            from .checkpoint import TrainingMetadata

            self._metadata = TrainingMetadata.from_dict(self._metadata_dict)
        return self._metadata

    @classmethod
    def load(cls, path: str | os.PathLike, backend: str = "eager", *, expected_config: DeepIPCConfig | None = None,
             control_config: ControlConfig | None = None, policy_weights: PolicyWeights | None = None,
             **kwargs) -> "Predictor":
        """Load a checkpoint (see :mod:`deepipc.checkpoint`; errors name what is wrong). The policy betas come from
        ``policy_weights`` if given, else from the checkpoint's metadata (stored betas or MGN loss weights), else
        0.5."""
        path = Path(path)
        name = resolve_backend_name(backend)
        sha = None
        if name != "eager":  # a fast backend: the checkpoint's export may be cached, then no torch is needed
            sha = prepared_cache.file_sha256(path) if path.is_file() else None
            entry = prepared_cache.lookup(path, kwargs.get("cache_dir"), sha) if sha else None
            if entry is not None and (expected_config is None or entry.config == expected_config):
                return cls._from_prepared(entry, name, control_config=control_config,
                                          policy_weights=policy_weights, **kwargs)
        from .checkpoint import load_checkpoint

        ckpt = load_checkpoint(path, expected_config=expected_config)
        if ckpt.model_name != "deepipc":
            log.info("loaded %s (model %s, config %r, epoch %s)", path, ckpt.model_name, ckpt.config.name,
                     ckpt.metadata.epoch)
            return cls(ckpt.model, backend, control_config=control_config, source=str(path), metadata=ckpt.metadata,
                       **kwargs)
        weights, origin = (policy_weights, "caller") if policy_weights is not None else \
            ckpt.metadata.resolved_policy_weights()
        log.info("loaded %s (config %r, epoch %s); policy betas from %s: %s", path, ckpt.config.name,
                 ckpt.metadata.epoch, origin, weights)
        predictor = cls(ckpt.model, backend, control_config=control_config, policy_weights=weights,
                        source=str(path), metadata=ckpt.metadata, policy_weights_origin=origin, **kwargs)
        graphs = getattr(predictor.backend, "graphs", None)
        if sha is not None and graphs is not None:
            stored, stored_origin = ckpt.metadata.resolved_policy_weights()  # the checkpoint's, not a caller's
            prepared_cache.save(path, sha, ckpt.config, graphs, stored, stored_origin, ckpt.metadata.to_dict(),
                                kwargs.get("cache_dir"))
        return predictor

    @classmethod
    def _from_prepared(cls, entry: prepared_cache.PreparedModel, backend: str, *,
                       control_config: ControlConfig | None = None, policy_weights: PolicyWeights | None = None,
                       cache_dir: str | os.PathLike | None = None, num_threads: int | None = None,
                       precision: str | None = None, warmup_runs: int = 3, calibration=None,
                       calibration_samples: int | None = None) -> "Predictor":
        """A predictor on the cached export of a checkpoint (see "Start-up" in the module doc): no torch."""
        self = cls.__new__(cls)
        weights, origin = (policy_weights, "caller") if policy_weights is not None else \
            (entry.policy_weights, entry.policy_weights_origin)
        self._model = None
        self._metadata = None
        self._setup(entry.config, control_config, weights, False, str(entry.checkpoint), entry.metadata, origin)
        if backend == "onnxruntime":
            if precision not in (None, "fp32", "auto"):
                raise ValueError("the onnxruntime backend runs fp32 only")
            self.backend = OnnxRuntimeBackend(entry.graphs, entry.config, num_threads)
        elif precision == "auto":
            from .precision import auto_backend

            self.backend = auto_backend(entry.graphs, entry.config, num_threads, calibration, calibration_samples)
        else:
            self.backend = OpenVinoBackend(entry.graphs, entry.config, num_threads, precision, calibration,
                                           calibration_samples)
        self.backend.warmup(warmup_runs)
        log.info("loaded %s from its prepared export %s (config %r, epoch %s); policy betas from %s: %s",
                 entry.checkpoint, entry.graphs.directory.name, entry.config.name, entry.metadata.get("epoch"),
                 origin, weights)
        return self

    @classmethod
    def untrained(cls, config: str | Any = "tiny", backend: str = "eager", *, seed: int = 0,
                  model: str = "deepipc", **kwargs) -> "Predictor":
        """A randomly initialised predictor (seeded) of registry model ``model`` for smoke runs; its predictions are
        flagged untrained."""
        import torch

        from .models import get_spec

        spec = get_spec(model)
        config = get_config(config) if isinstance(config, str) and model == "deepipc" else spec.get_config(config)
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            model = spec.build(config)
        return cls(model, backend, untrained=True, source=f"untrained(seed={seed})", **kwargs)

    @property
    def policy_weights(self) -> PolicyWeights | None:
        """Algorithm 1's betas (None for a model without a PID+MLP policy)."""
        return self.controller.weights

    def reset(self) -> None:
        """Clear the PID histories (new route, source swap, or after the vehicle was driven by someone else)."""
        self.controller.reset()

    def compare_with_eager(self, observations) -> BackendDeviation:
        """Run this predictor's backend and the eager reference on ``observations`` and report the worst
        deviation. Use it at startup (e.g. on a few recorded frames) to check a fast backend on *your* weights:
        bf16 error depends on the weights, so no fixed tolerance holds for every model."""
        from .backends import EagerBackend
        from .models import EagerModelBackend

        if isinstance(self.backend, (EagerBackend, EagerModelBackend)):
            reference = self.backend
        else:
            reference = EagerBackend(self.model) if self.model_name == "deepipc" else EagerModelBackend(self.model)
        wp = st = th = seg = 0.0
        frames = 0
        for obs in observations:
            inputs = self.preprocessor(obs)
            mine, ref = self.backend.run(inputs), reference.run(inputs)
            wp = max(wp, float(np.abs(mine.waypoints - ref.waypoints).max(initial=0.0)))
            st = max(st, abs(mine.mlp_steering - ref.mlp_steering))
            th = max(th, abs(mine.mlp_throttle - ref.mlp_throttle))
            seg = max(seg, float(np.mean(mine.seg_class != ref.seg_class)))
            frames += 1
        if not frames:
            raise ValueError("compare_with_eager needs at least one observation")
        return BackendDeviation(self.backend.name, self.backend.precision, frames, wp, st, th, seg)

    def __call__(self, obs: Observation) -> Prediction:
        t0 = time.perf_counter()
        inputs = self.preprocessor(obs)
        t1 = time.perf_counter()
        raw = self.backend.run(inputs)
        t2 = time.perf_counter()
        decision = self.controller.step(raw.waypoints, raw.mlp_steering, raw.mlp_throttle,
                                        inputs.wheel_speeds[0])
        t3 = time.perf_counter()
        return Prediction(
            seg_class_map=raw.seg_class,
            waypoints=raw.waypoints.astype(np.float64),
            mlp_steering=decision.mlp_steering,
            mlp_throttle=decision.mlp_throttle,
            pid_steering=decision.pid_steering,
            pid_throttle=decision.pid_throttle,
            steering=decision.steering,
            throttle=decision.throttle,
            control=decision,
            timing=Timing(preprocess_ms=(t1 - t0) * 1e3, network_ms=(t2 - t1) * 1e3, control_ms=(t3 - t2) * 1e3,
                          total_ms=(t3 - t0) * 1e3),
            backend=self.backend.name,
            precision=self.backend.precision,
            config_name=self.config.name,
            untrained=self.untrained_weights,
            warning=UNTRAINED_WARNING if self.untrained_weights else None,
            model_name=self.model_name,
            _point_cloud=inputs.point_cloud,
            _bev_grid=self.config if self.model_name == "deepipc" else None,
        )
