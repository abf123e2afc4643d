"""RANSAC PnP on exact correspondences from a synthetic frame's depth, with outliers; no network."""
import numpy as np
import pytest

from sceneloc.geometry import backproject_depth, pose_error
from sceneloc.localization.pnp import FLAG_NAMES, reprojection_errors, solve_pose
from sceneloc.scenes.sevenscenes import load_scene


def _correspondences(scene_root, outlier_fraction=0.5, pixel_noise=0.0, seed=0):
    """(uv, xyz, K, cam_from_world_gt, outlier mask) from every 2nd pixel of the first test frame."""
    scene = load_scene(scene_root)
    frame = scene.test[0]
    xyz = backproject_depth(scene.load_depth(frame), scene.K, frame.world_from_cam)
    h, w = xyz.shape[:2]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    uv = np.stack([u, v], -1)[::2, ::2].reshape(-1, 2)
    xyz = xyz[::2, ::2].reshape(-1, 3)
    rng = np.random.default_rng(seed)
    outlier = rng.random(len(uv)) < outlier_fraction
    lo, hi = np.nanmin(xyz, 0), np.nanmax(xyz, 0)
    xyz = xyz.copy()
    xyz[outlier] = rng.uniform(lo, hi, (outlier.sum(), 3))  # anywhere in the scene: wrong but plausible
    uv = uv + rng.normal(0, pixel_noise, uv.shape)
    return uv, xyz, scene.K, frame.cam_from_world, outlier


@pytest.mark.parametrize("flags", ["p3p", "usac_fast", "usac_nolo"])
def test_ground_truth_pose_from_half_outliers(tiny_scene, flags):
    uv, xyz, K, gt, outlier = _correspondences(tiny_scene)
    assert outlier.mean() == pytest.approx(0.5, abs=0.05)
    r = solve_pose(uv, xyz, K, threshold_px=2.0, flags=FLAG_NAMES[flags])
    assert r.ok, r.reason
    dt, dr = pose_error(r.cam_from_world, gt)
    assert dt < 1e-3 and np.degrees(dr) < 0.05
    valid = np.isfinite(xyz).all(1)
    # the inliers are the true correspondences: every valid one, and hardly any outlier by chance
    assert r.inlier_mask[valid & ~outlier].mean() > 0.99
    assert r.inlier_mask[outlier].mean() < 0.02
    assert r.median_reprojection_error_px < 0.05


def test_default_ransac_finds_the_pose_among_80_percent_outliers(tiny_scene):
    uv, xyz, K, gt, outlier = _correspondences(tiny_scene, outlier_fraction=0.8, pixel_noise=0.5, seed=2)
    r = solve_pose(uv, xyz, K, threshold_px=2.0)
    assert r.ok, r.reason
    dt, dr = pose_error(r.cam_from_world, gt)
    assert dt < 2e-3 and np.degrees(dr) < 0.1
    assert r.inlier_mask[outlier].mean() < 0.02


def test_errors_and_inliers_are_those_of_the_returned_pose(tiny_scene):
    uv, xyz, K, gt, _ = _correspondences(tiny_scene, pixel_noise=0.7, seed=1)
    r = solve_pose(uv, xyz, K, threshold_px=3.0)
    assert r.ok, r.reason
    err = reprojection_errors(uv, xyz, K, r.cam_from_world)
    np.testing.assert_allclose(r.reprojection_errors_px, err)
    assert np.array_equal(r.inlier_mask, err < 3.0)
    assert r.num_points == len(uv) and r.inlier_ratio == pytest.approx(r.num_inliers / len(uv))
    assert np.isinf(r.reprojection_errors_px[~np.isfinite(xyz).all(1)]).all()  # invalid depth: ignored
    dt, dr = pose_error(r.cam_from_world, gt)
    assert dt < 0.01 and np.degrees(dr) < 0.3  # noisy pixels: still close


def test_refinement_improves_noisy_pose(tiny_scene):
    uv, xyz, K, gt, _ = _correspondences(tiny_scene, pixel_noise=1.0, seed=2)
    raw = solve_pose(uv, xyz, K, threshold_px=4.0, refine=False)
    refined = solve_pose(uv, xyz, K, threshold_px=4.0, refine=True)
    assert raw.ok and refined.ok
    # LM minimises the squared error: over the RANSAC inliers it can only go down
    m = raw.inlier_mask
    assert np.mean(refined.reprojection_errors_px[m] ** 2) < np.mean(raw.reprojection_errors_px[m] ** 2)
    assert pose_error(refined.cam_from_world, gt)[0] < pose_error(raw.cam_from_world, gt)[0]
    assert pose_error(refined.cam_from_world, gt)[0] < 0.005


def test_min_inlier_ratio(tiny_scene):
    uv, xyz, K, _, _ = _correspondences(tiny_scene, outlier_fraction=0.5)
    assert solve_pose(uv, xyz, K, threshold_px=2.0, min_inlier_ratio=0.3).ok
    r = solve_pose(uv, xyz, K, threshold_px=2.0, min_inlier_ratio=0.6)
    assert not r.ok and r.cam_from_world is None and "need 60%" in r.reason


def test_no_pose_from_outliers_only(tiny_scene):
    uv, xyz, K, _, _ = _correspondences(tiny_scene, outlier_fraction=1.0)
    r = solve_pose(uv[:400], xyz[:400], K, threshold_px=1.0)
    assert not r.ok and r.cam_from_world is None
    assert "inliers" in r.reason or "no pose" in r.reason


def test_too_few_correspondences():
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    r = solve_pose(np.zeros((5, 2)), np.ones((5, 3)), K)
    assert not r.ok and "valid correspondences" in r.reason and r.inlier_mask.shape == (5,)
    r = solve_pose(np.full((50, 2), np.nan), np.ones((50, 3)), K)
    assert not r.ok and "only 0 valid" in r.reason
    with pytest.raises(ValueError):
        solve_pose(np.zeros((5, 2)), np.zeros((6, 3)), K)


def test_degenerate_inliers_give_no_pose():
    """Points in a 1 mm ball 1 m away: every point is an inlier of many poses, none is determined."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    rng = np.random.default_rng(0)
    xyz = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.001, (500, 3))
    uv = xyz[:, :2] / xyz[:, 2:] * 500 + [320, 240]  # camera at the origin (cam_from_world = identity)
    r = solve_pose(uv, xyz, K, threshold_px=5.0, flags=FLAG_NAMES["p3p"])  # classic RANSAC returns a pose
    assert not r.ok and r.cam_from_world is None and "degenerate" in r.reason
    r = solve_pose(uv, xyz, K, threshold_px=5.0)  # USAC sees the degeneracy itself
    assert not r.ok and r.cam_from_world is None and ("degenerate" in r.reason or "no pose" in r.reason)


def test_robust_refinement_resists_inliers_that_are_off(tiny_scene):
    # a quarter of the points 6-14 px off in one direction: inside the 20 px threshold, so least squares
    # bends the pose towards them; the Cauchy step should keep to the exact three quarters
    uv, xyz, K, gt, _ = _correspondences(tiny_scene, outlier_fraction=0.0, pixel_noise=0.5, seed=4)
    rng = np.random.default_rng(5)
    off = rng.random(len(uv)) < 0.25
    uv[off] += np.array([1.0, 0.3]) * rng.uniform(6, 14, (off.sum(), 1))
    plain = solve_pose(uv, xyz, K, threshold_px=20.0, robust_scale=0.0)
    robust = solve_pose(uv, xyz, K, threshold_px=20.0)
    assert plain.ok and robust.ok
    good = ~off & np.isfinite(xyz).all(1)
    assert np.median(robust.reprojection_errors_px[good]) < 0.5 * np.median(plain.reprojection_errors_px[good])
    assert pose_error(robust.cam_from_world, gt)[0] < 0.5 * pose_error(plain.cam_from_world, gt)[0]


def test_inlier_spread_is_the_second_principal_deviation():
    from sceneloc.localization.pnp import inlier_spread

    rng = np.random.default_rng(0)
    # points in the camera frame: std 0.5 m along x, 0.2 m along y, 0.01 m along z, 3 m ahead
    X = rng.normal(size=(400, 3)) * [0.5, 0.2, 0.01] + [0, 0, 3.0]
    spread, depth = inlier_spread(X, np.eye(4))
    assert spread == pytest.approx(np.std(X[:, 1], ddof=1), rel=0.02)
    assert depth == pytest.approx(np.median(X[:, 2]))
    # points on a line have no second axis
    line = np.outer(np.linspace(-1, 1, 50), [1.0, 2.0, 0.5]) + [0, 0, 3.0]
    assert inlier_spread(line, np.eye(4))[0] < 1e-6
