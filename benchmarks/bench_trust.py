"""When is a pose ``ok``? Every test frame's evidence and error, for models of scenes with ground truth.

For each MODEL=SCENE pair, localizes the scene's test frames with the model's keyframes and with the network
alone, and keeps per frame what a trust rule can look at (status, reason, network inliers and points, inlier
spread, keyframe mode and inliers) beside the pose error. Counts the confident wrong poses (ok but more than
25 cm or 10 degrees off) and the right ones (within 5 cm / 5 degrees) per model and mode. Writes the result
JSON (benchmarks/README.md) with every frame, for studying rules offline.

    python benchmarks/bench_trust.py runs/room/model.pt=runs/room runs/room2/m.pt=runs/room2 --max-test 300
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from sceneloc.benchmark.metrics import WRONG_R_DEG, WRONG_T_M, frame_errors
from sceneloc.localization.localizer import Localizer
from sceneloc.scenes.sevenscenes import load_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402


def frame_record(r, t_m: float, r_deg: float) -> dict:
    return {"image": r.image, "status": r.status, "reason": r.reason, "t_m": None if math.isinf(t_m) else t_m,
            "r_deg": None if math.isinf(r_deg) else r_deg, "inliers": r.inliers, "points": r.points,
            "refinement": r.refinement, "keyframe_mode": r.keyframe_mode, "keyframe_inliers": r.keyframe_inliers,
            "network_agreement": r.network_agreement}


AGREEMENT = (0, 10, 20, 40, 80)  # network cells under a keyframe pose
SHARE = (0.0, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4)  # inlier share of a network pose


def passes(rec: dict, agreement: int, share: float) -> bool:
    """Whether an ok pose stays ok under the rule: a keyframe pose needs ``agreement`` network cells under it, a
    network pose an inlier share of ``share``."""
    if rec["status"] != "ok":
        return False
    if rec["refinement"] == "keyframes":
        return rec["network_agreement"] >= agreement
    return rec["points"] > 0 and rec["inliers"] / rec["points"] >= share


def is_right(rec: dict) -> bool:
    return rec["t_m"] is not None and rec["t_m"] <= 0.05 and rec["r_deg"] <= 5


def is_wrong(rec: dict) -> bool:
    return rec["t_m"] is not None and (rec["t_m"] > WRONG_T_M or rec["r_deg"] > WRONG_R_DEG)


def rule_table(runs: list[dict]) -> list[dict]:
    """For every rule of the grid: right and confident wrong poses summed over the runs (modes apart)."""
    rows = []
    for refine in sorted({r["refine"] for r in runs}):
        mine = [rec for r in runs if r["refine"] == refine for rec in r["per_frame"]]
        for agreement in AGREEMENT if refine == "keyframes" else (0,):
            for share in SHARE:
                kept = [rec for rec in mine if passes(rec, agreement, share)]
                rows.append({"refine": refine, "agreement": agreement, "share": share, "frames": len(mine),
                             "right": sum(map(is_right, kept)), "wrong_ok": sum(map(is_wrong, kept))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", help="MODEL=SCENE")
    ap.add_argument("--max-test", type=int, default=300)
    common.add_results_argument(ap)
    args = ap.parse_args()
    runs = []
    for pair in args.pairs:
        model, scene_dir = pair.split("=", 1)
        scene = load_scene(scene_dir)
        frames = common.evenly_spaced(scene.test, args.max_test)
        for refine in ("auto", "none"):
            loc = Localizer(model, device="cpu", refine=refine, trust=False)  # the rules are studied below
            results = [loc.localize(f.color_path, K=scene.K, name=f.name) for f in frames]
            # the error of every pose given, ok or not: a rule may then turn any of them down
            t_m, r_deg = frame_errors([r.cam_from_world for r in results], [f.cam_from_world for f in frames])
            recs = [frame_record(r, t, d) for r, t, d in zip(results, t_m, r_deg)]
            ok = np.array([r.ok for r in results])
            right = ok & (t_m <= 0.05) & (r_deg <= 5)
            wrong = ok & ((t_m > WRONG_T_M) | (r_deg > WRONG_R_DEG))
            run = {"model": model, "scene": scene_dir, "refine": loc.refine, "frames": len(frames),
                   "right": int(right.sum()), "wrong_ok": int(wrong.sum()), "ok": int(ok.sum()), "per_frame": recs}
            runs.append(run)
            print(f"{model} {loc.refine:9s} ok {ok.sum()}/{len(frames)} right {right.sum()} wrong ok {wrong.sum()}",
                  flush=True)
    rules = rule_table(runs)
    for r in rules:
        print(f"{r['refine']:9s} agreement >= {r['agreement']:3d}  network share >= {r['share']:.2f}: "
              f"right {r['right']}/{r['frames']}  wrong ok {r['wrong_ok']}")
    path = common.write_results(common.results_path("bench_trust", args.results), {"runs": runs, "rules": rules})
    print(f"result: {path}")


if __name__ == "__main__":
    main()
