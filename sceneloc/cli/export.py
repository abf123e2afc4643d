"""``sceneloc export MODEL OUT.ply``: the scene as a coloured point cloud of predicted coordinates."""
from __future__ import annotations

import argparse

from sceneloc.cli.common import add_device_argument
from sceneloc.network.export import export_point_cloud


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="the scene as a coloured point cloud predicted by a model",
                       description="Write the scene coordinates a model predicts for a scene's frames, coloured by "
                                   "the image pixels, as a PLY point cloud.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("model", help="model file written by `sceneloc train`")
    p.add_argument("out", help="output .ply file (written atomically)")
    p.add_argument("--scene", help="7-Scenes-format scene folder (default: the model's training scene)")
    p.add_argument("--split", choices=["train", "test"], default="train", help="which frames to use")
    p.add_argument("--max-frames", type=int, default=100, help="frames to use, spread evenly over the split")
    add_device_argument(p)
    p.set_defaults(func=run)


def run(args) -> int:
    n = export_point_cloud(args.model, args.out, scene=args.scene, max_frames=args.max_frames, device=args.device,
                           split=args.split)
    print(f"wrote {args.out} ({n} points)")
    return 0
