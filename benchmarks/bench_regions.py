"""One model for a large scene against a model per region (ACE's ensembles), on the same test frames.

The scene's training cameras are split into regions by k-means on their centres (``--views-per-region`` views
a region on average); each region becomes a 7-Scenes-format scene of links to its frames (same world frame) and
trains its own model with ``sceneloc train``'s defaults, each in its own process (time and peak RSS). The test
frames of the whole scene are then localized with scene selection over the region models
(:class:`sceneloc.localization.selection.SceneSelector`: ranked by the keyframes' descriptors, the verified pose
with the most agreeing network cells wins), and with the one model (``--model``, e.g. bench_scale's) where given.

    python benchmarks/bench_regions.py runs/scale/scenes/wide_1800 --out runs/regions/wide_1800 \
        --model runs/scale/wide_1800/sceneloc/models/wide_1800.pt
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from sceneloc.localization.selection import SceneSelector
from sceneloc.scenes.sevenscenes import load_scene, write_matrix

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import bench_scale  # noqa: E402
import common  # noqa: E402


def split_regions(scene_root: Path, out: Path, views_per_region: int, seed: int = 0) -> list[Path]:
    """Region scenes of links to ``scene_root``'s training frames, k-means on the camera centres."""
    scene = load_scene(scene_root)
    centres = np.array([f.world_from_cam[:3, 3] for f in scene.train], np.float32)
    k = max(1, math.ceil(len(centres) / views_per_region))
    cv2.setRNGSeed(seed)
    _, labels, _ = cv2.kmeans(centres, k, None, (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4), 5,
                              cv2.KMEANS_PP_CENTERS)
    labels = labels.ravel()
    folders = []
    for r in range(k):
        folder = out / f"region-{r:02d}"
        seq = folder / "seq-01"
        seq.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(f for f, lab in zip(scene.train, labels) if lab == r):
            stem = seq / f"frame-{i:06d}"
            for src, suffix in ((f.color_path, ".color.png"), (f.depth_path, ".depth.png")):
                dst = Path(f"{stem}{suffix}")
                if src is not None and not dst.exists():
                    os.symlink(Path(src).resolve(), dst)
            write_matrix(Path(f"{stem}.pose.txt"), f.world_from_cam)
        (folder / "TrainSplit.txt").write_text("sequence1\n")
        write_matrix(folder / "intrinsics.txt", scene.K)
        folders.append(folder)
    return folders


def evaluate(localize, frames) -> dict:
    est, ms = [], []
    for f in frames:
        t0 = time.perf_counter()
        r = localize(str(f.color_path))
        ms.append(1000 * (time.perf_counter() - t0))
        est.append(r.cam_from_world if r.ok else None)
    return common.score_frames(est, frames, ms)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scene", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--views-per-region", type=int, default=600)
    p.add_argument("--model", type=Path, default=None, help="the one model of the whole scene, to compare")
    p.add_argument("--top-k", type=int, default=3)
    common.add_results_argument(p)
    args = p.parse_args(argv)
    regions = split_regions(args.scene, args.out / "regions", args.views_per_region)
    models = args.out / "models"
    models.mkdir(parents=True, exist_ok=True)
    builds = []
    for folder in regions:
        model = models / f"{folder.name}.pt"
        if not model.exists():
            cmd = [sys.executable, "-m", "sceneloc", "train", str(folder), str(model)]
            rc, seconds, peak = bench_scale.run_measured(cmd, args.out / f"{folder.name}_train.log")
            if rc != 0:
                raise SystemExit(f"bench_regions: training {folder} failed (exit {rc})")
            builds.append({"region": folder.name, "views": len(load_scene(folder).train), "seconds": round(seconds, 1),
                           "peak_rss_gb": round(peak, 3)})
            print(f"bench_regions: {folder.name}: {builds[-1]}", flush=True)
    test = load_scene(args.scene).test
    result = {"scene": str(args.scene), "regions": len(regions), "views_per_region": args.views_per_region,
              "builds": builds, "build_s": round(sum(b["seconds"] for b in builds), 1),
              "peak_rss_gb": max((b["peak_rss_gb"] for b in builds), default=None)}
    selector = SceneSelector(models, top_k=args.top_k, device="cpu")
    result["regions_metrics"] = evaluate(lambda path: selector.localize(path).result, test)
    if args.model:
        result["one_model_metrics"] = common.evaluate(args.model, load_scene(args.scene), test)
    path = common.write_results(common.results_path("bench_regions", args.results), result)
    print(json.dumps({k: v for k, v in result.items() if k != "builds"}, indent=1))
    print(f"bench_regions: wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
