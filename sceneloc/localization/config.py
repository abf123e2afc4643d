"""Localizer options: one home. Each field of :class:`LocalizerConfig` is a ``sceneloc localize`` flag
(``min_inlier_ratio`` is ``--min-inlier-ratio``; ``threshold_px`` is ``--threshold`` and ``lens`` is ``--camera``,
as their ``flag`` says) and a keyword of :class:`sceneloc.localization.localizer.Localizer`; the help text is in
the field.

The reasons for the defaults are in docs/method.md, "Figures behind the code".
"""
from __future__ import annotations

from dataclasses import dataclass

from sceneloc.localization import pnp
from sceneloc.localization.lens import LENS_MODES
from sceneloc.options import option

# At 640-pixel image width (the field's usual scale), see threshold_for_width. 20 px measured best among 10-40 px
# (the network's coordinates are off by a few cm, so 10 px is too strict; docs/method.md, "Figures behind the code").
DEFAULT_THRESHOLD_PX = 20.0
# Below 5% of the cells as inliers a pose is what chance gives, not a localization: wrong poses of a poor model
# stayed under it, right ones of a decent model far above (docs/method.md, "Figures behind the code").
DEFAULT_MIN_INLIER_RATIO = 0.05
PRECISIONS = ("auto", "int8", "fp32")  # of the encoder at query time (Localizer)
REFINEMENTS = ("auto", "keyframes", "check", "none")  # the last step of a query (Localizer)


@dataclass
class LocalizerConfig:
    """How a :class:`~sceneloc.localization.localizer.Localizer` localizes (where it runs, ``device``, and the
    intrinsics given on the command line, ``camera``, are its own arguments).

    ``precision`` "auto" runs the encoder in int8 on a CPU when the model file has its calibration
    (:mod:`sceneloc.network.int8`), else in fp32; "int8" requires it; "fp32" never uses it. ``refine`` "keyframes"
    refines each pose with corner matches against the model's keyframes (:mod:`sceneloc.localization.keyframes`);
    "check" keeps the network's pose, which the keyframes check, and takes theirs only where the network finds
    none; "auto" is "keyframes" or "check" as training measured which is the more precise on the scene
    (:mod:`sceneloc.training.consistency`), "none" without keyframes; "none" keeps the network's pose (checked by
    the keyframes where the model has them). ``lens`` "auto" undistorts a
    photo from the map's camera (the model file's ``cameras``: same image size, no intrinsics from the caller or
    the command line) as the training images were undistorted; "map" requires such a camera; "none" takes every
    photo as a pinhole image (:mod:`sceneloc.localization.lens`). ``trust`` False skips the evidence rules of
    :mod:`sceneloc.localization.trust` (to study them: benchmarks/bench_trust.py).
    """

    threshold_px: float = option(DEFAULT_THRESHOLD_PX, "RANSAC inlier threshold in pixels at 640-pixel image width "
                                 "(scaled to each image)", flag="--threshold")
    # None or 0 (the keyword API's old default) is the default too: the Localizer reads it as pnp.DEFAULT_ITERATIONS
    iterations: int = option(pnp.DEFAULT_ITERATIONS, "maximum RANSAC iterations")
    min_inliers: int = option(pnp.DEFAULT_MIN_INLIERS, "fewer RANSAC inliers than this (at least 4): failed")
    min_inlier_ratio: float = option(DEFAULT_MIN_INLIER_RATIO, "fewer inliers than this fraction of the network's "
                                     "cells: failed (chance level)")
    precision: str = option("auto", "the encoder's arithmetic: auto = int8 on a CPU when the model has its "
                            "calibration (faster, within about a frame in 300 of fp32's accuracy), else fp32",
                            choices=PRECISIONS)
    refine: str = option("auto", "keyframes = refine each pose with corner matches (ORB; SIFT in photo "
                         "collections) against the model's keyframes (more precise where the training poses agree, "
                         "and finds poses the network missed); check = keep the network's pose, checked by the "
                         "keyframes, theirs only where the network finds none; auto = whichever of the two training "
                         "measured as the more precise on the scene (sceneloc info shows it); none = the network's "
                         "pose only", choices=REFINEMENTS)
    lens: str = option("auto", "the lens of the map the model was trained on: auto = undistort images of the map "
                       "camera's size (without --focal/--intrinsics) as the training images were; map = require "
                       "it; none = take every image as a pinhole image", choices=LENS_MODES, flag="--camera")
    trust: bool = option(True, "a pose is ok only where independent evidence agrees with it (the network's cells "
                         "with a keyframe pose, the keyframes with the network's), else the image fails with a "
                         "reason; --no-trust skips these rules (to study them: benchmarks/bench_trust.py)")
