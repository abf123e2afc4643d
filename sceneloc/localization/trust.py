"""When a pose is ``ok``: independent evidence must agree with it.

A pose from the keyframes (corner matches with stored training views) is ok only where the network's own cells
agree with it: at least :data:`MIN_NETWORK_AGREEMENT` of them within the inlier threshold under that pose. A
pose from the network alone is ok only where a large enough share of its cells are inliers; where keyframes
were there and could not confirm it, that share must be larger (:data:`MIN_SHARE_UNCONFIRMED`): on Lund, the
network's poses that the keyframes did not confirm were the wrong ones. The figures behind these thresholds:
docs/experiments/2026-12-18_trust.md.
"""
from __future__ import annotations

# above chance: a network that has not learnt the scene agrees with 0-3 cells; over 1000 room test frames of 10
# models (0.5-10 min builds) no keyframe pose was wrong, and 5 keep every right one of the 2- to 10-minute models
MIN_NETWORK_AGREEMENT = 5  # network cells within the threshold under a keyframe pose
# the network's pose where no keyframes were tried (--refine none, or a model without them): RANSAC's checks
# alone, as before. 30% would turn 66 wrong ok poses of 1000 into 1 but cost 38 right ones, all in builds of 2
# minutes or less, and models of tests and users that have no keyframes (docs/experiments/2026-12-18_trust.md)
MIN_SHARE = 0.0
# Lund: every pose the keyframes did not confirm was 13-120% of the camera spread off, at 8-24% inliers
MIN_SHARE_UNCONFIRMED = 0.3  # ... where the model's keyframes were tried and did not confirm it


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
