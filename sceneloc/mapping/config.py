"""Mapping options: one home. Each field of :class:`MapConfig` is a ``sceneloc map`` flag (``max_image_size`` is
``--max-image-size``; ``single_camera`` False is ``--per-image-camera``) and a keyword of
:func:`sceneloc.mapping.build.map_images`; the help text is in the field.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sceneloc.options import option

MATCHERS = ("auto", "exhaustive", "sequential", "vocabtree", "poses")
MAPPERS = ("incremental", "global")
FIRST_OCTAVES = (-1, 0, 1)


@dataclass
class MapConfig:
    """How ``sceneloc map`` builds a map. ``poses_from`` skips pose estimation: points are triangulated from the
    scene's poses and K (the map is then in the scene's frame and units); ``align_to`` moves an SfM map into a
    scene's frame (robust sim3). ``intrinsics``: fx, fy, cx, cy, optionally followed by OpenCV's distortion
    coefficients k1, k2, p1, p2[, k3]."""

    camera_model: str | None = option(None, "COLMAP camera model (default SIMPLE_RADIAL; PINHOLE when intrinsics are "
                                      "known)", str)
    focal: float | None = option(None, "focal length prior in pixels (refined)", float)
    # the command line's type parses "fx,fy,cx,cy[,...]" text (sceneloc.cli.map)
    intrinsics: tuple[float, ...] | None = option(None, "fx,fy,cx,cy in pixels, optionally with OpenCV's distortion "
                                                  "coefficients k1,k2,p1,p2[,k3] (camera model OPENCV or "
                                                  "FULL_OPENCV; kept fixed)")
    single_camera: bool = option(True, "all images share one camera")
    matcher: str = option("auto", "auto: exhaustive up to 40 images; above, 'poses' (nearby cameras, needs "
                          "--poses-from) or sequential with loop detection", choices=MATCHERS)
    max_image_size: int = option(1600, "longest side for feature extraction")
    max_features: int = option(8192, "SIFT detections per image at most (COLMAP may add a second orientation to "
                               "each)")
    first_octave: int = option(-1, "SIFT's first octave: -1 (COLMAP's default) upsamples 2x, 0 (hloc's) is about "
                               "3x faster", choices=FIRST_OCTAVES)
    mapper: str = option("incremental", "COLMAP's incremental or global mapper", choices=MAPPERS)
    align_to: str | Path | None = option(None, "move the map into this scene's frame (robust sim3 on camera "
                                         "centres, rotation from orientations)", str, metavar="SCENE")
    poses_from: str | Path | None = option(None, "skip pose estimation: triangulate from this scene's poses and K",
                                           str, metavar="SCENE")
    pose_neighbours: int = option(15, "with --poses-from: match each image with this many nearby cameras")
    min_registered: float = option(0.8, "fail below this fraction of registered images")
