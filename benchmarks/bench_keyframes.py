"""Keyframe refinement (sceneloc/localization/keyframes.py): what it adds to a trained model's queries.

Builds keyframes for MODEL from SCENE's training views (as training does at its end), writes the model with
them to OUT (default: MODEL's name + ``.kf.pt``), then localizes the test frames with ``Localizer`` with and
without the refinement, alternating per frame so that both see the same machine load. Prints both scores and
writes them to the result JSON (benchmarks/README.md).

    python benchmarks/bench_keyframes.py MODEL SCENE [--keyframes 75] [--lift depth|triangulation] [--max-test 300]

``--lift triangulation`` ignores the scene's depth maps and triangulates the corners from the training poses,
as training does for scenes without depth.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from sceneloc.benchmark.metrics import frame_errors
from sceneloc.files import write_payload
from sceneloc.localization.localizer import Localizer
from sceneloc.network.keyframes import MAX_KEYFRAMES
from sceneloc.network.model import fuse_conv_bn
from sceneloc.network.model_file import load_model, read_model_payload
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.training.keyframes import build_keyframes

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402


def with_keyframes(model_path: Path, scene: Path, out: Path, count: int, lift: str = "depth") -> tuple[float, int]:
    """Write MODEL plus keyframes to ``out``; returns (seconds to build them, keyframe points)."""
    model = load_model(model_path)
    t0 = time.perf_counter()
    kf = build_keyframes(scene, fuse_conv_bn(model.net.encoder).eval(), model.K, count, progress=True,
                         use_depth=lift == "depth")
    secs = time.perf_counter() - t0
    if kf is None:
        raise SystemExit(f"{scene}: no training views to build keyframes from")
    if kf.lift != lift:
        raise SystemExit(f"{scene}: no depth maps; use --lift triangulation")
    payload = read_model_payload(model_path)
    payload["keyframes"] = kf.to_payload()
    payload["meta"]["keyframes"] = {"count": len(kf), "points": int(kf.offsets[-1]), "seconds": round(secs, 1),
                                    "lift": kf.lift}
    write_payload(out, payload)
    return secs, int(kf.offsets[-1])


def summary(name: str, s: dict) -> str:
    """One line of a ``common.score_frames`` entry."""
    return (f"{name:10s} 2cm/2deg {100 * s['acc_2cm_2deg']:5.1f}%  5cm/5deg {100 * s['acc_5cm_5deg']:5.1f}%  "
            f"10cm/10deg {100 * s['acc_10cm_10deg']:5.1f}%  median {100 * s['median_t_m']:.3f} cm / "
            f"{s['median_r_deg']:.3f} deg  query median {s['query_ms_median']:.1f} ms (p90 {s['query_ms_p90']:.1f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path)
    ap.add_argument("scene", type=Path)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--keyframes", type=int, default=MAX_KEYFRAMES)
    ap.add_argument("--lift", choices=["depth", "triangulation"], default="depth")
    ap.add_argument("--max-test", type=int, default=300)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", default="auto")
    common.add_results_argument(ap)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    out = a.out or a.model.with_suffix(".kf.pt")
    secs, points = with_keyframes(a.model, a.scene, out, a.keyframes, a.lift)
    print(f"{a.keyframes} keyframes ({a.lift}), {points} points, built in {secs:.1f} s; {out} is {out.stat().st_size / 1e6:.1f} MB "
          f"(without: {a.model.stat().st_size / 1e6:.1f} MB)")
    scene = load_scene(a.scene)
    test = common.evenly_spaced(scene.test, a.max_test)
    locs = {"network": Localizer(out, precision=a.precision, refine="none"),
            "keyframes": Localizer(out, precision=a.precision, refine="keyframes")}
    est = {k: [] for k in locs}
    ms = {k: [] for k in locs}
    modes, kf_ms = [], []
    for i, f in enumerate(test):
        rgb = scene.load_color(f)
        for k in (list(locs) if i % 2 == 0 else list(locs)[::-1]):
            r = locs[k].localize(rgb, K=scene.K)
            est[k].append(r.cam_from_world)
            ms[k].append(r.time_ms)
            if k == "keyframes":
                modes.append(r.keyframe_mode or "none")
                kf_ms.append(r.time_ms_keyframes)
    scores = {k: common.score_frames(est[k], test, ms[k]) for k in locs}
    print(f"{len(test)} test frames, encoder in {locs['network'].precision}")
    for k in locs:
        print(summary(k, scores[k]))
    print(f"keyframe step median {np.median(kf_ms):.1f} ms; poses from keyframes near the network's pose "
          f"{modes.count('prior')}, by retrieval {modes.count('retrieval')}, network only {modes.count('none')}")
    t, r = frame_errors(est["keyframes"], [f.cam_from_world for f in test])
    missed = [i for i in range(len(test)) if not (t[i] < 0.05 and r[i] < 5)]
    print("frames not within 5cm/5deg:", missed)
    path = common.write_results(common.results_path("bench_keyframes", a.results), {
        "model": str(a.model), "scene": str(a.scene), "model_with_keyframes": str(out), "keyframes": a.keyframes,
        "lift": a.lift, "points": points, "build_s": secs, "bytes": out.stat().st_size,
        "bytes_without": a.model.stat().st_size, "test_frames": len(test), "precision": locs["network"].precision,
        "threads": a.threads, "methods": scores, "keyframe_step_ms_median": float(np.median(kf_ms)),
        "keyframe_modes": {m: modes.count(m) for m in ("prior", "retrieval", "none")},
        "frames_not_within_5cm_5deg": missed})
    print(f"result: {path}")


if __name__ == "__main__":
    main()
