"""Keyframe refinement (sceneloc/keyframes.py): what it adds to a trained model's queries.

Builds keyframes for MODEL from SCENE's training views (as training does at its end), writes the model with
them to OUT (default: MODEL's name + ``.kf.pt``), then localizes the test frames with ``Localizer`` with and
without the refinement, alternating per frame so that both see the same machine load.

    python benchmarks/bench_keyframes.py MODEL SCENE [--keyframes 75] [--lift depth|triangulation] [--max-test 300]

``--lift triangulation`` ignores the scene's depth maps and triangulates the corners from the training poses,
as training does for scenes without depth.
"""
from __future__ import annotations

import argparse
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


def summary(name: str, est: list, gt: list, ms: list[float]) -> str:
    t, r = frame_errors(est, gt)
    acc = lambda c: 100 * np.mean((t < c / 100) & (r < c))  # noqa: E731
    return (f"{name:10s} 2cm/2deg {acc(2):5.1f}%  5cm/5deg {acc(5):5.1f}%  10cm/10deg {acc(10):5.1f}%  "
            f"median {100 * np.median(t):.3f} cm / {np.median(r):.3f} deg  query median {np.median(ms):.1f} ms "
            f"(p90 {np.percentile(ms, 90):.1f})")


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
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    out = a.out or a.model.with_suffix(".kf.pt")
    secs, points = with_keyframes(a.model, a.scene, out, a.keyframes, a.lift)
    print(f"{a.keyframes} keyframes ({a.lift}), {points} points, built in {secs:.1f} s; {out} is {out.stat().st_size / 1e6:.1f} MB "
          f"(without: {a.model.stat().st_size / 1e6:.1f} MB)")
    scene = load_scene(a.scene)
    test = scene.test[:: max(1, len(scene.test) // a.max_test)][: a.max_test]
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
    gt = [f.cam_from_world for f in test]
    print(f"{len(test)} test frames, encoder in {locs['network'].precision}")
    for k in locs:
        print(summary(k, est[k], gt, ms[k]))
    print(f"keyframe step median {np.median(kf_ms):.1f} ms; poses from keyframes near the network's pose "
          f"{modes.count('prior')}, by retrieval {modes.count('retrieval')}, network only {modes.count('none')}")
    t, r = frame_errors(est["keyframes"], gt)
    print("frames not within 5cm/5deg:", [i for i in range(len(test)) if not (t[i] < 0.05 and r[i] < 5)])


if __name__ == "__main__":
    main()
