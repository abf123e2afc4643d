"""The network alone's accuracy and RANSAC+refinement time with pycolmap's Cauchy step, capped at 5 iterations, and without. python benchmarks/diag/cauchy_acc.py SCENE MODEL [STEP] (docs/experiments/2026-12-21_one-keyframe-checks.md)"""
# ruff: noqa: E701, E702, I001 - one-off diagnostics, kept as they ran
import math
import sys
import time

import numpy as np

import sceneloc.localization.localizer as L
import sceneloc.localization.pnp as P
from sceneloc.geometry import pose_error
from sceneloc.scenes.detect import load_scene

scene = load_scene(sys.argv[1]); step=int(sys.argv[3]) if len(sys.argv)>3 else 1
frames=scene.test[::step]
imgs=[scene.load_color(f) for f in frames]
orig=P._robust_refine
for name in ("cauchy", "cauchy5", "none"):
    def rr(c,u,x,i,K,s, _it=None):
        if name=="none": return None
        return orig(c,u,x,i,K,s)
    if name=="cauchy5":
        import pycolmap
        def rr(cfw, uv, xyz, inliers, K, scale_px):
            cam = pycolmap.Camera(model="PINHOLE", width=max(1, int(round(2 * K[0, 2]))), height=max(1, int(round(2 * K[1, 2]))), params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
            opts = pycolmap.AbsolutePoseRefinementOptions(); opts.loss_function_scale = float(scale_px); opts.max_num_iterations=5
            start = pycolmap.Rigid3d(pycolmap.Rotation3d(cfw[:3, :3]), cfw[:3, 3])
            out = pycolmap.refine_absolute_pose(start, np.ascontiguousarray(uv), np.ascontiguousarray(xyz), np.ascontiguousarray(inliers), cam, opts)
            if not out: return None
            M=np.eye(4); M[:3]=out["cam_from_world"].matrix(); return M
    P._robust_refine = rr
    loc = L.Localizer(sys.argv[2], "cpu", refine="none", trust=False)
    e=[]; ts=[]
    for f,img in zip(frames,imgs):
        t=time.perf_counter(); r=loc.localize(img, K=scene.K); ts.append(r.time_ms_ransac)
        if r.ok:
            dt,dr=pose_error(r.cam_from_world, np.linalg.inv(f.world_from_cam)); e.append((dt,math.degrees(dr)))
        else: e.append((np.inf,np.inf))
    e=np.array(e)
    print(name, "median %.2f cm %.2f deg, 5cm5deg %.1f%%, 2cm %.1f%%, ransac ms %.1f" % (100*np.median(e[:,0]), np.median(e[:,1]), 100*np.mean((e[:,0]<=.05)&(e[:,1]<=5)), 100*np.mean((e[:,0]<=.02)&(e[:,1]<=2)), np.median(ts)))
