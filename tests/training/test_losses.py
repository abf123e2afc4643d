import math

import numpy as np
import pytest
import torch

from sceneloc.training.losses import angle_error_px, coord_error_px, robust, tau_schedule


def one(x):
    return torch.tensor([x], dtype=torch.float32)


def setup(y, uv=(320.0, 240.0), f=500.0):
    K = torch.tensor([[f, 0, 320.0], [0, f, 240.0], [0, 0, 1]])
    return (torch.tensor([y], dtype=torch.float32), torch.tensor([uv]), torch.eye(3)[None], torch.zeros(1, 3),
            torch.linalg.inv(K)[None], one(f))


def test_angle_zero_on_the_ray():
    # the centre pixel's ray is the optical axis; a point 3 m ahead lies on it
    assert angle_error_px(*setup([0.0, 0.0, 3.0])).item() == pytest.approx(0, abs=1e-4)


def test_angle_hand_computed_offset():
    # a point at (0.3, 0, 3): theta = atan(0.1); chord = 2 sin(theta/2); times f = 500
    theta = math.atan(0.1)
    expected = 500 * 2 * math.sin(theta / 2)
    assert angle_error_px(*setup([0.3, 0.0, 3.0])).item() == pytest.approx(expected, rel=1e-5)
    # close to the plain reprojection error (500 * 0.1 = 50 px) near the axis
    assert expected == pytest.approx(50, rel=0.01)


def test_angle_behind_camera_is_finite_and_maximal():
    e = angle_error_px(*setup([0.0, 0.0, -2.0])).item()
    assert e == pytest.approx(500 * 2.0, rel=1e-5)  # theta = 180 deg: chord 2


def test_angle_uses_pose_and_gradient_flows():
    y, uv, R, t, Kinv, f = setup([0.0, 0.0, 0.0])
    t = torch.tensor([[0.0, 0.0, 2.0]])  # camera 2 m in front of the world origin
    y.requires_grad_(True)
    e = angle_error_px(y, uv, R, t, Kinv, f)
    assert e.item() == pytest.approx(0, abs=1e-4)
    y2 = torch.tensor([[0.2, 0.0, 0.0]], requires_grad=True)
    e2 = angle_error_px(y2, uv, R, t, Kinv, f)
    e2.backward()
    assert y2.grad[0, 0] > 0  # moving the point back towards the ray lowers the error


def test_coord_error_px():
    e = coord_error_px(torch.tensor([[0.0, 0.03, 2.0]]), torch.tensor([[0.0, 0.0, 2.0]]), one(2.0), one(500.0))
    assert e.item() == pytest.approx(0.03 * 500 / 2.0)


def test_robust_and_schedule():
    e = torch.tensor([0.1, 100.0])
    r = robust(e, 10.0)
    assert r[0].item() == pytest.approx(0.1, rel=1e-3) and r[1].item() == pytest.approx(10.0, rel=1e-3)
    assert tau_schedule(0, 50, 2) == 50 and tau_schedule(1, 50, 2) == 2
    assert 2 < tau_schedule(0.5, 50, 2) < 50
    assert np.isclose(tau_schedule(0.25, 50, 2), 2 + 48 * 0.5)


def test_world_rays_give_the_same_angle_error_and_points_on_the_ray():
    import cv2

    from sceneloc.training.losses import angle_error_world_px, world_rays

    rng = np.random.default_rng(3)
    n = 50
    R = np.stack([cv2.Rodrigues(rng.normal(size=3))[0] for _ in range(n)])
    t = rng.normal(size=(n, 3))
    K = np.array([[500.0, 0, 320], [0, 480.0, 240], [0, 0, 1]])
    uv = rng.uniform(0, 640, (n, 2))
    xyz = rng.normal(size=(n, 3)) * 2
    R_t, t_t, uv_t, xyz_t = (torch.tensor(a, dtype=torch.float64) for a in (R, t, uv, xyz))
    Kinv = torch.linalg.inv(torch.tensor(K)).expand(n, 3, 3)
    focal = torch.full((n,), 490.0, dtype=torch.float64)
    centre, ray, length = world_rays(uv_t, R_t, t_t, Kinv)
    expected = angle_error_px(xyz_t, uv_t, R_t, t_t, Kinv, focal)
    assert torch.allclose(angle_error_world_px(xyz_t, centre, ray, focal), expected, atol=1e-9)
    assert expected.max() > 100  # random points: far from their rays, so the check is not trivially zero
    # a point at camera depth 2.5 on the ray projects back to its pixel, at that depth
    X = np.einsum("nij,nj->ni", R, (centre + 2.5 * length[:, None] * ray).numpy()) + t
    assert np.allclose(X[:, 2], 2.5) and np.allclose(X[:, :2] / X[:, 2:] @ K[:2, :2].T + K[:2, 2], uv)
