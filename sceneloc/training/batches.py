"""End-to-end training batches: warped crops from many views, each output cell with its source pixel and target.

Every crop is a random scale/rotation (and optional tilt) warp of a training image plus a mild brightness
change; each output cell keeps the source pixel it stands for, so the losses use the source camera unchanged.
"""
from __future__ import annotations

import math

import numpy as np

from sceneloc.network.model import OUTPUT_STRIDE, normalise_gray
from sceneloc.training.trainset import TrainingSet
from sceneloc.training.warp import map_points, warp_to, with_tilt


def crop_affine(rng, W, H, crop, scale_range=(2 / 3, 3 / 2), max_rot_deg=15.0) -> np.ndarray:
    """2x3 A mapping crop pixels to source pixels (COLMAP convention both sides)."""
    s = math.exp(rng.uniform(math.log(scale_range[0]), math.log(scale_range[1])))  # zoom of the crop
    a = math.radians(rng.uniform(-max_rot_deg, max_rot_deg))
    c, si = math.cos(a) / s, math.sin(a) / s
    L = np.array([[c, -si], [si, c]])
    half = crop / 2
    reach = np.abs(L).sum(1) * half  # keep most of the crop inside the image
    cx = rng.uniform(min(reach[0], W / 2), max(W - reach[0], W / 2))
    cy = rng.uniform(min(reach[1], H / 2), max(H - reach[1], H / 2))
    return np.hstack([L, (np.array([cx, cy]) - L @ [half, half])[:, None]])


def make_batch(ts: TrainingSet, rng: np.random.Generator, batch: int, crop: int, augment: bool = True,
               gain_range=(0.9, 1.1), offset: float = 8.0, tilt_deg: float = 0.0):
    """Warped crops (b, 1, crop, crop) and, per output cell, its frame, source pixel and 3D target.

    ``tilt_deg`` > 0 adds a perspective warp (:func:`tilt_homography`) to the augmentation."""
    idx = rng.choice(len(ts.images), size=batch, replace=len(ts.images) < batch)
    H, W = ts.images[0].shape
    imgs = np.empty((batch, crop, crop), np.float32)
    g = crop // OUTPUT_STRIDE
    cells = (np.stack(np.meshgrid(np.arange(g), np.arange(g)), -1).reshape(-1, 2) * OUTPUT_STRIDE
             + OUTPUT_STRIDE / 2).astype(np.float64)
    uv_src = np.empty((batch, g * g, 2))
    for b, i in enumerate(idx):
        A = crop_affine(rng, W, H, crop) if augment else np.array([[1.0, 0, rng.uniform(0, max(0, W - crop))],
                                                                      [0, 1.0, rng.uniform(0, max(0, H - crop))]])
        if augment:
            A = with_tilt(A, rng, ts.Ks[i], tilt_deg)
        warped = warp_to(ts.images[i], A, (crop, crop))
        if augment:  # mild: strong jitter removed the intensity cue and stalled short runs (benchmarks/bench_train.py)
            warped = warped * rng.uniform(*gain_range) + rng.uniform(-offset, offset)
        imgs[b] = normalise_gray(warped)
        uv_src[b] = map_points(A, cells)
    frame = np.repeat(idx, g * g)
    uv = uv_src.reshape(-1, 2)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    target, depth = ts.targets_at(frame, uv)
    return imgs, frame, uv, target, depth, inside
