"""Training pairs for pretraining the scene-agnostic encoder (``scripts/pretrain_encoder.py``): augmented crops
of two nearby views and the cells of one that see the same 3D point in the other (exact depth and poses,
occlusions removed)."""
from __future__ import annotations

import cv2
import numpy as np

from sceneloc.network.model import OUTPUT_STRIDE, normalise_gray, output_pixel_centers
from sceneloc.training.batches import crop_affine
from sceneloc.training.trainset import TrainingSet


def warped_crop(ts: TrainingSet, i: int, rng, crop: int, gain: float, offset: float, centre=None):
    """An augmented crop (crop, crop) of view i, normalised, and its 2x3 crop-to-source map A.

    ``centre``: the source pixel the crop's centre should land on (default: random)."""
    H, W = ts.images[i].shape
    A = crop_affine(rng, W, H, crop)
    if centre is not None:
        A[:, 2] = np.asarray(centre) - A[:, :2] @ [crop / 2, crop / 2]
    M = np.hstack([A[:, :2], (A[:, :2] @ [0.5, 0.5] + A[:, 2] - 0.5)[:, None]])  # OpenCV pixel centres
    g = cv2.warpAffine(ts.images[i], M, (crop, crop), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                       borderMode=cv2.BORDER_REFLECT101).astype(np.float32)
    g = g * rng.uniform(1 - gain, 1 + gain) + rng.uniform(-offset, offset)
    return normalise_gray(g), A


def project_centre(ts: TrainingSet, i: int, j: int, Ai: np.ndarray, crop: int):
    """Where the 3D point at the centre of crop i appears in view j (None when it does not)."""
    uv = (Ai[:, :2] @ [crop / 2, crop / 2] + Ai[:, 2])[None]
    X, _ = ts.targets_at(np.array([i]), uv)
    if not np.isfinite(X[0, 0]):
        return None
    T = ts.cam_from_world[j]
    Xj = T[:3, :3] @ X[0] + T[:3, 3]
    if Xj[2] <= 0.1:
        return None
    p = ts.Ks[j] @ Xj
    H, W = ts.images[j].shape
    return np.clip(p[:2] / p[2], [0, 0], [W, H])


def correspondences(ts: TrainingSet, i: int, j: int, Ai: np.ndarray, Aj: np.ndarray, crop: int):
    """Cells of crop i whose 3D point is visible in crop j: (cell index in i, continuous cell position in j)."""
    g = crop // OUTPUT_STRIDE
    cells = output_pixel_centers(crop, crop).reshape(-1, 2)
    uv_i = cells @ Ai[:, :2].T + Ai[:, 2]
    H, W = ts.images[i].shape
    inside = (uv_i[:, 0] >= 0) & (uv_i[:, 0] < W) & (uv_i[:, 1] >= 0) & (uv_i[:, 1] < H)
    X, _ = ts.targets_at(np.full(len(cells), i), uv_i)
    ok = inside & np.isfinite(X[:, 0])
    T = ts.cam_from_world[j]
    Xj = X @ T[:3, :3].T + T[:3, 3]
    ok &= Xj[:, 2] > 0.1
    p = Xj @ ts.Ks[j].T
    uv_j = p[:, :2] / np.where(ok, p[:, 2], 1.0)[:, None]
    ok &= (uv_j[:, 0] >= 0) & (uv_j[:, 0] < W) & (uv_j[:, 1] >= 0) & (uv_j[:, 1] < H)
    d = np.zeros(len(cells))
    d[ok] = ts.depth_mm[j, uv_j[ok, 1].astype(int), uv_j[ok, 0].astype(int)] / 1000.0
    ok &= np.abs(d - Xj[:, 2]) < 0.03 * Xj[:, 2]  # not occluded in view j
    L = Aj[:, :2]
    crop_j = (uv_j - Aj[:, 2]) @ np.linalg.inv(L).T
    pos = (crop_j - OUTPUT_STRIDE / 2) / OUTPUT_STRIDE  # continuous cell coordinates in crop j
    ok &= (pos >= 0).all(1) & (pos <= g - 1).all(1)
    return np.nonzero(ok)[0], pos[ok], X[ok]
