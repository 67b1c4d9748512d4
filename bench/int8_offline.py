"""The offline test's total metric (Table 3) of eager, OpenVINO fp32 and OpenVINO int8 on the same test frames.

    .venv/bin/python bench/int8_offline.py --checkpoint checkpoints/deepipc_lite.pt \\
        --calibration CACHE/trainval --test CACHE/test [--json]

Each test run (data-set caches of ``deepipc collect --split test`` recordings) is replayed in time order through
each backend's network and Algorithm 1, as ``deepipc.evaluate.evaluate_offline_run`` replays it. The fast
backends return the class map, not the sigmoid probabilities, so the IoU of all three is taken on the one-hot
class map (eager's too): the figures compare the backends with each other, not with ``deepipc eval-offline``'s
table. The int8 goal is a total metric within 0.01 of fp32.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as bench/inference.py: eager must not spin on a shared CPU

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deepipc.dataset import DrivingDataset, open_runs  # noqa: E402
from deepipc.inference import Predictor  # noqa: E402
from deepipc.metrics import OfflineMetrics  # noqa: E402
from deepipc.observation import NetworkInputs  # noqa: E402


def run_metrics(predictor: Predictor, dataset: DrivingDataset) -> dict:
    c = predictor.config
    metrics = OfflineMetrics(c.num_classes)
    predictor.reset()
    for i in range(len(dataset)):
        s = dataset[i]
        out = predictor.backend.run(NetworkInputs(
            rgb=np.ascontiguousarray(s["rgb"].permute(1, 2, 0).numpy().astype(np.uint8))[None],
            point_cloud=np.ascontiguousarray(s["point_cloud"].permute(1, 2, 0).numpy())[None],
            route_points=s["route_points"].numpy()[None], wheel_speeds=s["wheel_speeds"].numpy()[None]))
        dec = predictor.controller.step(out.waypoints, out.mlp_steering, out.mlp_throttle, s["wheel_speeds"].numpy())
        probs = torch.nn.functional.one_hot(torch.from_numpy(out.seg_class.astype(np.int64)), c.num_classes)
        metrics.update(probs.permute(2, 0, 1)[None].float(), s["seg"][None], torch.from_numpy(out.waypoints)[None],
                       s["waypoints"][None], [dec.steering], [float(s["steering"])], [dec.throttle],
                       [float(s["throttle"])])
    r = metrics.result()
    return {"tm": r.total_metric, "iou": r.iou, "mae_wp": r.mae_waypoints, "mae_st": r.mae_steering,
            "mae_th": r.mae_throttle, "samples": len(dataset)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--calibration", required=True, help="data-set caches of trainval recordings (int8)")
    p.add_argument("--test", required=True, help="data-set caches of test recordings")
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    runs = open_runs([args.test])
    if not runs or any(r.meta.get("split") != "test" for r in runs):
        p.error(f"--test {args.test}: needs data-set caches of test recordings only")
    predictors = {"eager": Predictor.load(args.checkpoint, "eager"),
                  "fp32": Predictor.load(args.checkpoint, "openvino", precision="fp32", cache_dir=args.cache_dir),
                  "int8": Predictor.load(args.checkpoint, "openvino", precision="int8", cache_dir=args.cache_dir,
                                         calibration=args.calibration)}
    results = {}
    for name, predictor in predictors.items():
        per_run = [run_metrics(predictor, DrivingDataset([r], predictor.config)) for r in runs]
        results[name] = {k: float(np.mean([r[k] for r in per_run])) for k in ("tm", "iou", "mae_wp", "mae_st",
                                                                                 "mae_th")}
        results[name]["samples"] = sum(r["samples"] for r in per_run)
        print(f"{name:6s} " + "  ".join(f"{k} {v:.4f}" for k, v in results[name].items() if k != "samples"))
    results["int8_tm_minus_fp32"] = results["int8"]["tm"] - results["fp32"]["tm"]
    print(f"int8 total metric - fp32: {results['int8_tm_minus_fp32']:+.4f} (goal: within 0.01)")
    if args.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
