"""Benchmark of ``sceneloc map`` on synthetic scenes: stage times and accuracy after alignment.

    python benchmarks/bench_map.py --frames 100 500 --out /tmp/bench_map

For each frame count it renders one lap of a synthetic 640x480 room (cached in OUT), maps it with
``sceneloc.map_images`` (matcher ``auto``: exhaustive up to 40 images, sequential above), aligns the map to
the ground truth and prints extraction, matching and mapping times with the residuals; all figures go to the
result JSON (benchmarks/README.md). Not a test: timings depend on the machine (the result records its CPU and
core count); ``*_cpu_s`` are CPU seconds of all threads, which stay meaningful when others share the cores.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from sceneloc.scenes.synthetic import synth_scene  # isort: skip - before pycolmap (import order matters for the renderer)
from sceneloc.mapping.build import map_images  # isort: skip

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402


def bench(frames: int, out: Path, width: int, height: int, matcher: str, mapper: str, seed: int) -> dict:
    scene = out / f"scene_{frames}_{width}x{height}_s{seed}"
    t = time.perf_counter()
    if not scene.exists():
        synth_scene(scene, frames=frames, train_seqs=1, test_seqs=0, width=width, height=height, seed=seed)
    render_s = time.perf_counter() - t
    map_dir = out / f"map_{frames}_{matcher}_{mapper}"
    shutil.rmtree(map_dir, ignore_errors=True)  # time every stage from scratch
    r = map_images(scene, map_dir, matcher=matcher, mapper=mapper, align_to=scene)
    a = r.alignment
    return {"frames": frames, "size": f"{width}x{height}", "matcher": matcher, "mapper": mapper,
            "render_s": round(render_s, 1), **{f"{k}_s": round(v, 1) for k, v in r.timings_s.items()},
            "registered": r.registered, "total": r.total, "points": r.num_points,
            "mean_track_length": round(r.mean_track_length, 2),
            "mean_reprojection_error_px": round(r.mean_reprojection_error_px, 3),
            "median_center_error_cm": round(100 * a["center_error_m"]["median"], 3),
            "median_rotation_error_deg": round(a["rotation_error_deg"]["median"], 4),
            "max_center_error_cm": round(100 * a["center_error_m"]["max"], 3)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, nargs="+", default=[100])
    p.add_argument("--out", type=Path, default=Path("/tmp/bench_map"))
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--matcher", default="auto")
    p.add_argument("--mapper", default="incremental")
    p.add_argument("--seed", type=int, default=1)
    common.add_results_argument(p)
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [bench(n, args.out, args.width, args.height, args.matcher, args.mapper, args.seed) for n in args.frames]
    path = common.write_results(common.results_path("bench_map", args.results), {"results": rows})
    keys = ["frames", "matcher", "extract_s", "extract_cpu_s", "match_s", "match_cpu_s", "map_s", "map_cpu_s",
            "total_s", "registered", "total", "median_center_error_cm", "median_rotation_error_deg"]
    print(" | ".join(keys))
    for row in rows:
        print(" | ".join(str(row.get(k, "-")) for k in keys))
    print(f"result: {path}")


if __name__ == "__main__":
    main()
