"""Many scenes serially versus on Ray: wall-clock time and accuracy of `sceneloc benchmark` over several synthetic
rooms, one scene after another and with `--cluster local` (each scene a Ray task), and the scaling expected on
N machines from the per-scene times.

    python benchmarks/bench_cluster.py --scenes 4 --minutes 2              # the issue's measurement (about 45 min)
    python benchmarks/bench_cluster.py --scenes 2 --iterations 30 --frames 12 --width 160 --height 120  # smoke

The rooms (seeds 100, 101, ...) are rendered once into --data and reused. Both runs train each scene for the
same budget; on the cluster each task gets --cores-per-scene cores (default: the machine's cores over the
scenes), so a scene trains with fewer threads but several train at once. Expected time on N machines of this
kind: ceil(scenes / (N * tasks per machine)) rounds of the median per-scene wall time of the cluster run.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from sceneloc.benchmark.run import run_benchmark
from sceneloc.runtime import cpu_threads
from sceneloc.scenes.synthetic import is_rendered, synth_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402


def rooms(data: Path, n: int, frames: int, width: int, height: int) -> Path:
    for i in range(n):
        folder = data / f"room_{i:02d}"
        params = dict(seed=100 + i, frames_per_sequence=frames, train_sequences=2, test_sequences=1, width=width,
                      height=height)
        if not is_rendered(folder, **params):
            synth_scene(folder, frames=frames, train_seqs=2, test_seqs=1, width=width, height=height, seed=100 + i,
                        overwrite=True)
    return data


def summary(report: dict, wall_s: float) -> dict:
    return {"wall_s": round(wall_s, 1), "per_scene_s": {k: round(v, 1) for k, v in report["timings_s"].items()
                                                          if k not in ("total", "synthetic_scene")},
            "average": report["average"], "failed_scenes": report["failed_scenes"],
            "cluster": report["config"]["cluster"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--minutes", type=float, default=2.0)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--frames", type=int, default=300, help="frames per sequence (2 train + 1 test)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--methods", default="sceneloc,sift")
    ap.add_argument("--cores-per-scene", type=int, default=None)
    ap.add_argument("--modes", default="serial,cluster", help="which runs, in this order")
    ap.add_argument("--data", type=Path, default=Path("runs/bench_cluster/data"))
    ap.add_argument("--out", type=Path, default=Path("runs/bench_cluster"))
    common.add_results_argument(ap)
    args = ap.parse_args()
    data = rooms(args.data, args.scenes, args.frames, args.width, args.height)
    names = [f"room_{i:02d}" for i in range(args.scenes)]
    kw = dict(scenes=names, methods=tuple(args.methods.split(",")), minutes=args.minutes if args.iterations is None
              else None, iterations=args.iterations, device="cpu", progress=False)
    runs = {}
    for mode in args.modes.split(","):
        t0 = time.perf_counter()
        report = run_benchmark(data, args.out / mode, cluster="local" if mode == "cluster" else None,
                               cores_per_scene=args.cores_per_scene, **kw)
        runs[mode] = summary(report, time.perf_counter() - t0)
        print(f"{mode}: {runs[mode]['wall_s']:.0f} s", flush=True)
    payload: dict = {"scenes": args.scenes, "minutes": kw["minutes"], "iterations": args.iterations,
                     "frames_per_sequence": args.frames, "size": [args.width, args.height], "runs": runs}
    if "serial" in runs and "cluster" in runs:
        payload["speedup_cluster_over_serial"] = round(runs["serial"]["wall_s"] / runs["cluster"]["wall_s"], 3)
    if "cluster" in runs:
        c = runs["cluster"]
        per_scene = np.median(list(c["per_scene_s"].values()))
        slots = max(1, cpu_threads() // c["cluster"]["cores_per_scene"])  # tasks side by side on one such machine
        payload["expected_wall_s_on_n_machines"] = {
            str(n): round(math.ceil(args.scenes / (n * slots)) * float(per_scene), 1) for n in (1, 2, 4, 8)}
        payload["scaling_model"] = ("ceil(scenes / (machines * tasks per machine)) rounds of the median per-scene "
                                    "wall time of the cluster run; driver-side scoring and writing not included")
    path = common.write_results(common.results_path("bench_cluster", args.results), payload)
    print(f"results -> {path}")


if __name__ == "__main__":
    main()
