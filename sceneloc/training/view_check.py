"""Training views whose poses lie: found by the geometry of their matches with neighbouring views, before training.

A view whose image does not fit its pose (an image rotated against it, a pose moved by a labelling slip) teaches
the network wrong coordinates, and its keyframe then vouches for wrong query poses. Each view's ORB corners are
matched (ratio test) with those of a few neighbouring views by pose, at several distances (the next views of a
video are too close to show a wrong position, farther ones too). OpenCV's RANSAC fundamental matrix keeps the
matches that fit *some* two-view geometry; the pair's agreement is the share of those that also fit the *given*
poses: with depth maps, a corner lifted with its depth reprojects next to its match in the other view (both
ways); without, its Sampson distance under the poses' epipolar geometry is small. A view is left out where the
median agreement over its pairs is below :data:`MIN_AGREEMENT` while its partners agree with their other
partners: a lying view spoils its own pairs only. Views with too few usable pairs (texture-less, isolated)
cannot be judged and stay in.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from sceneloc.geometry import invert_rigid, to_rigid3d
from sceneloc.network.keyframes import RATIO, detect, lift, orb, view_distance
from sceneloc.training.trainset import TrainingSet

# neighbours by pose at these ranks (0 = the nearest): a spread of baselines, from the next video frame to views
# a few metres on, so that a wrong rotation shows in every pair and a wrong position in the wider ones
PARTNER_RANKS = (0, 2, 6, 14)
MIN_MATCHES = 20  # matches that fit some two-view geometry, for a pair to count
MIN_PAIRS = 2  # counted pairs, for a view to be judged
MIN_AGREEMENT = 0.5  # median share of a view's geometric matches that fit the given poses
REPROJECTION_PX = 16.0  # at 640 px width, with depth: Kinect depth, registration, mocap timing (docs/experiments/2026-12-21_rules-beyond-rooms.md)
EPIPOLAR_PX = 3.0  # at 640 px width, without depth
FUNDAMENTAL_PX = 3.0  # at 640 px width: RANSAC threshold of the free two-view geometry
CORNERS = 600


@dataclass
class ViewCheck:
    """The outcome: the views left out (name, why) and how many could be judged."""

    excluded: list[dict] = field(default_factory=list)  # {"name", "agreement", "pairs", "reason"}
    judged: int = 0
    views: int = 0
    seconds: float = 0.0

    def to_meta(self) -> dict:
        return {"views": self.views, "judged": self.judged, "excluded": self.excluded, "seconds": self.seconds}


def pair_agreement(uv_i: np.ndarray, uv_j: np.ndarray, K_i: np.ndarray, K_j: np.ndarray, cam_from_world_i: np.ndarray,
                   cam_from_world_j: np.ndarray, width: int, lifted_i: tuple[np.ndarray, np.ndarray] | None = None,
                   lifted_j: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[float, int]:
    """(agreement, matches) of matched pixels ``uv_i`` <-> ``uv_j`` of two views with the given poses.

    ``matches`` = those that fit OpenCV's RANSAC fundamental matrix; agreement = the share of them that also fit
    the given poses (NaN where fewer than :data:`MIN_MATCHES` fit any geometry). With depth maps, ``lifted_i`` and
    ``lifted_j`` are the matched pixels' world points and whether each is usable (``keyframes.lift``); without,
    the poses' epipolar geometry decides."""
    s = width / 640.0
    if len(uv_i) < 8:
        return float("nan"), 0
    _, mask = cv2.findFundamentalMat(uv_i, uv_j, cv2.FM_RANSAC, FUNDAMENTAL_PX * s, 0.999)
    if mask is None:
        return float("nan"), 0
    keep = mask.ravel().astype(bool)
    if keep.sum() < MIN_MATCHES:
        return float("nan"), int(keep.sum())
    a, b = uv_i[keep].astype(np.float64), uv_j[keep].astype(np.float64)
    if lifted_i is not None and lifted_j is not None:
        lifted_i, lifted_j = tuple(x[keep] for x in lifted_i), tuple(x[keep] for x in lifted_j)
        agree, usable = np.zeros(len(a), bool), np.zeros(len(a), bool)
        for src, dst, Kd, Td, (xyz, ok) in ((a, b, K_j, cam_from_world_j, lifted_i),
                                             (b, a, K_i, cam_from_world_i, lifted_j)):
            cam = xyz @ Td[:3, :3].T + Td[:3, 3]
            front = ok & (cam[:, 2] > 1e-6)
            proj = (cam[front] @ Kd.T)
            err = np.full(len(src), np.inf)
            err[front] = np.linalg.norm(proj[:, :2] / proj[:, 2:3] - dst[front], axis=1)
            usable |= ok
            agree |= ok & (err < REPROJECTION_PX * s)
        if usable.sum() < MIN_MATCHES:
            return float("nan"), int(usable.sum())
        return float(agree[usable].mean()), int(usable.sum())
    E = pycolmap.essential_matrix_from_pose(to_rigid3d(cam_from_world_j @ invert_rigid(cam_from_world_i)))
    F = np.linalg.inv(K_j).T @ E @ np.linalg.inv(K_i)
    d = np.sqrt(np.asarray(pycolmap.compute_squared_sampson_error(a, b, F)))
    return float(np.mean(d < EPIPOLAR_PX * s)), len(a)


def check_views(ts: TrainingSet, progress: bool = True, threads: int = 2) -> ViewCheck:
    """Find the training views of ``ts`` whose poses disagree with their neighbours' (see the module docstring)."""
    t0 = time.perf_counter()
    n = len(ts.images)
    out = ViewCheck(views=n)
    if n < 3:
        return out
    det = orb(features=CORNERS)
    use_depth = ts.supervision == "depth" and ts.depth_mm is not None
    width = ts.images[0].shape[1]

    def features(i):
        uv, des = detect(ts.images[i], det)
        if not use_depth:
            return uv, des, None
        # each corner lifted once here, not once per pair it is matched in (4 pairs a view)
        xyz, ok = lift(uv, ts.depth_mm[i].astype(np.float32) / 1000.0, ts.Ks[i], invert_rigid(ts.cam_from_world[i]))
        return uv, des, (xyz, ok)

    with ThreadPoolExecutor(threads) as pool:  # OpenCV releases the GIL
        feats = list(tqdm(pool.map(features, range(n)), total=n, desc="train: checking poses (corners)", unit="view",
                          disable=not progress))
    world_from_cam = np.array([invert_rigid(T) for T in ts.cam_from_world])
    pairs = set()
    for i in range(n):
        order = [int(j) for j in np.argsort(view_distance(world_from_cam, world_from_cam[i])) if j != i]
        pairs |= {(min(i, order[r]), max(i, order[r])) for r in PARTNER_RANKS if r < len(order)}
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def judge(pair):
        i, j = pair
        (uv_i, des_i, lifted_i), (uv_j, des_j, lifted_j) = feats[i], feats[j]
        if len(des_i) < 2 or len(des_j) < 2:
            return pair, float("nan")
        good = [m[0] for m in matcher.knnMatch(des_i, des_j, k=2) if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
        if len(good) < MIN_MATCHES:
            return pair, float("nan")
        qi = np.array([m.queryIdx for m in good])
        ti = np.array([m.trainIdx for m in good])
        agreement, _ = pair_agreement(
            uv_i[qi].astype(np.float32), uv_j[ti].astype(np.float32), ts.Ks[i], ts.Ks[j], ts.cam_from_world[i],
            ts.cam_from_world[j], width, lifted_i=(lifted_i[0][qi], lifted_i[1][qi]) if use_depth else None,
            lifted_j=(lifted_j[0][ti], lifted_j[1][ti]) if use_depth else None)
        return pair, agreement

    with ThreadPoolExecutor(threads) as pool:
        judged = dict(tqdm(pool.map(judge, sorted(pairs)), total=len(pairs), desc="train: checking poses (pairs)",
                           unit="pair", disable=not progress))
    by_view: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for (i, j), agreement in judged.items():
        if np.isfinite(agreement):
            by_view[i].append((j, agreement))
            by_view[j].append((i, agreement))
    score = np.array([np.median([a for _, a in v]) if len(v) >= MIN_PAIRS else np.nan for v in by_view])
    out.judged = int(np.isfinite(score).sum())
    suspects = [i for i in range(n) if np.isfinite(score[i]) and score[i] < MIN_AGREEMENT]
    for i in suspects:
        # a view whose partners mostly agree with the rest of their partners is the one at fault, not them
        others = [score[j] for j, _ in by_view[i] if np.isfinite(score[j])]
        if others and np.median(others) < MIN_AGREEMENT:
            continue
        out.excluded.append({"name": ts.names[i], "agreement": round(float(score[i]), 3), "pairs": len(by_view[i]),
                             "reason": f"only {100 * score[i]:.0f}% of its matches with {len(by_view[i])} neighbouring "
                                       f"views fit the given poses (others: {100 * np.median(others):.0f}%)"})
    out.seconds = round(time.perf_counter() - t0, 1)
    return out


def without_views(ts: TrainingSet, names: set[str]) -> TrainingSet:
    """``ts`` without the views named: images, cameras, 3D targets and the tracks' observations in them."""
    keep = np.array([nm not in names for nm in ts.names])
    if keep.all():
        return ts
    new_index = np.cumsum(keep) - 1
    tracks = ts.tracks
    if len(tracks.get("frame", ())):
        ptr, frame, uv = tracks["ptr"], tracks["frame"], tracks["uv"]
        obs_keep = keep[frame]
        counts = np.add.reduceat(obs_keep.astype(np.int64), ptr[:-1]) if len(frame) else np.zeros(len(ptr) - 1, np.int64)
        counts[ptr[:-1] == ptr[1:]] = 0  # reduceat on an empty range gives the next element; empty tracks stay empty
        tracks = dict(tracks, ptr=np.concatenate([[0], np.cumsum(counts)]).astype(ptr.dtype),
                      frame=new_index[frame[obs_keep]].astype(frame.dtype), uv=uv[obs_keep])
    sel = np.nonzero(keep)[0]
    return TrainingSet(images=[ts.images[i] for i in sel], Ks=ts.Ks[sel], cam_from_world=ts.cam_from_world[sel],
                       names=[ts.names[i] for i in sel], supervision=ts.supervision,
                       depth_mm=None if ts.depth_mm is None else ts.depth_mm[sel],
                       sparse_xyz=None if ts.sparse_xyz is None else ts.sparse_xyz[sel],
                       sparse_id=None if ts.sparse_id is None else ts.sparse_id[sel],
                       tracks=tracks, cameras=ts.cameras, triangulation_s=ts.triangulation_s,
                       views_in_source=ts.views_in_source)
