"""What the yield guard (deepipc.yield_guard) adds to a plan's compute, against the plan itself, in one run.

    .venv/bin/python bench/yield_guard.py [--checkpoint checkpoints/deepipc_lite.pt] [--repeats 100] [--json]

Timed, wall clock, alternating so both see the same machine load: the predictor's call on a synthetic 720x1280
observation (preprocessing, the network, BEV, Algorithm 1: what the inference node runs per plan), and the guard's
per-plan work on that prediction as the node does it (``Prediction.points_of``, ``Tracker.update``, ``look``,
``YieldGuard.step``), with the class map overwritten by a busy scene: two people crossing and a parked car in view
(~3,400 points with a depth, of the order of the busiest frames of the online test), their tracks carried over
from plan to plan. Reports the medians and the guard's median share of the plan, and names the CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from emulated_drive import cpu_name  # noqa: E402


def busy_class_map(shape: tuple[int, int], frame: int) -> np.ndarray:
    from deepipc.classes import CLASS_NAMES

    road, person, car = (CLASS_NAMES.index(n) for n in ("road", "person", "car"))
    h, w = shape
    seg = np.full(shape, road, dtype=np.uint8)
    for k, (col, width) in enumerate(((0.30, 0.04), (0.62, 0.05))):  # two people walking across, ~2 px a plan
        c = int(w * col) + 2 * frame * (1 if k == 0 else -1)
        seg[h // 3:h - h // 8, max(0, c):min(w, c + int(w * width))] = person
    seg[h // 2:h - h // 6, int(w * 0.05):int(w * 0.22)] = car
    return seg


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default=str(REPO / "checkpoints" / "deepipc_lite.pt"))
    p.add_argument("--backend", default="fast")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--repeats", type=int, default=100)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    from deepipc.geometry import CameraIntrinsics
    from deepipc.inference import Predictor
    from deepipc.observation import Observation
    from deepipc.yield_guard import YieldGuard, look

    predictor = Predictor.load(args.checkpoint, backend=args.backend, num_threads=args.threads, warmup_runs=1)
    rng = np.random.default_rng(0)
    depth = np.full((720, 1280), 6.0, dtype=np.float32)
    depth[400:] = np.linspace(6.0, 1.5, 320, dtype=np.float32)[:, None]  # the ground comes nearer downwards
    obs = Observation(rgb=rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8), depth=depth,
                      intrinsics=CameraIntrinsics(700.0, 700.0, 640.0, 360.0), color_order="bgr",
                      route_points=np.array([[0.0, 10.0], [0.0, 20.0]], dtype=np.float32),
                      wheel_speeds=np.array([8.0, 8.0], dtype=np.float32))
    guard = YieldGuard()
    plan_ms, guard_ms, points = [], [], []
    pred = predictor(obs)
    for k in range(args.repeats):
        t0 = time.perf_counter()
        pred = predictor(obs)
        t1 = time.perf_counter()
        busy = dataclasses.replace(pred, seg_class_map=busy_class_map(pred.seg_class_map.shape, k))
        t2 = time.perf_counter()
        pts, cls = busy.points_of(guard.cfg.classes)
        tracks = guard.tracker.update(pts, cls, k * 250_000_000, 1.2, 0.0)
        view = look(tracks, busy.waypoints, obs.route_points, guard.cfg, k * 250_000_000)
        guard.step(view, 1.2, float(busy.throttle))
        t3 = time.perf_counter()
        plan_ms.append((t1 - t0) * 1e3)
        guard_ms.append((t3 - t2) * 1e3)
        points.append(len(pts))
    out = {"cpu": cpu_name(), "backend": predictor.backend.name, "precision": predictor.backend.precision,
           "repeats": args.repeats, "plan_ms_median": round(statistics.median(plan_ms), 3),
           "guard_ms_median": round(statistics.median(guard_ms), 3),
           "guard_ms_p95": round(sorted(guard_ms)[int(0.95 * len(guard_ms))], 3),
           "guard_share_of_plan": round(statistics.median(g / p for g, p in zip(guard_ms, plan_ms)), 4),
           "points_median": int(statistics.median(points)), "tracks_last": len(guard.tracker.tracks)}
    print(f"CPU: {out['cpu']}; {out['backend']} {out['precision']}; {args.repeats} plans")
    print(f"plan (predictor call): median {out['plan_ms_median']:.2f} ms")
    print(f"yield guard: median {out['guard_ms_median']:.2f} ms, p95 {out['guard_ms_p95']:.2f} ms on "
          f"{out['points_median']} points ({out['tracks_last']} tracks); median share of the plan "
          f"{100 * out['guard_share_of_plan']:.1f} %")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
