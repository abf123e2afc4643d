"""``sceneloc train SCENE MODEL``: a per-scene scene coordinate regressor."""
from __future__ import annotations

import argparse

from sceneloc.network.encoders import ENCODERS
from sceneloc.network.keyframes import MAX_KEYFRAMES
from sceneloc.training.trainer import train


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="train a scene coordinate regressor for one scene",
                       description="Train a per-scene scene coordinate regressor (angle-based reprojection loss).",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("scene", help="7-Scenes-format scene folder or `sceneloc map` output folder")
    p.add_argument("model", help="output model file (.pt)")
    p.add_argument("--minutes", type=float, default=None, help="time budget (10 minutes unless --iterations is given)")
    p.add_argument("--iterations", type=int, default=None, help="iteration budget (with --minutes: first reached)")
    p.add_argument("--supervision", default="auto", choices=["auto", "depth", "sfm", "none"],
                   help="3D targets: depth maps, SfM points, or none (poses only); auto picks what the scene has")
    p.add_argument("--batch", type=int, default=8, help="crops per step, each from another training view")
    p.add_argument("--crop", type=int, default=128, help="crop side in pixels at training resolution")
    p.add_argument("--scale", type=float, default=None,
                   help="training resolution relative to the images (default: about 320 px wide on a CPU, 640 on CUDA)")
    p.add_argument("--encoder", default="finetune", choices=list(ENCODERS),
                   help="pretrained: the shipped encoder, frozen, head-only training; finetune: start from it, "
                        "then train end to end and head only like scratch; scratch: learn the encoder for this "
                        "scene end to end first; random: a frozen random encoder (a baseline)")
    p.add_argument("--head-fraction", type=float, default=0.5,
                   help="with --encoder scratch: share of the budget for training the head alone on a buffer "
                        "of frozen encoder features")
    p.add_argument("--head-warmup", type=float, default=0.1,
                   help="with --encoder finetune and depth or SfM targets: share of the budget for training the "
                        "head alone on the pretrained features before training end to end")
    p.add_argument("--keyframes", type=int, default=MAX_KEYFRAMES,
                   help="training views kept as keyframes for precise queries (ORB features lifted with the depth "
                        "maps, or triangulated from the training poses without depth supervision); 0: none")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: all cores; on a machine busy with other work 1 is much faster)")
    p.add_argument("--resume", action="store_true", help="continue from MODEL.ckpt")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args) -> int:
    minutes = 10.0 if args.minutes is None and args.iterations is None else args.minutes
    r = train(args.scene, args.model, minutes=minutes, iterations=args.iterations, supervision=args.supervision,
              device=args.device, resume=args.resume, seed=args.seed, batch=args.batch, crop=args.crop, scale=args.scale,
              head_fraction=args.head_fraction, head_warmup=args.head_warmup, threads=args.threads,
              encoder=args.encoder, keyframes=args.keyframes)
    print(f"wrote {r.model_path} ({r.bytes / 1e6:.1f} MB): {r.iterations} iterations in {r.seconds:.0f} s, "
          f"supervision {r.supervision}, {r.inlier_fraction:.0%} of cells within 10 px at the end")
    return 0
