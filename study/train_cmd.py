"""``deepipc train``: recordings -> sample cache -> a trained checkpoint (``deepipc.train``).

    deepipc train --config lite --recordings runs/recordings --out runs/train_lite
    deepipc train --model aim-mt --config lite --recordings runs/recordings --out runs/train_aim_mt_lite

``--model`` picks the registry model (``deepipc``, ``aim-mt``, ``huang``; :mod:`deepipc.models`), trained on the same
recordings with the same optimiser and schedule and its own losses (AIM-MT's depth targets: the recorded depth).

Train and validation sets come from the train-val recordings, split by route (``--val-routes``, default every
fourth train-val route: trainval_04, trainval_08, trainval_12, both conditions), as the paper keeps its val set
apart from the train set. The cache (``--cache``, default runs/cache) is built once from the MCAP files and
memory-mapped afterwards. ``--resume`` continues an interrupted run from ``OUT/state.pt``.
For several machines or GPUs: ``torchrun --nproc_per_node N -m study.train_cmd ...``.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

DEFAULT_VAL_ROUTES = "trainval_04,trainval_08,trainval_12"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from deepipc.train import TrainOptions

    d = TrainOptions()
    from deepipc.models import MODEL_NAMES

    p.add_argument("--model", default="deepipc", choices=MODEL_NAMES,
                   help="which model to train (deepipc.models; each trains with its own losses); default deepipc")
    p.add_argument("--config", default="lite", choices=("paper", "lite", "tiny"), help="the model's preset")
    p.add_argument("--recordings", nargs="*", default=["runs/recordings/trainval"],
                   help="MCAP files or folders (default runs/recordings/trainval)")
    p.add_argument("--cache", default="runs/cache", help="sample cache folder (default runs/cache)")
    p.add_argument("--out", default="runs/train", help="output folder (checkpoints, logs, plot)")
    p.add_argument("--val-routes", default=DEFAULT_VAL_ROUTES, help="train-val routes used for validation")
    p.add_argument("--conditions", default="noon,evening")
    p.add_argument("--every", type=int, default=1, help="use every k-th training sample (default 1 = all)")
    p.add_argument("--val-every", type=int, default=1, help="use every k-th validation sample")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--epoch-samples", type=int, default=None,
                   help="samples per epoch (a random subset each epoch; default the whole training set)")
    p.add_argument("--manoeuvre-oversample", type=float, default=d.manoeuvre_oversample, metavar="K",
                   help="draw turn and swerve samples K times as often as straight cruising (default 1 = uniform)")
    p.add_argument("--start-oversample", type=float, default=d.start_oversample, metavar="K",
                   help="draw the samples of each recording's first --start-s seconds (starting from standstill, "
                        "e.g. behind a parked car) K times as often again (default 1)")
    p.add_argument("--start-s", type=float, default=d.start_s, metavar="S",
                   help="how many seconds from a recording's start --start-oversample covers (default %(default)s)")
    p.add_argument("--stop-oversample", type=float, default=d.stop_oversample, metavar="K",
                   help="draw the samples where the expert slows for or stands before something mid-drive (a person "
                        "stepping out, a cyclist; deepipc.dataset.STOP_FRACTION) K times as often again (default 1)")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--plateau-patience", type=int, default=d.plateau_patience)
    p.add_argument("--early-stop", type=int, default=d.early_stop)
    p.add_argument("--mgn-every", type=int, default=d.mgn_every)
    p.add_argument("--mgn-lr", type=float, default=d.mgn_lr)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--max-minutes", type=float, default=None, help="stop after this much training time")
    p.add_argument("--stop-after-steps", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--save-every-s", type=float, default=d.save_every_s)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--imagenet", default=None, help="torchvision ImageNet weights for the RGB encoder (EfficientNet "
                   "for deepipc, ResNet for the baselines)")
    p.add_argument("--init", default=None, metavar="CHECKPOINT",
                   help="fine-tune: start from this checkpoint's weights and MGN loss weights (fresh optimiser; "
                        "a --resume state takes precedence)")
    p.add_argument("--device", default="auto")
    p.add_argument("--resume", action="store_true", help="continue from OUT/state.pt")
    p.add_argument("--ship", default=None, metavar="PATH", help="copy best.pt here at the end")
    p.add_argument("--refresh-data", action="store_true",
                   help="re-scan --recordings at each epoch end and train on new ones too (data still being "
                        "collected); a changed validation set restarts the best-checkpoint bookkeeping")
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last line")


def run(args: argparse.Namespace) -> int:
    import json
    import shutil

    from deepipc.dataset import DrivingDataset, cache_bytes, split_runs
    from deepipc.models import get_spec
    from deepipc.train import TrainOptions, Trainer
    from study.dataset_build import build_cache

    cfg = get_spec(args.model).get_config(args.config)
    conds = [c for c in args.conditions.split(",") if c]
    val_routes = [r for r in args.val_routes.split(",") if r]

    def load_sets():
        runs = build_cache(args.recordings, args.cache, log=lambda s: print(s, file=sys.stderr))
        tv = [r for r in runs if r.meta.get("split") in ("trainval", "unknown")]
        train_runs = split_runs(tv, conditions=conds, exclude_routes=val_routes)
        val_runs = split_runs(tv, conditions=conds, routes=val_routes)
        if not val_runs:  # a tiny data set (tests): validate on the training runs rather than not at all
            print("no validation routes in the data: validating on the training runs", file=sys.stderr)
            val_runs = train_runs
        return runs, DrivingDataset(train_runs, cfg, every=args.every), DrivingDataset(val_runs, cfg)

    import os

    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:  # torchrun: rank 0 builds the cache, the others wait and then open it
        import torch

        if not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if torch.cuda.is_available() and args.device != "cpu"
                                                 else "gloo")
        if rank == 0:
            load_sets()
        torch.distributed.barrier()
    runs, train_set, val_set = load_sets()
    note = {"train": train_set.describe(), "val": val_set.describe(), "cache_bytes": cache_bytes(runs),
            "recordings": [str(r) for r in args.recordings]}
    opt = TrainOptions(
        model=args.model, config=args.config, out=args.out, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
        weight_decay=args.weight_decay, plateau_patience=args.plateau_patience, early_stop=args.early_stop,
        seed=args.seed, mgn_every=args.mgn_every, mgn_lr=args.mgn_lr, epoch_samples=args.epoch_samples,
        manoeuvre_oversample=args.manoeuvre_oversample, start_oversample=args.start_oversample,
        start_s=args.start_s, stop_oversample=args.stop_oversample,
        val_every=args.val_every, max_minutes=args.max_minutes, stop_after_steps=args.stop_after_steps,
        save_every_s=args.save_every_s, num_workers=args.num_workers, threads=args.threads,
        imagenet=args.imagenet, init=args.init, device=args.device, resume=args.resume,
        command="deepipc train " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if sys.argv[1:2] == ["train"]
        else " ".join(shlex.quote(a) for a in sys.argv), data_note=note)
    print(f"train: {note['train']}\nval: {note['val']}", file=sys.stderr)
    trainer = Trainer(opt, train_set, val_set)
    if args.refresh_data:
        def refresh():
            _, tr, va = load_sets()
            if len(tr) != len(trainer.train_set) or len(va) != len(trainer.val_set):
                print(f"data refreshed: train {tr.describe()}; val {va.describe()}", file=sys.stderr)
                return tr, va
            return None

        trainer.refresh = refresh
    result = trainer.fit()
    best = Path(args.out) / "best.pt"
    if rank != 0:
        return 0
    if args.ship and best.is_file():
        Path(args.ship).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(best, args.ship)
        print(f"shipped {best} -> {args.ship}", file=sys.stderr)
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "history"}))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="deepipc train", description=__doc__.split("\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
