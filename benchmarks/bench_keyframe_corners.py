"""Keyframe corners on a photo collection, the network held fixed: one model of ``bench_real.py``, its keyframes
rebuilt from each variant's corners, the held-out photos localized with each.

OUT is a ``bench_real.py --out`` folder (its two maps; the photos it names); MODEL a model trained there (default
OUT/model_finetune_auto.pt). Each variant (``bench_real.corner_variant``: ``orb``, ``sift``,
``sift-triangulated``, each with an optional ``:COUNT`` of corners per view, the queries' too) rebuilds the
keyframes from the same training views (those the model left out stay out) and localizes the raw test photos
through the map's lens, as ``sceneloc localize`` does, with the trust rules applied to the kept evidence. Writes
the result JSON (benchmarks/README.md).

    python benchmarks/bench_keyframe_corners.py runs/lund orb orb:2000 sift:1000 sift sift-triangulated
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from sceneloc.benchmark.metrics import WRONG_R_DEG, frame_errors
from sceneloc.geometry import camera_center
from sceneloc.localization.localizer import Localizer
from sceneloc.mapping.map_folder import load_map, read_json
from sceneloc.network.model_file import read_model_payload

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402
from bench_real import (  # noqa: E402
    RIGHT_T_REL,
    WRONG_T_REL,
    corner_variant,
    reference_in_train_frame,
    trusted_poses,
    with_corners,
)


def left_out(model: Path) -> set[str]:
    """The training views the model kept out of training and keyframes (held out by --minutes auto, or lying)."""
    training = read_model_payload(model)["meta"].get("training") or {}
    return set((training.get("auto") or {}).get("held_out", [])) | {
        e["name"] for e in (training.get("view_check") or {}).get("excluded", [])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path, help="a bench_real.py --out folder")
    ap.add_argument("variants", nargs="+", help="corner variants: orb, sift or sift-triangulated, each with :COUNT")
    ap.add_argument("--model", type=Path, help="default: OUT/model_finetune_auto.pt")
    ap.add_argument("--images", type=Path, help="the photos (default: the folder OUT's full map was made from)")
    common.add_results_argument(ap)
    args = ap.parse_args()
    for v in args.variants:
        try:
            corner_variant(v)
        except argparse.ArgumentTypeError as e:
            ap.error(str(e))
    model = args.model or args.out / "model_finetune_auto.pt"
    full, part = load_map(args.out / "map_all"), load_map(args.out / "map_train")
    images = args.images or Path(read_json(args.out / "map_all" / "map.json")["images_root"])
    ref, _ = reference_in_train_frame(full, part)
    centres = np.array([camera_center(im.cam_from_world) for im in part.images if im.registered])
    spread = float(np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, 1))))
    train = {im.name for im in part.images}
    test = sorted(n for n in ref if n not in train)
    rows = {}
    for variant in args.variants:
        path, secs, points = with_corners(model, args.out / "map_train", variant, left_out(model))
        loc = Localizer(path, device="cpu", lens="auto", trust=False)
        results = [loc.localize(images / n) for n in test]
        t_m, r_deg = frame_errors(trusted_poses(results, True), [ref[n] for n in test])
        t_rel = t_m / spread
        rows[variant] = {"keyframe_points": points, "keyframes_s": round(secs, 1),
                         "trusted": int(np.isfinite(t_rel).sum()), "right": int(np.sum(t_rel <= RIGHT_T_REL)),
                         "wrong_ok": int(np.sum(np.isfinite(t_rel) & ((t_rel > WRONG_T_REL) | (r_deg > WRONG_R_DEG)))),
                         "median_t_rel": float(np.median(t_rel)), "median_r_deg": float(np.median(r_deg)),
                         "query_ms_median": round(float(np.median([x.time_ms for x in results])), 1),
                         "keyframes_ms_median": round(float(np.median([x.time_ms_keyframes for x in results])), 1),
                         "t_rel_per_image": t_rel.round(4).tolist(),
                         "keyframe_inliers_per_image": [x.keyframe_inliers for x in results]}
        print(variant, rows[variant], flush=True)
    path = common.write_results(common.results_path("bench_keyframe_corners", args.results), {
        "out": str(args.out), "model": str(model), "test": test, "camera_spread": spread, "rows": rows})
    print(f"result: {path}")


if __name__ == "__main__":
    main()
