"""Speed of `sceneloc synth`: frames per second at 640x480 on this machine (rendering + writing PNGs).

    python benchmarks/bench_synth.py --frames 60

Reports the median per-frame time of the render call and of a whole frame (render + 3 files written), and
the room build time (textures); writes them to the result JSON (benchmarks/README.md).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sceneloc.geometry import intrinsics_matrix, invert_rigid
from sceneloc.scenes.sevenscenes import write_frame
from sceneloc.scenes.synthetic import make_room, make_trajectory, render

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seed", type=int, default=0)
    common.add_results_argument(ap)
    args = ap.parse_args()
    t0 = time.perf_counter()
    room = make_room(args.seed)
    t_room = time.perf_counter() - t0
    f = 525.0 * args.width / 640
    K = intrinsics_matrix(f, f, args.width / 2, args.height / 2)
    poses = make_trajectory(args.seed + 1, args.frames, room)
    render(room, K, invert_rigid(poses[0]), args.width, args.height)  # first call builds the BVH
    t_render, t_frame = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i, world_from_cam in enumerate(poses):
            a = time.perf_counter()
            rgb, depth = render(room, K, invert_rigid(world_from_cam), args.width, args.height)
            b = time.perf_counter()
            write_frame(Path(tmp), i, rgb, depth, world_from_cam)
            c = time.perf_counter()
            t_render.append(b - a)
            t_frame.append(c - a)
    med_r, med_f = np.median(t_render), np.median(t_frame)
    print(f"room build (textures, mesh): {t_room:.2f} s; faces {len(room.mesh.faces)}, atlas {room.atlas.shape[0] / 1e6:.1f} M texels")
    print(f"{args.width}x{args.height}, {args.frames} frames: render median {1000 * med_r:.0f} ms, "
          f"render+write median {1000 * med_f:.0f} ms -> {1 / med_f:.1f} frames/s (p90 {1000 * np.percentile(t_frame, 90):.0f} ms)")
    path = common.write_results(common.results_path("bench_synth", args.results), {
        "width": args.width, "height": args.height, "frames": args.frames, "seed": args.seed,
        "room_build_s": t_room, "faces": len(room.mesh.faces), "atlas_texels": int(room.atlas.shape[0]),
        "render_ms_median": 1000 * med_r, "frame_ms_median": 1000 * med_f,
        "frame_ms_p90": 1000 * np.percentile(t_frame, 90), "frames_per_s": 1 / med_f})
    print(f"result: {path}")


if __name__ == "__main__":
    main()
