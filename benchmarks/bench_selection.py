"""Scene selection over a folder of models: share of test images assigned to the right scene, "no scene" and
wrong, and the time selection adds over localizing with the right model alone.

    python benchmarks/bench_selection.py --rooms 4 --minutes 5                   # 4 rooms + 2 look-alikes
    python benchmarks/bench_selection.py --rooms 1 --iterations 60 --frames 16 --width 160 --height 120 \
        --queries 4                                                                # smoke

The dataset: --rooms synthetic rooms of different layouts (seeds 200, 201, ...) plus the hard case, two copies
of one layout (seed 300) with different textures and lights (--texture-seed 1 and 2). Each gets a model
(`sceneloc train-all`, serial); then --queries test frames per room are localized through
``SceneSelector`` (--top-scenes) and, for the time, through the right room's ``Localizer`` alone.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from sceneloc.benchmark.cluster import train_all
from sceneloc.geometry import pose_error
from sceneloc.localization.localizer import Localizer
from sceneloc.localization.selection import DEFAULT_TOP_K, SceneSelector
from sceneloc.scenes.detect import load_scene
from sceneloc.scenes.synthetic import is_rendered, synth_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402


def dataset(data: Path, n: int, frames: int, width: int, height: int) -> dict[str, dict]:
    specs = {f"room_{i:02d}": {"seed": 200 + i, "texture_seed": None} for i in range(n)}
    specs.update({"twin_a": {"seed": 300, "texture_seed": 1}, "twin_b": {"seed": 300, "texture_seed": 2}})
    for name, s in specs.items():
        params = dict(seed=s["seed"], frames_per_sequence=frames, train_sequences=2, test_sequences=1, width=width,
                      height=height, texture_seed=s["texture_seed"])
        if not is_rendered(data / name, **params):
            synth_scene(data / name, frames=frames, train_seqs=2, test_seqs=1, width=width, height=height,
                        seed=s["seed"], texture_seed=s["texture_seed"], overwrite=True)
    return specs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rooms", type=int, default=4, help="rooms of different layouts (plus the two look-alikes)")
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--queries", type=int, default=30, help="test frames per room")
    ap.add_argument("--top-scenes", type=int, default=DEFAULT_TOP_K)
    ap.add_argument("--data", type=Path, default=Path("runs/bench_selection/data"))
    ap.add_argument("--models", type=Path, default=Path("runs/bench_selection/models"))
    common.add_results_argument(ap)
    args = ap.parse_args()
    specs = dataset(args.data, args.rooms, args.frames, args.width, args.height)
    missing = [n for n in specs if not (args.models / f"{n}.pt").exists()]
    if missing:
        train_all(args.data, args.models, scenes=missing, minutes=args.minutes if args.iterations is None else None,
                  iterations=args.iterations, device="cpu", progress=False)
    selector = SceneSelector(args.models, top_k=args.top_scenes, device="cpu")
    alone = {n: Localizer(args.models / f"{n}.pt", device="cpu") for n in specs}
    rows = []
    for name in specs:
        scene = load_scene(args.data / name)
        for f in common.evenly_spaced(scene.test, args.queries):
            rgb = scene.load_color(f)
            t0 = time.perf_counter()
            r_alone = alone[name].localize(rgb, K=scene.K)
            t_alone = 1000 * (time.perf_counter() - t0)
            s = selector.localize(rgb, name=f.name)
            # the selector got the array without a camera: it used each model's training camera, the scene's here
            err = pose_error(s.result.cam_from_world, f.cam_from_world)[0] if s.scene == name else None
            ranked_first = s.candidates[0]["scene"] if s.candidates else None
            rows.append({"room": name, "frame": f.name, "picked": s.scene, "ranked_first": ranked_first,
                         "t_err_m": err, "ms_selection": s.time_ms_total, "ms_ranking": s.time_ms_ranking,
                         "ms_alone": t_alone, "alone_ok": r_alone.ok})
    def share(sel, key=lambda r: r["picked"] == r["room"]):
        sel = list(sel)
        return round(float(np.mean([key(r) for r in sel])), 4) if sel else None
    twins = [r for r in rows if r["room"].startswith("twin")]
    payload = {
        "rooms": list(specs), "queries_per_room": args.queries, "top_scenes": args.top_scenes,
        "minutes": args.minutes if args.iterations is None else None, "iterations": args.iterations,
        "size": [args.width, args.height], "frames_per_sequence": args.frames,
        "right": share(rows), "no_scene": share(rows, lambda r: r["picked"] is None),
        "wrong": share(rows, lambda r: r["picked"] not in (None, r["room"])),
        "ranked_first_right": share(rows, lambda r: r["ranked_first"] == r["room"]),
        "twins_right": share(twins), "twins_wrong": share(twins, lambda r: r["picked"] not in (None, r["room"])),
        "alone_ok": share(rows, lambda r: r["alone_ok"]),
        "ms_selection_median": round(float(np.median([r["ms_selection"] for r in rows])), 1),
        "ms_ranking_median": round(float(np.median([r["ms_ranking"] for r in rows])), 1),
        "ms_alone_median": round(float(np.median([r["ms_alone"] for r in rows])), 1),
        "rows": rows}
    payload["added_ms_median"] = round(payload["ms_selection_median"] - payload["ms_alone_median"], 1)
    path = common.write_results(common.results_path("bench_selection", args.results), payload)
    print({k: v for k, v in payload.items() if k != "rows"})
    print(f"results -> {path}")


if __name__ == "__main__":
    main()
