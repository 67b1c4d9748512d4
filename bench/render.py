"""Benchmark of the mock camera: time to render one 1280x720 RGB + depth + labels frame on one core.

    python bench/render.py [--world-seed N] [--condition noon|evening] [--frames N] [--agents moving|static] [--json]

Renders frames along a route of the default world (poses 1.25 m apart, so each frame sees a different view) and
reports the median frame time (wall clock, ``frame_ms``) and the CPU time the rendering thread used for it
(``frame_cpu_ms``: on a shared machine the wall time also counts the time other processes held the core), with a
per-stage breakdown. ``--agents moving`` adds the run's moving agents (``drivers_mock.agents``), one simulated
second per frame. It also times a plain copy of a 1280x720x3 uint8 image, interleaved with the frames, and
reports the ratio frame / copy. OpenCV is limited to one thread; numpy's element-wise operations use one anyway.
With ``--json`` the last line is one JSON object (``frame_ms`` first).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from drivers_mock.render import Renderer  # noqa: E402
from drivers_mock.scene import Scene  # noqa: E402
from drivers_mock.world import DEFAULT_WORLD_SEED, world_for_seed  # noqa: E402


def poses_along(path: np.ndarray, step_m: float, n: int) -> list[tuple[float, float, float]]:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    out = []
    for k in range(n):
        t = (k * step_m) % (s[-1] - 1.0)
        x, y = np.interp(t, s, path[:, 0]), np.interp(t, s, path[:, 1])
        x2, y2 = np.interp(t + 0.5, s, path[:, 0]), np.interp(t + 0.5, s, path[:, 1])
        out.append((float(x), float(y), float(np.arctan2(y2 - y, x2 - x))))
    return out


def median_ms(ts: list[float]) -> float:
    return round(statistics.median(ts) * 1e3, 3)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.split("\n\n")[0])
    ap.add_argument("--world-seed", type=int, default=DEFAULT_WORLD_SEED)
    ap.add_argument("--condition", default="noon", choices=("noon", "evening"))
    ap.add_argument("--route", default=None, help="route to drive along (default: the first)")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--agents", default="static", choices=("moving", "static"),
                    help="moving: with the run's moving agents, 1 s of simulated time per frame (default static)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON on the last line")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)

    world = world_for_seed(args.world_seed)
    route = world.route(args.route or next(iter(world.routes)))
    scene = Scene(world, run_seed=0, keep_clear=[route.start_pose[:2]], agents=args.agents, lane_xy=route.path_xy)
    r = Renderer(scene, args.condition)
    poses = poses_along(route.path_xy, 1.25, args.frames)
    r.render(*poses[0])  # warm-up: first-touch page faults of the grids

    src = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)
    frame_t, frame_cpu, copy_t = [], [], []
    stages: dict[str, list[float]] = {}
    for k, pose in enumerate(poses):
        t = time.perf_counter()
        src.copy()
        copy_t.append(time.perf_counter() - t)
        t, c = time.perf_counter(), time.thread_time()
        r.render(*pose, t_s=float(k))
        frame_cpu.append(time.thread_time() - c)
        frame_t.append(time.perf_counter() - t)
    # the stages once more, one by one, for the breakdown
    for pose in poses[: max(10, len(poses) // 3)]:
        for name, ms in stage_times(r, pose).items():
            stages.setdefault(name, []).append(ms)
    result = {
        "frame_ms": median_ms(frame_t),
        "frame_cpu_ms": median_ms(frame_cpu),
        "copy_ms": median_ms(copy_t),
        "ratio_to_copy": round(statistics.median(frame_t) / statistics.median(copy_t), 1),
        "fps": round(1.0 / statistics.median(frame_t), 1),
        "frames": len(frame_t),
        "frame_ms_p90": round(float(np.percentile(frame_t, 90)) * 1e3, 3),
        "stages_ms": {k: round(statistics.median(v), 3) for k, v in stages.items()},
        "condition": args.condition, "world_seed": args.world_seed, "size": [1280, 720],
        "primitives": len(scene.prims), "agents": len(scene.agents),
    }
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:16s} {v}")
    return 0


def stage_times(r: Renderer, pose) -> dict[str, float]:
    """The renderer's stages timed separately (CPU ms of this thread), in the order ``Renderer.render`` runs
    them."""
    H, W = r.cam.height, r.cam.width
    v = r.view(*pose)
    rng = np.random.default_rng(0)
    bgr = np.empty((H, W, 3), np.uint8)
    labels = r.label_base.copy()
    out = {}
    clock = time.thread_time
    t = clock()
    r._sky_into(bgr, pose[2])
    out["sky"] = clock() - t
    t = clock()
    r._ground_into(bgr, labels, v)
    out["ground"] = clock() - t
    depth = r.depth_ground.copy()
    t = clock()
    r._objects_into(bgr, labels, depth, v)
    out["objects"] = clock() - t
    t = clock()
    r._camera_effects(bgr, rng)
    out["camera"] = clock() - t
    t = clock()
    r._depth_effects(depth, rng)
    out["depth"] = clock() - t
    return {k: v * 1e3 for k, v in out.items()}


if __name__ == "__main__":
    raise SystemExit(main())
