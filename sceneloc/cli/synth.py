"""``sceneloc synth``: render a synthetic scene in the 7-Scenes (or Cambridge, 12-Scenes) layout."""
from __future__ import annotations

import argparse

from sceneloc.scenes.synthetic import synth_scene


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="render a synthetic scene (7-Scenes, 12-Scenes or Cambridge layout)",
                       description="Render a synthetic indoor scene (exact depth and poses) in the 7-Scenes layout.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("out", help="output scene folder")
    p.add_argument("--frames", type=int, default=300, help="frames per sequence")
    p.add_argument("--train-seqs", type=int, default=2, help="training sequences")
    p.add_argument("--test-seqs", type=int, default=1, help="test sequences")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--focal", type=float, default=None, help="focal length in pixels (default 525 * width / 640)")
    p.add_argument("--seed", type=int, default=0, help="room layout, textures and trajectories")
    p.add_argument("--texture-seed", type=int, default=None,
                   help="other textures and lights on the layout of --seed (default: the layout's own)")
    p.add_argument("--layout", choices=["7scenes", "cambridge", "12scenes"], default="7scenes",
                   help="file layout to write (cambridge: no depth)")
    p.add_argument("--nuisance", action="store_true", help="add noise, blur and exposure changes to test frames")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.set_defaults(func=run)


def run(args) -> int:
    out = synth_scene(args.out, frames=args.frames, train_seqs=args.train_seqs, test_seqs=args.test_seqs,
                      width=args.width, height=args.height, seed=args.seed, nuisance=args.nuisance,
                      focal=args.focal, overwrite=args.overwrite, texture_seed=args.texture_seed,
                      layout=args.layout)
    print(f"wrote {out} ({args.frames * (args.train_seqs + args.test_seqs)} frames)")
    return 0
