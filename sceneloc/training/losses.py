"""Training losses, all in pixel-like units so that thresholds read as pixels.

- ``angle_error_px``: the angle-based reprojection error (Li, Ylioinas, Verbeek, Kannala 2018). For a
  pixel's viewing ray r = K^-1 [u, v, 1] and a predicted scene point y in camera coordinates X = R y + t,
  the chord |r/|r| - X/|X|| = 2 sin(theta/2), times the focal length. It is smooth and stays meaningful
  when X is behind the camera or near the image plane, where the plain reprojection error is undefined.
- ``coord_error_px``: distance to a 3D target (depth or SfM point) divided by the target's depth and
  times the focal length: the pixel shift the error would cause if it were sideways.
- ``robust``: a soft clamp tau * tanh(e / tau) whose threshold tau shrinks during training.
"""
from __future__ import annotations

import math

import torch


def camera_points(xyz_n3: torch.Tensor, R_n33: torch.Tensor, t_n3: torch.Tensor) -> torch.Tensor:
    """World points into each point's camera: X = R y + t (all fp32)."""
    return torch.einsum("nij,nj->ni", R_n33, xyz_n3) + t_n3


def rays(uv_n2: torch.Tensor, Kinv_n33: torch.Tensor) -> torch.Tensor:
    """Viewing rays K^-1 [u, v, 1] of pixels (not normalised)."""
    uv1 = torch.cat([uv_n2, torch.ones_like(uv_n2[:, :1])], 1)
    return torch.einsum("nij,nj->ni", Kinv_n33, uv1)


def angle_error_px(xyz_n3, uv_n2, R_n33, t_n3, Kinv_n33, focal_n) -> torch.Tensor:
    """Chord between the viewing ray and the direction to the predicted point, times the focal length."""
    X = camera_points(xyz_n3, R_n33, t_n3)
    r = rays(uv_n2, Kinv_n33)
    chord = (r / r.norm(dim=1, keepdim=True) - X / X.norm(dim=1, keepdim=True).clamp_min(1e-6)).norm(dim=1)
    return chord * focal_n


def world_rays(uv_n2, R_n33, t_n3, Kinv_n33) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Camera centres (n, 3), unit viewing directions (n, 3), both in world coordinates, and the length of
    K^-1 [u, v, 1] (n,): a point at camera depth d on the ray is centre + d * length * direction."""
    r = rays(uv_n2, Kinv_n33)
    length = r.norm(dim=1)
    centre = -torch.einsum("nji,nj->ni", R_n33, t_n3)  # -R^T t
    return centre, torch.einsum("nji,nj->ni", R_n33, r / length[:, None]), length


def angle_error_world_px(xyz_n3, centre_n3, ray_n3, focal_n) -> torch.Tensor:
    """:func:`angle_error_px` from :func:`world_rays`: the same chord, since a rotation keeps lengths, in four
    fewer operations per cell (the head phase's steps are small enough for that to count)."""
    d = xyz_n3 - centre_n3
    return (ray_n3 - d / d.norm(dim=1, keepdim=True).clamp_min(1e-6)).norm(dim=1) * focal_n


def coord_error_px(xyz_n3, target_n3, depth_n, focal_n) -> torch.Tensor:
    """3D distance to the target as the pixel shift it would cause at the target's depth."""
    return (xyz_n3 - target_n3).norm(dim=1) * focal_n / depth_n.clamp_min(0.1)


def robust(err: torch.Tensor, tau: float) -> torch.Tensor:
    """Soft clamp: ~err for err << tau, -> tau for err >> tau (bounded influence of outliers)."""
    return tau * torch.tanh(err / tau)


def tau_schedule(progress: float, tau_start: float, tau_end: float) -> float:
    """Threshold that shrinks from tau_start to tau_end as training progresses (0..1), as in ACE (sqrt)."""
    p = min(max(progress, 0.0), 1.0)
    return tau_end + (tau_start - tau_end) * (1 - math.sqrt(p))
