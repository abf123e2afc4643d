"""When a pose is ok: the evidence rules of sceneloc/localization/trust.py."""
from __future__ import annotations

from sceneloc.localization import trust
from sceneloc.localization.trust import untrusted


def test_a_keyframe_pose_needs_the_networks_cells_to_agree():
    assert untrusted("keyframes", trust.MIN_NETWORK_AGREEMENT, 0, 1200, True) == ""
    why = untrusted("keyframes", trust.MIN_NETWORK_AGREEMENT - 1, 500, 1200, True)
    assert why.startswith("unconfirmed") and f"only {trust.MIN_NETWORK_AGREEMENT - 1} of the network's 1200" in why


def test_a_network_pose_needs_a_larger_share_when_keyframes_did_not_confirm_it():
    # Lund, 2026-12-18: a wrong network pose with 240 of 1064 cells as inliers, not confirmed by the keyframes
    assert untrusted("", 240, 240, 1064, keyframes_tried=True).startswith("unconfirmed: the keyframes")
    assert untrusted("", 400, 400, 1064, keyframes_tried=True) == ""
    # without keyframes tried (--refine none, or a model without them) RANSAC's own checks decide
    assert untrusted("", 100, 100, 1200, keyframes_tried=False) == ""
