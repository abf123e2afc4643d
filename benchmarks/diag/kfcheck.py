"""refine_pose near a prior 1 cm off each test frame's ground truth with the 3, 2 and 1 nearest keyframes: time, confident poses, errors. python benchmarks/diag/kfcheck.py SCENE MODEL (docs/experiments/2026-12-21_one-keyframe-checks.md)"""
# ruff: noqa: E701, E702, I001 - one-off diagnostics, kept as they ran
import math
import sys
import time

import numpy as np

import sceneloc.localization.keyframes as KF
from sceneloc.geometry import pose_error
from sceneloc.localization.localizer import Localizer
from sceneloc.scenes.detect import load_scene

scene = load_scene(sys.argv[1]); loc = Localizer(sys.argv[2], "cpu")
frames = scene.test
K = scene.K
data=[]
for f in frames:
    img = scene.load_color(f); gray, corners = loc._keyframe_corners(img)
    data.append((gray, corners, np.linalg.inv(f.world_from_cam)))
rng=np.random.default_rng(0)
for k in (3,2,1):
    KF.PRIOR_KEYFRAMES = KF.CHECK_KEYFRAMES = k  # exactly k keyframes (CHECK_KEYFRAMES came after the study)
    ts, ok, errs, conf = [], 0, [], 0
    for gray, corners, gt in data:
        # a prior a little off, as constant velocity gives: 1 cm / 0.5 deg
        prior = gt.copy(); prior[:3,3] += rng.normal(0,0.01,3)
        t=time.perf_counter(); r=KF.refine_pose(loc.model.keyframes, gray, K, prior, None, corners=corners, precise=False); ts.append(time.perf_counter()-t)
        if r.ok:
            ok+=1; conf+=KF.confident(r, KF.TRACKING_CONFIDENT_SHARE); dt,dr=pose_error(r.cam_from_world, gt); errs.append((dt,math.degrees(dr)))
    e=np.array(errs)
    print(k, "ms %.1f ok %d confident %d of %d, err median %.1f cm p90 %.1f cm max %.1f cm %.1f deg" % (1000*np.median(ts), ok, conf, len(data), 100*np.median(e[:,0]), 100*np.percentile(e[:,0],90), 100*e[:,0].max(), e[:,1].max()))
