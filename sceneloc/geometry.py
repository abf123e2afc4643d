"""Pose conventions and conversions: the one place where sceneloc turns one pose form into another.

Conventions (see docs/formats/conventions.md):
- ``cam_from_world`` (4x4) maps world points to camera coordinates, X_c = R X_w + t (COLMAP, OpenCV).
- ``world_from_cam`` (4x4) is its inverse (7-Scenes ``pose.txt``).
- Cameras are OpenCV-style: x right, y down, z forward.
- Pixel coordinates follow COLMAP: the centre of the top-left pixel is (0.5, 0.5).
- Quaternions always carry their order in the name: ``quat_wxyz`` (kornia, COLMAP images.txt,
  the field's result lines) or ``quat_xyzw`` (pycolmap ``Rotation3d.quat``, scipy).
"""
from __future__ import annotations

import cv2
import numpy as np
import pycolmap


def make_rigid(R_33: np.ndarray, t_3: np.ndarray) -> np.ndarray:
    """A 4x4 rigid transform from a rotation matrix and a translation."""
    T = np.eye(4)
    T[:3, :3] = R_33
    T[:3, 3] = np.asarray(t_3, dtype=np.float64).reshape(3)
    return T


def invert_rigid(T_44: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (exact, without a general matrix inverse)."""
    R = T_44[:3, :3]
    t = T_44[:3, 3]
    return make_rigid(R.T, -R.T @ t)


def is_rigid(T_44: np.ndarray, tol: float = 1e-3) -> bool:
    """True when T is a finite 4x4 matrix with an orthonormal, right-handed rotation."""
    T = np.asarray(T_44, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or abs(np.linalg.det(R) - 1.0) > tol:
        return False
    return bool(np.allclose(T[3], [0, 0, 0, 1], atol=tol))


def orthonormalize(R_33: np.ndarray) -> np.ndarray:
    """The nearest rotation matrix (SVD), for poses read from text with few digits."""
    U, _, Vt = np.linalg.svd(R_33)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates: -R^T t."""
    R = cam_from_world[:3, :3]
    return -R.T @ cam_from_world[:3, 3]


# --- quaternions (order in every name) -------------------------------------------------------------

def quat_wxyz_from_matrix(R_33: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 from a rotation matrix (via pycolmap)."""
    quat_xyzw = np.asarray(pycolmap.Rotation3d(np.asarray(R_33, dtype=np.float64)).quat, dtype=np.float64)
    quat_wxyz = quat_xyzw[[3, 0, 1, 2]]
    return quat_wxyz if quat_wxyz[0] >= 0 else -quat_wxyz


def matrix_from_quat_wxyz(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix from a quaternion (w, x, y, z); it need not be normalised."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    return np.asarray(pycolmap.Rotation3d(quat_xyzw_from_wxyz(q / np.linalg.norm(q))).matrix())


def quat_xyzw_from_wxyz(quat_wxyz: np.ndarray) -> np.ndarray:
    return np.asarray(quat_wxyz, dtype=np.float64)[[1, 2, 3, 0]]


def quat_wxyz_from_xyzw(quat_xyzw: np.ndarray) -> np.ndarray:
    return np.asarray(quat_xyzw, dtype=np.float64)[[3, 0, 1, 2]]


# --- library boundaries ----------------------------------------------------------------------------

def to_rigid3d(cam_from_world: np.ndarray) -> pycolmap.Rigid3d:
    """pycolmap Rigid3d (whose quaternion is xyzw) from a 4x4 cam_from_world."""
    quat_xyzw = quat_xyzw_from_wxyz(quat_wxyz_from_matrix(cam_from_world[:3, :3]))
    return pycolmap.Rigid3d(pycolmap.Rotation3d(quat_xyzw), np.asarray(cam_from_world[:3, 3], dtype=np.float64))


def from_rigid3d(rigid: pycolmap.Rigid3d) -> np.ndarray:
    """4x4 matrix from a pycolmap Rigid3d (for an Image, pass ``image.cam_from_world()``)."""
    return np.vstack([np.asarray(rigid.matrix(), dtype=np.float64), [0, 0, 0, 1]])


def rvec_tvec_from_cam_from_world(cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's (rvec, tvec), which map world to camera like cam_from_world."""
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(cam_from_world[:3, :3], dtype=np.float64))
    return rvec.reshape(3), np.asarray(cam_from_world[:3, 3], dtype=np.float64).copy()


def cam_from_world_from_rvec_tvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return make_rigid(R, np.asarray(tvec, dtype=np.float64).reshape(3))


# --- cameras ---------------------------------------------------------------------------------------

def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, sx: float, sy: float | None = None) -> np.ndarray:
    """Intrinsics of the same camera after resizing the image by (sx, sy).

    With COLMAP's pixel convention (pixel centres at +0.5), a resize scales the principal point directly.
    """
    sy = sx if sy is None else sy
    S = np.diag([sx, sy, 1.0])
    return S @ K


def project(K: np.ndarray, cam_from_world: np.ndarray, xyz_n3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points; returns pixel coordinates (n, 2) and depths (n,) along the camera z axis."""
    X = xyz_n3 @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (X @ K.T)[:, :2] / z[:, None]
    return uv, z


def backproject_depth(depth_hw: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray | None = None) -> np.ndarray:
    """3D points (h, w, 3) of a depth map (metres along z; 0 = invalid, gives NaN), in world or camera frame."""
    h, w = depth_hw.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    X = rays * np.where(depth_hw > 0, depth_hw, np.nan)[..., None]
    if world_from_cam is not None:
        X = X @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    return X



def undistorted_pinhole(model: str, width: int, height: int, params) -> pycolmap.Camera:
    """The pinhole camera COLMAP undistorts a lens into (``pycolmap.undistort_camera``, default options, as
    ``sceneloc map`` undistorts its images): its own size and principal point."""
    cam = pycolmap.Camera(model=model, width=width, height=height, params=[float(v) for v in params])
    return pycolmap.undistort_camera(pycolmap.UndistortCameraOptions(), cam)


def undistortion_maps(model: str, width: int, height: int, params) -> tuple[pycolmap.Camera, np.ndarray, np.ndarray]:
    """(pinhole camera, map_x, map_y): for each pixel of the undistorted image, where it lies in the lens's image,
    as float32 ``cv2.remap`` tables (OpenCV indices: pixel centres at integers). One place for this arithmetic, so
    that a scene reader and the localizer's map lens undistort alike."""
    cam = pycolmap.Camera(model=model, width=width, height=height, params=[float(v) for v in params])
    pin = undistorted_pinhole(model, width, height, params)
    w, h = int(pin.width), int(pin.height)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)  # COLMAP: pixel centres at +0.5
    rays = np.c_[pin.cam_from_img(np.c_[u.ravel(), v.ravel()]), np.ones(u.size)]
    src = cam.img_from_cam(rays, check_cheirality=False) - 0.5  # OpenCV: pixel centres at integers
    return pin, src[:, 0].reshape(h, w).astype(np.float32), src[:, 1].reshape(h, w).astype(np.float32)


def interpolate_world_from_cam(world_from_cam_a: np.ndarray, world_from_cam_b: np.ndarray, alpha: float) -> np.ndarray:
    """The pose a fraction ``alpha`` of the way from a to b: the camera centre linearly, the rotation by slerp
    (pycolmap's ``interpolate_camera_poses`` on world_from_cam, whose translation is the centre)."""
    a, b = to_rigid3d(world_from_cam_a), to_rigid3d(world_from_cam_b)
    return from_rigid3d(pycolmap.interpolate_camera_poses(a, b, float(alpha)))

def pose_error(cam_from_world_est: np.ndarray, cam_from_world_gt: np.ndarray) -> tuple[float, float]:
    """(camera-centre distance in metres, rotation angle in radians) between two poses."""
    dt = float(np.linalg.norm(camera_center(cam_from_world_est) - camera_center(cam_from_world_gt)))
    R = cam_from_world_est[:3, :3] @ cam_from_world_gt[:3, :3].T
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return dt, float(np.arccos(cos))


def look_at(center: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """world_from_cam of an OpenCV camera at ``center`` looking at ``target`` (world z up)."""
    f = np.asarray(target, float) - np.asarray(center, float)
    f /= np.linalg.norm(f)
    right = np.cross(f, up)
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        right, down = c * right + s * down, -s * right + c * down
    return make_rigid(np.stack([right, down, f], axis=1), center)
