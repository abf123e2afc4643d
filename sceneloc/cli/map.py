"""``sceneloc map IMAGES OUT``: structure from motion (pycolmap) on a photo folder or a 7-Scenes scene."""
from __future__ import annotations

import argparse

from sceneloc.mapping.build import map_images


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
    p.add_argument("--camera-model", default=None,
                   help="COLMAP camera model (default SIMPLE_RADIAL; PINHOLE when intrinsics are known)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--focal", type=float, default=None, help="focal length prior in pixels (refined)")
    g.add_argument("--intrinsics", type=_intrinsics_arg, default=None, help="fx,fy,cx,cy in pixels, optionally with OpenCV's distortion coefficients k1,k2,p1,p2[,k3] "
                        "(camera model OPENCV or FULL_OPENCV; kept fixed)")
    p.add_argument("--single-camera", dest="single_camera", action="store_true", default=True,
                   help="all images share one camera")
    p.add_argument("--per-image-camera", dest="single_camera", action="store_false", default=argparse.SUPPRESS,
                   help="one camera per image")
    p.add_argument("--matcher", default="auto", choices=["auto", "exhaustive", "sequential", "vocabtree", "poses"],
                   help="auto: exhaustive up to 40 images; above, 'poses' (nearby cameras, needs --poses-from) "
                        "or sequential with loop detection")
    p.add_argument("--max-image-size", type=int, default=1600, help="longest side for feature extraction")
    p.add_argument("--max-features", type=int, default=8192, help="SIFT detections per image at most (COLMAP may add a second orientation to each)")
    p.add_argument("--first-octave", type=int, default=-1, choices=[-1, 0, 1],
                   help="SIFT's first octave: -1 (COLMAP's default) upsamples 2x, 0 (hloc's) is about 3x faster")
    p.add_argument("--mapper", default="incremental", choices=["incremental", "global"])
    p.add_argument("--align-to", default=None, metavar="SCENE", help="move the map into this scene's frame (robust sim3 on camera centres, rotation from orientations)")
    p.add_argument("--poses-from", default=None, metavar="SCENE",
                   help="skip pose estimation: triangulate from this scene's poses and K")
    p.add_argument("--pose-neighbours", type=int, default=15,
                   help="with --poses-from: match each image with this many nearby cameras")
    p.add_argument("--min-registered", type=float, default=0.8, help="fail below this fraction of registered images")
    p.set_defaults(func=run)


def run(args) -> int:
    r = map_images(args.images, args.out, camera_model=args.camera_model, focal=args.focal, intrinsics=args.intrinsics,
                   single_camera=args.single_camera, matcher=args.matcher, max_image_size=args.max_image_size,
                   max_features=args.max_features, first_octave=args.first_octave,
                   pose_neighbours=args.pose_neighbours,
                   mapper=args.mapper, align_to=args.align_to, poses_from=args.poses_from,
                   min_registered=args.min_registered, verbose=getattr(args, "verbose", False))
    return 0 if r.registered else 2
