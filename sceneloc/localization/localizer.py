"""The localize stage: a trained model and photos in, camera poses (and whether to trust them) out.

Per image: read it and find its intrinsics (:func:`sceneloc.localization.queries.prepare_query`), predict
scene coordinates (network), RANSAC PnP + refinement (:mod:`sceneloc.localization.pnp`), then, where the model
has keyframes, corner matches (ORB, or SIFT in photo collections) with those near that pose or like the image
(:mod:`sceneloc.localization.keyframes`).
Output files: :mod:`sceneloc.localization.output`.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sceneloc.errors import InputError
from sceneloc.geometry import (
    camera_center,
    invert_rigid,
    is_rigid,
    make_rigid,
    matrix_from_quat_wxyz,
    pose_error,
    quat_wxyz_from_matrix,
)
from sceneloc.localization import pnp
from sceneloc.localization.config import (  # noqa: F401 - the defaults live with the options, importable here as before
    DEFAULT_MIN_INLIER_RATIO,
    DEFAULT_THRESHOLD_PX,
    PRECISIONS,
    REFINEMENTS,
    LocalizerConfig,
)
from sceneloc.localization.keyframes import TRACKING_CONFIDENT_SHARE, confident, refine_pose
from sceneloc.localization.lens import LENS_MODES, map_cameras
from sceneloc.localization.pnp import (
    ROBUST_SCALE,
    PnPResult,
    inlier_spread,
    refine_lm,
    refine_robust,
    reprojection_errors,
    solve_from_prior,
    solve_pose,
)
from sceneloc.localization.queries import CameraOption, DecodedImage, Query, prepare_query
from sceneloc.localization.trust import ROLL_HALF_TURN, SceneExtent, ambiguous, disagrees, untrusted
from sceneloc.network import int8
from sceneloc.network.keyframes import detect
from sceneloc.network.model_file import SceneModel, load_model
from sceneloc.network.predict import predict_query
from sceneloc.runtime import one_blas_thread, pick_device

MIN_SPREAD_SCALES = 0.01  # inlier points spanning less than 1% of the scene radius cannot fix a pose
IN_MEMORY = "<model in memory>"  # a Localizer's model_path where its model came from memory (from_model)
# A pose found from a motion prior (Localizer.localize's prior_cam_from_world) stands only this close to the prior
# (trust.SceneExtent.prior_max_shift): farther, the prior disagrees with the image and the query falls back to full
# relocalization. Frames of one camera a second apart move well under this; the keyframe gate (40 px at 640) already
# keeps the pose near the prior, this is the second guard for the network-only path, whose LM may slide to another
# minimum
PRIOR_MAX_ROTATION_RAD = math.radians(30.0)


def threshold_for_width(threshold_px_640: float, width: int) -> float:
    """Inlier threshold in pixels of an image ``width`` wide, from one given at 640-pixel width.

    Defining it at a fixed width makes one number work for any resolution: a prediction that is off by
    a given angle is off by twice as many pixels in an image twice as wide.
    """
    return threshold_px_640 * width / 640.0


@dataclass
class LocalizationResult:
    """One image's outcome. ``cam_from_world`` is None when ``status == "failed"``; ``reason`` says why."""

    image: str
    status: str  # "ok" or "failed"
    reason: str = ""
    cam_from_world: np.ndarray | None = None
    width: int = 0
    height: int = 0
    K: np.ndarray | None = None  # intrinsics used, in pixels of the given image
    intrinsics_source: str = ""  # "given", "cli", "map", "scene", "exif" or "model"
    inliers: int = 0
    points: int = 0  # correspondences (network output cells)
    reprojection_error_px: float = float("nan")  # median over inliers, pixels of the given image
    threshold_px: float = float("nan")  # inlier threshold used, pixels of the given image
    time_ms: float = 0.0  # everything for this image, reading the file included
    time_ms_network: float = 0.0  # resize + network
    time_ms_ransac: float = 0.0  # RANSAC + refinement
    refinement: str = ""  # "keyframes" when the pose comes from corner matches with keyframes, else "" (network only)
    keyframe_inliers: int = 0
    keyframe_mode: str = ""  # "prior" (keyframes near the network's pose) or "retrieval" (most similar ones)
    time_ms_keyframes: float = 0.0
    bad_input: bool = False  # failed because of the input (unreadable file, unusable intrinsics)
    lens: dict | None = None  # the lens the photo was undistorted with (then width, height, K are the undistorted's)
    prior_used: bool = False  # the pose came from a motion prior (Localizer.localize's prior_cam_from_world)
    fallback: bool = False  # a prior was given but disagreed with the image: full relocalization ran instead
    # the network's cells within the inlier threshold under the final pose: independent evidence for a pose that
    # the keyframes gave (for the network's own pose, its inliers)
    network_agreement: int = 0

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / self.points if self.points else 0.0

    @property
    def world_from_cam(self) -> np.ndarray | None:
        return None if self.cam_from_world is None else invert_rigid(self.cam_from_world)

    @property
    def camera_center(self) -> np.ndarray | None:
        return None if self.cam_from_world is None else camera_center(self.cam_from_world)

    def to_dict(self) -> dict:
        """The JSON form (see docs/formats/localization_output.md)."""
        ok = self.cam_from_world is not None
        d = {"image": self.image, "status": self.status, "reason": self.reason,
             "cam_from_world": {"quat_wxyz": quat_wxyz_from_matrix(self.cam_from_world[:3, :3]).tolist(),
                                "t": self.cam_from_world[:3, 3].tolist()} if ok else None,
             "world_from_cam": self.world_from_cam.tolist() if ok else None,
             "camera_center": self.camera_center.tolist() if ok else None,
             "inliers": self.inliers, "points": self.points, "inlier_ratio": self.inlier_ratio,
             "reprojection_error_px": _num(self.reprojection_error_px), "threshold_px": _num(self.threshold_px),
             "width": self.width, "height": self.height,
             "intrinsics": None if self.K is None else {
                 "fx": float(self.K[0, 0]), "fy": float(self.K[1, 1]), "cx": float(self.K[0, 2]),
                 "cy": float(self.K[1, 2]), "source": self.intrinsics_source},
             "lens": self.lens,
             "time_ms": round(self.time_ms, 3), "time_ms_network": round(self.time_ms_network, 3),
             "time_ms_ransac": round(self.time_ms_ransac, 3),
             "refinement": self.refinement or None, "keyframe_mode": self.keyframe_mode or None,
             "keyframe_inliers": self.keyframe_inliers, "time_ms_keyframes": round(self.time_ms_keyframes, 3),
             "prior_used": self.prior_used, "fallback": self.fallback,
             "network_agreement": self.network_agreement}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> LocalizationResult:
        """A result back from its JSON form (:meth:`to_dict`), as a service's answer carries it."""
        cam_from_world = None
        if d.get("cam_from_world"):
            cam_from_world = make_rigid(matrix_from_quat_wxyz(np.asarray(d["cam_from_world"]["quat_wxyz"], float)),
                                        np.asarray(d["cam_from_world"]["t"], float))
        intr = d.get("intrinsics")
        K = None if not intr else np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])

        def num(key: str) -> float:
            v = d.get(key)
            return float("nan") if v is None else float(v)

        return cls(d["image"], d["status"], d.get("reason", ""), cam_from_world, width=int(d.get("width", 0)),
                   height=int(d.get("height", 0)), K=K, intrinsics_source=intr["source"] if intr else "",
                   inliers=int(d.get("inliers", 0)), points=int(d.get("points", 0)),
                   reprojection_error_px=num("reprojection_error_px"), threshold_px=num("threshold_px"),
                   time_ms=float(d.get("time_ms", 0.0)), time_ms_network=float(d.get("time_ms_network", 0.0)),
                   time_ms_ransac=float(d.get("time_ms_ransac", 0.0)), refinement=d.get("refinement") or "",
                   keyframe_inliers=int(d.get("keyframe_inliers", 0)), keyframe_mode=d.get("keyframe_mode") or "",
                   time_ms_keyframes=float(d.get("time_ms_keyframes", 0.0)), lens=d.get("lens"),
                   prior_used=bool(d.get("prior_used", False)), fallback=bool(d.get("fallback", False)),
                   network_agreement=int(d.get("network_agreement", 0)))


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


class Localizer:
    """Load a model once, then localize images one by one.

    The options are :class:`~sceneloc.localization.config.LocalizerConfig`'s fields (what each one does: its
    docstring), given as ``config``, as keywords (``Localizer(path, threshold_px=15.0)``), or both: a keyword
    replaces the config's value. ``threshold_px`` is the RANSAC inlier threshold at 640-pixel image width (scaled
    to each image). What "auto" chose is ``self.precision`` ("int8" or "fp32") and ``self.refine`` ("keyframes",
    "check" or "none"). ``camera``: intrinsics from the command line (a focal length or K, optionally with distortion).
    """

    def __init__(self, model_path: str | Path | SceneModel, device: str = "auto", *,
                 config: LocalizerConfig | None = None, camera: CameraOption | None = None, **options):
        cfg = dataclasses.replace(config or LocalizerConfig(), **options)  # an unknown keyword: TypeError
        self.config = cfg
        self.trust = cfg.trust
        if isinstance(model_path, SceneModel):  # from_model: a model in memory, on its own device
            self.model, self.model_path = model_path, Path(IN_MEMORY)
            self.device = self.model.net.center.device if device == "auto" else pick_device(device)
            if self.model.net.center.device.type != self.device.type:
                raise ValueError(f"the model is on {self.model.net.center.device}, not on {self.device}")
        else:
            self.device = pick_device(device)
            self.model_path = Path(model_path)
            self.model = load_model(model_path, self.device)
        self.precision = _pick_precision(cfg.precision, self.model, self.device, self.model_path)
        self.refine = _pick_refinement(cfg.refine, self.model, self.model_path)
        if cfg.lens not in LENS_MODES:
            raise InputError(f"camera {cfg.lens!r}: must be one of {', '.join(LENS_MODES)}")
        self.lens = cfg.lens
        self.map_cameras = map_cameras(self.model.meta)
        self._local = threading.local()  # a keyframe corner detector per thread: a service runs queries in several
        self.threshold_px = float(cfg.threshold_px)
        # None (the keyword API's default before LocalizerConfig) and 0 keep meaning the default
        self.iterations = cfg.iterations or pnp.DEFAULT_ITERATIONS
        self.min_inliers = pnp.DEFAULT_MIN_INLIERS if cfg.min_inliers is None else cfg.min_inliers
        self.min_inlier_ratio = float(cfg.min_inlier_ratio)
        self.camera = camera or CameraOption()
        self._center = self.model.net.center.detach().cpu().numpy().reshape(3).astype(float)
        self._scale = float(self.model.net.scale)
        self._extent = SceneExtent.from_meta(self.model.meta, self._scale)
        self._scene_cache: dict = {}

    @classmethod
    def from_model(cls, model: SceneModel, device: str = "auto", **options) -> Localizer:
        """A localizer over a model in memory (:func:`~sceneloc.network.model_file.model_in_memory`, or one
        :func:`~sceneloc.network.model_file.load_model` gave), with the options of ``__init__`` (``config``,
        ``camera``, LocalizerConfig's fields as keywords): the same state as from its file. ``device`` "auto" keeps
        the model's; another device than the model's is a ValueError."""
        return cls(model, device, **options)

    def localize(self, image: str | Path | np.ndarray | DecodedImage, K: np.ndarray | None = None,
                 name: str | None = None, query: Query | None = None,
                 prior_cam_from_world: np.ndarray | None = None) -> LocalizationResult:
        """Localize one image (a path, an RGB uint8 array or a :class:`DecodedImage`). Bad input gives a failed
        result, not an exception.

        ``prior_cam_from_world`` is a motion prior (where the camera is expected: :mod:`sceneloc.localization.tracking`
        predicts it from a camera's last poses). With keyframes, the keyframes near it are matched first, gated by
        it, and a confident pose near the prior stands where the network's cells agree with it (RANSAC and
        retrieval are skipped, the network is not); without keyframes, the prior is RANSAC's one hypothesis,
        refined on the network's cells within the threshold of it. Either pose passes the same verdict as any
        other. Where the prior disagrees with the image the query runs as without one (``fallback``);
        ``prior_used`` says the pose came from the prior. Several threads may call this at once (the service does).
        """
        t0 = time.perf_counter()
        if prior_cam_from_world is not None and not is_rigid(np.asarray(prior_cam_from_world, float)):
            raise ValueError("prior_cam_from_world must be a finite 4x4 rigid transform")
        try:
            q = prepare_query(image, self.camera, self.model.K, self.model.train_size, K=K, name=name, query=query,
                              cache=self._scene_cache, cameras=self.map_cameras, lens=self.lens)
        except InputError as e:
            name = name or ("<array>" if isinstance(image, (np.ndarray, DecodedImage)) else str(image))
            return LocalizationResult(name, "failed", str(e), time_ms=1000 * (time.perf_counter() - t0), bad_input=True)
        with one_blas_thread():  # numpy's idle BLAS threads would spin on the cores torch needs
            res = self._solve(q.rgb, q.K, q.intrinsics_source, q.name, t0, prior_cam_from_world)
        res.lens = q.lens
        return res

    def _keyframe_corners(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """(the query in gray, its corners of the keyframes' kind), as every keyframe step takes them."""
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        return gray, detect(gray, self._keyframe_detector())

    def _keyframe_detector(self):
        det = getattr(self._local, "detector", None)
        if det is None:
            # the keyframes' corner kind, scales and corner count: fewer corners were faster but less precise
            # (docs/method.md, "Figures behind the code"); one per thread, since OpenCV's detectors keep state
            det = self._local.detector = self.model.keyframes.detector()
        return det

    def _near_prior(self, cam_from_world: np.ndarray, prior_cam_from_world: np.ndarray) -> bool:
        dt, dr = pose_error(cam_from_world, prior_cam_from_world)
        return dt <= self._extent.prior_max_shift and dr <= PRIOR_MAX_ROTATION_RAD

    def _solve(self, rgb: np.ndarray, K: np.ndarray, source: str, name: str, t0: float,
               prior: np.ndarray | None = None) -> LocalizationResult:
        h, w = rgb.shape[:2]
        use_kf = self.refine == "keyframes"
        thr = threshold_for_width(self.threshold_px, w)
        gray = corners = None
        t_tracking = 0.0
        tracked = None  # the keyframes' pose near the prior, before the verdict
        stand_in = self.refine == "check"  # the keyframes' pose where the network finds none
        # "check": the keyframes near the prior are the independent check of the network's pose from the prior, in
        # place of matching them again near that pose (on tum_fr1_rpy a session otherwise saved only RANSAC:
        # 69.9 against 73.1 ms a frame; docs/experiments/2026-12-21_keyframe-consistency.md)
        if prior is not None and (use_kf or (stand_in and self.trust)):
            t = time.perf_counter()
            gray, corners = self._keyframe_corners(rgb)
            # no descriptor: where the keyframes near the prior fail, full relocalization does the retrieval
            kr = refine_pose(self.model.keyframes, gray, K, prior, None, corners=corners, precise=use_kf)
            t_tracking = 1000 * (time.perf_counter() - t)
            if (confident(kr, TRACKING_CONFIDENT_SHARE) and not self._too_far(kr.cam_from_world)
                    and self._near_prior(kr.cam_from_world, prior)):
                tracked = kr
        t1 = time.perf_counter()
        check = not use_kf and self.trust and self.model.keyframes is not None
        # the network runs on the prior's path too: its cells are the evidence independent of the prior and of the
        # keyframes the prior picked, so that a drifting session cannot confirm itself (the same verdict as below)
        xyz, uv, gem_c = predict_query(self.model, rgb, K, int8=self.precision == "int8",
                                       descriptor=use_kf or check or stand_in)
        t2 = time.perf_counter()
        if tracked is not None and use_kf:
            agreement, why = self._verdict(tracked.cam_from_world, uv, xyz, K, thr, "keyframes", 0, len(uv), True)
            if not why:
                return LocalizationResult(name, "ok", "", tracked.cam_from_world, w, h, K, source, points=len(uv),
                                          threshold_px=thr, time_ms=1000 * (time.perf_counter() - t0),
                                          time_ms_network=1000 * (t2 - t1), refinement="keyframes",
                                          keyframe_mode=tracked.mode, keyframe_inliers=tracked.num_inliers,
                                          time_ms_keyframes=t_tracking, prior_used=True, network_agreement=agreement)
        if prior is not None and not use_kf:
            r = solve_from_prior(uv, xyz, K, prior, threshold_px=thr, min_inliers=self.min_inliers,
                                 min_inlier_ratio=self.min_inlier_ratio)
            if r.ok and not self._implausible(r, xyz) and self._near_prior(r.cam_from_world, prior):
                t3 = time.perf_counter()
                res = LocalizationResult(name, "ok", "", r.cam_from_world, w, h, K, source, r.num_inliers,
                                         r.num_points, r.median_reprojection_error_px, thr,
                                         time_ms_network=1000 * (t2 - t1), time_ms_ransac=1000 * (t3 - t2),
                                         prior_used=True)
                verdict = None
                if check and tracked is not None:
                    verdict = disagrees(res.cam_from_world, tracked.cam_from_world, self._extent)
                    res.keyframe_mode, res.keyframe_inliers = tracked.mode, tracked.num_inliers
                    res.time_ms_keyframes = t_tracking
                elif check:
                    verdict = self._check_network_pose(res, rgb, gem_c, gray, corners)
                res.network_agreement, why = self._verdict(res.cam_from_world, uv, xyz, K, thr, "", res.inliers,
                                                           res.points, check, verdict)
                if not why:
                    res.time_ms = 1000 * (time.perf_counter() - t0)
                    return res
            # the failed try counts as RANSAC time (t2 stays where the network ended)
        # with keyframes the network's pose is only their prior: its LM rounds (2 ms) are skipped and its robust
        # polish (7 ms) waits until they fail
        r = solve_pose(uv, xyz, K, threshold_px=thr, iterations=self.iterations, min_inliers=self.min_inliers,
                       min_inlier_ratio=self.min_inlier_ratio, robust_scale=0.0 if use_kf else ROBUST_SCALE,
                       lm=not use_kf)
        t3 = time.perf_counter()
        res = LocalizationResult(name, "ok" if r.ok else "failed", r.reason, r.cam_from_world, w, h, K, source,
                                 r.num_inliers, r.num_points, r.median_reprojection_error_px, thr,
                                 time_ms_network=1000 * (t2 - t1), time_ms_ransac=1000 * (t3 - t2),
                                 fallback=prior is not None)
        if res.ok:
            res.reason = self._implausible(r, xyz)
            if res.reason:
                res.status, res.cam_from_world = "failed", None
        if use_kf:
            polished: list[np.ndarray] = []

            def polish_network_pose() -> np.ndarray:
                # the LM rounds and the Cauchy step that --refine none gives the network's pose; once
                if not polished:
                    t4 = time.perf_counter()
                    valid = np.isfinite(uv).all(1) & np.isfinite(xyz).all(1)
                    pose, err, inl = refine_lm(res.cam_from_world, uv[valid], xyz[valid], r.inlier_mask[valid], K, thr)
                    res.cam_from_world, _, _ = refine_robust(pose, uv[valid], xyz[valid], inl, K, thr, errors_n=err)
                    res.time_ms_ransac += 1000 * (time.perf_counter() - t4)
                    polished.append(res.cam_from_world)
                return polished[0]

            if not self._refine_with_keyframes(res, rgb, gem_c, polish_network_pose, gray, corners) and res.ok:
                polish_network_pose()  # the network's pose stands
            res.time_ms_keyframes += t_tracking  # the keyframes near the prior were matched too
        elif stand_in and not res.ok:
            # by descriptor: there is no network pose
            self._refine_with_keyframes(res, rgb, gem_c, lambda: None, gray, corners)
        verdict = None  # --refine none on a model with keyframes: theirs on the network's pose (None: they found none)
        if res.ok and check and res.refinement != "keyframes":
            verdict = self._check_network_pose(res, rgb, gem_c, gray, corners)
        if res.ok:
            res.network_agreement, why = self._verdict(res.cam_from_world, uv, xyz, K, thr, res.refinement, res.inliers,
                                                       res.points, use_kf or check or stand_in, verdict)
            if why:
                res.status, res.reason, res.cam_from_world = "failed", why, None
        res.time_ms = 1000 * (time.perf_counter() - t0)
        return res

    def _verdict(self, cam_from_world: np.ndarray, uv: np.ndarray, xyz: np.ndarray, K: np.ndarray, thr: float,
                 refinement: str, inliers: int, points: int, keyframes_tried: bool,
                 check: str | None = None) -> tuple[int, str]:
        """The one verdict every pose passes before it leaves the localizer: (the network's cells that agree with
        it, why it cannot be trusted or ""). ``check``: the keyframes' verdict on a ``--refine none`` pose."""
        agreement = int(np.sum(reprojection_errors(uv, xyz, K, cam_from_world) < thr))
        if not self.trust:
            return agreement, ""
        if check:
            return agreement, check
        why = untrusted(refinement, agreement, inliers, points, keyframes_tried) if check is None else ""
        if not why:
            # the alternative a near-symmetric scene allows: the same camera rolled half a turn
            rolled = int(np.sum(reprojection_errors(uv, xyz, K, ROLL_HALF_TURN @ cam_from_world) < thr))
            why = ambiguous(agreement, rolled)
        return agreement, why

    def _check_network_pose(self, res: LocalizationResult, rgb: np.ndarray, gem_c: np.ndarray | None,
                            gray: np.ndarray | None = None,
                            corners: tuple[np.ndarray, np.ndarray] | None = None) -> str | None:
        """``--refine none``: the pose stays the network's and the keyframes are the independent evidence for it.
        Started from it (and by descriptor where that fails), do they find a pose near it? "" where they do, why
        not where they find another, None where they find none (then the share rule decides, as when the
        keyframes do not confirm a pose of the default path)."""
        t = time.perf_counter()
        if corners is None:  # a session's prior path may have detected them already
            gray, corners = self._keyframe_corners(rgb)
        # their pose is compared within centimetres, not output: no Cauchy polish
        kr = refine_pose(self.model.keyframes, gray, res.K, res.cam_from_world, None, corners=corners, precise=False)
        if not confident(kr) and gem_c is not None:
            # by descriptor among all keyframes: refine_pose's own retrieval skips those tried near the prior, and
            # near a wrong pose those can be the most similar ones
            again = refine_pose(self.model.keyframes, gray, res.K, None, gem_c, corners=corners, precise=False)
            if again.ok and (not kr.ok or again.num_inliers > kr.num_inliers):
                kr = again
        res.time_ms_keyframes = 1000 * (time.perf_counter() - t)
        if not kr.ok or self._too_far(kr.cam_from_world):
            return None
        res.keyframe_mode, res.keyframe_inliers = kr.mode, kr.num_inliers  # the check's evidence, in the result
        return disagrees(res.cam_from_world, kr.cam_from_world, self._extent)

    def _refine_with_keyframes(self, res: LocalizationResult, rgb: np.ndarray, gem_c: np.ndarray,
                               polish_network_pose: Callable[[], np.ndarray], gray: np.ndarray | None = None,
                               corners: tuple[np.ndarray, np.ndarray] | None = None) -> bool:
        """Replace the network's pose by one from corner matches with keyframes, or find one where it failed;
        False where the keyframes gave no pose.

        The first try takes the network's RANSAC pose as it is. Where that gives no confident pose, the network's
        pose is polished (LM and the Cauchy step, which it needs anyway should the keyframes fail) and the
        keyframes near it are tried again: on three held-out Lund photos (5-minute model, every 4th photo held
        out) the unpolished pose let through 135-190 gated matches of which 28-33 agreed, too few, and the
        polished one 217-233 with 72-76.
        """
        t = time.perf_counter()
        if corners is None:
            gray, corners = self._keyframe_corners(rgb)
        kr = refine_pose(self.model.keyframes, gray, res.K, res.cam_from_world if res.ok else None, gem_c,
                         corners=corners)
        t_polish = res.time_ms_ransac
        if res.ok and not confident(kr):
            again = refine_pose(self.model.keyframes, gray, res.K, polish_network_pose(), None, corners=corners)
            if again.ok and (confident(again) or not kr.ok or again.num_inliers > kr.num_inliers):
                kr = again
        t_polish = res.time_ms_ransac - t_polish  # counted as the network's, not the keyframes'
        if kr.ok and self._too_far(kr.cam_from_world):
            kr.ok = False
        if kr.ok:
            res.status, res.reason, res.cam_from_world = "ok", "", kr.cam_from_world
            res.refinement, res.keyframe_mode, res.keyframe_inliers = "keyframes", kr.mode, kr.num_inliers
        elif not res.ok:  # both failed: say why for both
            res.reason = f"{res.reason}; {kr.reason or 'keyframes: the pose is implausibly far from the scene'}"
        res.time_ms_keyframes = 1000 * (time.perf_counter() - t) - t_polish
        return kr.ok

    def _too_far(self, cam_from_world: np.ndarray) -> float | None:
        """The camera's distance from the scene centre (m) where it is implausibly far, else None."""
        dist = float(np.linalg.norm(camera_center(cam_from_world) - self._center))
        return dist if dist > self._extent.max_center_distance else None

    def _implausible(self, r: PnPResult, xyz: np.ndarray) -> str:
        """Why a RANSAC pose cannot be trusted given the scene's size, or "" when it can."""
        dist = self._too_far(r.cam_from_world)
        if dist:
            e = self._extent
            return (f"implausible pose: camera {e.length(dist)} from the scene centre (at most "
                    f"{e.length(e.max_center_distance)}: the scene's radius is about {e.length(e.scale)}, its training "
                    f"cameras within {e.length(e.camera_radius)})")
        spread, _ = inlier_spread(xyz[r.inlier_mask], r.cam_from_world)
        if spread < MIN_SPREAD_SCALES * self._scale:
            # a model that predicts nearly one point everywhere lets RANSAC park the camera right next to it
            return (f"implausible pose: the {r.num_inliers} inlier points span only {self._extent.length(spread)} "
                    f"(the scene's radius is about {self._extent.length(self._scale)})")
        return ""


def _pick_precision(precision: str, model, device, path: Path) -> str:
    """"int8" or "fp32" for a Localizer (see its docstring); InputError when "int8" cannot be had."""
    if precision not in PRECISIONS:
        raise InputError(f"precision {precision!r}: must be one of {', '.join(PRECISIONS)}")
    why = ("the model file has no int8 calibration (trained by an older sceneloc)" if not model.meta.get("int8")
           else f"this torch has no {int8.ENGINE} int8 kernels" if not int8.available()
           else "int8 queries run on a CPU only" if device.type != "cpu" else "")
    if precision == "int8" and why:
        raise InputError(f"{path}: --precision int8: {why}; use --precision fp32")
    if precision == "fp32" or why:
        return "fp32"
    try:
        model.int8_encoder  # built here, so that a record that does not fit fails now and not per image
    except ValueError as e:
        if precision == "int8":
            raise InputError(f"{path}: --precision int8: {e}") from None
        return "fp32"
    return "int8"


def _pick_refinement(refine: str, model, path: Path) -> str:
    """"keyframes", "check" or "none" for a Localizer (LocalizerConfig's docstring); InputError when keyframes
    cannot be had."""
    if refine not in REFINEMENTS:
        raise InputError(f"refine {refine!r}: must be one of {', '.join(REFINEMENTS)}")
    if refine in ("keyframes", "check") and model.keyframes is None:
        raise InputError(f"{path}: --refine {refine}: the model file has no keyframes (trained without depth maps, "
                         f"with --keyframes 0, or by an older sceneloc); use --refine none")
    if refine == "none" or model.keyframes is None:
        return "none"
    if refine == "auto":
        # training's measurement (sceneloc.training.consistency); files from before it have none: keyframes
        consistency = (model.meta.get("keyframes") or {}).get("consistency") or {}
        return "check" if consistency.get("refine") is False else "keyframes"
    return refine


# --- output ----------------------------------------------------------------------------------------


# --- CLI -------------------------------------------------------------------------------------------


