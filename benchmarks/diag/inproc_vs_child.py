"""Train in this process as sceneloc benchmark does, then time the queries here and in a fresh child, two rounds (a fourth argument skips training). python benchmarks/diag/inproc_vs_child.py SCENE MODEL [notrain] (docs/experiments/2026-12-21_scenes-of-real-size.md)"""
# ruff: noqa: E701, E702, I001 - one-off diagnostics, kept as they ran
import sys
import time

import numpy as np

import sceneloc
from sceneloc.benchmark.methods import queries_in_child, query_sceneloc
from sceneloc.scenes.detect import load_scene

print(sceneloc.__file__)
def main():
    scene = load_scene(sys.argv[1]); model = sys.argv[2]
    t = time.perf_counter(); (sceneloc.train(sys.argv[1], model, progress=False) if len(sys.argv) < 4 else None); print("train s", round(time.perf_counter() - t, 1))
    import resource; print("maxrss GB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6)
    for rnd in (1, 2):
        for where, fn in (("here", query_sceneloc), ("child", queries_in_child)):
            runs = fn(scene, model, "cpu", "auto", "auto", False)
            print(rnd, where, " ".join(f"{r.method} {np.median(r.query_ms):.1f} ms (ok {sum(p is not None for p in r.cam_from_world)})" for r in runs), flush=True)


if __name__ == '__main__':
    main()
