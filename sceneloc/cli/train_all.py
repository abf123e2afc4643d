"""``sceneloc train-all DATA OUT_DIR``: a model for every scene of a dataset, one after another or on Ray."""
from __future__ import annotations

import argparse
import sys

from sceneloc.benchmark.cluster import train_all
from sceneloc.cli.benchmark import add_cluster_arguments
from sceneloc.cli.common import add_device_argument
from sceneloc.errors import InputError
from sceneloc.training.config import minutes_value


def add_parser(sub) -> None:
    p = sub.add_parser("train-all", help="train a model for every scene of a dataset (optionally on Ray)",
                       description="Train OUT_DIR/<scene>.pt for every scene of DATA (any of the three layouts); "
                                   "`sceneloc localize OUT_DIR IMAGE...` then picks the scene per image. With "
                                   "--cluster each scene is a Ray task; a scene that fails is reported and the "
                                   "others are trained. Summary: OUT_DIR/train_all.json.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("data", help="dataset root (several scene folders) or one scene folder")
    p.add_argument("out_dir", help="folder for the <scene>.pt models")
    p.add_argument("--scenes", default=None, help="comma-separated scene folder names (default: all)")
    p.add_argument("--minutes", type=minutes_value, default="auto",
                   help="training budget per scene: minutes, or auto (until held-out views stop improving)")
    p.add_argument("--iterations", type=int, default=None, help="cap on the training iterations per scene")
    p.add_argument("--checkpoint-minutes", type=float, default=None,
                   help="minutes between training checkpoints (an interrupted scene resumes from the last)")
    add_cluster_arguments(p)
    add_device_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()] if args.scenes else None
    extra = {"checkpoint_minutes": args.checkpoint_minutes} if args.checkpoint_minutes else {}
    summary = train_all(args.data, args.out_dir, cluster=args.cluster, scenes=scenes, minutes=args.minutes,
                        iterations=args.iterations, device=args.device, cores_per_scene=args.cores_per_scene,
                        progress=not args.quiet, **extra)
    failed = {k: v for k, v in summary["scenes"].items() if v["status"] != "ok"}
    for name, v in summary["scenes"].items():
        if v["status"] == "ok":
            print(f"{name}: {v['iterations']} iterations in {v['seconds']:.0f} s -> {args.out_dir}/{name}.pt")
        else:
            print(f"sceneloc: scene {name} failed: {v['reason']}", file=sys.stderr)
    if failed:
        raise InputError(f"{len(failed)} of {len(summary['scenes'])} scenes failed (see above)")
    return 0
