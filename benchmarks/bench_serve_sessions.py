"""Sessions through the service: a scene's test sequences sent to ``sceneloc serve`` in order, with and without a
session, interleaved frame by frame (as bench_sessions.py does in-process).

    python benchmarks/bench_serve_sessions.py --scene ../shared/data/tum_fr1_rpy --model MODEL

Every frame goes as PNG bytes with the scene's intrinsics (``scene_size``: as ``sceneloc localize --server`` sends
a scene's frames), once in a session per sequence and once alone. Reported per mode: 5cm/5deg recall against
ground truth, failures, ok but more than 10 cm / 5 deg off, client-side latency median and p90, and for the session
how many answers came from the prior and how many fell back. Result JSON per benchmarks/README.md.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from sceneloc.client import Client
from sceneloc.geometry import make_rigid, matrix_from_quat_wxyz, pose_error
from sceneloc.scenes.detect import load_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, however the script is started
import common  # noqa: E402
from bench_serve import start_server  # noqa: E402


def _ms(v) -> dict:
    v = np.asarray(v, float)
    return {"median": round(float(np.median(v)), 2), "p90": round(float(np.percentile(v, 90)), 2), "n": int(v.size)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", type=Path, required=True, help="scene folder with a test split (any layout sceneloc reads)")
    p.add_argument("--model", type=Path, required=True, help="model trained on the scene")
    common.add_results_argument(p)
    args = p.parse_args(argv)
    scene = load_scene(args.scene)
    sequences = _blocks(scene.test)
    K = scene.K
    intr = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    with tempfile.TemporaryDirectory() as tmp:
        proc, url = start_server(args.model, 0, Path(tmp) / "server.log", [])
        try:
            runs = {"session": [], "alone": []}
            with Client(url) as client:
                for k, frames in enumerate(sequences):
                    for f in frames:
                        rgb = scene.load_color(f)
                        png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
                        for mode in ("session", "alone"):
                            t = time.perf_counter()
                            d = client.localize(png, session=f"cam-{k}" if mode == "session" else None,
                                                intrinsics=intr, scene_size=(scene.width, scene.height),
                                                media_type="image/png", name=f.name)
                            ms = 1000 * (time.perf_counter() - t)
                            r = d["results"][0] if "results" in d else d
                            cfw = r.get("cam_from_world")
                            est = None if r["status"] != "ok" or not cfw else make_rigid(
                                matrix_from_quat_wxyz(np.array(cfw["quat_wxyz"])), np.array(cfw["t"]))
                            err = (np.inf, np.inf) if est is None else pose_error(est, f.cam_from_world)
                            runs[mode].append({"ms": ms, "t": err[0], "r": np.degrees(err[1]),
                                               "prior_used": bool(r.get("prior_used")),
                                               "fallback": bool(r.get("fallback"))})
                    client.close_session(f"cam-{k}")
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    out = {}
    for mode, rows in runs.items():
        t, r = np.array([x["t"] for x in rows]), np.array([x["r"] for x in rows])
        ok = np.isfinite(t)
        out[mode] = {"frames": len(rows), "failures": int((~ok).sum()),
                     "acc_5cm_5deg": float(np.mean((t <= 0.05) & (r <= 5.0))),
                     "ok_but_off_10cm_5deg": int(np.sum(ok & ((t > 0.10) | (r > 5.0)))),
                     "latency_ms": _ms([x["ms"] for x in rows]),
                     "prior_used": int(sum(x["prior_used"] for x in rows)),
                     "fallback": int(sum(x["fallback"] for x in rows))}
        print(f"{mode}: 5cm/5deg {out[mode]['acc_5cm_5deg']:.3f}, {out[mode]['failures']} failures, "
              f"{out[mode]['ok_but_off_10cm_5deg']} ok but off, latency {out[mode]['latency_ms']['median']} ms median "
              f"(p90 {out[mode]['latency_ms']['p90']}), {out[mode]['prior_used']} from the prior, "
              f"{out[mode]['fallback']} fallbacks", flush=True)
    path = common.write_results(common.results_path("bench_serve_sessions", args.results),
                                {"scene": str(args.scene), "model": str(args.model), "sequences": len(sequences),
                                 "modes": out})
    print(f"-> {path}")
    return 0


def _blocks(frames) -> list[list]:
    """Consecutive frames of one camera: split where the sequence name changes or the frame rate breaks (TUM's
    test blocks of one recording are apart in time)."""
    blocks: list[list] = []
    for f in frames:
        prev = blocks[-1][-1] if blocks else None
        new = prev is None or prev.name.split("/")[0] != f.name.split("/")[0] or (
            f.timestamp is not None and prev.timestamp is not None and f.timestamp - prev.timestamp > 1.0)
        if new:
            blocks.append([])
        blocks[-1].append(f)
    return blocks


if __name__ == "__main__":
    sys.exit(main())
