"""``precision='auto'``: the fastest precision this CPU runs natively that stays close enough to fp32, per model.

The candidates are the precisions :class:`~deepipc.cpu.CpuInfo` says this CPU runs natively (fp32 always, bf16
with AVX-512 BF16 or AMX, int8 where OpenVINO has int8 kernels) and, for int8, only when calibration data is given
(:mod:`deepipc.int8` quantizes with it, once, and caches the result). Each candidate's OpenVINO backend runs the
same fixed check frames as the fp32 one, and is judged against it by :data:`RULE`:

* **waypoints**: at most 2 cm from fp32 on every frame. That is the RTK-GNSS noise the route points themselves
  carry (1-2 cm), so a precision within it changes the plan less than the position fix already does; the shipped
  ``lite`` checkpoint's bf16 measured 1.5 cm worst on 40 recorded test frames (0.9 mm median), inside it.
* **MLP commands** (steering, throttle): at most 0.02 on every frame and 0.005 on average over the frames, each.
  The issue's acceptance of a precision is the offline total metric within 0.01 of fp32; its control terms
  MAE_steering + MAE_throttle can move by no more than the mean |difference| of the commands (the triangle
  inequality), so two means of 0.005 keep that part within 0.01. bf16 of the shipped ``lite`` moved them by
  5e-3 worst. The int8 graph of the same checkpoint (7.1 cm and 0.062 worst on 60 test frames, with a total
  metric only 0.0005 off) does not pass: its worst frames are further from fp32 than this start-up check,
  which cannot run the offline evaluation, can vouch for; ``precision='int8'`` still runs it when asked.

The segmentation pixels that change class are recorded beside, not judged (they reach the plan only through the
BEV, which the waypoints already measure).

The baselines (:mod:`deepipc.single_graph`, :func:`auto_single_graph`) are judged by the same rule on the outputs
each one has, the ones its controller drives with: AIM-MT's waypoints (its PID steers and brakes on them, it has no
commands of its own), Huang et al.'s direct steering and throttle (its final commands before clipping; it has no
waypoints). An output a model lacks is NaN or empty for every precision and counts as no deviation; a candidate
that gives NaN where fp32 gives a number deviates infinitely. Their segmentation does not reach the plan at all,
so it is recorded and not judged either. Their candidates are fp32 and, where native, bf16 (no int8: it quantizes
DeepIPC's perception graph only), and their check frames are the same synthetic observations with the route points
and wheel speeds of :data:`BRANCH_INPUTS` in turn, so that every one of Huang's three command branches is checked
(the synthetic route points all select the straight branch).

Check frames: the int8 calibration frames when calibration data is given (recorded trainval frames, the closest
to what the vehicle sees; :data:`CHECK_FRAMES` of them spread over the set), else as many synthetic observations
(:func:`deepipc.synthetic.synthetic_observation`, fixed seeds): a vehicle has no data set on board, and synthetic
frames need nothing, are identical on every machine and cost no torch. They are not the road the model was trained
on, so they can understate or overstate its deviation: bf16 of the shipped ``lite`` moved its waypoints by 9.6 mm
and its MLP commands by 4.8e-3 on these 8 frames (2.7e-3 on average; a 2-core AMX Xeon), against 1.5 cm and
5e-3 worst on 40 recorded test frames, both inside the rule. Calibration frames carry only the perception graph's
inputs, so the driving graph (fp32 for every candidate) gets fixed route points and wheel speeds
(:data:`DRIVING_INPUTS`).

Timing: each candidate's network time (both graphs) on the check frames, in alternating blocks (one untimed call
after each switch) so all candidates see the same machine load; the median decides, and the fastest passing
candidate wins. fp32 is the fallback whenever nothing else is native, passes, or is faster.

The verdict (precision, deviations, timings, the CPU's model and flags, the frames) is cached as JSON beside the
exported graph, ``<export>/precision/<key>.json``, keyed by the model (the export's key: a hash of the checkpoint's
config and every weight, so a changed checkpoint misses while a copy of the same weights hits), the CPU (model
name, flags, OpenVINO's capabilities), the OpenVINO version, the calibration entry, the thread count and
:data:`AUTO_VERSION` with the rule: a restarted node reads it and compiles only the chosen precision. A verdict file that is unreadable, for another key or names a precision this CPU cannot run is
logged, measured again and rewritten (atomically: a temporary file renamed into place).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import os
import statistics
import time
from dataclasses import asdict, dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from atomic_file import write_file_atomic

from .config import DeepIPCConfig
from .cpu import CpuInfo
from .runtime import ExportedGraphs, OpenVinoBackend, OpenVinoCompiled, _import_openvino

log = logging.getLogger(__name__)
# Bump when the candidates, the frames, the timing or RULE's meaning change: part of every verdict's key.
AUTO_VERSION = "deepipc-auto-precision-1"
CHECK_FRAMES = 8
TIMING_BLOCKS = 2
PRECISIONS = ("fp32", "bf16", "int8")
# Route points (vehicle frame, m) and wheel speeds (rad/s) for the calibration frames, which carry none: straight
# at cruise (1.25 m/s on 0.15 m wheels), gentle left and right, a sharp turn, slow and starting from standstill.
DRIVING_INPUTS = (
    (((0.0, 6.0), (0.0, 18.0)), (8.3, 8.3)),
    (((-1.0, 6.0), (-4.0, 16.0)), (7.5, 8.3)),
    (((1.0, 6.0), (4.0, 16.0)), (8.3, 7.5)),
    (((-5.0, 4.0), (-12.0, 6.0)), (4.0, 6.0)),
    (((0.5, 5.0), (1.0, 15.0)), (2.0, 2.0)),
    (((0.0, 6.0), (0.5, 18.0)), (0.0, 0.0)),
)
# The baselines' check frames: Algorithm 2's straight, left and right in turn (deepipc.control.route_command).
BRANCH_INPUTS = (
    (((0.0, 6.0), (0.0, 18.0)), (8.3, 8.3)),
    (((-5.0, 4.0), (-12.0, 6.0)), (4.0, 6.0)),
    (((5.0, 4.0), (12.0, 6.0)), (6.0, 4.0)),
    (((-1.0, 6.0), (-4.0, 16.0)), (7.5, 8.3)),
)


@dataclass(frozen=True)
class Rule:
    """Largest deviation from fp32 a precision may have on the check frames (see the module doc)."""

    waypoints_m: float = 0.02
    controls: float = 0.02
    controls_mean: float = 0.005

    def failures(self, m: "Measured") -> list[str]:
        """Why ``m`` breaks the rule (empty: it passes)."""
        out = []
        if m.waypoints_m > self.waypoints_m:
            out.append(f"waypoints {m.waypoints_m:.3g} m > {self.waypoints_m} m")
        if m.controls > self.controls:
            out.append(f"MLP commands {m.controls:.3g} > {self.controls} on a frame")
        if m.controls_mean > self.controls_mean:
            out.append(f"MLP commands {m.controls_mean:.3g} > {self.controls_mean} on average")
        return out


RULE = Rule()


@dataclass(frozen=True)
class Measured:
    """One candidate against fp32 on the check frames: worst waypoint deviation (m), worst and mean MLP command
    deviation (the larger of steering and throttle), worst fraction of pixels changing class, median network ms."""

    precision: str
    median_ms: float
    waypoints_m: float = 0.0
    controls: float = 0.0
    controls_mean: float = 0.0
    seg_pixel_fraction: float = 0.0

    @classmethod
    def from_dict(cls, d: dict) -> "Measured":
        numbers = ("median_ms", "waypoints_m", "controls", "controls_mean", "seg_pixel_fraction")
        if d["precision"] not in PRECISIONS:
            raise ValueError(f"a measurement names an unknown precision {d['precision']!r}")
        # A deviation may be infinite (a candidate lacking an output fp32 has), never NaN or negative; a time finite.
        bad = [k for k in numbers if not isinstance(d[k], (int, float)) or np.isnan(d[k]) or d[k] < 0
               or (k == "median_ms" and not np.isfinite(d[k]))]
        if bad:
            raise ValueError(f"a measurement of {d['precision']} holds bad {', '.join(bad)}: {d}")
        return cls(d["precision"], *(float(d[k]) for k in numbers))


def choose(measured: Iterable[Measured], native: Iterable[str], rule: Rule = RULE) -> tuple[str, str]:
    """The precision to run and why, from what was measured: the fastest of fp32 and the native candidates that
    pass ``rule``; fp32 when nothing else is native, passes or is faster (also when fp32 itself was not timed)."""
    measured = list(measured)
    native = set(native)
    by_name = {m.precision: m for m in measured}
    fp32 = by_name.get("fp32")
    passing, refused = [], []
    for m in measured:
        if m.precision == "fp32":
            continue
        if m.precision not in native:
            refused.append(f"{m.precision} not native on this CPU")
        elif (why := rule.failures(m)):
            refused.append(f"{m.precision} off fp32 ({'; '.join(why)})")
        else:
            passing.append(m)
    if fp32 is None:  # nothing to compare speed with: the reference itself is the safe answer
        return "fp32", "fp32 was not timed; fp32 is the fallback"
    best = min(passing + [fp32], key=lambda m: m.median_ms)
    times = ", ".join(f"{m.precision} {m.median_ms:.1f} ms" for m in sorted(measured, key=lambda m: m.median_ms))
    notes = f" ({'; '.join(refused)})" if refused else ""
    if best is fp32:
        if passing:
            return "fp32", f"fp32 is the fastest ({times}){notes}"
        return "fp32", f"no other precision qualifies{notes}; fp32 is the fallback ({times})"
    return best.precision, (f"{best.precision} is the fastest within the rule ({times}); waypoints "
                            f"{best.waypoints_m:.2g} m, MLP commands {best.controls:.2g} off fp32{notes}")


@dataclass(frozen=True)
class Verdict:
    precision: str
    reason: str
    measured: tuple[Measured, ...]
    cpu: dict
    frames: str
    rule: dict
    key: str
    openvino: str
    measured_at: float
    cached: bool = False

    def to_json(self) -> str:
        d = asdict(self)
        d.pop("cached")
        return json.dumps({"format": AUTO_VERSION, **d}, indent=1, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "Verdict":
        d = json.loads(text)
        if not isinstance(d, dict) or d.get("format") != AUTO_VERSION:
            raise ValueError(f"not a verdict of format {AUTO_VERSION!r}")
        v = cls(precision=str(d["precision"]), reason=str(d["reason"]),
                measured=tuple(Measured.from_dict(m) for m in d["measured"]), cpu=dict(d["cpu"]),
                frames=str(d["frames"]), rule=dict(d["rule"]), key=str(d["key"]), openvino=str(d["openvino"]),
                measured_at=float(d["measured_at"]), cached=True)
        if v.precision not in PRECISIONS:
            raise ValueError(f"unknown precision {v.precision!r}")
        return v

    def describe(self) -> str:
        """One log line: the choice, why, on what."""
        return (f"precision auto: {self.precision} ({'cached verdict' if self.cached else 'measured now'}, "
                f"{self.frames}): {self.reason}")


def openvino_version() -> str:
    try:
        return importlib_metadata.version("openvino")
    except importlib_metadata.PackageNotFoundError:
        return "none"


def verdict_key(model_key: str, cpu: CpuInfo, runtime: str, calibration_key: str | None,
                num_threads: int | None, rule: Rule = RULE) -> str:
    """What a verdict depends on: the model (the export's key, which hashes the checkpoint's config and weights),
    the CPU, the runtime, the int8 entry, the thread count, this code and its rule."""
    parts = [AUTO_VERSION, json.dumps(asdict(rule), sort_keys=True), f"model {model_key}", f"cpu {cpu.key()}",
             f"openvino {runtime}", f"int8 {calibration_key or '-'}", f"threads {num_threads or 'all'}"]
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:32]


def verdict_path(directory: Path, key: str) -> Path:
    """Where the verdict of ``key`` lives in the export ``directory``."""
    return Path(directory) / "precision" / f"{key}.json"


def load_verdict(path: Path, key: str, cpu: CpuInfo) -> Verdict | None:
    """The cached verdict, or None when there is none (quietly) or it is not usable (logged)."""
    if not path.is_file():
        return None
    try:
        v = Verdict.from_json(path.read_text())
        if v.key != key:
            raise ValueError(f"it is for key {v.key}, not {key}")
        if v.precision != "fp32" and v.precision not in cpu.native_precisions():
            raise ValueError(f"it names {v.precision}, which this CPU does not run natively")
    except (OSError, ValueError, KeyError, TypeError) as e:  # JSONDecodeError is a ValueError
        log.warning("precision verdict %s is not usable (%s): measuring again", path, e)
        return None
    return v


def save_verdict(path: Path, verdict: Verdict) -> bool:
    """Writes the verdict atomically; False (logged) when it cannot: the next start then measures again."""
    try:
        write_file_atomic(path, lambda f: f.write(verdict.to_json()))
    except OSError as e:
        log.warning("could not write the precision verdict %s (%s): the next start measures again", path, e)
        return False
    return True


# --- measuring ------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CheckFrame:
    """One frame as a backend's ``run_check`` takes it: DeepIPC's graphs read the BEV cells, the baselines' single
    graph the point cloud (the int8 calibration frames carry only cells)."""

    rgb: np.ndarray  # (1, H, W, 3) uint8
    bev_cells: np.ndarray | None  # (1, H, W) int32
    route_points: np.ndarray  # (1, 2, 2) float32
    wheel_speeds: np.ndarray  # (1, 2) float32
    point_cloud: np.ndarray | None = None  # (1, H, W, 3) float32


def calibration_check_frames(calibration_npz: Path, count: int = CHECK_FRAMES) -> list[CheckFrame]:
    """``count`` of the int8 calibration frames, spread over the set, with :data:`DRIVING_INPUTS` in turn."""
    data = np.load(calibration_npz)
    rgb, cells = data["rgb"], data["bev_cells"]
    picks = np.unique(np.linspace(0, len(rgb) - 1, min(count, len(rgb))).astype(int))
    out = []
    for n, i in enumerate(picks):
        rp, ws = DRIVING_INPUTS[n % len(DRIVING_INPUTS)]
        out.append(CheckFrame(np.ascontiguousarray(rgb[i:i + 1]), np.ascontiguousarray(cells[i:i + 1], np.int32),
                              np.array([rp], np.float32), np.array([ws], np.float32)))
    return out


def synthetic_check_frames(config: DeepIPCConfig, count: int = CHECK_FRAMES) -> list[CheckFrame]:
    """``count`` synthetic observations (seeds 1000...), preprocessed as the inference path does."""
    return list(_synthetic_check_frames(config, count))


@functools.lru_cache(maxsize=4)  # drawing 8 HD720 frames takes ~1 s here; they never change within a process
def _synthetic_check_frames(config: DeepIPCConfig, count: int) -> tuple[CheckFrame, ...]:
    from .bev_cells import bev_cell_index
    from .observation import FramePreprocessor
    from .synthetic import synthetic_observation

    prep = FramePreprocessor(config)
    out = []
    for i in range(count):
        x = prep(synthetic_observation(seed=1000 + i))
        cells = bev_cell_index(x.point_cloud, config.bev_height, config.bev_width, config.bev_lateral_range_m,
                               config.bev_forward_range_m)
        out.append(CheckFrame(x.rgb, cells, x.route_points, x.wheel_speeds))
    return _frozen(out)


def single_graph_check_frames(config, count: int = CHECK_FRAMES) -> list[CheckFrame]:
    """The baselines' check frames: ``count`` synthetic observations (seeds 1000...) preprocessed for ``config``,
    with :data:`BRANCH_INPUTS` in turn."""
    return list(_single_graph_check_frames(config, count))


@functools.lru_cache(maxsize=4)
def _single_graph_check_frames(config, count: int) -> tuple[CheckFrame, ...]:
    from .observation import FramePreprocessor
    from .synthetic import synthetic_observation

    prep = FramePreprocessor(config)
    out = []
    for i in range(count):
        x = prep(synthetic_observation(seed=1000 + i))
        rp, ws = BRANCH_INPUTS[i % len(BRANCH_INPUTS)]
        out.append(CheckFrame(x.rgb, None, np.array([rp], np.float32), np.array([ws], np.float32), x.point_cloud))
    return _frozen(out)


def _frozen(frames: list[CheckFrame]) -> tuple[CheckFrame, ...]:
    for f in frames:  # shared between calls: nobody may change them
        for a in (f.rgb, f.bev_cells, f.route_points, f.wheel_speeds, f.point_cloud):
            if a is not None:
                a.flags.writeable = False
    return tuple(frames)


def _deviation(a: float, b: float) -> float:
    """|a - b| of one command; 0 when neither has it (NaN: the model has no such output), inf when one lacks it."""
    if math.isnan(a) and math.isnan(b):
        return 0.0
    d = abs(a - b)
    return math.inf if math.isnan(d) else d


def measure(backends: dict[str, OpenVinoCompiled], frames: list[CheckFrame],
            blocks: int = TIMING_BLOCKS) -> list[Measured]:
    """Each backend against ``backends['fp32']`` on ``frames``, and its median time per frame."""
    if "fp32" not in backends or not frames:
        raise ValueError("measuring needs the fp32 backend and at least one check frame")
    times: dict[str, list[float]] = {p: [] for p in backends}
    outputs: dict[str, list] = {p: [] for p in backends}
    for block in range(blocks):
        for p, b in backends.items():
            b.run_check(frames[0])
            for f in frames:
                t0 = time.perf_counter()
                out = b.run_check(f)
                times[p].append((time.perf_counter() - t0) * 1e3)
                if block == 0:
                    outputs[p].append(out)
    ref = outputs["fp32"]
    result = []
    for p in backends:
        wp, ctl, seg = [], [], []
        for a, r in zip(outputs[p], ref):
            wp.append(float(np.abs(a.waypoints - r.waypoints).max(initial=0.0)))
            ctl.append(max(_deviation(a.mlp_steering, r.mlp_steering), _deviation(a.mlp_throttle, r.mlp_throttle)))
            seg.append(float(np.mean(a.seg_class != r.seg_class)))
        result.append(Measured(p, round(statistics.median(times[p]), 3), float(f"{max(wp):.4g}"),
                               float(f"{max(ctl):.4g}"), float(f"{statistics.fmean(ctl):.4g}"),
                               float(f"{max(seg):.4g}")))
    return result


def auto_backend(graphs: ExportedGraphs, config: DeepIPCConfig, num_threads: int | None = None, calibration=None,
                 calibration_samples: int | None = None) -> OpenVinoBackend:
    """The OpenVINO backend of the precision chosen for this CPU and model (its :class:`Verdict` in ``.auto``):
    read from the cached verdict, or measured now and cached."""
    cpu = _this_cpu()
    native = cpu.native_precisions()
    calibration_key = None
    if calibration is not None and "int8" in native:
        from .int8 import CALIBRATION_SAMPLES, calibration_runs, int8_key

        roots = [calibration] if isinstance(calibration, (str, os.PathLike)) else list(calibration)
        runs = calibration_runs(roots)  # bad calibration data is refused here, by name, as for 'int8'
        calibration_key = int8_key(runs, calibration_samples or CALIBRATION_SAMPLES)

    def frames(backends):
        if "int8" in backends:
            f = calibration_check_frames(backends["int8"].int8.calibration)
            return f, f"{len(f)} int8 calibration frames"
        f = synthetic_check_frames(config)
        return f, f"{len(f)} synthetic frames"

    return _choose_backend(
        graphs.directory, cpu, [p for p in native if p != "int8" or calibration_key is not None],
        lambda p: OpenVinoBackend(graphs, config, num_threads, p, calibration, calibration_samples), frames,
        num_threads, calibration_key)


def auto_single_graph(network, cache_dir=None, num_threads: int | None = None) -> OpenVinoCompiled:
    """:func:`auto_backend` for a baseline's single graph (:mod:`deepipc.single_graph`): fp32 and, where native,
    bf16 on :func:`single_graph_check_frames`, by the same rule, the verdict cached beside its export."""
    from .single_graph import SingleGraphOpenVinoBackend, export_single_graph

    directory = export_single_graph(network, cache_dir).parent
    cpu = _this_cpu()

    def frames(backends):
        f = single_graph_check_frames(network.config)
        return f, f"{len(f)} synthetic frames, Algorithm 2's three branches"

    return _choose_backend(directory, cpu, [p for p in cpu.native_precisions() if p != "int8"],
                           lambda p: SingleGraphOpenVinoBackend(network, cache_dir, num_threads, p), frames,
                           num_threads, None)


def _this_cpu() -> CpuInfo:
    from .cpu import detect

    ov = _import_openvino()
    return detect(ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"))


def _choose_backend(directory: Path, cpu: CpuInfo, candidates: list[str], make: Callable[[str], OpenVinoCompiled],
                    check_frames: Callable[[dict], tuple[list[CheckFrame], str]], num_threads: int | None,
                    calibration_key: str | None) -> OpenVinoCompiled:
    """The backend ``make(precision)`` of the verdict cached in the export ``directory``, or of the one measured
    now on ``check_frames(backends)`` (frames and their description) among ``candidates``, and cached."""
    native = cpu.native_precisions()
    key = verdict_key(directory.name, cpu, openvino_version(), calibration_key, num_threads)
    path = verdict_path(directory, key)
    cached = load_verdict(path, key, cpu)
    if cached is not None:
        backend = make(cached.precision)
        backend.auto = cached
        return backend

    log.info("precision auto: measuring %s against fp32 for %s on %s", ", ".join(candidates), directory.name,
             cpu.model)
    backends, broken = {}, []
    for p in candidates:
        try:
            backends[p] = make(p)
        except RuntimeError as e:  # OpenVINO cannot compile this one here: it is no candidate, fp32 still is
            if p == "fp32":
                raise
            first = str(e).splitlines()[0] if str(e) else type(e).__name__
            log.warning("precision auto: %s could not be compiled (%s); it is no candidate", p, first)
            broken.append(f"{p} could not be compiled: {first}")
    frames, described = check_frames(backends)
    measured = measure(backends, frames)
    precision, reason = choose(measured, native)
    if broken:
        reason += f" ({'; '.join(broken)})"
    verdict = Verdict(precision, reason, tuple(measured), cpu.to_dict(), described, asdict(RULE), key,
                      openvino_version(), time.time())
    save_verdict(path, verdict)
    backend = backends[precision]
    backend.auto = verdict
    return backend
