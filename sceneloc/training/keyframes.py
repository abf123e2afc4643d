"""Building keyframes at training: which views, and the world points of their corners.

The corners are ORB's in video (7-Scenes-format scenes, and map folders triangulated from a scene's poses) and
SIFT's in photo collections (map folders of SfM), whose views are metres apart and see surfaces at other scales.
Where training uses depth maps, a corner's point is read from its view's depth (:func:`sceneloc.keyframes.lift`).
Without depth (``sceneloc map`` folders, or ``--supervision none|sfm``) it is triangulated from the training
poses: each keyframe's corners are matched with those of its nearest keyframes, kept where they fit the
epipolar geometry of the two poses, and triangulated from all the views that agree (:func:`triangulate`). A
SIFT corner that sits on one of its map folder image's SfM observations takes that observation's point instead
(:func:`on_map_points`): the map's points are bundle-adjusted with all the views.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pycolmap
import torch
from tqdm import tqdm

from sceneloc.geometry import invert_rigid, to_rigid3d
from sceneloc.mapping.map_folder import load_map
from sceneloc.network.keyframes import (
    CORNERS_PER_VIEW,
    DESCRIPTOR_BYTES,
    MAX_KEYFRAMES,
    ORB_LEVELS,
    ORB_LEVELS_PHOTOS,
    RATIO,
    Keyframes,
    detect,
    detector,
    gem,
    lift,
    matchable,
    matcher,
    view_distance,
)
from sceneloc.network.model import to_network_input
from sceneloc.network.predict import resize_for_network
from sceneloc.scenes.detect import is_scene_folder, load_scene
from sceneloc.scenes.sevenscenes import read_color
from sceneloc.training.coverage import covering_keyframes, evenly_spaced

# the nearest other keyframes, whose corners a keyframe's corners are matched with to triangulate them: 5 gave
# nearly all the points and precision of 8 (docs/method.md, "Figures behind the code")
PARTNERS = 5
EPIPOLAR_PX = 2.0  # at 640 px width: Sampson distance of a match under the two poses
REPROJECTION_PX = 2.0  # at 640 px width: a triangulated point must reproject this close in every view it uses
MIN_ANGLE_DEG = 2.0  # rays meeting at less than this angle fix the depth too loosely
MIN_VIEWS = 2  # the keyframe itself and at least one partner that agrees
# a SIFT corner this close (px) to an SfM observation of its view is that observation: a corner that OpenCV and
# COLMAP both find in an image lies within a fraction of a pixel in both, the others pixels apart
# (docs/experiments/2026-12-18_sift-keyframes.md)
MAP_POINT_PX = 0.5


@dataclass
class View:
    """A training view as keyframes need it."""

    name: str
    load_rgb: Callable[[], np.ndarray]
    K: np.ndarray  # of the image load_rgb gives
    world_from_cam: np.ndarray
    load_depth: Callable[[], np.ndarray] | None = None  # metres at the colour image's pixels, 0 = invalid
    # a map folder image's SfM observations: (uv_n2 in COLMAP's pixel convention, their points xyz_n3)
    map_points: tuple[np.ndarray, np.ndarray] | None = None


def training_views(root: str | Path, use_depth: bool) -> tuple[list[View], bool] | None:
    """The training views of a 7-Scenes-format scene or a ``sceneloc map`` folder (registered images), with
    their depth maps where ``use_depth`` and every view has one, and whether they are a photo collection (a map
    folder of SfM) rather than video (a scene, or a map folder triangulated from a scene's poses); None for
    anything else."""
    root = Path(root)
    if is_scene_folder(root):
        scene = load_scene(root)
        depth = use_depth and scene.train_has_depth
        return [View(f.name, lambda f=f: scene.load_color(f), scene.K, f.world_from_cam,
                     (lambda f=f: scene.load_depth(f)) if depth else None) for f in scene.train], False
    if (root / "map.json").is_file():
        m = load_map(root)
        # a map of a scene's frames from their known poses is that scene's video, whose views see each surface at
        # the scale of its neighbours: one ORB scale, as for the scene itself (docs/results.md, "Without depth maps")
        photos = not (m.meta.get("options") or {}).get("poses_from")
        rows = m.point_index()
        return [View(im.name, lambda im=im: read_color(im.path), im.K, np.linalg.inv(im.cam_from_world),
                     map_points=(im.keypoints_xy, m.xyz[[rows[int(p)] for p in im.point_ids]].reshape(-1, 3)))
                for im in m.images if im.registered], photos
    return None


@torch.no_grad()
def build_keyframes(root, encoder: torch.nn.Module, net_K: np.ndarray, max_keyframes: int = MAX_KEYFRAMES,
                    progress: bool = True, use_depth: bool = True, exclude: set[str] = frozenset(),
                    corner_kind: str | None = None, corners_per_view: int | None = None,
                    use_map_points: bool = True, view_distance: float | None = None) -> Keyframes | None:
    """Keyframes from the training views of ``root`` that cover the others' poses (:mod:`sceneloc.training.coverage`
    at the scene's ``view_distance``; None: evenly spaced ones), at most ``max_keyframes``; None where there are
    no views (or fewer than two to triangulate from, or no corner with a point).

    ``encoder`` (BatchNorm folded, eval mode) gives the global descriptors at the network's scale ``net_K``,
    as :func:`sceneloc.model.predict_query` does for a query. Points come from the depth maps where
    ``use_depth`` and the views have them, else by :func:`points_without_depth`; ``Keyframes.lift`` says which. The
    corners are of ``corner_kind`` ("orb" or "sift"); None picks by the views: SIFT in photo collections, ORB (one
    scale) in video. ORB in a photo collection looks at ``ORB_LEVELS_PHOTOS`` scales. ``corners_per_view``
    overrides the detector's corner count (``CORNERS_PER_VIEW``), and ``use_map_points`` False
    triangulates every SIFT corner, those on SfM observations too (both for studies: benchmarks/bench_real.py).
    """
    found = training_views(root, use_depth) if max_keyframes > 0 else None
    if not found or not found[0]:
        return None
    views, photos = found
    views = [v for v in views if v.name not in exclude]  # views left out of training (their poses lie, or held out)
    if not views:
        return None
    depth = views[0].load_depth is not None
    if not depth and len(views) < 2:
        return None
    # the views that cover the others in their order, not farthest-point sampling over the poses: queries come
    # from where the camera went, and farthest-point picks the odd outlying views (a worse median; docs/method.md,
    # "Figures behind the code"). A fixed count (75 evenly spaced views) covered a room but not a building of them
    # (docs/experiments/2026-12-21_scenes-of-real-size.md)
    share = 0.0
    if view_distance is None or not view_distance > 0:
        idx = evenly_spaced(len(views), max_keyframes)
    else:
        idx, share = covering_keyframes(np.array([v.world_from_cam for v in views]), view_distance, max_keyframes)
    device = next(encoder.parameters()).device
    levels = ORB_LEVELS_PHOTOS if photos else ORB_LEVELS
    corner_kind = corner_kind or ("sift" if photos else "orb")
    corners_per_view = corners_per_view or CORNERS_PER_VIEW[corner_kind]
    det = detector(corner_kind, levels, corners_per_view)
    picked, corners, detected, gems = [views[i] for i in idx], [], [], []
    for v in tqdm(picked, desc="train: keyframes", unit="view", disable=not progress):
        rgb = v.load_rgb()
        uv, des = detect(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), det)
        if depth:
            xyz, ok = lift(uv, v.load_depth(), v.K, v.world_from_cam)
            corners.append((des[ok], xyz[ok]))
        else:
            detected.append((uv, des, rgb.shape[1]))
        x = to_network_input(resize_for_network(rgb, v.K, net_K)).to(device)
        gems.append(gem(encoder(x.contiguous(memory_format=torch.channels_last))))
    how = "depth"
    if not depth:
        corners, how = points_without_depth(picked, detected, corner_kind, use_map_points)
    offsets = np.cumsum([0] + [len(d) for d, _ in corners]).astype(np.int64)
    if offsets[-1] == 0:
        return None
    return Keyframes([v.name for v in picked], np.array([v.world_from_cam for v in picked]), offsets,
                     np.concatenate([d for d, _ in corners]).reshape(-1, DESCRIPTOR_BYTES[corner_kind]),
                     np.concatenate([p for _, p in corners]).reshape(-1, 3).astype(np.float32),
                     np.array(gems, np.float32), how, levels, corner_kind, corners_per_view, share)


def points_without_depth(views: list[View], corners: list[tuple[np.ndarray, np.ndarray, int]], corner_kind: str,
                         use_map_points: bool = True) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """(descriptors, world points) of each keyframe's corners that have a point, and where the points came from
    (``Keyframes.lift``): :func:`triangulate`, and for SIFT corners on one of their view's SfM observations
    (:func:`on_map_points`) that observation's point instead: the map's own points, bundle-adjusted with every
    view and seen from more of them. (COLMAP's corners are SIFT's too; ORB's do not sit on them.)"""
    out, used_map = [], False
    for v, (uv, des, _), (idx, xyz_tri) in zip(views, corners, triangulate(views, corners, corner_kind)):
        xyz = np.full((len(uv), 3), np.nan)
        xyz[idx] = xyz_tri
        if use_map_points and corner_kind == "sift" and v.map_points is not None:
            on, xyz_map = on_map_points(uv, *v.map_points)
            xyz[on] = xyz_map
            used_map = used_map or len(on) > 0
        ok = np.isfinite(xyz[:, 0])
        out.append((des[ok], xyz[ok]))
    return out, "map+triangulation" if used_map else "triangulation"


def on_map_points(uv_n2: np.ndarray, map_uv_m2: np.ndarray, map_xyz_m3: np.ndarray,
                  max_px: float = MAP_POINT_PX) -> tuple[np.ndarray, np.ndarray]:
    """The corners ``uv_n2`` within ``max_px`` of one of a view's SfM observations ``map_uv_m2``: their indices and
    the nearest observation's point."""
    if not len(uv_n2) or not len(map_uv_m2):
        return np.zeros(0, np.int64), np.zeros((0, 3))
    # exact nearest neighbours in the image plane, without a corners-by-observations array (maps hold thousands)
    nearest = cv2.BFMatcher(cv2.NORM_L2).match(uv_n2.astype(np.float32), map_uv_m2.astype(np.float32))
    pairs = np.array([(m.queryIdx, m.trainIdx) for m in nearest if m.distance <= max_px], np.int64).reshape(-1, 2)
    return pairs[:, 0], map_xyz_m3[pairs[:, 1]]


def triangulate(views: list[View], corners: list[tuple[np.ndarray, np.ndarray, int]], corner_kind: str = "orb"
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(indices, world points) of the corners that triangulate, for each of the keyframes ``views``, from their
    ``corners`` = (uv, descriptors of ``corner_kind``, image width).

    A keyframe's corner is matched (ratio test) with the corners of the ``PARTNERS`` other keyframes nearest it
    by :func:`view_distance` (keyframes, not all training views: the next views of a video are too close for a
    baseline). A match counts where its Sampson distance (pycolmap) under the two poses is within
    ``EPIPOLAR_PX``. The point is pycolmap's multi-view triangulation from the corner and all its counted
    matches; views where it lies behind the camera or reprojects farther than ``REPROJECTION_PX`` are dropped
    and it is triangulated again from the rest, and it is kept where ``MIN_VIEWS`` views agree and two of their
    rays meet at ``MIN_ANGLE_DEG`` or more.
    """
    poses = np.array([v.world_from_cam for v in views])
    cam_from_world = [invert_rigid(p) for p in poses]
    rays = []
    for v, (uv, _, _) in zip(views, corners):
        r = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(v.K).T
        rays.append(r / np.linalg.norm(r, axis=1, keepdims=True))
    match = matcher(corner_kind)
    rows = [matchable(des, corner_kind) for _, des, _ in corners]  # as the matcher takes them
    out = []
    for i, (uv_i, des_i, width) in enumerate(corners):
        obs: list[list[tuple[int, int]]] = [[] for _ in range(len(uv_i))]  # (view, corner) per corner
        for j in [int(j) for j in np.argsort(view_distance(poses, poses[i])) if j != i][:PARTNERS]:
            uv_j, des_j, _ = corners[j]
            if len(des_i) < 2 or len(des_j) < 2:
                continue
            good = [m[0] for m in match.knnMatch(rows[i], rows[j], k=2)
                    if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
            if not good:
                continue
            a = np.array([m.queryIdx for m in good])
            b = np.array([m.trainIdx for m in good])
            d = _sampson_px(uv_i[a], uv_j[b], views[i].K, views[j].K, cam_from_world[j] @ poses[i])
            ok = d < EPIPOLAR_PX * width / 640.0
            for qa, tb in zip(a[ok], b[ok]):
                obs[qa].append((j, int(tb)))
        keep, xyz = [], []
        for a, seen in enumerate(obs):
            if len(seen) + 1 < MIN_VIEWS:
                continue
            X = _triangulate_one([(i, a)] + seen, corners, rays, views, cam_from_world, REPROJECTION_PX * width / 640.0)
            if X is not None:
                keep.append(a)
                xyz.append(X)
        out.append((np.array(keep, np.int64), np.array(xyz, np.float64).reshape(-1, 3)))
    return out


def _sampson_px(uv1: np.ndarray, uv2: np.ndarray, K1: np.ndarray, K2: np.ndarray,
                cam2_from_cam1: np.ndarray) -> np.ndarray:
    """Sampson distances (px) of matches uv1 <-> uv2 under the fundamental matrix of the two views' relative pose."""
    E = pycolmap.essential_matrix_from_pose(to_rigid3d(cam2_from_cam1))
    F = np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)
    return np.sqrt(np.asarray(pycolmap.compute_squared_sampson_error(uv1, uv2, F)))


def _triangulate_one(obs: list[tuple[int, int]], corners, rays, views: list[View], cam_from_world: list[np.ndarray],
                     max_px: float) -> np.ndarray | None:
    """The world point of observations (view, corner), or None where it fails a check of :func:`triangulate`."""
    for _ in range(2):  # once with all views, once more without those that disagree
        X = pycolmap.triangulate_multi_view_point([cam_from_world[k][:3] for k, _ in obs],
                                                  np.array([rays[k][c] for k, c in obs]))
        if X is None:
            return None
        X = np.asarray(X, np.float64).reshape(3)
        Xc = np.array([cam_from_world[k][:3] @ np.r_[X, 1.0] for k, _ in obs])
        err = np.array([np.linalg.norm((views[k].K @ x)[:2] / x[2] - corners[k][0][c]) if x[2] > 0 else np.inf
                        for (k, c), x in zip(obs, Xc)])
        agree = err <= max_px
        if agree.all():
            break
        obs = [o for o, a in zip(obs, agree) if a]
        if len(obs) < MIN_VIEWS:
            return None
    else:
        return None
    dirs = np.array([cam_from_world[k][:3, :3].T @ (x / np.linalg.norm(x)) for (k, _), x in zip(obs, Xc)])  # world axes
    return X if np.degrees(np.arccos(np.clip((dirs @ dirs.T).min(), -1, 1))) >= MIN_ANGLE_DEG else None
