"""When a pose is ``ok``: independent evidence must agree with it.

A pose from the keyframes (corner matches with stored training views) is ok only where the network's own cells
agree with it: at least :data:`MIN_NETWORK_AGREEMENT` of them within the inlier threshold under that pose. A
pose from the network alone is ok only where a large enough share of its cells are inliers; where keyframes
were there and could not confirm it, that share must be larger (:data:`MIN_SHARE_UNCONFIRMED`): on Lund, the
network's poses that the keyframes did not confirm were the wrong ones. With ``--refine none`` on a model that has
keyframes the pose stays the network's, and the keyframes check it: started from it, they must land within
:data:`CHECK_MAX_SHIFT_SCALES` / :data:`CHECK_MAX_ROTATION_DEG` of it (:func:`disagrees`), or, where they find
no pose, the share rule applies. The figures behind these thresholds: docs/experiments/2026-12-18_trust.md.
"""
from __future__ import annotations

import math

import numpy as np

from sceneloc.geometry import pose_error

# above chance: a network that has not learnt the scene agrees with 0-3 cells; over 1000 room test frames of 10
# models (0.5-10 min builds) no keyframe pose was wrong, and 5 keep every right one of the 2- to 10-minute models
MIN_NETWORK_AGREEMENT = 5  # network cells within the threshold under a keyframe pose
# the network's pose of a model without keyframes: RANSAC's checks alone, as before. 30% would turn 66 wrong ok
# poses of 1000 into 1 but cost 38 right ones, all in builds of 2 minutes or less, and models of tests and users
# that have no keyframes (docs/experiments/2026-12-18_trust.md)
MIN_SHARE = 0.0
# Lund: every pose the keyframes did not confirm was 13-120% of the camera spread off, at 8-24% inliers
MIN_SHARE_UNCONFIRMED = 0.3  # ... where the model's keyframes were tried and did not confirm it
# --refine none: the keyframes' pose, started from the network's, within this of it: 5% of the scene radius, 11 cm
# in the default room (a wrong pose is 25 cm off there) and on Lund 5% of the camera spread (where 5% is wrong).
# The network's wrong ok poses of the default builds were 0.25-0.9 m off and image-consistent (hundreds of
# keyframe matches agree within 5 px), so only the keyframes' own pose tells them (docs/experiments/2026-12-18_trust.md)
CHECK_MAX_SHIFT_SCALES = 0.05
CHECK_MAX_ROTATION_DEG = 10.0


def untrusted(refinement: str, network_agreement: int, inliers: int, points: int, keyframes_tried: bool) -> str:
    """Why an ok pose cannot be trusted ("" when it can): ``refinement`` "keyframes" for a keyframe pose."""
    if refinement == "keyframes":
        if network_agreement < MIN_NETWORK_AGREEMENT:
            return (f"unconfirmed: only {network_agreement} of the network's {points} cells agree with the keyframes' "
                    f"pose (at least {MIN_NETWORK_AGREEMENT} needed)")
        return ""
    share = inliers / points if points else 0.0
    need = MIN_SHARE_UNCONFIRMED if keyframes_tried else MIN_SHARE
    if share < need:
        return (f"unconfirmed: the keyframes did not confirm the network's pose, and only {100 * share:.0f}% of its "
                f"cells are inliers (at least {100 * need:.0f}% needed then)" if keyframes_tried else
                f"unconfirmed: only {100 * share:.0f}% of the network's cells are inliers (at least {100 * need:.0f}%)")
    return ""


def disagrees(network_cam_from_world: np.ndarray, keyframe_cam_from_world: np.ndarray, scale: float) -> str:
    """Why the keyframes' pose contradicts the network's ("" when they agree); ``scale``: the scene radius."""
    dt, dr = pose_error(network_cam_from_world, keyframe_cam_from_world)
    if dt <= CHECK_MAX_SHIFT_SCALES * scale and math.degrees(dr) <= CHECK_MAX_ROTATION_DEG:
        return ""
    return (f"unconfirmed: the keyframes, started from the network's pose, put the camera {dt:.2f} scene units and "
            f"{math.degrees(dr):.1f} deg away from it (at most {CHECK_MAX_SHIFT_SCALES * scale:.2f} and "
            f"{CHECK_MAX_ROTATION_DEG:g} deg)")
