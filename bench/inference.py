"""Latency of the inference API, eager PyTorch vs the fast backend, in one run, for any model of the registry.

    .venv/bin/python bench/inference.py                       # DeepIPC paper and lite, 30 timed calls each
    .venv/bin/python bench/inference.py --configs paper --repeats 50 --json
    .venv/bin/python bench/inference.py --checkpoint runs/best.pt   # a trained model instead of random weights
    .venv/bin/python bench/inference.py --model aim-mt,huang  # the baselines' paper and lite (deepipc.models)

What is timed: ``Predictor.__call__`` on a raw synthetic 720x1280 observation (centre crop + nearest resize, depth
back-projection, the network including argmax and BEV projection, and Algorithm 1), wall clock, batch 1. Eager and
fast calls alternate in blocks (``--block``), so both see the same machine load; medians are reported because this
2-core machine is shared and noisy.

    .venv/bin/python bench/inference.py --checkpoint checkpoints/deepipc_lite.pt --frames runs/cache  # + real frames

Without a checkpoint the model is randomly initialised (seeded). Deviation = max over the observations of
|fast - eager| for waypoints (m) and the MLP commands, and the fraction of pixels whose predicted class differs.
Read the deviations of a random model with care: a fresh model's BatchNorm layers are identities, its GRU
saturates and its waypoints hardly depend on the image, so bf16 errors in perception barely reach them (a lower
bound); ``--calibrate-bn`` sets BN statistics from synthetic frames, which makes the random model sensitive, indeed
chaotic (its segmentation logits have no margins), so its deviations are an upper bound. Only ``--checkpoint`` with
a trained model measures what a vehicle would see, and ``--frames`` adds the deviation on recorded frames (the
network inputs of a data-set cache, ``deepipc train --cache``), spread evenly over all its runs.

``--model`` (comma-separated registry names, default ``deepipc``) benches each model's presets in turn, on the
same fast backend (OpenVINO for every model where it is installed; the baselines as one graph,
:mod:`deepipc.single_graph`). A baseline has only some of DeepIPC's outputs: AIM-MT no MLP commands (its
``mlp_*`` figures are its PID's), Huang et al. no waypoints (its waypoint deviation is 0).

FLOPs are counted from the conv/linear/GRU layers (``deepipc.flops``, DeepIPC only: null for the baselines);
"achieved GFLOP/s" divides them by the median end-to-end latency, so it includes preprocessing and control. With
``--json`` the last line is one JSON object: {"cpu": {"model", "flags", "openvino", "isa_cap"}, "paper": {"model",
"params", "eager_ms", "fast_ms", "fast_backend", "wp_dev_m", "gflops", ...}, "lite": {...}} (a baseline's configs
are keyed ``aim-mt-paper``, ``huang-lite``, ...): ``cpu`` names the processor, the instruction sets of
``deepipc.cpu.FLAGS_OF_INTEREST`` it has, OpenVINO's capabilities and any instruction-set cap, so figures from
different machines are never mixed up.

    .venv/bin/python bench/inference.py --precision auto --json   # what the inference node would pick, and why
    ONEDNN_MAX_CPU_ISA=AVX2 .venv/bin/python bench/inference.py --precision fp32 --json  # an AVX2-only CPU's kernels

Under an instruction-set cap (``ONEDNN_MAX_CPU_ISA``, :mod:`deepipc.cpu`) OpenVINO's kernels keep to it: an AVX-512
machine then runs what an AVX2-only one would (the same kernels on another core, so a ratio to fp32 carries over
better than a latency), and ``cpu.isa_cap`` in the JSON says so.

    .venv/bin/python bench/inference.py --model deepipc,aim-mt,huang --interleave --precision bf16 --json

``--interleave`` compares the models with each other instead of with eager: per config, every model's fast backend
runs one frame in turn (round robin, ``--repeats`` rounds, network time of ``backend.run``), so all see the same
machine load; it reports each model's median and the median over rounds of its time divided by the first model's
in the same round (``ratio``), the figure to trust on a loaded machine. JSON: {"cpu", "interleaved": {config:
{model: {"median_ms", "ratio", "backend"}}}}.

With ``--precision auto`` each config's object gains ``auto``: the chosen precision, the reason, whether the verdict
came from the cache, and each candidate's median network time and deviation from fp32 (``deepipc.precision``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

# torch's OpenMP threads busy-wait by default. On an idle machine that makes eager ~25 % faster (paper 240 vs
# 323 ms measured here), but the spinning threads then take the cores from whatever runs next in the process (the
# fast backend measured 111 instead of 59 ms) and eager itself collapses 10-40x as soon as another process uses a
# core. Passive waiting keeps both figures meaningful on this shared machine; export OMP_WAIT_POLICY=ACTIVE to
# measure torch's default. Must be set before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deepipc.backends import resolve_backend_name  # noqa: E402
from deepipc.checkpoint import load_checkpoint  # noqa: E402
from deepipc.config import get_config  # noqa: E402
from deepipc.cpu import detect, openvino_capabilities  # noqa: E402
from deepipc.dataset import DatasetError, DrivingDataset, open_runs  # noqa: E402
from deepipc.flops import count_flops  # noqa: E402
from deepipc.inference import Predictor  # noqa: E402
from deepipc.model import DeepIPC, count_parameters  # noqa: E402
from deepipc.models import MODEL_NAMES, get_spec, spec_of  # noqa: E402
from deepipc.observation import NetworkInputs  # noqa: E402
from deepipc.synthetic import calibrate_batchnorm, synthetic_observation  # noqa: E402


def timed_call(predictor, obs) -> tuple[float, object]:
    t0 = time.perf_counter()
    pred = predictor(obs)
    return (time.perf_counter() - t0) * 1e3, pred


def bench_config(model: DeepIPC, fast_backend: str, repeats: int, num_obs: int, threads: int | None,
                 cache_dir: str | None, precision: str | None, block: int = 10,
                 frames: list[NetworkInputs] | None = None, calibration: list[str] | None = None,
                 calibration_samples: int | None = None, perf_counts: bool = False) -> dict:
    cfg = model.config
    observations = [synthetic_observation(seed=100 + i) for i in range(num_obs)]
    common = dict(num_threads=threads, cache_dir=cache_dir)
    t0 = time.perf_counter()
    eager = Predictor(model, "eager", **common)
    t1 = time.perf_counter()
    fast = Predictor(model, fast_backend, precision=precision, calibration=calibration,
                     calibration_samples=calibration_samples, **common)
    t2 = time.perf_counter()
    # int8 is judged against fp32 on the same backend, timed in the same blocks (the goal is a ratio to fp32).
    fp32 = Predictor(model, fast_backend, precision="fp32", **common) if precision == "int8" else None

    # Deviation: same observation sequence, fresh PID state on both.
    eager.reset()
    fast.reset()
    wp_dev = st_dev = th_dev = final_st_dev = final_th_dev = seg_diff = wp_scale = 0.0
    for obs in observations:
        e, f = eager(obs), fast(obs)
        wp_dev = max(wp_dev, float(np.abs(e.waypoints - f.waypoints).max(initial=0.0)))
        wp_scale = max(wp_scale, float(np.abs(e.waypoints).max(initial=0.0)))
        st_dev = max(st_dev, abs(e.mlp_steering - f.mlp_steering))
        th_dev = max(th_dev, abs(e.mlp_throttle - f.mlp_throttle))
        final_st_dev = max(final_st_dev, abs(e.steering - f.steering))
        final_th_dev = max(final_th_dev, abs(e.throttle - f.throttle))
        seg_diff = max(seg_diff, float(np.mean(e.seg_class_map != f.seg_class_map)))

    # Latency: alternate blocks of eager and fast calls on the same observations. Blocks, not single calls:
    # right after an eager call the fast backend measured ~8 ms slower (paper; caches and the other runtime's
    # threads), which a node running only the fast backend never sees; alternating still exposes both to the same
    # machine load.
    eager_ms, fast_ms, fast_parts, fp32_ms = [], [], [], []
    for start in range(0, repeats, block):
        n = min(block, repeats - start)
        for i in range(start, start + n):
            eager_ms.append(timed_call(eager, observations[i % num_obs])[0])
        if fp32 is not None:
            timed_call(fp32, observations[0])
            for i in range(start, start + n):
                fp32_ms.append(timed_call(fp32, observations[i % num_obs])[0])
        timed_call(fast, observations[0])  # one untimed call after the switch
        for i in range(start, start + n):
            ms, pred = timed_call(fast, observations[i % num_obs])
            fast_ms.append(ms)
            fast_parts.append(pred.timing)

    recorded = frame_deviation(eager, fast, frames) if frames else {}
    extra = {}
    verdict = getattr(fast.backend, "auto", None)
    if verdict is not None:
        extra["auto"] = {"precision": verdict.precision, "reason": verdict.reason, "cached": verdict.cached,
                         "frames": verdict.frames, "measured": [vars(m) for m in verdict.measured]}
    if fp32 is not None:
        f32_med = statistics.median(fp32_ms)
        extra = {"fp32_ms": round(f32_med, 2), "fp32_min_ms": round(min(fp32_ms), 2),
                 "int8_speedup_vs_fp32": round(f32_med / statistics.median(fast_ms), 2),
                 "int8_calibration_frames": int(len(np.load(fast.backend.int8.calibration)["rgb"]))}
        if frames:
            extra.update({f"vs_fp32_{k}": v for k, v in frame_deviation(fp32, fast, frames).items()})
        if perf_counts:
            extra["perf_counts_ms"] = {"fp32": layer_times(fp32.backend, frames or []),
                                       "int8": layer_times(fast.backend, frames or [])}

    flops = count_flops(model)["total"] if isinstance(model, DeepIPC) else None
    e_med, f_med = statistics.median(eager_ms), statistics.median(fast_ms)
    return {
        "model": spec_of(model).name,
        "params": count_parameters(model),
        "input": f"{cfg.input_height}x{cfg.input_width}",
        "eager_ms": round(e_med, 2),
        "fast_ms": round(f_med, 2),
        "fast_backend": f"{fast.backend.name}-{fast.backend.precision}",
        "speedup": round(e_med / f_med, 2),
        "wp_dev_m": float(f"{wp_dev:.3g}"),
        "wp_max_abs_m": float(f"{wp_scale:.3g}"),
        "mlp_steering_dev": float(f"{st_dev:.3g}"),
        "mlp_throttle_dev": float(f"{th_dev:.3g}"),
        "final_steering_dev": float(f"{final_st_dev:.3g}"),
        "final_throttle_dev": float(f"{final_th_dev:.3g}"),
        "seg_pixels_differing": float(f"{seg_diff:.3g}"),
        "gflops": round(flops / 1e9, 3) if flops else None,
        "eager_gflops_per_s": round(flops / 1e9 / (e_med / 1e3), 1) if flops else None,
        "fast_gflops_per_s": round(flops / 1e9 / (f_med / 1e3), 1) if flops else None,
        "eager_p90_ms": round(float(np.percentile(eager_ms, 90)), 2),
        "fast_p90_ms": round(float(np.percentile(fast_ms, 90)), 2),
        "eager_min_ms": round(min(eager_ms), 2),
        "fast_min_ms": round(min(fast_ms), 2),
        "fast_preprocess_ms": round(statistics.median(t.preprocess_ms for t in fast_parts), 2),
        "fast_network_ms": round(statistics.median(t.network_ms for t in fast_parts), 2),
        "fast_control_ms": round(statistics.median(t.control_ms for t in fast_parts), 3),
        "setup_s": {"eager": round(t1 - t0, 1), "fast": round(t2 - t1, 1)},
        "repeats": repeats,
        **recorded,
        **extra,
    }


def interleaved(models: dict[str, list], repeats: int, threads: int | None, cache_dir: str | None,
                precision: str | None) -> dict:
    """``models``: config -> [network, ...]; each config's fast backends run round robin (see the module doc)."""
    out = {}
    observations = [synthetic_observation(seed=100 + i) for i in range(4)]
    for cfg, nets in models.items():
        ps = [Predictor(net, "fast", precision=precision, num_threads=threads, cache_dir=cache_dir) for net in nets]
        names = [spec_of(net).name for net in nets]
        inputs = [[p.preprocessor(o) for o in observations] for p in ps]
        times = [[] for _ in ps]
        for r in range(repeats):
            for k, p in enumerate(ps):
                t0 = time.perf_counter()
                p.backend.run(inputs[k][r % len(observations)])
                times[k].append((time.perf_counter() - t0) * 1e3)
        out[cfg] = {n: {"median_ms": round(statistics.median(t), 2),
                        "ratio": round(statistics.median(a / b for a, b in zip(t, times[0])), 2),
                        "backend": f"{p.backend.name}-{p.backend.precision}"} for n, t, p in zip(names, times, ps)}
    return out


def layer_times(backend, frames: list[NetworkInputs], runs: int = 10) -> dict:
    """Perception-graph time per OpenVINO kernel kind (exec type, e.g. ``jit_avx2_I8``; ms per frame, median
    frame of ``runs``), from OpenVINO's own counters (``PERF_COUNT``) on a separately compiled copy."""
    import openvino as ov

    compiled = ov.Core().compile_model(str(backend.perception_graph), "CPU", {
        "PERFORMANCE_HINT": "LATENCY", "PERF_COUNT": True,
        "INFERENCE_PRECISION_HINT": "f32" if backend.precision in ("fp32", "int8") else "bf16"})
    request = compiled.create_infer_request()
    c = backend.config
    inputs = frames[0] if frames else NetworkInputs(
        rgb=np.zeros((1, c.input_height, c.input_width, 3), np.uint8),
        point_cloud=np.zeros((1, c.input_height, c.input_width, 3), np.float32),
        route_points=np.zeros((1, 2, 2), np.float32), wheel_speeds=np.zeros((1, 2), np.float32))
    feed = {"rgb": inputs.rgb, "bev_cells": backend.bev_cells(inputs)}
    per_run = []
    for _ in range(runs + 2):
        request.infer(feed)
        totals: dict[str, float] = {}
        for p in request.get_profiling_info():
            key = f"{p.node_type}/{p.exec_type}"
            totals[key] = totals.get(key, 0.0) + p.real_time.total_seconds() * 1e3
        per_run.append(totals)
    per_run = per_run[2:]  # the first runs allocate
    keys = sorted({k for t in per_run for k in t})
    med = {k: statistics.median(t.get(k, 0.0) for t in per_run) for k in keys}
    top = dict(sorted(med.items(), key=lambda kv: -kv[1])[:12])
    return {"total": round(sum(med.values()), 2), **{k: round(v, 2) for k, v in top.items()}}


def cached_frames(roots: list[str], config, count: int) -> list[NetworkInputs]:
    """``count`` network inputs spread evenly over every cached run under ``roots``, as the data set feeds them."""
    runs = open_runs(roots)
    if not runs:
        raise SystemExit(f"--frames: no data-set cache under {', '.join(roots)}")
    try:
        dataset = DrivingDataset(runs, config)
    except DatasetError as exc:
        raise SystemExit(f"--frames: {exc}") from exc
    frames = []
    for i in np.linspace(0, len(dataset) - 1, min(count, len(dataset))).astype(int):
        s = dataset[int(i)]
        frames.append(NetworkInputs(
            rgb=np.ascontiguousarray(s["rgb"].permute(1, 2, 0).numpy().astype(np.uint8))[None],
            point_cloud=np.ascontiguousarray(s["point_cloud"].permute(1, 2, 0).numpy())[None],
            route_points=s["route_points"].numpy()[None], wheel_speeds=s["wheel_speeds"].numpy()[None]))
    return frames


def frame_deviation(eager, fast, frames: list[NetworkInputs]) -> dict:
    """Network outputs of the fast backend against eager on each frame: max and median waypoint deviation (m),
    max MLP command deviation, max fraction of pixels whose class differs."""
    wp, ctl, seg = [], [], []
    for inputs in frames:
        e, f = eager.backend.run(inputs), fast.backend.run(inputs)
        wp.append(float(np.abs(e.waypoints - f.waypoints).max(initial=0.0)))
        # np.nanmax: AIM-MT's network has no commands (NaN from both backends)
        ctl.append(float(np.nanmax([abs(e.mlp_steering - f.mlp_steering), abs(e.mlp_throttle - f.mlp_throttle), 0.0])))
        seg.append(float(np.mean(e.seg_class != f.seg_class)))
    return {"frames": len(frames), "frames_wp_dev_m": float(f"{max(wp):.3g}"),
            "frames_wp_dev_median_m": float(f"{statistics.median(wp):.3g}"),
            "frames_mlp_dev": float(f"{max(ctl):.3g}"), "frames_seg_pixels_differing": float(f"{max(seg):.3g}")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--model", default="deepipc",
                        help=f"comma-separated models of the registry: {', '.join(MODEL_NAMES)} (default deepipc)")
    parser.add_argument("--configs", default="paper,lite", help="comma-separated presets (default paper,lite)")
    parser.add_argument("--interleave", action="store_true",
                        help="time the models against each other, round robin per config (see above), not eager")
    parser.add_argument("--repeats", type=int, default=30, help="timed calls per backend and config (default 30)")
    parser.add_argument("--observations", type=int, default=4, help="distinct synthetic observations (default 4)")
    parser.add_argument("--block", type=int, default=10, help="calls per backend before switching (default 10)")
    parser.add_argument("--fast-backend", default="fast",
                        help="openvino, onnxruntime or fast (= openvino if installed) (default fast)")
    parser.add_argument("--precision", default=None, choices=("auto", "fp32", "bf16", "int8"),
                        help="fast backend precision: auto (what the inference node picks: the fastest native one "
                             "within deepipc.precision's rule of fp32), bf16, fp32 or int8 (int8 is also timed "
                             "against fp32; needs --calibration) (default: bf16 where native, else fp32)")
    parser.add_argument("--calibration", default=None,
                        help="comma-separated data-set caches of trainval recordings to calibrate int8 on")
    parser.add_argument("--calibration-samples", type=int, default=None, help="int8 calibration frames (default 300)")
    parser.add_argument("--perf-counts", action="store_true",
                        help="with int8: perception time per OpenVINO kernel kind, fp32 and int8 (PERF_COUNT)")
    parser.add_argument("--threads", type=int, default=None, help="backend threads (default: all cores)")
    parser.add_argument("--checkpoint", default=None, help="bench this checkpoint instead of random weights")
    parser.add_argument("--frames", default=None,
                        help="comma-separated data-set cache folders: also measure the deviation on recorded frames")
    parser.add_argument("--frame-count", type=int, default=40, help="recorded frames for --frames (default 40)")
    parser.add_argument("--calibrate-bn", action="store_true",
                        help="set a random model's BN statistics from synthetic frames (see above)")
    parser.add_argument("--cache-dir", default=None, help="ONNX cache (default $DEEPIPC_CACHE_DIR or ~/.cache/deepipc)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = parser.parse_args(argv)

    fast_backend = resolve_backend_name(args.fast_backend)
    if fast_backend == "eager":
        parser.error("--fast-backend must not be eager")
    cpu = detect(openvino_capabilities())
    results = {"cpu": {"model": cpu.model, "flags": list(cpu.flags),
                       "openvino": list(cpu.openvino) if cpu.openvino is not None else None}}
    if args.checkpoint:
        models = {"checkpoint": load_checkpoint(args.checkpoint).model}
    else:
        models = {}
        for model_name in [m.strip() for m in args.model.split(",") if m.strip()]:
            try:
                spec = get_spec(model_name)
            except ValueError as exc:
                parser.error(f"--model: {exc}")
            for name in [c.strip() for c in args.configs.split(",") if c.strip()]:
                torch.manual_seed(args.seed)
                try:
                    model = DeepIPC(get_config(name)) if model_name == "deepipc" else spec.build(name)
                except ValueError as exc:
                    parser.error(f"--configs: {exc}")
                if args.calibrate_bn:
                    calibrate_batchnorm(model, seed=args.seed)
                models[name if model_name == "deepipc" else f"{model_name}-{name}"] = model.eval()
    print(cpu.describe())
    if args.interleave:
        if args.checkpoint or len(models) < 2:
            parser.error("--interleave compares two or more models of --model, without --checkpoint")
        by_config: dict[str, list] = {}
        for model in models.values():
            by_config.setdefault(model.config.name, []).append(model)
        results["interleaved"] = interleaved(by_config, args.repeats, args.threads, args.cache_dir, args.precision)
        for cfg, row in results["interleaved"].items():
            print(f"[{cfg}] " + ", ".join(f"{n} {r['backend']} {r['median_ms']} ms ({r['ratio']}x)"
                                          for n, r in row.items()))
        if args.json:
            print(json.dumps(results))
        return 0
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, OMP_WAIT_POLICY="
          f"{os.environ.get('OMP_WAIT_POLICY')}; fast backend {fast_backend}; {args.repeats} timed calls per backend, "
          f"alternating")
    for name, model in models.items():
        frames = (cached_frames([f.strip() for f in args.frames.split(",") if f.strip()], model.config,
                                args.frame_count) if args.frames else None)
        calibration = [c.strip() for c in args.calibration.split(",") if c.strip()] if args.calibration else None
        r = bench_config(model, fast_backend, args.repeats, args.observations, args.threads, args.cache_dir,
                         args.precision, args.block, frames, calibration, args.calibration_samples, args.perf_counts)
        results[model.config.name if name == "checkpoint" else name] = r
        print(f"\n[{name}] {r['model']}, {r['params']:,} params, input {r['input']}, {r['gflops']} GFLOP/frame")
        print(f"  eager          median {r['eager_ms']:8.2f} ms  p90 {r['eager_p90_ms']:8.2f}  "
              f"min {r['eager_min_ms']:8.2f}  {r['eager_gflops_per_s']} GFLOP/s")
        print(f"  {r['fast_backend']:<14} median {r['fast_ms']:8.2f} ms  p90 {r['fast_p90_ms']:8.2f}  "
              f"min {r['fast_min_ms']:8.2f}  "
              f"{r['fast_gflops_per_s']} GFLOP/s  (preprocess {r['fast_preprocess_ms']} ms, "
              f"network {r['fast_network_ms']} ms, control {r['fast_control_ms']} ms)")
        print(f"  speedup {r['speedup']}x; deviation vs eager: waypoints {r['wp_dev_m']:.2e} m "
              f"(largest waypoint coordinate {r['wp_max_abs_m']:.3g} m), "
              f"MLP steering {r['mlp_steering_dev']:.2e}, throttle {r['mlp_throttle_dev']:.2e}, final steering "
              f"{r['final_steering_dev']:.2e}, throttle {r['final_throttle_dev']:.2e}, "
              f"seg pixels differing {100 * r['seg_pixels_differing']:.3f} %")
        if "frames" in r:
            print(f"  on {r['frames']} recorded frames: waypoints max {r['frames_wp_dev_m']:.2e} m, median "
                  f"{r['frames_wp_dev_median_m']:.2e} m; MLP commands max {r['frames_mlp_dev']:.2e}; seg pixels "
                  f"differing max {100 * r['frames_seg_pixels_differing']:.3f} %")
        if "fp32_ms" in r:
            print(f"  openvino-fp32   median {r['fp32_ms']:8.2f} ms  min {r['fp32_min_ms']:8.2f}: int8 is "
                  f"{r['int8_speedup_vs_fp32']}x fp32 ({r['int8_calibration_frames']} calibration frames)")
        if "vs_fp32_frames" in r:
            print(f"  int8 vs fp32 on {r['vs_fp32_frames']} recorded frames: waypoints max "
                  f"{r['vs_fp32_frames_wp_dev_m']:.2e} m, median {r['vs_fp32_frames_wp_dev_median_m']:.2e} m; MLP "
                  f"commands max {r['vs_fp32_frames_mlp_dev']:.2e}; seg pixels differing max "
                  f"{100 * r['vs_fp32_frames_seg_pixels_differing']:.3f} %")
        if "auto" in r:
            print(f"  precision auto chose {r['auto']['precision']} "
                  f"({'cached verdict' if r['auto']['cached'] else 'measured now'}, {r['auto']['frames']}): "
                  f"{r['auto']['reason']}")
        for kind, times in r.get("perf_counts_ms", {}).items():
            print(f"  {kind} perception by kernel (ms): " + ", ".join(f"{k} {v}" for k, v in times.items()))
        print(f"  setup: eager {r['setup_s']['eager']} s, fast {r['setup_s']['fast']} s (export/compile or cache, "
              f"warm-up)")
    if args.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
