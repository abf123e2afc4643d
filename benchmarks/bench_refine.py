"""Pose refinement variants on the same network predictions: what the last (robust) step of sceneloc.pnp buys.

Predicts scene coordinates once per test frame, then solves each frame's pose with every variant:
``lm`` (RANSAC + LM only, ``robust_scale=0``), ``cauchy`` (the default: + pycolmap refinement with a Cauchy
loss), ``cauchy_s<k>`` (other loss scales, as fractions of the threshold), ``cauchy_without_lm`` (RANSAC, then
the Cauchy refinement alone: on the 300 test frames of the default room with a 10-minute model, 80.0% within
5 cm / 5 deg against the default's 86.7%, since the LM rounds also re-collect the inliers) and ``loransac`` (pycolmap's
LO-RANSAC + refinement instead of OpenCV's RANSAC) and ``lm_trimmed`` (the Cauchy step replaced by two more
OpenCV LM rounds on the inliers within 1/2, then 1/4 of the threshold: a trimmed least squares).

Measured 2026-12-17 (AMD EPYC, 2 threads, all 300 test frames of the default room, five 10- and 5-minute models):
``lm_trimmed`` took 7 ms a frame against the default's 13 ms, and scored -0.7 to +0.4 points within 5cm/5deg
of it (-0.3 on average, about one frame in 300), so the Cauchy step stays.

    python benchmarks/bench_refine.py runs/bench_train/model_finetune_depth_10min.pt /work/room640 --max-test 150
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
import pycolmap
import torch

import sceneloc.localization.pnp as pnp
from sceneloc.benchmark.metrics import frame_errors
from sceneloc.geometry import cam_from_world_from_rvec_tvec, rvec_tvec_from_cam_from_world
from sceneloc.localization.localizer import DEFAULT_THRESHOLD_PX, threshold_for_width
from sceneloc.network.model_file import load_model
from sceneloc.network.predict import predict_coords
from sceneloc.scenes.sevenscenes import load_scene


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


def trimmed_lm(cam_from_world, uv, xyz, inliers, K, scale_px, fractions=(0.5, 0.25)):
    """In place of pnp._robust_refine: LM on the inliers within shrinking fractions of the threshold."""
    threshold = scale_px / pnp.ROBUST_SCALE
    for f in fractions:
        m = pnp.reprojection_errors(uv, xyz, K, cam_from_world) < f * threshold
        if m.sum() < 20:
            break
        r, t = rvec_tvec_from_cam_from_world(cam_from_world)
        r, t = cv2.solvePnPRefineLM(np.ascontiguousarray(xyz[m]), np.ascontiguousarray(uv[m]), K, None,
                                    r.reshape(3, 1).copy(), t.reshape(3, 1).copy())
        cam_from_world = cam_from_world_from_rvec_tvec(r, t)
    return cam_from_world


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("scene")
    ap.add_argument("--max-test", type=int, default=150)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.model, torch.device("cpu"))
    scene = load_scene(args.scene)
    step = max(1, len(scene.test) // args.max_test)
    frames = scene.test[::step][: args.max_test]
    preds = []
    for f in frames:
        rgb = scene.load_color(f)
        preds.append((*predict_coords(model, rgb, scene.K), rgb.shape[1], rgb.shape[0]))
    variants = {"lm": dict(robust_scale=0.0), "cauchy": {}, "cauchy_s0.1": dict(robust_scale=0.1),
                "cauchy_s0.5": dict(robust_scale=0.5), "cauchy_without_lm": dict(lm=False)}
    gt = [f.cam_from_world for f in frames]
    print("| variant | 2cm/2° | 5cm/5° | 10cm/10° | median | solve ms |\n|---|---|---|---|---|---|")
    robust_refine = pnp._robust_refine
    for name in [*variants, "lm_trimmed", "loransac"]:
        pnp._robust_refine = trimmed_lm if name == "lm_trimmed" else robust_refine
        est, ms = [], []
        for xyz, uv, w, h in preds:
            thr = threshold_for_width(DEFAULT_THRESHOLD_PX, w)
            t0 = time.perf_counter()
            if name == "loransac":
                est.append(loransac(uv, xyz, scene.K, w, h, thr))
            else:
                r = pnp.solve_pose(uv, xyz, scene.K, threshold_px=thr, min_inlier_ratio=0.05, **variants.get(name, {}))
                est.append(r.cam_from_world if r.ok else None)
            ms.append(1000 * (time.perf_counter() - t0))
        t, r = frame_errors(est, gt)
        acc = [100 * np.mean((t < d / 100) & (r < d)) for d in (2, 5, 10)]
        print(f"| {name} | {acc[0]:.1f}% | {acc[1]:.1f}% | {acc[2]:.1f}% | {100 * np.median(t):.2f} cm / "
              f"{np.median(r):.2f}° | {np.median(ms):.1f} |", flush=True)


if __name__ == "__main__":
    main()
