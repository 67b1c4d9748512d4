"""The inference node: DeepIPC at 4 Hz (the paper's observation rate).

Each cycle takes the latest camera frame, local route points and wheel speeds, runs the inference API
(``deepipc.inference.Predictor``: crop, resize, network, BEV, PID+MLP policy) and publishes the prediction with
its input stamps and compute time, plus small segmentation and BEV class maps for monitoring. Steering goes out
in the bus's convention (+ = right; the model steers + = left): ``deepipc.control.model_to_bus_steering``. A cycle whose
inputs are not all fresh and valid is skipped and counted, never acted on; a cycle with no new camera frame is
skipped too (the plan would repeat the last one). When the camera or the route source changes generation (a
restart or a swap), the PID histories are reset.

The yield guard (``--yield-guard on``, the default; :mod:`deepipc.yield_guard`) tracks the people and vehicles the
network segments and sets the plan's throttle to 0 while one is, or is about to be, in the plan's way within the
distance the vehicle needs to stop; the plan says so (``yielding``, ``yield_reason``, ``clear_m``) and the node
logs each stop. Its tracks are kept across a camera restart: a hold is released only by clear plans.

Model choice: ``--checkpoint PATH`` (the default is the project's shipped checkpoint when there is one), or
``--untrained CONFIG`` (with ``--model``) for a clearly labelled random model (pipeline smoke runs). The checkpoint
names its model (``deepipc``, ``aim-mt``, ``huang``: ``deepipc.models``), and the node runs whichever it is; the
baselines have no BEV image and Huang et al. no waypoints (:func:`plan_waypoints`). ``--backend`` picks the CPU
runtime (``fast``: OpenVINO if installed, else ONNX Runtime, for every model; ``eager`` is the PyTorch
reference). ``--precision auto`` (the default) runs the fastest precision this CPU has natively that
stays within :mod:`deepipc.precision`'s rule of fp32 on the loaded checkpoint, measured at the first start and
cached; the node logs the CPU's capabilities and the choice at start, one line each.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from bus.core import Core, Inputs, Out
from units import NS

log = logging.getLogger(__name__)
REPO = Path(__file__).resolve().parent.parent
SHIPPED_CHECKPOINT = REPO / "checkpoints" / "deepipc_lite.pt"
MONITOR_MAX = (128, 256)  # largest seg/BEV image published for monitoring (rows, cols)


def block_max(class_map: np.ndarray, max_hw: tuple[int, int] = MONITOR_MAX) -> np.ndarray:
    """Shrinks a class map by an integer factor keeping the highest class of each block (sparse BEV points
    survive, unlike nearest subsampling)."""
    h, w = class_map.shape
    f = max(1, int(np.ceil(max(h / max_hw[0], w / max_hw[1]))))
    if f == 1:
        return class_map
    hh, ww = h // f * f, w // f * f
    return class_map[:hh, :ww].reshape(hh // f, f, ww // f, f).max(axis=(1, 3))


def plan_waypoints(waypoints: np.ndarray) -> np.ndarray:
    """The (3, 2) waypoints a plan carries (bus.messages' Prediction: +1, +2, +3 s). A model with more (AIM-MT
    paper, +1..+4 s) sends the first three; a model without waypoints (Huang et al.) sends the vehicle's origin
    three times, which the displays draw as nothing ahead: the plan's schema needs finite numbers there."""
    wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
    if len(wp) == 0:
        return np.zeros((3, 2))
    if len(wp) < 3:
        raise ValueError(f"a plan needs 3 waypoints, the model gave {len(wp)}")
    return wp[:3]


class InferenceCore(Core):
    name = "inference"
    inputs = {"camera": "camera.rgbd", "route": "route.local", "whill": "whill.state"}
    outputs = ("plan.prediction",)
    # Plans at 4 Hz on average, each made the moment a camera frame arrives (not on a free-running tick, which
    # would add up to a camera period of waiting): a frame is used when it arrives no earlier than half a frame
    # period before the next plan is due. The 4 Hz tick remains as a watchdog that counts stale cycles; it never
    # plans itself.
    rate_hz = 4.0
    wake_on = ("camera",)
    grace_s = 10.0
    EARLY_NS = 50_000_000

    def __init__(self, predictor, *, model_name: str, timer: Callable[[], float] = time.perf_counter,
                 publish_images: bool = True, yield_guard=None):
        super().__init__()
        self.predictor = predictor
        self.yield_guard = yield_guard  # deepipc.yield_guard.YieldGuard, or None: the model's throttle unguarded
        self.model_name = model_name
        self.timer = timer  # measures compute time only; never changes behaviour
        self.publish_images = publish_images
        self.last_camera_seq: tuple[int, int] | None = None
        self.next_due_ns: int | None = None
        self.last_skip_ns: int | None = None

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        period = int(NS / self.rate_hz)
        bad = inp.failures("camera", "route", "whill")
        if bad:
            if self.last_skip_ns is None or now_ns - self.last_skip_ns >= period - self.EARLY_NS:
                self.counters["skipped_stale"] += 1  # counted once per cycle, not per frame
                self.last_skip_ns = now_ns
            self.note = "skipping: " + "; ".join(bad)
            return []
        cam, route, whill = inp.latest["camera"], inp.latest["route"], inp.latest["whill"]
        # A plan starts only as its frame arrives (or, after a plan that ran long, with the newest frame that came
        # meanwhile): a tick never plans on a frame that arrived too early and has waited since.
        if (cam.gen, cam.seq) == self.last_camera_seq or not inp.new["camera"]:
            self.counters["skipped_no_new_frame"] += 1
            return []
        if self.next_due_ns is not None and now_ns < self.next_due_ns - self.EARLY_NS:
            return []  # too early for the next plan: wait for a later frame
        self.next_due_ns = self.next_due_ns + period if (
            self.next_due_ns is not None and now_ns - self.next_due_ns < period) else now_ns + period
        self.last_camera_seq = (cam.gen, cam.seq)
        from deepipc.control import model_to_bus_steering as to_bus
        from deepipc.geometry import CameraIntrinsics
        from deepipc.observation import Observation

        t0 = self.timer()
        try:
            obs = Observation(rgb=cam["rgb"], depth=cam["depth"],
                              intrinsics=CameraIntrinsics(cam["fx"], cam["fy"], cam["cx"], cam["cy"]),
                              color_order=cam["color_order"],
                              route_points=np.array([route["rp1"], route["rp2"]], dtype=np.float32),
                              wheel_speeds=np.array([whill["left_radps"], whill["right_radps"]], dtype=np.float32))
            pred = self.predictor(obs)
        except ValueError as e:  # an observation the model cannot take: say why, do not act
            self.counters["skipped_bad_input"] += 1
            self.note = f"skipping: bad observation: {e}"
            log.warning("inference: %s", self.note)
            return []
        arrays = {}
        if self.publish_images:
            arrays["seg"] = block_max(pred.seg_class_map.astype(np.uint8))
            if pred.has_bev:  # the baselines have no BEV map
                arrays["bev"] = block_max(np.clip(pred.bev_class_map, 0, None).astype(np.uint8))
        throttle, guard = float(pred.throttle), {}
        if self.yield_guard is not None:
            throttle, guard = self._guard(pred, route, whill, cam.stamp_ns)
        compute_ms = (self.timer() - t0) * 1e3
        self.counters["plans"] += 1
        self.note = f"{self.model_name}: {compute_ms:.0f} ms" + (" (UNTRAINED model)" if pred.untrained else "") \
            + (f"; {guard['yield_reason']}" if guard.get("yield_reason") else "")
        return [Out("plan.prediction", {
            "waypoints": plan_waypoints(pred.waypoints).tolist(),
            "mlp_steering": to_bus(float(pred.mlp_steering)), "mlp_throttle": float(pred.mlp_throttle),
            "pid_steering": to_bus(float(pred.pid_steering)), "pid_throttle": float(pred.pid_throttle),
            "steering": to_bus(float(pred.steering)), "throttle": throttle,
            "camera_stamp_ns": cam.stamp_ns, "route_stamp_ns": route.stamp_ns, "whill_stamp_ns": whill.stamp_ns,
            "compute_ms": compute_ms, "model": self.model_name, **guard,
        }, arrays, valid=True)]

    def _guard(self, pred, route, whill, camera_stamp_ns: int) -> tuple[float, dict]:
        """The yield guard's throttle and the plan's fields that say what it saw (deepipc.yield_guard)."""
        from deepipc.yield_guard import look
        from vehicle.whill import WHEEL_RADIUS_M, wheels_to_twist

        g = self.yield_guard
        # the wheels' own odometry: not every model's decision carries a speed
        speed, omega = wheels_to_twist(whill["left_radps"] * WHEEL_RADIUS_M, whill["right_radps"] * WHEEL_RADIUS_M)
        points, classes = pred.points_of(g.cfg.classes)
        tracks = g.tracker.update(points, classes, camera_stamp_ns, speed, omega)
        view = look(tracks, pred.waypoints, [route["rp1"], route["rp2"]], g.cfg, camera_stamp_ns)
        was = g.holding
        throttle, why = g.step(view, abs(speed), float(pred.throttle))
        if g.holding and not was:
            self.counters["yield_stops"] += 1
            log.info("inference: %s", why)
        if why:
            self.counters["yield_plans"] += 1  # plans whose throttle the guard cut or capped
        clear = min(view.clear_m, view.standing_m)
        return throttle, {"yielding": throttle == 0.0 and bool(why), "yield_reason": why,
                          **({"clear_m": clear} if math.isfinite(clear) else {})}

    def on_generation_change(self, input_name: str, old_gen, new_gen) -> None:
        if input_name in ("camera", "route"):
            self.predictor.reset()
            self.counters["pid_resets"] += 1
            log.info("inference: %s source changed generation; PID histories reset", input_name)


def add_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("inference")
    g.add_argument("--checkpoint", default=None,
                   help=f"model checkpoint (default: {SHIPPED_CHECKPOINT.relative_to(REPO)} when present)")
    g.add_argument("--untrained", default=None, metavar="CONFIG",
                   help="run a randomly initialised model of this config (paper, lite, tiny): smoke runs only")
    g.add_argument("--model", default="deepipc",
                   help="registry model (deepipc, aim-mt, huang) of --untrained; a --checkpoint names its own")
    g.add_argument("--backend", default="fast", help="eager | onnxruntime | openvino | fast (default)")
    g.add_argument("--threads", type=int, default=None, help="threads for the backend")
    # auto by default: the machines differ (an AMX Xeon runs lite's bf16 in 10 ms against 17 in fp32, an AVX2-only
    # laptop has no bf16 at all), so the node takes the fastest precision this CPU runs natively that stays within
    # deepipc.precision's rule of fp32 on this checkpoint (waypoints 2 cm, MLP commands 0.02; bf16 moves the
    # shipped lite's waypoints by ~1 mm, 1.5 cm worst on recorded frames), measured once and cached.
    g.add_argument("--precision", choices=("auto", "fp32", "bf16", "int8"), default="auto",
                   help="OpenVINO precision: auto (default: the fastest native precision within deepipc.precision's "
                        "rule of fp32, measured once per checkpoint and CPU; int8 a candidate with --calibration), "
                        "fp32, bf16 (refused on a CPU without native bf16), int8 (needs --calibration)")
    g.add_argument("--calibration", default=None,
                   help="int8: data-set caches of trainval recordings to calibrate on (quantized once, then cached)")
    g.add_argument("--no-images", action="store_true", help="do not publish the seg/BEV monitoring images")
    g.add_argument("--yield-guard", choices=("on", "off"), default="on",
                   help="cut the throttle while a person or vehicle the model segments is in the plan's way "
                        "(deepipc.yield_guard; default on; off: the model's own throttle, as the paper drives)")


def build_predictor(args: argparse.Namespace):
    predictor, name = _build_predictor(args)
    log_precision(predictor, args.precision)
    return predictor, name


def log_precision(predictor, asked: str) -> None:
    """Two lines at start: what this CPU can run, and which precision runs and why."""
    from deepipc.cpu import detect, openvino_capabilities

    backend = predictor.backend
    cpu = getattr(backend, "cpu", None) or detect(openvino_capabilities())
    log.info("inference: %s", cpu.describe())
    verdict = getattr(backend, "auto", None)
    if verdict is not None:
        log.info("inference: %s", verdict.describe())
    elif asked == "auto":
        log.info("inference: precision auto: %s (the %s backend runs nothing else)", backend.precision, backend.name)
    else:
        log.info("inference: precision %s on %s, as asked", backend.precision, backend.name)


def _build_predictor(args: argparse.Namespace):
    from deepipc.inference import Predictor

    # A precision the backend or the CPU cannot run is refused by deepipc.backends; "auto" is chosen by
    # deepipc.precision. One warm-up run: it takes the runtime's first-run cost out of the first plan; more only
    # delay a restarted node (each ~0.1-0.2 s here), and the first real frames warm the rest.
    kw = {"num_threads": args.threads, "precision": args.precision, "warmup_runs": 1}
    if args.calibration:
        kw["calibration"] = args.calibration

    args.checkpoint = args.checkpoint or None  # the process list passes "" for "the shipped one"
    if args.untrained and args.checkpoint:
        raise ValueError("give --checkpoint or --untrained, not both")
    if args.untrained:
        return Predictor.untrained(args.untrained, backend=args.backend, model=args.model, **kw), \
            f"untrained-{args.untrained}" if args.model == "deepipc" else f"untrained-{args.model}-{args.untrained}"
    path = Path(args.checkpoint) if args.checkpoint else SHIPPED_CHECKPOINT
    if not path.is_file():
        if args.checkpoint:
            raise FileNotFoundError(f"checkpoint not found: {path}")
        log.warning("no shipped checkpoint at %s: running an UNTRAINED lite model (it will not drive well)", path)
        return Predictor.untrained("lite", backend=args.backend, **kw), "untrained-lite"
    return Predictor.load(path, backend=args.backend, **kw), path.stem


def build(args: argparse.Namespace) -> InferenceCore:
    predictor, name = build_predictor(args)
    return InferenceCore(predictor, model_name=name, publish_images=not args.no_images,
                         yield_guard=make_yield_guard(args.yield_guard))


def make_yield_guard(choice: str):
    """The guard of ``--yield-guard on|off`` (None for off)."""
    if choice not in ("on", "off"):
        raise ValueError(f"--yield-guard must be on or off, got {choice!r}")
    from deepipc.yield_guard import YieldGuard

    return YieldGuard() if choice == "on" else None


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main("inference", build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
