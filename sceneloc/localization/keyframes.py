"""Keyframe refinement: from the network's pose to a precise one, with corner features of training views.

The regressor predicts one point per 8x8-pixel cell, about a centimetre off, and that caps a query's pose at
a centimetre or two. A training view with a depth map pins points far more precisely. So training keeps
up to ``MAX_KEYFRAMES`` evenly spaced training views as keyframes: their corners (OpenCV's ORB, or SIFT in
photo collections: ``Keyframes.corner_kind``), lifted to
world points with the view's depth (or, without depth, triangulated from the training poses:
:mod:`sceneloc.training.keyframes`), and a global descriptor (GeM of the final encoder's features). A query
matches its own corners of the same kind to the keyframes nearest its network pose (or, when the network found no pose,
to those most like it by descriptor) and solves PnP again on those matches (:func:`refine_pose`).
"""
from __future__ import annotations

import numpy as np

from sceneloc.geometry import invert_rigid, pose_error, project
from sceneloc.localization.pnp import ROBUST_SCALE, PnPResult, solve_pose
from sceneloc.network.keyframes import RATIO, Keyframes, detect

PRIOR_KEYFRAMES = 3  # keyframes matched when the network gave a pose
# ... when the pose only checks another (``refine_pose(precise=False)``: --refine none / check, and a check
# session's prior): the one nearest. It is compared within centimetres, and on tum_fr1_rpy, whose keyframes
# disagree with each other by centimetres, three near a pose 1 cm from the truth gave a confident pose on 47 of 57
# test frames in 10.5 ms, one on 57 in 5.3 ms (the default room: 300 of 300 either way, 13.1 against 4.3 ms;
# docs/experiments/2026-12-21_one-keyframe-checks.md)
CHECK_KEYFRAMES = 1
RETRIEVAL_KEYFRAMES = 3  # keyframes matched when it did not
GATE_PX = 40.0  # at 640 px width: a match must reproject this close under the network's pose
THRESHOLD_PX = 3.0  # RANSAC threshold at 640 px width (ORB and SIFT corners are within a pixel or two)
MIN_INLIERS = 30
# without the network's pose nothing gates the matches, so a share of them must agree too: wrong poses stayed
# well under a quarter, right ones above a third (docs/method.md, "Figures behind the code")
RETRIEVAL_MIN_SHARE = 0.25
# near a wrong network pose the gate lets through matches that agree by chance, but fewer than half of them; right
# poses had at least half (docs/method.md, "Figures behind the code"). So a pose with fewer must beat what
# retrieval finds, and like a retrieved pose have at least RETRIEVAL_MIN_SHARE
PRIOR_CONFIDENT_SHARE = 0.5


# A motion prior's keyframe pose: the verdict's network cells back it (Localizer._verdict), so the share a retrieved
# pose needs is enough. On tum_fr1_rpy right poses near a perfect prior had 25-54% of their gated matches (median
# 36%), and 0.5 let the prior stand on 9 of 53 frames (docs/experiments/2026-12-21_rules-beyond-rooms.md)
TRACKING_CONFIDENT_SHARE = RETRIEVAL_MIN_SHARE


def confident(r: PnPResult, share: float = PRIOR_CONFIDENT_SHARE) -> bool:
    """A keyframe pose near the prior that at least ``share`` of its matches agree with."""
    return r.ok and r.mode == "prior" and r.num_inliers >= share * r.num_points


def _matches(kf: Keyframes, ids, uv_n2: np.ndarray, des: np.ndarray, K: np.ndarray | None = None,
             cam_from_world: np.ndarray | None = None, gate_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-tested matches of the query's corners with keyframes ``ids``: (query uv (n, 2), world xyz (n, 3)).

    With a prior ``cam_from_world`` only pairs whose keyframe point projects within ``gate_px`` of the query
    corner are compared (OpenCV skips masked pairs), so the ratio test weighs only the candidates near the
    prior, and matching costs less.
    """
    matcher = kf.matcher()
    des = kf.matchable(des)
    q32 = uv_n2.astype(np.float32)
    q, p = [], []
    for i in ids:
        kdes, kxyz = kf.features(int(i))
        if len(kdes) < 2:
            continue
        kdes = kf.matchable(kdes)
        mask = None
        if cam_from_world is not None:
            proj, z = project(K, cam_from_world, kxyz.astype(np.float64))
            p32 = np.where(z[:, None] > 0, proj, -1e6).astype(np.float32)
            # squared distances |q|^2 + |p|^2 - 2 q.p as one product of augmented rows, so that the only
            # query-by-point temporaries are its result and the mask: inside a query each fresh 4 MB array cost
            # more than its arithmetic (likely page faults) (docs/method.md, "Figures behind the code")
            d2 = np.c_[q32, (q32 * q32).sum(1), np.ones(len(q32), np.float32)] @ \
                np.c_[-2 * p32, np.ones(len(p32), np.float32), (p32 * p32).sum(1)].T
            mask = (d2 < gate_px * gate_px).view(np.uint8)
        for m in (matcher.knnMatch(des, kdes, k=2) if mask is None else matcher.knnMatch(des, kdes, k=2, mask=mask)):
            if len(m) == 2 and m[0].distance < RATIO * m[1].distance:
                q.append(m[0].queryIdx)
                p.append(kxyz[m[0].trainIdx])
    return uv_n2[q].reshape(-1, 2), np.asarray(p, np.float64).reshape(-1, 3)


def _solve(uv, xyz, K, width, iterations, min_inliers, precise: bool = True):
    # OpenCV's USAC (P3P samples, MSAC), LM, then pycolmap's Cauchy polish (as for the network's cells): the polish
    # made the keyframe poses more precise for a few ms; USAC rather than EPnP RANSAC, since 3-point samples need
    # far fewer iterations where few matches agree (docs/method.md, "Figures behind the code")
    # a pose that fewer than RETRIEVAL_MIN_SHARE of the matches agree with fails, near the prior or not

    # not precise: no Cauchy polish, for a pose that only checks another within centimetres (5 ms of 12 saved;
    # LM stays: without it two right tum_fr1_rpy poses failed the check, docs/experiments/2026-12-21_keyframe-consistency.md)
    r = solve_pose(uv, xyz, K, threshold_px=THRESHOLD_PX * width / 640.0, iterations=iterations,
                   min_inliers=min_inliers, flags=None, robust_scale=ROBUST_SCALE if precise else 0.0)
    if r.ok and r.num_inliers < RETRIEVAL_MIN_SHARE * len(uv):
        r.ok, r.reason = False, f"only {r.num_inliers} of {len(uv)} matches agree"
    return r


def refine_pose(kf: Keyframes, gray_hw: np.ndarray, K: np.ndarray, prior_cam_from_world: np.ndarray | None = None,
                gem_c: np.ndarray | None = None, detector=None, min_inliers: int = MIN_INLIERS,
                corners: tuple[np.ndarray, np.ndarray] | None = None, precise: bool = True) -> PnPResult:
    """A query's cam_from_world from corner matches with keyframes, or ``ok=False`` with the reason.

    With ``prior_cam_from_world`` (the network's pose) the keyframes nearest it are matched and only matches
    that reproject within ``GATE_PX`` under it count; failing that, or without a prior, the keyframes most
    similar by the global descriptor ``gem_c`` are matched with no gate. A pose near the prior that fewer than
    ``PRIOR_CONFIDENT_SHARE`` of its matches agree with stands only if retrieval finds none with more inliers,
    and one with fewer than ``RETRIEVAL_MIN_SHARE`` never.
    ``gray_hw`` is the query at the size ``K`` describes; ``corners`` its :func:`detect` output (with the
    keyframes' ``Keyframes.detector``) where that is already at hand; ``detector`` defaults to that one.
    ``precise`` False, for a pose that only checks another: the :data:`CHECK_KEYFRAMES` nearest the prior are
    matched first (the usual ``PRIOR_KEYFRAMES`` where they give no confident pose), and the Cauchy step after
    RANSAC and LM is skipped.
    """
    w = gray_hw.shape[1]
    uv, des = detect(gray_hw, detector or kf.detector()) if corners is None else corners
    if len(uv) < min_inliers:
        return PnPResult.failed(f"keyframes: only {len(uv)} {kf.corner_kind.upper()} corners in the query")
    tried: set[int] = set()
    reason = "keyframes: no prior pose and no descriptor"
    weak = None  # a pose near the prior that too few of its matches agree with
    if prior_cam_from_world is not None:
        nearest = kf.nearest(prior_cam_from_world, PRIOR_KEYFRAMES)
        tries = [nearest]
        if not precise and len(nearest) > CHECK_KEYFRAMES:  # a check: the nearest alone first, then the usual few
            tries.insert(0, nearest[:CHECK_KEYFRAMES])
        for ids in tries:
            tried = set(ids.tolist())
            quv, xyz = _matches(kf, ids, uv, des, K, prior_cam_from_world, GATE_PX * w / 640.0)
            r = _solve(quv, xyz, K, w, 200, min_inliers, precise)
            if r.ok:
                r.keyframes, r.mode = sorted(tried), "prior"
                if weak is None or r.num_inliers > weak.num_inliers:
                    weak = r
                if confident(r):
                    return r
            else:
                reason = f"keyframes near the network's pose: {r.reason}"
    if gem_c is not None:
        ids = [i for i in kf.most_similar(gem_c, RETRIEVAL_KEYFRAMES + len(tried)) if int(i) not in tried]
        ids = ids[:RETRIEVAL_KEYFRAMES]
        quv, xyz = _matches(kf, ids, uv, des)
        r = _solve(quv, xyz, K, w, 2000, min_inliers, precise)
        if r.ok and (weak is None or r.num_inliers > weak.num_inliers):
            r.keyframes, r.mode = sorted(map(int, ids)), "retrieval"
            return r
        reason = f"{reason}; keyframes by descriptor: {r.reason}" if tried else f"keyframes by descriptor: {r.reason}"
    return weak or PnPResult.failed(reason)


def leave_one_out_errors(kf: Keyframes, K: np.ndarray, width: int, sample: int = 0) -> np.ndarray:
    """How well the keyframes agree with each other: (n, 2) errors (distance, radians) of each keyframe's stored
    cam_from_world against the pose its own corners give when matched, as a query's are, with the points of its
    ``PRIOR_KEYFRAMES`` nearest other keyframes (inf where that finds no pose). ``K`` and ``width``: the
    keyframes' camera (their corners are their points projected back through it). ``sample`` > 0: that many
    evenly spaced keyframes only.

    Keyframe points are as good as the keyframe's pose and depth: where those disagree among themselves (motion
    capture timed a few ms off a fast-turning camera), a query's keyframe pose inherits the error of whichever
    keyframe it matched most, while the network averages over every view (docs/experiments/2026-12-21_keyframe-consistency.md).
    """
    n = len(kf)
    idx = np.arange(n) if not sample or sample >= n else np.linspace(0, n - 1, sample).round().astype(int)
    out = np.full((len(idx), 2), np.inf)
    for row, i in enumerate(idx):
        cam_from_world = invert_rigid(kf.world_from_cam[i])
        des, xyz = kf.features(int(i))
        uv, z = project(K, cam_from_world, xyz.astype(np.float64))
        keep = z > 0
        others = [j for j in kf.nearest(cam_from_world, PRIOR_KEYFRAMES + 1) if j != i][:PRIOR_KEYFRAMES]
        quv, pxyz = _matches(kf, others, uv[keep], des[keep], K, cam_from_world, GATE_PX * width / 640.0)
        r = _solve(quv, pxyz, K, width, 200, MIN_INLIERS)
        if r.ok:
            out[row] = pose_error(r.cam_from_world, cam_from_world)
    return out
