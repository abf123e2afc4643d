"""When a pose is ``ok``: independent evidence must agree with it.

A pose from the keyframes (corner matches with stored training views) is ok only where the network's own cells
agree with it: at least :data:`MIN_NETWORK_AGREEMENT` of them within the inlier threshold under that pose. A
pose from the network alone is ok only where a large enough share of its cells are inliers; where keyframes
were there and could not confirm it, that share must be larger (:data:`MIN_SHARE_UNCONFIRMED`): on Lund, the
network's poses that the keyframes did not confirm were the wrong ones. With ``--refine none`` or ``check`` on a model that
has keyframes the pose stays the network's, and the keyframes check it (in a ``check`` session: those matched near
the prior): started from it, they must land within
:attr:`SceneExtent.check_max_shift` / :data:`CHECK_MAX_ROTATION_DEG` of it (:func:`disagrees`), or, where they find
no pose, the share rule applies. The figures behind these thresholds: docs/experiments/2026-12-18_trust.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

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
# --refine none: the keyframes' pose, started from the network's, within this of it: 7% of the viewing distance
# (the median camera-to-scene distance), at most 10 cm in a metric scene. In the default room (1.5 m) that is the
# 10-11 cm that 5% of its radius gave before, where a wrong pose is 25 cm off; for an object seen from 0.65 m,
# 4.5 cm instead of the 2 mm that its radius gave, which refused every pose (docs/experiments/2026-12-21_rules-beyond-rooms.md).
# The network's wrong ok poses of the default builds were 0.25-0.9 m off and image-consistent (hundreds of
# keyframe matches agree within 5 px), so only the keyframes' own pose tells them (docs/experiments/2026-12-18_trust.md)
CHECK_MAX_SHIFT_VIEW_DISTANCE = 0.07
CHECK_MAX_SHIFT_M = 0.10
CHECK_MAX_ROTATION_DEG = 10.0
# A camera farther from the scene centre than this many scene radii, and than this many times the farthest
# training camera, is implausible: a room's cameras stand inside it, an object's 15-20 of its radii away
MAX_CENTER_DISTANCE_SCALES = 10.0
MAX_CENTER_DISTANCE_CAMERAS = 3.0
# A pose found from a motion prior stands only this close to the prior (a share of the larger of the scene radius
# and the viewing distance: 0.5 m in the default room, 16 cm around an object seen from 0.65 m)
PRIOR_MAX_SHIFT_SHARE = 0.25


@dataclass(frozen=True)
class SceneExtent:
    """The sizes a model's rules compare with: ``scale`` (the mean distance of the scene's points from its centre,
    the network's normalisation), ``camera_radius`` (the farthest training camera from the centre),
    ``view_distance`` (median distance from a training camera to the point it sees) and whether the units are
    metres. Model files from before 2026-12-21 have only the scale: the others then follow from it as in a room."""

    scale: float
    camera_radius: float = 0.0
    view_distance: float = 0.0
    metric: bool = True

    @classmethod
    def from_meta(cls, meta: dict, scale: float) -> SceneExtent:
        """From a model file's metadata and its network's ``scale``."""
        scale = float(scale)
        e = meta.get("extent") or {}
        return cls(scale, float(e.get("camera_radius", 0.0)), float(e.get("view_distance", scale)),
                   bool(e.get("metric", True)))

    @property
    def max_center_distance(self) -> float:
        return max(MAX_CENTER_DISTANCE_SCALES * self.scale, MAX_CENTER_DISTANCE_CAMERAS * self.camera_radius)

    @property
    def check_max_shift(self) -> float:
        shift = CHECK_MAX_SHIFT_VIEW_DISTANCE * self.view_distance
        return min(shift, CHECK_MAX_SHIFT_M) if self.metric else shift

    @property
    def prior_max_shift(self) -> float:
        return PRIOR_MAX_SHIFT_SHARE * max(self.scale, self.view_distance)

    def length(self, x: float) -> str:
        """A distance as a person reads it: metres, centimetres or millimetres, or scene units where not metric."""
        if not self.metric:
            return f"{x:.3g} scene units"
        return f"{x:.2f} m" if abs(x) >= 1 else f"{100 * x:.1f} cm" if abs(x) >= 0.01 else f"{1000 * x:.1f} mm"


# The evidence for a pose against the alternative a near-symmetric scene makes image-consistent: the same camera
# rolled half a turn about its optical axis. Over the suite's right poses (dino_ring, tum_fr1_rpy: 67 of them) the
# rolled pose had at most 5% of the pose's agreeing cells; a pose whose rolled twin has half as many is a coin toss
# (docs/experiments/2026-12-21_rules-beyond-rooms.md)
MAX_ROLLED_SHARE = 0.5
# ... and at least this many: a briefly trained network agrees with 8-15 cells of a right pose and its twin with up to
# 5 by chance (the tracking tests' model), so below 10 the twin is noise, not an alternative
MIN_ROLLED_AGREEMENT = 10
ROLL_HALF_TURN = np.diag([-1.0, -1.0, 1.0, 1.0])  # left-multiplies cam_from_world: x and y of the camera flip


def ambiguous(agreement: int, rolled_agreement: int) -> str:
    """Why a pose is no better supported than its half-turn-rolled twin ("" when it clearly is)."""
    if rolled_agreement < max(MIN_ROLLED_AGREEMENT, MAX_ROLLED_SHARE * agreement):
        return ""
    return (f"unconfirmed: the same camera rolled 180 deg is as well supported ({rolled_agreement} of the network's "
            f"cells agree with it, {agreement} with this pose)")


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


def disagrees(network_cam_from_world: np.ndarray, keyframe_cam_from_world: np.ndarray, extent: SceneExtent) -> str:
    """Why the keyframes' pose contradicts the network's ("" when they agree)."""
    dt, dr = pose_error(network_cam_from_world, keyframe_cam_from_world)
    if dt <= extent.check_max_shift and math.degrees(dr) <= CHECK_MAX_ROTATION_DEG:
        return ""
    return (f"unconfirmed: the keyframes, started from the network's pose, put the camera {extent.length(dt)} and "
            f"{math.degrees(dr):.1f} deg away from it (at most {extent.length(extent.check_max_shift)} and "
            f"{CHECK_MAX_ROTATION_DEG:g} deg)")
