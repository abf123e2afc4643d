"""Pose refinement variants on the same network predictions: what the last (robust) step of sceneloc's PnP buys.

Predicts scene coordinates once per test frame, then solves each frame's pose with every variant:
``lm`` (RANSAC + LM only, ``robust_scale=0``), ``cauchy`` (the default: + pycolmap refinement with a Cauchy
loss), ``cauchy_s<k>`` (other loss scales, as fractions of the threshold), ``cauchy_without_lm`` (RANSAC, then
the Cauchy refinement alone), ``lm_trimmed`` (the Cauchy step replaced by two more OpenCV LM rounds on the
inliers within 1/2, then 1/4 of the threshold: a trimmed least squares) and ``loransac`` (pycolmap's LO-RANSAC +
refinement instead of OpenCV's RANSAC). Prints one table row per variant and writes all rows to the result JSON
(benchmarks/README.md).

    python benchmarks/bench_refine.py runs/bench_train/model_finetune_depth_10min.pt /work/room640 --max-test 150
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import torch

from sceneloc.geometry import cam_from_world_from_rvec_tvec, is_rigid, rvec_tvec_from_cam_from_world
from sceneloc.localization.localizer import DEFAULT_THRESHOLD_PX, threshold_for_width
from sceneloc.localization.pnp import (
    DEFAULT_MIN_INLIERS,
    DEFAULT_MIN_SPREAD,
    inlier_spread,
    reprojection_errors,
    solve_pose,
)
from sceneloc.network.model_file import load_model
from sceneloc.network.predict import predict_coords
from sceneloc.scenes.sevenscenes import load_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402

MIN_INLIER_RATIO = 0.05


def loransac(uv, xyz, K, width, height, thr):
    cam = pycolmap.Camera(model="PINHOLE", width=width, height=height, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = thr
    out = pycolmap.estimate_and_refine_absolute_pose(uv, xyz, cam, opts)
    if out is None or out["num_inliers"] < 20:  # it returns a pose from 3 points; same floor as solve_pose
        return None
    T = np.eye(4)
    T[:3] = out["cam_from_world"].matrix()
    return T


def trimmed_lm(cam_from_world, uv, xyz, K, threshold, fractions=(0.5, 0.25)):
    """LM on the points within shrinking fractions of the threshold (where there are at least 20)."""
    for f in fractions:
        m = reprojection_errors(uv, xyz, K, cam_from_world) < f * threshold
        if m.sum() < 20:
            break
        r, t = rvec_tvec_from_cam_from_world(cam_from_world)
        r, t = cv2.solvePnPRefineLM(np.ascontiguousarray(xyz[m]), np.ascontiguousarray(uv[m]), K, None,
                                    r.reshape(3, 1).copy(), t.reshape(3, 1).copy())
        cam_from_world = cam_from_world_from_rvec_tvec(r, t)
    return cam_from_world


def solve_lm_trimmed(uv, xyz, K, thr, min_inlier_ratio=MIN_INLIER_RATIO):
    """``solve_pose`` with :func:`trimmed_lm` in place of its Cauchy step: RANSAC + LM (``robust_scale=0``), then
    the trimmed rounds, kept under the Cauchy step's guard (at least 0.9 of the inliers stay) and checked as
    ``solve_pose`` checks its final pose. Unlike a trimmed step inside ``solve_pose``, a frame whose LM pose
    fails those checks stays failed even where the trimmed pose would pass them (rare: it needs 20 inliers within
    half the threshold, and a pose that then gains enough inliers or spread). None: no pose."""
    uv, xyz = np.asarray(uv, np.float64).reshape(-1, 2), np.asarray(xyz, np.float64).reshape(-1, 3)  # as solve_pose
    r = solve_pose(uv, xyz, K, threshold_px=thr, min_inlier_ratio=min_inlier_ratio, robust_scale=0.0)
    if not r.ok:
        return None
    pose = trimmed_lm(r.cam_from_world, uv, xyz, K, thr)
    inliers = reprojection_errors(uv, xyz, K, pose) < thr
    if inliers.sum() < 0.9 * r.num_inliers:
        return r.cam_from_world
    if not is_rigid(pose) or inliers.sum() < max(DEFAULT_MIN_INLIERS, 4) or inliers.mean() < min_inlier_ratio:
        return None
    spread, depth = inlier_spread(xyz[inliers], pose)
    return pose if spread >= DEFAULT_MIN_SPREAD * depth else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("scene")
    ap.add_argument("--max-test", type=int, default=150)
    ap.add_argument("--threads", type=int, default=1)
    common.add_results_argument(ap)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.model, torch.device("cpu"))
    scene = load_scene(args.scene)
    frames = common.evenly_spaced(scene.test, args.max_test)
    preds = []
    for f in frames:
        rgb = scene.load_color(f)
        preds.append((*predict_coords(model, rgb, scene.K), rgb.shape[1], rgb.shape[0]))
    variants = {"lm": dict(robust_scale=0.0), "cauchy": {}, "cauchy_s0.1": dict(robust_scale=0.1),
                "cauchy_s0.5": dict(robust_scale=0.5), "cauchy_without_lm": dict(lm=False)}
    print("| variant | 2cm/2° | 5cm/5° | 10cm/10° | median | solve ms |\n|---|---|---|---|---|---|")
    rows = []
    for name in [*variants, "lm_trimmed", "loransac"]:
        est, ms = [], []
        for xyz, uv, w, h in preds:
            thr = threshold_for_width(DEFAULT_THRESHOLD_PX, w)
            t0 = time.perf_counter()
            if name == "loransac":
                est.append(loransac(uv, xyz, scene.K, w, h, thr))
            elif name == "lm_trimmed":
                est.append(solve_lm_trimmed(uv, xyz, scene.K, thr))
            else:
                r = solve_pose(uv, xyz, scene.K, threshold_px=thr, min_inlier_ratio=MIN_INLIER_RATIO,
                               **variants[name])
                est.append(r.cam_from_world if r.ok else None)
            ms.append(1000 * (time.perf_counter() - t0))
        s = common.score_frames(est, frames)
        rows.append({"variant": name, **s, "solve_ms_median": float(np.median(ms))})
        print(f"| {name} | {100 * s['acc_2cm_2deg']:.1f}% | {100 * s['acc_5cm_5deg']:.1f}% | "
              f"{100 * s['acc_10cm_10deg']:.1f}% | {100 * s['median_t_m']:.2f} cm / {s['median_r_deg']:.2f}° | "
              f"{np.median(ms):.1f} |", flush=True)
    path = common.write_results(common.results_path("bench_refine", args.results), {
        "model": args.model, "scene": args.scene, "test_frames": len(frames), "threads": args.threads, "rows": rows})
    print(f"result: {path}")


if __name__ == "__main__":
    main()
