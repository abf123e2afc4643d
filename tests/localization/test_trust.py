"""When a pose is ok: the evidence rules of sceneloc/localization/trust.py."""
from __future__ import annotations

import numpy as np

from sceneloc.geometry import make_rigid
from sceneloc.localization import trust
from sceneloc.localization.trust import disagrees, untrusted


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


def test_refine_none_the_keyframes_pose_must_land_near_the_networks():
    """The keyframes' pose within 5% of the scene radius and 10 degrees of the network's, or the pose is turned down."""
    net = np.eye(4)
    c, s = np.cos(np.radians(12.0)), np.sin(np.radians(12.0))
    turned = make_rigid(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.zeros(3))
    assert disagrees(net, make_rigid(np.eye(3), np.array([0.08, 0, 0])), scale=2.0) == ""  # 8 cm of 10
    assert disagrees(net, make_rigid(np.eye(3), np.array([0.15, 0, 0])), scale=2.0).startswith("unconfirmed")
    assert disagrees(net, turned, scale=2.0).startswith("unconfirmed")  # 12 degrees
