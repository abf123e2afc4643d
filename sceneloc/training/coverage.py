"""Which training views stand for the rest: keyframes that cover the training poses, and evenly spread subsets.

Two views are alike when their cameras stand close and they look at the same place. Both are measured as a
share of the scene's view distance ``d`` (the median camera-to-surface distance), so one rule serves a 7 cm
object, a room and a street: a view is covered by a keyframe when both its camera centre and the point ``d``
along its optical axis lie within ``radius_share * d`` of the keyframe's.
"""
from __future__ import annotations

import numpy as np

# 0.18 of the view distance: on the default room's 600 training views (view distance 2 m) alone this gives 74
# keyframes, about the 75 evenly spaced ones it had (docs/experiments/2026-12-21_scenes-of-real-size.md); 23 laps
# of that room (6,900 views) need 237
COVER_SHARE = 0.18
# the evenly spaced views every scene keeps at least (all of them where it has fewer): 75 measured best on the
# default room (docs/experiments/2026-12-18_guided-matching-75-keyframes.md), and coverage alone would give the
# real suite's small scenes fewer than they had (tum_fr1_rpy 16 instead of 75, dino_ring 19 instead of 35)
MIN_KEYFRAMES = 75


def pose_points(world_from_cam_n44: np.ndarray, view_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """(camera centres (n, 3), the points ``view_distance`` along each optical axis (n, 3))."""
    centres = world_from_cam_n44[:, :3, 3]
    return centres, centres + view_distance * world_from_cam_n44[:, :3, 2]


def greedy_cover(world_from_cam_n44: np.ndarray, view_distance: float, radius_share: float = COVER_SHARE,
                 start: np.ndarray | list[int] = ()) -> np.ndarray:
    """Indices of views (sorted) such that every view is within the radius of one of them (itself included):
    the ``start`` views, then each view, in order, that none picked before covers. In video order this keeps
    the views where the camera went, not the outlying ones that farthest-point sampling would prefer."""
    n = len(world_from_cam_n44)
    if n == 0:
        return np.zeros(0, np.int64)
    c, p = pose_points(np.asarray(world_from_cam_n44, np.float64), view_distance)
    r2 = (radius_share * view_distance) ** 2
    kc = np.empty((n, 3))
    kp = np.empty((n, 3))
    picked = [int(i) for i in start]
    kc[:len(picked)], kp[:len(picked)] = c[picked], p[picked]
    taken = set(picked)
    for i in range(n):
        if i in taken:
            continue
        if picked:
            k = len(picked)
            near = (((kc[:k] - c[i]) ** 2).sum(1) <= r2) & (((kp[:k] - p[i]) ** 2).sum(1) <= r2)
            if near.any():
                continue
        kc[len(picked)], kp[len(picked)] = c[i], p[i]
        picked.append(i)
    return np.array(sorted(picked), np.int64)


def covering_keyframes(world_from_cam_n44: np.ndarray, view_distance: float, cap: int,
                       radius_share: float = COVER_SHARE, floor: int = MIN_KEYFRAMES) -> tuple[np.ndarray, float]:
    """(indices of keyframes, the radius share used): ``floor`` evenly spaced views (all where there are fewer)
    and the views :func:`greedy_cover` adds at ``radius_share`` so that every view is covered; where that is more
    than ``cap``, the smallest radius that needs at most ``cap`` (bisection: the count falls as the radius grows)."""
    n = len(world_from_cam_n44)
    if cap <= 0 or not n:
        return np.zeros(0, np.int64), radius_share
    start = evenly_spaced(n, min(floor, cap))
    idx = greedy_cover(world_from_cam_n44, view_distance, radius_share, start)
    if len(idx) <= cap:
        return idx, radius_share
    lo, hi = radius_share, radius_share * 2
    while len(greedy_cover(world_from_cam_n44, view_distance, hi, start)) > cap:
        lo, hi = hi, hi * 2
        if hi > 1e3:  # every view the same pose: one keyframe covers them all long before this
            break
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        if len(greedy_cover(world_from_cam_n44, view_distance, mid, start)) > cap:
            lo = mid
        else:
            hi = mid
    return greedy_cover(world_from_cam_n44, view_distance, hi, start)[:cap], hi


def evenly_spaced(n: int, k: int) -> np.ndarray:
    """``min(n, k)`` indices evenly spread over ``range(n)`` (every n/k-th view, in order)."""
    if k >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max(1, k)).round().astype(np.int64))


def coverage_radius(world_from_cam_n44: np.ndarray, keyframes: np.ndarray, view_distance: float) -> np.ndarray:
    """For each view, the share of the view distance to its nearest keyframe (the larger of the centres' and
    the looked-at points' distances): what :func:`greedy_cover` bounds."""
    c, p = pose_points(np.asarray(world_from_cam_n44, np.float64), view_distance)
    kc, kp = c[keyframes], p[keyframes]
    out = np.empty(len(c))
    for i in range(len(c)):
        out[i] = np.maximum(np.linalg.norm(kc - c[i], axis=1), np.linalg.norm(kp - p[i], axis=1)).min()
    return out / view_distance
