"""A session's tracked frames against single images on the first 30 test frames: total, network, RANSAC and keyframe medians. python benchmarks/diag/track_prof3.py SCENE MODEL (docs/experiments/2026-12-21_one-keyframe-checks.md)"""
# ruff: noqa: E701, E702, I001 - one-off diagnostics, kept as they ran
import sys
import time

import numpy as np

from sceneloc.localization.localizer import Localizer
from sceneloc.localization.queries import Query
from sceneloc.localization.tracking import Track
from sceneloc.scenes.detect import load_scene

scene = load_scene(sys.argv[1]); loc = Localizer(sys.argv[2], "cpu")
q = Query(scene.name, scene.root, scene.K, (scene.width, scene.height))
imgs=[scene.load_color(f) for f in scene.test[:30]]
for rep in range(2):
  for use_prior in (True, False):
    tr = Track(); rows=[]
    for img in imgs:
        t=time.perf_counter(); r=tr.localize(loc, img, query=q, use_prior=use_prior); tot=1000*(time.perf_counter()-t)
        rows.append((tot, r.time_ms_network, r.time_ms_ransac, r.time_ms_keyframes, r.prior_used))
    a=np.array(rows,float); p=a[:,4]>0 if use_prior else np.ones(len(a),bool)
    print(use_prior, "n", p.sum(), "median total %.1f net %.1f ransac %.1f kf %.1f" % tuple(np.median(a[p,:4],0)))
