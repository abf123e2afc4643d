"""Benchmark of ``sceneloc localize``: time per 640x480 query (network / RANSAC split) and PnP variants.

    python benchmarks/bench_localize.py [--scene DIR] [--model MODEL] [--frames 12] [--threads 2] [--out JSON]

Without --scene a 640x480 synthetic scene is rendered into a temporary folder. Three parts:
A. PnP variants (solver flags, thresholds, iterations) on ground-truth scene coordinates of the test frames
   (from depth, at the network's stride-8 cells: 4800 per frame) with 50% / 80% outliers and 1 px noise.
B. The same variants on network predictions. Without --model a model is trained with ``sceneloc.train``
   for --fit-iterations steps, a stand-in for a properly trained one: only the comparison between variants
   means something, not the absolute accuracy.
C. The full query (read image, network, RANSAC + refinement) through ``Localizer`` with the default
   architecture at 640x480 input (``--model``, else random weights: the network time does not depend on
   them, and RANSAC on random predictions runs all its iterations, the worst case).
All timings are medians over frames, on however many cores torch is given (``--threads``, default 2). The
figures go to the result JSON (``--out``; benchmarks/README.md).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from sceneloc.benchmark.metrics import accuracy, frame_errors
from sceneloc.geometry import backproject_depth
from sceneloc.localization.localizer import DEFAULT_MIN_INLIER_RATIO, Localizer
from sceneloc.localization.pnp import FLAG_NAMES, solve_pose
from sceneloc.network.model import OUTPUT_STRIDE, SceneCoordNet
from sceneloc.network.model_file import load_model, save_model
from sceneloc.network.predict import predict_coords
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.scenes.synthetic import synth_scene
from sceneloc.training.trainer import train

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402


def gt_cells(scene, frame) -> tuple[np.ndarray, np.ndarray]:
    """(uv, xyz) of the stride-8 output cells of a frame, from its depth (NaN where invalid)."""
    s = OUTPUT_STRIDE
    xyz = backproject_depth(scene.load_depth(frame), scene.K, frame.world_from_cam)[s // 2::s, s // 2::s]
    hh, ww = xyz.shape[:2]
    u, v = np.meshgrid(np.arange(ww) * s + s / 2, np.arange(hh) * s + s / 2)
    return np.stack([u, v], -1).reshape(-1, 2), xyz.reshape(-1, 3)


def corrupt(uv, xyz, outlier_fraction, noise_px, rng):
    xyz = xyz.copy()
    out = rng.random(len(xyz)) < outlier_fraction
    lo, hi = np.nanmin(xyz, 0), np.nanmax(xyz, 0)
    xyz[out] = rng.uniform(lo, hi, (out.sum(), 3))
    return uv + rng.normal(0, noise_px, uv.shape), xyz


def evaluate_pnp(cases, K, gts, **kw) -> dict:
    """Run solve_pose on each (uv, xyz); medians of time and error, and accuracy buckets."""
    t, est = [], []
    for uv, xyz in cases:
        t0 = time.perf_counter()
        r = solve_pose(uv, xyz, K, **kw)
        t.append(1000 * (time.perf_counter() - t0))
        est.append(r.cam_from_world if r.ok else None)
    dt, dr = frame_errors(est, gts)
    return {"ms": round(float(np.median(t)), 2), "localized": float(np.mean([e is not None for e in est])),
            "median_cm": round(float(np.median(dt) * 100), 2), "median_deg": round(float(np.median(dr)), 3),
            "5cm5deg": accuracy(dt, dr, 0.05, 5.0), "10cm10deg": accuracy(dt, dr, 0.10, 10.0)}


VARIANTS = [(f, 10.0, 1000) for f in ("p3p", "ap3p", "sqpnp", "usac_nolo", "usac_fast", "usac_default", "usac_magsac")] + \
    [("p3p", thr, 1000) for thr in (5.0, 20.0)] + [(f, thr, 1000) for f in ("usac_nolo", "usac_fast") for thr in (5.0, 20.0)] + \
    [("p3p", 10.0, it) for it in (100, 10000)]


def compare_variants(cases, K, gts, width: int) -> list[dict]:
    rows = []
    for flag, thr, it in VARIANTS:
        res = evaluate_pnp(cases, K, gts, threshold_px=thr * width / 640, iterations=it, flags=FLAG_NAMES[flag],
                       min_inlier_ratio=DEFAULT_MIN_INLIER_RATIO)  # as the localizer does
        rows.append({"flags": flag, "threshold_px_640": thr, "iterations": it, **res})
        print(f"  {flag:13s} thr {thr:4.0f} it {it:5d}: {res}", flush=True)
    return rows


def fit_small_model(scene, path: Path, iterations: int = 800, seed: int = 0) -> Path:
    """A quickly trained stand-in model (``sceneloc.train`` with an iteration budget, one thread)."""
    return train(scene.root, path, minutes=None, iterations=iterations, supervision="depth", device="cpu",
                 seed=seed, threads=1, progress=False).model_path


def random_default_model(scene, path: Path) -> Path:
    net = SceneCoordNet(center=(0.0, 0.0, 1.0), scale=2.0)
    arch = {"encoder_width": 16, "channels": 256, "head_hidden": 256}
    save_model(path, net.eval(), {"arch": arch, "train_size": [scene.width, scene.height], "K": scene.K.tolist()})
    return path


def time_queries(model_path: Path, frames, repeats: int = 1) -> dict:
    loc = Localizer(model_path, device="cpu")
    loc.localize(frames[0].color_path)  # warm-up (first call allocates)
    rs = [loc.localize(f.color_path) for _ in range(repeats) for f in frames]
    med = lambda v: round(float(np.median(v)), 2)  # noqa: E731
    return {"frames": len(rs), "localized": float(np.mean([r.ok for r in rs])), "time_ms": med([r.time_ms for r in rs]),
            "time_ms_network": med([r.time_ms_network for r in rs]), "time_ms_ransac": med([r.time_ms_ransac for r in rs]),
            "points": rs[0].points, "threshold_px": rs[0].threshold_px}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", help="640x480 7-Scenes-format scene with depth (default: render one)")
    ap.add_argument("--model", help="trained model (default: fit a small one, and random default weights for timing)")
    ap.add_argument("--frames", type=int, default=12, help="test frames per measurement")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fit-iterations", type=int, default=800)
    ap.add_argument("--fit-out", help="where to keep the fitted small model (reuse it with --model)")
    common.add_results_argument(ap, "--out")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_localize_"))
    if args.scene:
        scene = load_scene(args.scene)
    else:
        print("rendering a 640x480 scene ...", flush=True)
        scene = load_scene(synth_scene(tmp / "room", frames=40, train_seqs=2, test_seqs=1, width=640, height=480,
                                       seed=5, progress=False))
    frames = common.evenly_spaced(scene.test, args.frames)
    gts = [f.cam_from_world for f in frames]
    report = {"scene": str(scene.root), "size": [scene.width, scene.height], "threads": args.threads}

    print("A. PnP variants on ground-truth coordinates + outliers (1 px noise):", flush=True)
    rng = np.random.default_rng(0)
    cells = [gt_cells(scene, f) for f in frames]
    for frac in (0.5, 0.8):
        print(f" {int(frac * 100)}% outliers", flush=True)
        cases = [corrupt(uv, xyz, frac, 1.0, rng) for uv, xyz in cells]
        report[f"gt_outliers_{int(frac * 100)}"] = compare_variants(cases, scene.K, gts, scene.width)

    model = Path(args.model) if args.model else None
    if model is None:
        print(f"training a stand-in model ({args.fit_iterations} iterations) ...", flush=True)
        t0 = time.perf_counter()
        model = fit_small_model(scene, Path(args.fit_out) if args.fit_out else tmp / "small.pt",
                                iterations=args.fit_iterations)
        report["small_model_fit_s"] = round(time.perf_counter() - t0, 1)
    m = load_model(model, "cpu")
    for split, fr in (("test", frames), ("train", common.evenly_spaced(scene.train, args.frames))):
        print(f"B. PnP variants on network predictions ({split} frames, model {model.name}):", flush=True)
        cases = [predict_coords(m, scene.load_color(f), scene.K) for f in fr]
        cases = [(uv, xyz) for xyz, uv in cases]
        report[f"network_{split}"] = compare_variants(cases, scene.K, [f.cam_from_world for f in fr], scene.width)

    print("C. full queries through Localizer:", flush=True)
    report["query_model"] = {"model": str(model), **time_queries(model, frames)}
    print(f"  {model.name}: {report['query_model']}", flush=True)
    # the default architecture at 640x480, whatever model part B used (network time does not depend on weights)
    rnd = random_default_model(scene, tmp / "random_default.pt")
    report["query_default_arch_random"] = time_queries(rnd, frames)
    print(f"  default architecture, random weights: {report['query_default_arch_random']}", flush=True)
    path = common.write_results(common.results_path("bench_localize", args.out), report)
    print(f"result: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
