"""``sceneloc train SCENE MODEL``: a per-scene scene coordinate regressor."""
from __future__ import annotations

import argparse

from sceneloc.cli.common import add_config_arguments, add_device_argument, config_values
from sceneloc.training.config import TrainConfig
from sceneloc.training.trainer import train


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="train a scene coordinate regressor for one scene",
                       description="Train a per-scene scene coordinate regressor (angle-based reprojection loss).",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("scene", help="7-Scenes-format scene folder or `sceneloc map` output folder")
    p.add_argument("model", help="output model file (.pt)")
    add_config_arguments(p, TrainConfig, defaults={"minutes": None})  # auto unless --iterations is given
    add_device_argument(p)
    p.add_argument("--resume", action="store_true", help="continue from MODEL.ckpt")
    p.set_defaults(func=run)


def run(args) -> int:
    options = config_values(args, TrainConfig)
    if options["minutes"] is None and options["iterations"] is None:
        options["minutes"] = "auto"
    r = train(args.scene, args.model, device=args.device, resume=args.resume, **options)
    print(f"wrote {r.model_path} ({r.bytes / 1e6:.1f} MB): {r.iterations} iterations in {r.seconds:.0f} s, "
          f"supervision {r.supervision}, {r.inlier_fraction:.0%} of cells within 10 px at the end")
    if r.views and r.views["loaded"] < r.views["in_source"]:
        print(f"trained on {r.views['loaded']} of the scene's {r.views['in_source']} training views, evenly spread "
              f"(memory budget {r.views['memory_budget_gb']:g} GB, --memory-gb)")
    if r.stop:
        print(f"stopped: {r.stop}")
    if r.queries:
        print(f"queries: {r.queries}")
    if r.excluded:
        print(f"left out {len(r.excluded)} training view(s) whose poses disagree with their neighbours': "
              + ", ".join(e["name"] for e in r.excluded))
    return 0
