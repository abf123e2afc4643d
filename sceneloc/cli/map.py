"""``sceneloc map IMAGES OUT``: structure from motion (pycolmap) on a photo folder or a 7-Scenes scene."""
from __future__ import annotations

import argparse

from sceneloc.cli.common import add_config_argument, add_config_arguments, config_values
from sceneloc.mapping.build import map_images
from sceneloc.mapping.config import MapConfig


def _intrinsics_arg(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) not in (4, 8, 9) or vals[0] <= 0 or vals[1] <= 0:
        raise argparse.ArgumentTypeError(f"expected fx,fy,cx,cy[,k1,k2,p1,p2[,k3]] with positive focal lengths, "
                                         f"got {text!r}")
    return vals


def add_parser(sub) -> None:
    p = sub.add_parser("map", help="camera poses and sparse points from images (SfM with COLMAP)",
                       description="Build a map (poses, intrinsics, 3D points with tracks) from a folder of images "
                                   "or a 7-Scenes-format scene's training split. See docs/formats/map_folder.md.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("images", help="folder of images (recursive) or a 7-Scenes-format scene")
    p.add_argument("out", help="output map folder (re-running reuses its database)")
    add_config_argument(p, MapConfig, "camera_model")
    g = p.add_mutually_exclusive_group()
    add_config_argument(g, MapConfig, "focal")
    add_config_argument(g, MapConfig, "intrinsics", type=_intrinsics_arg)
    # two flags for one field, as before: --single-camera (the default) and --per-image-camera
    add_config_argument(p, MapConfig, "single_camera", action="store_true")
    p.add_argument("--per-image-camera", dest="single_camera", action="store_false", default=argparse.SUPPRESS,
                   help="one camera per image")
    add_config_arguments(p, MapConfig, skip=("camera_model", "focal", "intrinsics", "single_camera"))
    p.set_defaults(func=run)


def run(args) -> int:
    r = map_images(args.images, args.out, **config_values(args, MapConfig), verbose=getattr(args, "verbose", False))
    return 0 if r.registered else 2
