"""Camera pose from 2D-3D correspondences: RANSAC PnP (OpenCV), LM refinement on the inliers (OpenCV),
then one robust (Cauchy) refinement with pycolmap.

Pure geometry, no network: the localizer feeds it predicted scene coordinates, the benchmark's SIFT
baseline feeds it matched points. Pixel coordinates must be consistent with K (sceneloc uses COLMAP's
convention, pixel centres at +0.5; OpenCV does not care as long as uv and K agree).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import pycolmap

from sceneloc.geometry import cam_from_world_from_rvec_tvec, is_rigid, project, rvec_tvec_from_cam_from_world

# OpenCV's USAC (P3P hypotheses, MSAC score): as accurate as classic P3P RANSAC and several times faster;
# MAGSAC localized fewer frames, SQPnP/EPnP hypotheses were slower. USAC's local optimisation (what USAC_FAST
# adds) is left out, since the LM and Cauchy refinement below do that job for less time
# (benchmarks/bench_localize.py; figures in docs/method.md, "Figures behind the code"). ``flags=None`` selects
# it; an OpenCV flag (FLAG_NAMES) selects that solver instead.
DEFAULT_FLAGS = None
DEFAULT_ITERATIONS = 1000
DEFAULT_CONFIDENCE = 0.9999
DEFAULT_MIN_INLIERS = 20
# Cauchy loss scale of the last refinement, as a fraction of the inlier threshold. Plain least squares lets the
# inliers far from the pose pull as hard as the good ones; the Cauchy step raised 5cm/5deg for a few ms a
# query, and scales 0.1-0.5 did about as well (docs/experiments/2026-12-12_cauchy-refinement.md).
ROBUST_SCALE = 0.25
DEFAULT_MIN_SPREAD = 0.02  # inlier points must spread over at least 2% of their depth (second principal axis)
FLAG_NAMES = {
    "p3p": cv2.SOLVEPNP_P3P, "ap3p": cv2.SOLVEPNP_AP3P, "epnp": cv2.SOLVEPNP_EPNP, "sqpnp": cv2.SOLVEPNP_SQPNP,
    "usac_nolo": None, "usac_fast": cv2.USAC_FAST, "usac_default": cv2.USAC_DEFAULT, "usac_accurate": cv2.USAC_ACCURATE,
    "usac_magsac": cv2.USAC_MAGSAC,
}


@dataclass
class PnPResult:
    """A pose from 2D-3D correspondences: the network's cells (:func:`solve_pose`) or corner matches with keyframes
    (:func:`sceneloc.localization.keyframes.refine_pose`, which fills ``keyframes`` and ``mode``).
    ``cam_from_world`` is None unless ``ok``. The stage's own result is
    :class:`sceneloc.localization.localizer.LocalizationResult`."""

    ok: bool
    reason: str  # empty when ok; else why there is no pose
    cam_from_world: np.ndarray | None
    inlier_mask: np.ndarray  # (n,) bool over the input correspondences
    num_points: int  # correspondences given (including non-finite ones)
    reprojection_errors_px: np.ndarray = field(repr=False)  # (n,) under the final pose; inf behind camera / no pose
    time_ms_ransac: float = 0.0
    time_ms_refine: float = 0.0
    keyframes: list[int] = field(default_factory=list)  # keyframes matched (refine_pose)
    mode: str = ""  # refine_pose: "prior" (keyframes near the network's pose) or "retrieval" (by descriptor)

    @classmethod
    def failed(cls, reason: str, num_points: int = 0) -> PnPResult:
        return cls(False, reason, None, np.zeros(num_points, bool), num_points, np.full(num_points, np.inf))

    @property
    def num_inliers(self) -> int:
        return int(self.inlier_mask.sum())

    @property
    def inlier_ratio(self) -> float:
        return self.num_inliers / self.num_points if self.num_points else 0.0

    @property
    def median_reprojection_error_px(self) -> float:
        """Median error of the inliers (NaN without inliers)."""
        e = self.reprojection_errors_px[self.inlier_mask]
        return float(np.median(e)) if e.size else float("nan")


def reprojection_errors(uv_n2: np.ndarray, xyz_n3: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """Pixel distance between uv and the projected points; inf for points behind the camera or non-finite."""
    proj, z = project(K, cam_from_world, xyz_n3)
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(proj - uv_n2, axis=1)
        err[~(z > 1e-6) | ~np.isfinite(err)] = np.inf
    return err


def solve_pose(uv_n2: np.ndarray, xyz_n3: np.ndarray, K: np.ndarray, threshold_px: float = 10.0,
               iterations: int = DEFAULT_ITERATIONS, confidence: float = DEFAULT_CONFIDENCE,
               flags: int | None = DEFAULT_FLAGS, min_inliers: int = DEFAULT_MIN_INLIERS, refine: bool = True,
               min_spread: float = DEFAULT_MIN_SPREAD, min_inlier_ratio: float = 0.0,
               seed: int | None = 0, robust_scale: float = ROBUST_SCALE, lm: bool = True) -> PnPResult:
    """cam_from_world from pixel coordinates (n, 2) and world points (n, 3), robust to outliers.

    ``threshold_px`` is the inlier threshold in pixels of the given uv. Non-finite correspondences are
    ignored. After RANSAC, the pose is refined with Levenberg-Marquardt on the inliers, the inliers are
    re-collected under the refined pose and refined once more if they changed; last, pycolmap refines it on
    the inliers with a Cauchy loss of scale ``robust_scale * threshold_px`` (0 skips this step). A result with fewer than
    ``min_inliers`` inliers or a smaller fraction than ``min_inlier_ratio`` of all correspondences given,
    inliers that are degenerate (their 3D points spread along less than two axes by
    ``min_spread`` times their median depth), or a non-finite or non-rigid pose, is ``ok=False`` with a reason.
    ``seed`` fixes OpenCV's RNG so that results are repeatable (None leaves it alone). ``lm=False`` skips the
    Levenberg-Marquardt rounds and goes from RANSAC straight to the robust refinement.
    """
    uv_n2 = np.asarray(uv_n2, dtype=np.float64).reshape(-1, 2)
    xyz_n3 = np.asarray(xyz_n3, dtype=np.float64).reshape(-1, 3)
    K = np.asarray(K, dtype=np.float64)
    if uv_n2.shape[0] != xyz_n3.shape[0]:
        raise ValueError(f"solve_pose: {uv_n2.shape[0]} pixels but {xyz_n3.shape[0]} points")
    n = uv_n2.shape[0]
    none = np.zeros(n, bool)

    def failed(reason: str, t_ransac: float = 0.0, t_refine: float = 0.0) -> PnPResult:
        return PnPResult(False, reason, None, none, n, np.full(n, np.inf), t_ransac, t_refine)

    valid = np.isfinite(uv_n2).all(1) & np.isfinite(xyz_n3).all(1)
    idx = np.flatnonzero(valid)
    need = max(min_inliers, 4)
    if idx.size < need:
        return failed(f"only {idx.size} valid correspondences (need at least {need})")
    uv, xyz = uv_n2[idx], xyz_n3[idx]
    if seed is not None:
        cv2.setRNGSeed(int(seed))
    t0 = time.perf_counter()
    try:
        if flags is None:
            found, rvec, tvec, inl = _usac_no_local_optimisation(xyz, uv, K, threshold_px, iterations, confidence, seed)
        else:
            found, rvec, tvec, inl = cv2.solvePnPRansac(
                np.ascontiguousarray(xyz), np.ascontiguousarray(uv), K, None,
                iterationsCount=int(iterations), reprojectionError=float(threshold_px), confidence=float(confidence),
                flags=int(flags))
    except cv2.error as e:  # degenerate configurations make some solvers throw instead of returning False
        return failed(f"RANSAC failed ({str(e).strip().splitlines()[-1][:120]})", 1000 * (time.perf_counter() - t0))
    t_ransac = 1000 * (time.perf_counter() - t0)
    if not found or inl is None or len(inl) < 4:
        return failed("RANSAC found no pose", t_ransac)
    cam_from_world = cam_from_world_from_rvec_tvec(rvec, tvec)
    err = reprojection_errors(uv, xyz, K, cam_from_world)
    inliers = err < threshold_px
    t1 = time.perf_counter()
    if refine and inliers.sum() >= 4:
        if lm:
            cam_from_world, err, inliers = refine_lm(cam_from_world, uv, xyz, inliers, K, threshold_px, err)
        if robust_scale > 0 and inliers.sum() >= 4:
            cam_from_world, err, inliers = refine_robust(cam_from_world, uv, xyz, inliers, K, threshold_px,
                                                         robust_scale, err)
    t_refine = 1000 * (time.perf_counter() - t1)
    return _checked(cam_from_world, idx, err, inliers, n, xyz, threshold_px, need, min_inlier_ratio, min_spread,
                    t_ransac, t_refine)


def _checked(cam_from_world: np.ndarray, idx: np.ndarray, err: np.ndarray, inliers: np.ndarray, n: int,
             xyz: np.ndarray, threshold_px: float, need: int, min_inlier_ratio: float, min_spread: float,
             t_ransac: float = 0.0, t_refine: float = 0.0) -> PnPResult:
    """A pose's PnPResult over all ``n`` correspondences (``idx``: the valid ones, which ``err``, ``inliers`` and
    ``xyz`` index), failed with the reason where it is not rigid or its inliers are too few or degenerate."""
    none = np.zeros(n, bool)
    errors = np.full(n, np.inf)
    errors[idx] = err
    mask = none.copy()
    mask[idx] = inliers
    result = PnPResult(True, "", cam_from_world, mask, n, errors, t_ransac, t_refine)
    if not is_rigid(cam_from_world):
        return PnPResult(False, "the pose is not a finite rigid transform", None, none, n, np.full(n, np.inf),
                         t_ransac, t_refine)
    if result.num_inliers < need:
        result.ok, result.cam_from_world = False, None
        result.reason = f"only {result.num_inliers} inliers within {threshold_px:.3g} px (need {need})"
        return result
    if result.inlier_ratio < min_inlier_ratio:
        # a few dozen inliers among thousands of cells is what chance gives a wrong pose
        result.ok, result.cam_from_world = False, None
        result.reason = (f"only {result.num_inliers} inliers within {threshold_px:.3g} px = "
                         f"{100 * result.inlier_ratio:.1f}% of {n} correspondences (need {100 * min_inlier_ratio:.0f}%)")
        return result
    spread, depth = inlier_spread(xyz[inliers], cam_from_world)
    if spread < min_spread * depth:
        # all inliers (nearly) on one point or line: the pose is not determined, whatever the count says
        # (typical of an untrained model that predicts about the same coordinate everywhere)
        result.ok, result.cam_from_world = False, None
        result.reason = (f"degenerate inliers: the {result.num_inliers} inlier points span only {100 * spread:.1f} cm "
                         f"at {depth:.2f} m")
    return result


def solve_from_prior(uv_n2: np.ndarray, xyz_n3: np.ndarray, K: np.ndarray, prior_cam_from_world: np.ndarray,
                     threshold_px: float = 10.0, min_inliers: int = DEFAULT_MIN_INLIERS,
                     min_spread: float = DEFAULT_MIN_SPREAD, min_inlier_ratio: float = 0.0,
                     robust_scale: float = ROBUST_SCALE) -> PnPResult:
    """:func:`solve_pose` with the prior pose as its one hypothesis instead of RANSAC's: the correspondences
    within ``threshold_px`` of the prior are its inliers, LM and the Cauchy step refine it, and the same checks
    decide. A prior far from the truth leaves too few inliers and fails; the caller then runs RANSAC."""
    uv_n2 = np.asarray(uv_n2, dtype=np.float64).reshape(-1, 2)
    xyz_n3 = np.asarray(xyz_n3, dtype=np.float64).reshape(-1, 3)
    K = np.asarray(K, dtype=np.float64)
    n = uv_n2.shape[0]
    need = max(min_inliers, 4)
    valid = np.isfinite(uv_n2).all(1) & np.isfinite(xyz_n3).all(1)
    idx = np.flatnonzero(valid)
    uv, xyz = uv_n2[idx], xyz_n3[idx]
    t0 = time.perf_counter()
    err = reprojection_errors(uv, xyz, K, prior_cam_from_world)
    inliers = err < threshold_px
    if inliers.sum() < need:
        return PnPResult(False, f"only {int(inliers.sum())} correspondences within {threshold_px:.3g} px of the prior "
                         f"(need {need})", None, np.zeros(n, bool), n, np.full(n, np.inf))
    cam_from_world, err, inliers = refine_lm(prior_cam_from_world, uv, xyz, inliers, K, threshold_px, err)
    if robust_scale > 0 and inliers.sum() >= 4:
        cam_from_world, err, inliers = refine_robust(cam_from_world, uv, xyz, inliers, K, threshold_px, robust_scale,
                                                     err)
    return _checked(cam_from_world, idx, err, inliers, n, xyz, threshold_px, need, min_inlier_ratio, min_spread,
                    0.0, 1000 * (time.perf_counter() - t0))


def refine_lm(cam_from_world: np.ndarray, uv_n2: np.ndarray, xyz_n3: np.ndarray, inliers_n: np.ndarray, K: np.ndarray,
              threshold_px: float, errors_n: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`solve_pose`'s LM rounds (OpenCV) on the inliers: refine, re-collect the inliers within
    ``threshold_px``, refine again only if they changed. Returns (cam_from_world, reprojection errors, inliers)."""
    err = reprojection_errors(uv_n2, xyz_n3, K, cam_from_world) if errors_n is None else errors_n
    inliers = inliers_n
    for _ in range(2):
        r, t = rvec_tvec_from_cam_from_world(cam_from_world)
        # (3, 1) vectors: OpenCV silently skips the refinement when given flat (3,) arrays
        r, t = cv2.solvePnPRefineLM(np.ascontiguousarray(xyz_n3[inliers]), np.ascontiguousarray(uv_n2[inliers]), K,
                                    None, r.reshape(3, 1).copy(), t.reshape(3, 1).copy())
        refined = cam_from_world_from_rvec_tvec(r, t)
        err_new = reprojection_errors(uv_n2, xyz_n3, K, refined)
        inl_new = err_new < threshold_px
        if inl_new.sum() < inliers.sum() * 0.9 or not np.all(np.isfinite(refined)):
            break  # refinement drifted (should not happen on sane data): keep the pose given
        changed = not np.array_equal(inl_new, inliers)
        cam_from_world, err, inliers = refined, err_new, inl_new
        if not changed or inliers.sum() < 4:
            break
    return cam_from_world, err, inliers


def refine_robust(cam_from_world: np.ndarray, uv_n2: np.ndarray, xyz_n3: np.ndarray, inliers_n: np.ndarray,
                  K: np.ndarray, threshold_px: float, robust_scale: float = ROBUST_SCALE,
                  errors_n: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`solve_pose`'s last step: pycolmap's refinement with a Cauchy loss of ``robust_scale * threshold_px``
    on the inliers. Returns (cam_from_world, reprojection errors, inliers under it); the pose given when the
    refinement fails or loses more than a tenth of the inliers."""
    if errors_n is None:
        errors_n = reprojection_errors(uv_n2, xyz_n3, K, cam_from_world)
    robust = _robust_refine(cam_from_world, uv_n2, xyz_n3, inliers_n, K, robust_scale * threshold_px)
    if robust is not None:
        err_new = reprojection_errors(uv_n2, xyz_n3, K, robust)
        if (err_new < threshold_px).sum() >= 0.9 * inliers_n.sum():  # same guard as the LM rounds'
            return robust, err_new, err_new < threshold_px
    return cam_from_world, errors_n, inliers_n


def _usac_no_local_optimisation(xyz: np.ndarray, uv: np.ndarray, K: np.ndarray, threshold_px: float,
                                iterations: int, confidence: float, seed: int | None):
    """OpenCV USAC PnP (uniform sampling, MSAC score, least-squares polish), no local optimisation."""
    params = cv2.UsacParams()
    params.threshold, params.confidence, params.maxIterations = float(threshold_px), float(confidence), int(iterations)
    params.sampler, params.score = cv2.SAMPLING_UNIFORM, cv2.SCORE_METHOD_MSAC
    params.loMethod, params.final_polisher = cv2.LOCAL_OPTIM_NULL, cv2.LSQ_POLISHER
    if seed is not None:  # USAC keeps its own generator: cv2.setRNGSeed does not reach it
        params.randomGeneratorState = int(seed)
    found, _, rvec, tvec, inl = cv2.solvePnPRansac(np.ascontiguousarray(xyz), np.ascontiguousarray(uv), K.copy(), None,
                                                   params=params)
    return found, rvec, tvec, inl


def _robust_refine(cam_from_world: np.ndarray, uv: np.ndarray, xyz: np.ndarray, inliers: np.ndarray, K: np.ndarray,
                   scale_px: float) -> np.ndarray | None:
    """pycolmap's pose refinement (Ceres, Cauchy loss of ``scale_px``) on the inliers; None if it fails."""
    cam = pycolmap.Camera(model="PINHOLE", width=max(1, int(round(2 * K[0, 2]))), height=max(1, int(round(2 * K[1, 2]))),
                          params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    opts = pycolmap.AbsolutePoseRefinementOptions()
    opts.loss_function_scale = float(scale_px)
    start = pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_world[:3, :3]), cam_from_world[:3, 3])
    out = pycolmap.refine_absolute_pose(start, np.ascontiguousarray(uv), np.ascontiguousarray(xyz),
                                        np.ascontiguousarray(inliers), cam, opts)
    if not out:
        return None
    refined = np.eye(4)
    refined[:3] = out["cam_from_world"].matrix()
    return refined if np.all(np.isfinite(refined)) else None


def inlier_spread(xyz_n3: np.ndarray, cam_from_world: np.ndarray) -> tuple[float, float]:
    """(second principal standard deviation of the points in metres, their median depth in metres).

    The second axis, not the first: points on a line leave the rotation about it free; a plane is fine.
    """
    X = xyz_n3 @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    Xc = X - X.mean(0)
    # eigenvalues of the 3x3 scatter, not an SVD of the (n, 3) points: numpy's SVD of a few hundred rows wakes
    # OpenBLAS's thread pool, whose spinning threads compete with torch's and slowed the next network call
    # several-fold (docs/method.md, "Figures behind the code")
    ev = np.linalg.eigvalsh(np.einsum("ni,nj->ij", Xc, Xc)) / max(len(X) - 1, 1)  # ascending
    return float(np.sqrt(max(ev[1], 0.0))), float(np.median(X[:, 2]))
