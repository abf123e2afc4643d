"""Sessions (motion priors) against independent queries: test sequences played in order, both ways.

    python benchmarks/bench_sessions.py --scene SCENE --model MODEL [--strides 1 3] [--max-frames N] [--threads 2]

Each test sequence of the scene is played in frame order (every ``stride``-th frame: a client that sends fewer
frames a second sees larger motion between them), and every frame is localized twice, interleaved so that both
see the same machine load: once with a :class:`sceneloc.localization.tracking.Track` (the prior from the poses
before it: what ``sceneloc localize --sequence`` and the service's sessions do) and once without. Reported per
stride and mode: recall within 2cm/2deg, 5cm/5deg, 10cm/10deg, failures, median and p90 query time, and for the
tracked run how many frames used the prior and how many fell back, with the query time of each kind.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from sceneloc.geometry import pose_error
from sceneloc.localization.localizer import Localizer
from sceneloc.localization.tracking import Track
from sceneloc.scenes.detect import load_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402


def _ms(values) -> dict:
    v = np.asarray(list(values), float)
    if v.size == 0:
        return {"median": None, "p90": None, "n": 0}
    return {"median": round(float(np.median(v)), 2), "p90": round(float(np.percentile(v, 90)), 2), "n": int(v.size)}


def _off(est, gt) -> bool:
    dt, dr = pose_error(est, gt)
    return dt > 0.10 or np.degrees(dr) > 5.0


def stretches(frames) -> dict[str, list]:
    """Test frames by sequence, and a sequence's frames by stretch where its timestamps jump (a TUM sequence's
    test blocks): a client's session sees one stretch of video, not a jump across the training frames between."""
    by_seq: dict[str, list] = {}
    for f in frames:
        by_seq.setdefault(f.name.split("/")[0], []).append(f)
    out = {}
    for seq, fs in by_seq.items():
        ts = np.array([getattr(f, "timestamp", None) or np.nan for f in fs], float)
        if len(fs) < 3 or not np.all(np.isfinite(ts)):
            out[seq] = fs
            continue
        gaps = np.diff(ts)
        cuts = np.nonzero(gaps > 5 * np.median(gaps))[0] + 1
        for k, part in enumerate(np.split(np.arange(len(fs)), cuts)):
            out[f"{seq}#{k + 1}" if len(cuts) else seq] = [fs[i] for i in part]
    return out


def play(loc: Localizer, scene, stride: int, max_frames: int | None) -> dict:
    """Both modes over every test sequence at one stride; metrics per mode."""
    by_seq = stretches(scene.test)
    out = {"tracked": {"frames": [], "results": []}, "independent": {"frames": [], "results": []}}
    for seq, frames in sorted(by_seq.items()):
        frames = frames[::stride][:max_frames]
        track, plain = Track(), Track()
        for i, f in enumerate(frames):
            # alternate which goes first, so that neither always finds the caches warm
            order = [("tracked", track, True), ("independent", plain, False)]
            for mode, tr, use_prior in (order if i % 2 == 0 else order[::-1]):
                # the frame as the scene loads it (a TUM frame undistorted through its lens), with the scene's K
                res = tr.localize(loc, scene.load_color(f), K=scene.K, name=f.name, use_prior=use_prior)
                out[mode]["frames"].append(f)
                out[mode]["results"].append(res)
        print(f"  stride {stride} {seq}: {len(frames)} frames", file=sys.stderr, flush=True)
    summary = {}
    for mode, d in out.items():
        rs, fs = d["results"], d["frames"]
        m = common.score_frames([r.cam_from_world if r.ok else None for r in rs], fs, [r.time_ms for r in rs])
        far = [r.ok and _off(r.cam_from_world, f.cam_from_world) for r, f in zip(rs, fs)]
        entry = {"frames": len(rs), "failures": sum(not r.ok for r in rs), "ok_but_off_10cm_5deg": int(sum(far)),
                 "acc_2cm_2deg": m["acc_2cm_2deg"], "acc_5cm_5deg": m["acc_5cm_5deg"],
                 "acc_10cm_10deg": m["acc_10cm_10deg"], "median_t_m": m["median_t_m"], "median_r_deg": m["median_r_deg"],
                 "query_ms": _ms(r.time_ms for r in rs), "network_ms": _ms(r.time_ms_network for r in rs)}
        if mode == "tracked":
            entry.update({"prior_used": sum(r.prior_used for r in rs), "fallback": sum(r.fallback for r in rs),
                          "query_ms_prior_used": _ms(r.time_ms for r in rs if r.prior_used),
                          "query_ms_fallback": _ms(r.time_ms for r in rs if r.fallback),
                          "query_ms_no_prior": _ms(r.time_ms for r in rs if not r.prior_used and not r.fallback)})
        summary[mode] = entry
    t, i = summary["tracked"], summary["independent"]
    if t["query_ms"]["median"] and i["query_ms"]["median"]:
        summary["query_ms_median_ratio_tracked_to_independent"] = round(t["query_ms"]["median"] / i["query_ms"]["median"], 3)
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", type=Path, required=True, help="scene folder with a test split (any layout sceneloc reads)")
    p.add_argument("--model", type=Path, required=True, help="model trained on the scene")
    p.add_argument("--strides", type=int, nargs="+", default=[1, 3], help="play every n-th frame of each sequence")
    p.add_argument("--max-frames", type=int, default=None, help="at most this many frames a sequence (per stride)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--device", default="cpu")
    common.add_results_argument(p)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    scene = load_scene(args.scene)
    loc = Localizer(args.model, device=args.device)
    runs = {}
    for stride in args.strides:
        runs[str(stride)] = play(loc, scene, stride, args.max_frames)
        t, i = runs[str(stride)]["tracked"], runs[str(stride)]["independent"]
        print(f"stride {stride}: tracked 5cm/5deg {t['acc_5cm_5deg']:.3f}, {t['failures']} failures, "
              f"{t['ok_but_off_10cm_5deg']} ok but off, "
              f"{t['query_ms']['median']} ms median ({t['prior_used']} from the prior, {t['fallback']} fallbacks); "
              f"independent {i['acc_5cm_5deg']:.3f}, {i['failures']} failures, {i['ok_but_off_10cm_5deg']} ok but "
              f"off, {i['query_ms']['median']} ms",
              file=sys.stderr)
    path = common.write_results(common.results_path("bench_sessions", args.results), {
        "scene": str(args.scene), "model": str(args.model), "model_bytes": args.model.stat().st_size,
        "precision": loc.precision, "refine": loc.refine, "strides": runs}, device=args.device)
    print(f"-> {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
