"""When a pose is ok: the evidence rules of sceneloc/localization/trust.py."""
from __future__ import annotations

import numpy as np
import pytest

from sceneloc.geometry import make_rigid
from sceneloc.localization import trust
from sceneloc.localization.trust import SceneExtent, disagrees, untrusted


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
    """The keyframes' pose within 7% of the viewing distance (at most 10 cm) and 10 degrees of the network's, or
    the pose is turned down."""
    net = np.eye(4)
    c, s = np.cos(np.radians(12.0)), np.sin(np.radians(12.0))
    turned = make_rigid(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.zeros(3))
    room = SceneExtent(scale=2.0, camera_radius=1.0, view_distance=1.5)  # 7% of 1.5 m: 10.5 cm, capped at 10
    assert room.check_max_shift == pytest.approx(0.10)
    assert disagrees(net, make_rigid(np.eye(3), np.array([0.08, 0, 0])), room) == ""  # 8 cm of 10
    assert disagrees(net, make_rigid(np.eye(3), np.array([0.15, 0, 0])), room).startswith("unconfirmed")
    assert disagrees(net, turned, room).startswith("unconfirmed")  # 12 degrees
    # an object 7 cm across seen from 0.65 m: its radius (3.4 cm) would allow 1.7 mm; 7% of the viewing distance 4.55 cm
    dino = SceneExtent(scale=0.034, camera_radius=0.66, view_distance=0.65)
    assert disagrees(net, make_rigid(np.eye(3), np.array([0.03, 0, 0])), dino) == ""
    why = disagrees(net, make_rigid(np.eye(3), np.array([0.06, 0, 0])), dino)
    assert why.startswith("unconfirmed") and "6.0 cm" in why and "4.6 cm" in why  # legible units
    # SfM units: no metric cap
    sfm = SceneExtent(scale=2.0, camera_radius=1.0, view_distance=10.0, metric=False)
    assert disagrees(net, make_rigid(np.eye(3), np.array([0.5, 0, 0])), sfm) == ""


def test_the_scene_extent_takes_the_cameras_and_the_viewing_distance():
    """An object's cameras stand many of its radii away: the far rule and the prior gate follow the cameras."""
    room = SceneExtent(scale=2.13, camera_radius=0.94, view_distance=1.48)
    assert room.max_center_distance == pytest.approx(21.3)  # 10 radii, as before
    assert room.prior_max_shift == pytest.approx(0.25 * 2.13)
    dino = SceneExtent(scale=0.034, camera_radius=0.66, view_distance=0.65)
    assert dino.max_center_distance == pytest.approx(1.98)  # 3 x the farthest training camera, not 0.34 m
    assert dino.prior_max_shift == pytest.approx(0.25 * 0.65)
    old = SceneExtent.from_meta({}, 2.0)  # a model file without the extent: the room rules it had
    assert old.max_center_distance == pytest.approx(20.0) and old.check_max_shift == pytest.approx(0.10)
    assert SceneExtent.from_meta({"extent": {"camera_radius": 0.6, "view_distance": 0.6, "metric": True}},
                                 0.03).max_center_distance == pytest.approx(1.8)


def test_a_pose_no_better_supported_than_its_half_turn_twin_is_ambiguous():
    """Cells of a near-symmetric scene: half of them support a pose, half the same camera rolled 180 degrees."""
    from sceneloc.localization.pnp import reprojection_errors

    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(0, 640, 400), rng.uniform(0, 480, 400)], 1)
    rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T
    xyz = rays * rng.uniform(1.5, 2.5, (len(uv), 1))  # camera at the origin: cam_from_world = identity
    pose = np.eye(4)
    assert np.allclose(trust.ROLL_HALF_TURN[:3, :3], make_rigid(np.diag([-1.0, -1, 1]), np.zeros(3))[:3, :3])
    clean = int(np.sum(reprojection_errors(uv, xyz, K, pose) < 10))
    rolled = int(np.sum(reprojection_errors(uv, xyz, K, trust.ROLL_HALF_TURN @ pose) < 10))
    assert clean == 400 and rolled < 20 and trust.ambiguous(clean, rolled) == ""
    twin = xyz.copy()
    twin[::2] = xyz[::2] * [-1, -1, 1]  # every other cell predicts the point the rolled camera would see there
    clean = int(np.sum(reprojection_errors(uv, twin, K, pose) < 10))
    rolled = int(np.sum(reprojection_errors(uv, twin, K, trust.ROLL_HALF_TURN @ pose) < 10))
    assert clean == 200 and rolled == 200
    assert trust.ambiguous(clean, rolled).startswith("unconfirmed: the same camera rolled 180 deg")


def test_no_path_lets_a_pose_through_that_its_half_turn_twin_explains_as_well(kf_scene, kf_model, monkeypatch):
    """A near-symmetric scene end to end: the network's cells (replaced by exact ones) support the true pose and,
    every other cell, the same camera rolled 180 degrees. Single images, a session's prior and every refinement
    must refuse the pose; with all cells on the true pose the same paths give it ok (so the refusal is the
    twin's doing). The keyframes are kf_model's real ones, so they find the true pose by themselves."""
    from sceneloc.geometry import invert_rigid, pose_error
    from sceneloc.localization import localizer as localizer_mod
    from sceneloc.localization.localizer import Localizer
    from sceneloc.scenes.sevenscenes import load_scene

    scene = load_scene(kf_scene)
    frame = scene.test[5]
    rgb, depth = scene.load_color(frame), scene.load_depth(frame)
    real = localizer_mod.predict_query
    twin_share = {"every": 0}

    def cells(model, image, K, int8=False, descriptor=True):
        _, uv, gem_c = real(model, image, K, int8=int8, descriptor=descriptor)
        rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T
        d = depth[np.clip(uv[:, 1].astype(int), 0, depth.shape[0] - 1), np.clip(uv[:, 0].astype(int), 0, depth.shape[1] - 1)]
        d = np.where(d > 0, d, 2.0)[:, None]
        xyz = (rays * d) @ invert_rigid(frame.cam_from_world)[:3, :3].T + invert_rigid(frame.cam_from_world)[:3, 3]
        if twin_share["every"]:
            rolled = trust.ROLL_HALF_TURN @ frame.cam_from_world  # the rolled camera sees these along the same rays
            twin = (rays * d) @ invert_rigid(rolled)[:3, :3].T + invert_rigid(rolled)[:3, 3]
            xyz[::twin_share["every"]] = twin[::twin_share["every"]]
        return xyz, uv, gem_c

    monkeypatch.setattr(localizer_mod, "predict_query", cells)
    paths = [(refine, prior) for refine in ("keyframes", "check", "none") for prior in (None, frame.cam_from_world)]
    for every in (0, 2):
        twin_share["every"] = every
        for refine, prior in paths:
            r = Localizer(kf_model, "cpu", refine=refine).localize(rgb, K=scene.K, prior_cam_from_world=prior)
            where = (every, refine, prior is not None, r.reason)
            if every:
                assert not r.ok and "rolled 180" in r.reason, where
            else:
                assert r.ok, where
                dt, dr = pose_error(r.cam_from_world, frame.cam_from_world)
                assert dt < 0.01 and np.degrees(dr) < 0.5, where
