"""The test frames whose pose is more than 5 cm / 5 deg off or failed, with their evidence; run from a worktree with PYTHONPATH to compare code versions. python benchmarks/diag/frames_cmp.py SCENE MODEL"""
# ruff: noqa: E701, E702, I001 - one-off diagnostics, kept as they ran
import sys
import numpy as np
import math
from sceneloc.scenes.detect import load_scene
from sceneloc.localization.localizer import Localizer
from sceneloc.geometry import pose_error
import sceneloc; print(sceneloc.__file__)
scene = load_scene(sys.argv[1]); loc = Localizer(sys.argv[2], "cpu")
bad=0
for f in scene.test:
    r = loc.localize(scene.load_color(f), K=scene.K)
    if r.ok:
        dt,dr = pose_error(r.cam_from_world, np.linalg.inv(f.world_from_cam))
        if dt>0.05 or math.degrees(dr)>5 or '236.22' in f.name:
            print(f.name, "ok %.1f cm %.2f deg kf_inl %d agree %d inl %d/%d" % (100*dt, math.degrees(dr), r.keyframe_inliers, r.network_agreement, r.inliers, r.points))
    else:
        print(f.name, "failed", r.reason[:150])
