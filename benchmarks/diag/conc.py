"""The keyframe check near a prior and the network, one after the other and at once on two threads. python benchmarks/diag/conc.py SCENE MODEL (docs/experiments/2026-12-21_one-keyframe-checks.md)"""
# ruff: noqa: E701, E702, I001 - one-off diagnostics, kept as they ran
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from sceneloc.localization.keyframes import refine_pose
from sceneloc.localization.localizer import Localizer
from sceneloc.network.predict import predict_query
from sceneloc.scenes.detect import load_scene

scene = load_scene(sys.argv[1]); loc = Localizer(sys.argv[2], "cpu")
frames = scene.test[:40]
imgs = [scene.load_color(f) for f in frames]
priors = [np.linalg.inv(f.world_from_cam) for f in frames]
K = scene.K
ex = ThreadPoolExecutor(1)
def kf(img, prior):
    gray, corners = loc._keyframe_corners(img)
    return refine_pose(loc.model.keyframes, gray, K, prior, None, corners=corners, precise=False)
def net(img):
    return predict_query(loc.model, img, K, int8=True, descriptor=True)
for img,p in zip(imgs[:3],priors[:3]): kf(img,p); net(img)
for threads in (2,):
    torch.set_num_threads(threads)
    for rep in range(2):
        seq, con, tk, tn = [], [], [], []
        for img, p in zip(imgs, priors):
            t=time.perf_counter(); kf(img,p); t1=time.perf_counter(); net(img); t2=time.perf_counter()
            seq.append(t2-t); tk.append(t1-t); tn.append(t2-t1)
            t=time.perf_counter(); fut=ex.submit(kf,img,p); net(img); fut.result(); con.append(time.perf_counter()-t)
        print(threads, "seq %.1f (kf %.1f net %.1f) concurrent %.1f" % tuple(1000*np.median(x) for x in (seq,tk,tn,con)))
