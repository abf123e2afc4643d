"""Query time of several models in one fresh process, interleaved frame by frame. python benchmarks/diag/query_time.py SCENE MODEL1,MODEL2 [REFINE] (docs/experiments/2026-12-21_scenes-of-real-size.md)"""
# ruff: noqa: E701, E702, I001 - one-off diagnostics, kept as they ran
import sys
import time
import numpy as np
from sceneloc.scenes.detect import load_scene
from sceneloc.localization.localizer import Localizer
from sceneloc.localization.queries import Query
scene = load_scene(sys.argv[1]); models = sys.argv[2].split(","); refine = sys.argv[3] if len(sys.argv) > 3 else "auto"
locs = [Localizer(m, "cpu", refine=refine) for m in models]
q = Query(scene.name, scene.root, scene.K, (scene.width, scene.height))
frames = scene.test[::3][:100]
imgs = [scene.load_color(f) for f in frames]
for loc in locs: loc.localize(imgs[0], query=q)  # warm
rows = {m: [] for m in models}
for img in imgs:
    for m, loc in zip(models, locs):
        t = time.perf_counter(); r = loc.localize(img, query=q); dt = 1000 * (time.perf_counter() - t)
        rows[m].append((dt, r.time_ms_network, r.time_ms_ransac, r.time_ms_keyframes, r.keyframe_mode == "retrieval", r.ok))
for m in models:
    a = np.array(rows[m], float)
    print(m.split("/")[-1], "total %.1f net %.1f ransac %.1f kf %.1f retrieval %d ok %d" % (
        np.median(a[:, 0]), np.median(a[:, 1]), np.median(a[:, 2]), np.median(a[:, 3]), a[:, 4].sum(), a[:, 5].sum()))
