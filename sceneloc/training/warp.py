"""Image warps for augmentation that keep track of where every output pixel came from.

Both the end-to-end crops (``sceneloc.training.make_batch``) and the feature buffer's augmented passes
(``sceneloc.training.buffer``) resample an image through a map from output pixels to source pixels; each output cell
then keeps the source pixel it stands for, so the losses use the source camera and targets unchanged.
"""
from __future__ import annotations

import cv2
import numpy as np


def tilt_homography(rng: np.random.Generator, K: np.ndarray, max_deg: float) -> np.ndarray:
    """3x3 map from the pixels of a virtual camera, turned up to ``max_deg`` about its x and y axes, to K's.

    A camera turned about its centre sees exactly this homography of the image (K R K^-1), so the warp
    shows surfaces under a new perspective while every pixel keeps its source ray and 3D target.
    """
    ax, ay = np.radians(rng.uniform(-max_deg, max_deg, 2))
    Rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    Ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    return K @ Rx @ Ry @ np.linalg.inv(K)


def with_tilt(src_from_out: np.ndarray, rng: np.random.Generator, K: np.ndarray, max_deg: float) -> np.ndarray:
    """``src_from_out`` (2x3) followed by a random :func:`tilt_homography` (3x3); unchanged when ``max_deg`` is 0."""
    if max_deg <= 0:
        return src_from_out
    return tilt_homography(rng, K, max_deg) @ np.vstack([src_from_out, [0, 0, 1]])


def warp_to(img: np.ndarray, src_from_out: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``img`` resampled at ``src_from_out`` (2x3 affine or 3x3 homography, COLMAP pixel convention both
    sides) for an output of ``size`` (w, h), float32, borders reflected."""
    T = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]])  # OpenCV pixel -> COLMAP pixel
    H = np.linalg.inv(T) @ np.vstack([src_from_out, [0, 0, 1]])[:3] @ T
    flags, border = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, cv2.BORDER_REFLECT101
    if src_from_out.shape[0] == 2:
        return cv2.warpAffine(img, H[:2], size, flags=flags, borderMode=border).astype(np.float32)
    return cv2.warpPerspective(img, H, size, flags=flags, borderMode=border).astype(np.float32)


def map_points(src_from_out: np.ndarray, uv_n2: np.ndarray) -> np.ndarray:
    """Pixels (n, 2) through a 2x3 affine or a 3x3 homography."""
    h = uv_n2 @ src_from_out[:, :2].T + src_from_out[:, 2]
    return h if src_from_out.shape[0] == 2 else h[:, :2] / h[:, 2:3]
