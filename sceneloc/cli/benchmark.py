"""``sceneloc benchmark [DATA]``: sceneloc and the SIFT baseline on the same frames, with the field's metrics."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sceneloc.benchmark.run import METHODS, PARALLEL_MIN_CORES, run_benchmark
from sceneloc.cli.common import add_config_argument, add_device_argument
from sceneloc.errors import InputError
from sceneloc.localization.config import LocalizerConfig
from sceneloc.training.config import minutes_value


def add_parser(sub) -> None:
    p = sub.add_parser("benchmark", help="score sceneloc and a SIFT baseline on scenes (7-Scenes, 12-Scenes, Cambridge)",
                       description="Train/map each method on the training split of every scene, localize every test "
                                   "frame and score against the ground truth. With no DATA (or --synthetic) it "
                                   "renders the default synthetic scene into OUT/synthetic first.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("data", nargs="?", default=None, help="dataset root (several scene folders) or one scene folder")
    p.add_argument("--synthetic", action="store_true", help="benchmark the default synthetic scene (ignores DATA)")
    p.add_argument("--scenes", default=None, help="comma-separated scene folder names (default: all)")
    p.add_argument("--out", default="runs/benchmark", help="output folder")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, from {', '.join(METHODS)}")
    p.add_argument("--minutes", type=minutes_value, default="auto",
                   help="training budget of sceneloc per scene: minutes, or auto (until held-out views stop improving)")
    p.add_argument("--iterations", type=int, default=None, help="cap on sceneloc's training iterations")
    p.add_argument("--poses", choices=["gt", "sfm"], default="gt",
                   help="training poses: ground truth, or an SfM map of the training images (sim3-aligned to GT for scoring)")
    p.add_argument("--sfm-mapper", choices=["incremental", "global"], default="incremental",
                   help="with --poses sfm: COLMAP's incremental or global mapper")
    p.add_argument("--models", default=None, help="folder of <scene>.pt models to reuse instead of training")
    add_device_argument(p)
    g = p.add_argument_group("synthetic scene (with --synthetic or no DATA)")
    g.add_argument("--frames", type=int, default=300, help="frames per sequence (2 train + 1 test sequences)")
    g.add_argument("--width", type=int, default=640)
    g.add_argument("--height", type=int, default=480)
    g.add_argument("--seed", type=int, default=0)
    order = p.add_mutually_exclusive_group()
    order.add_argument("--serial", dest="parallel", action="store_false", default=argparse.SUPPRESS,
                       help="build the methods one after the other, each with all cores (the default below "
                            f"{PARALLEL_MIN_CORES} cores)")
    order.add_argument("--parallel", dest="parallel", action="store_true", default=argparse.SUPPRESS,
                       help="build the sift map on one core while sceneloc trains on the others (the default "
                            f"with {PARALLEL_MIN_CORES} or more cores)")

    # the localizer's options again: default and choices from LocalizerConfig
    add_config_argument(p, LocalizerConfig, "precision", help="sceneloc's query encoder (as `sceneloc localize "
                                                              "--precision`)")
    add_config_argument(p, LocalizerConfig, "refine", help="sceneloc's last step (as `sceneloc localize --refine`)")
    add_cluster_arguments(p)
    p.add_argument("--checkpoint-minutes", type=float, default=None,
                   help="minutes between sceneloc's training checkpoints (a retried Ray task resumes from the last)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def add_cluster_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("many scenes on Ray (pip install 'sceneloc[cluster]')")
    g.add_argument("--cluster", default=None, metavar="auto|local|ADDRESS",
                   help="run each scene as a Ray task: local = a Ray cluster on this machine, auto = the running one "
                        "(ray start) or else local, or a cluster's address HOST:PORT; default: one scene after another")
    g.add_argument("--cores-per-scene", type=int, default=None,
                   help="cores each scene's task asks Ray for (default: the cluster's cores over the scenes)")


def _split(s: str | None) -> list[str] | None:
    return [x.strip() for x in s.split(",") if x.strip()] if s else None


def run(args) -> int:
    run_benchmark(args.data, args.out, scenes=_split(args.scenes), methods=tuple(_split(args.methods) or ()),
                           minutes=args.minutes, iterations=args.iterations, poses=args.poses, models=args.models,
                           device=args.device, sfm_mapper=args.sfm_mapper, synthetic=args.synthetic, frames=args.frames, width=args.width,
                           height=args.height, seed=args.seed, progress=not args.quiet, parallel=getattr(args, "parallel", None),
                           precision=args.precision, refine=args.refine, cluster=args.cluster,
                           cores_per_scene=args.cores_per_scene,
                           train_options={"checkpoint_minutes": args.checkpoint_minutes} if args.checkpoint_minutes else None)
    print(Path(args.out, "report.md").read_text())
    report = json.loads(Path(args.out, "report.json").read_text())
    failed = report.get("failed_scenes") or {}
    if failed:
        for name, why in failed.items():
            print(f"sceneloc: scene {name} failed: {why}", file=sys.stderr)
        raise InputError(f"{len(failed)} of {len(report['config']['scenes'])} scenes failed (see above; the report "
                         f"holds the others: {Path(args.out, 'report.md')})")
    return 0
