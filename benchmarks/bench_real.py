"""sceneloc on real photos without ground truth: held-out images of a photo set, scored against SfM.

1. Structure from motion of all images (pycolmap, global mapper): the reference poses ("pseudo ground truth").
2. A second map of the training images only (every image but each ``--test-every``-th): what sceneloc and
   the SIFT baseline are built from. The test images never enter it.
3. The reference poses of the test images are moved into the training map's frame by the sim3 that maps
   the shared training cameras' centres (pycolmap.estimate_sim3d).
4. Each encoder trains for ``--minutes`` on the training map (SfM points as targets, tracks for the
   multi-view loss); sceneloc (with its keyframes, triangulated from the training poses, and with the network
   alone) and the SIFT baseline localize the test images (undistorted, reference K). These rows are biased: the
   reference K is the full map's calibration, not the training map's that both methods were built with (on Lund
   f = 744.1 px at 1028 px width against 706.7 at 1036), and every method, SIFT included, comes out 2-3% of the
   camera spread off. Read the raw rows (5), which go through the training map's own lens.
5. The raw test photos, as a user has them (``--raw``): sceneloc through the training map's lens (the model
   file's camera, ``--camera auto``) and as pinhole photos (``--camera none``: EXIF focal, else the training
   camera), and the SIFT baseline on the photos undistorted through the same map camera.
6. With ``--corners orb sift-triangulated sift:1000 ...``: each model's keyframes rebuilt by the same network
   from each variant's corners (the training views training used, written beside the model as
   ``MODEL.<variant>.pt``), and the test images localized with them as in 4 and 5: the corners' effect with the
   network held fixed. ``sift`` is what a map folder of SfM gets (SIFT corners, the map's points where a corner
   sits on an SfM observation, triangulated elsewhere), ``sift-triangulated`` triangulates every corner, ``orb``
   is what it got before (8 scales); ``:COUNT`` sets the corners per view (and the queries').

SfM has no metric scale, so translation errors are given relative to the spread of the training cameras
(the RMS distance of their centres to their mean); rotation errors are in degrees. Writes the result JSON
(benchmarks/README.md) and OUT/bench_real.md; the maps and models stay in OUT.

    python benchmarks/bench_real.py ../shared/data/lund --minutes 5 --encoder finetune scratch --out runs/bench_lund
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap

from sceneloc.benchmark.metrics import WRONG_R_DEG, frame_errors
from sceneloc.benchmark.sift import SiftBaseline
from sceneloc.files import write_payload
from sceneloc.geometry import camera_center
from sceneloc.localization.lens import MapCamera, camera_for_size
from sceneloc.localization.localizer import Localizer
from sceneloc.mapping.build import map_images
from sceneloc.mapping.map_folder import load_map, map_lenses
from sceneloc.network.keyframes import MAX_KEYFRAMES
from sceneloc.network.model import fuse_conv_bn
from sceneloc.network.model_file import load_model, read_model_payload
from sceneloc.scenes.sevenscenes import read_color
from sceneloc.training.config import minutes_value
from sceneloc.training.keyframes import build_keyframes
from sceneloc.training.trainer import train

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
WRONG_T_REL = 0.05  # of the camera spread: Lund's three wrong poses of 2026-12-18 were 11-18% off
RIGHT_T_REL = 0.01  # of the camera spread: a pose this close counts as right


def _num(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 5)


def reference_in_train_frame(full, part) -> tuple[dict[str, np.ndarray], float]:
    """Every registered image of map ``full`` as cam_from_world in the frame of map ``part`` (sim3 on shared
    cameras), and the RMS distance of the shared camera centres after the alignment."""
    reg_full = {im.name: im for im in full.images if im.registered}
    reg_part = {im.name: im for im in part.images if im.registered}
    shared = sorted(set(reg_full) & set(reg_part))
    if len(shared) < 3:
        raise SystemExit(f"only {len(shared)} images are registered in both maps; cannot align them")
    src = np.array([camera_center(reg_full[n].cam_from_world) for n in shared])
    tgt = np.array([camera_center(reg_part[n].cam_from_world) for n in shared])
    part_from_full = pycolmap.estimate_sim3d(src, tgt)
    s, R, t = part_from_full.scale, part_from_full.rotation.matrix(), part_from_full.translation
    out = {}
    for name, im in reg_full.items():
        c = s * R @ camera_center(im.cam_from_world) + t
        rot = im.cam_from_world[:3, :3] @ R.T  # cam_from_part = cam_from_full . full_from_part (rotation part)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rot, -rot @ c
        out[name] = T
    resid = np.linalg.norm((s * (R @ src.T).T + t) - tgt, axis=1)
    return out, float(np.sqrt(np.mean(resid ** 2)))


def localize_twice(model: Path, inputs: list, **options) -> tuple[list, list, str]:
    """(results without the trust rules, results with them, the refinement used) of ``inputs`` (path or
    (path, K) each): every pose's evidence and error is kept for studying the rules, and the verdict is the
    localizer's own (some rules, such as the keyframes' check of a ``--refine none`` pose, need the localizer)."""
    def run(trust):
        loc = Localizer(model, device="cpu", trust=trust, **options)
        return [loc.localize(x) if not isinstance(x, tuple) else loc.localize(x[0], K=x[1]) for x in inputs], loc

    results, _ = run(False)
    trusted, loc = run(True)
    return results, trusted, loc.refine


def corner_variant(text: str) -> tuple[str, int | None, bool]:
    """``"sift"``, ``"orb:2000"``, ``"sift-triangulated:4000"`` -> (corner kind, corners per view or None for the
    kind's default, whether SIFT corners on SfM observations take the map's points)."""
    kind, _, count = text.partition(":")
    if kind not in ("orb", "sift", "sift-triangulated") or (count and not count.isdigit()):
        raise argparse.ArgumentTypeError(f"{text}: not orb, sift or sift-triangulated, with an optional :COUNT")
    return kind.split("-")[0], int(count) if count else None, kind != "sift-triangulated"


def with_corners(model: Path, map_dir: Path, variant: str, exclude: set[str]) -> tuple[Path, float, int]:
    """``model`` with its keyframes rebuilt by its own network from the corners ``variant`` names
    (:func:`corner_variant`), written to ``MODEL.<variant>.pt``: (that path, seconds to build them, keyframe
    points)."""
    kind, count, use_map_points = corner_variant(variant)
    loaded = load_model(model)
    t0 = time.perf_counter()
    kf = build_keyframes(map_dir, fuse_conv_bn(loaded.net.encoder).eval(), loaded.K, MAX_KEYFRAMES, progress=False,
                         use_depth=False, exclude=exclude, corner_kind=kind, corners_per_view=count,
                         use_map_points=use_map_points)
    secs = time.perf_counter() - t0
    payload = read_model_payload(model)
    payload["keyframes"] = kf.to_payload()
    payload["meta"]["keyframes"] = {"count": len(kf), "points": int(kf.offsets[-1]), "seconds": round(secs, 1),
                                    "lift": kf.lift, "corner_kind": kf.corner_kind}
    out = model.with_suffix(f".{variant.replace(':', '_')}.pt")
    write_payload(out, payload)
    return out, secs, int(kf.offsets[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", help="folder of photos of one place")
    ap.add_argument("--test-every", type=int, default=5, help="every k-th image (sorted by name) is held out")
    ap.add_argument("--minutes", type=minutes_value, nargs="+", default=["auto"],
                    help="training budgets (a model each): minutes, or auto (sceneloc train's default)")
    ap.add_argument("--encoder", nargs="+", default=["finetune", "scratch"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="runs/bench_real")
    ap.add_argument("--raw", action="store_true", help="also localize the raw test photos (step 5)")
    ap.add_argument("--corners", nargs="*", default=[], type=str, metavar="VARIANT",
                    help="also localize with each model's keyframes rebuilt from these corners (step 6): orb, sift "
                         "or sift-triangulated, each with an optional :COUNT")
    common.add_results_argument(ap)
    args = ap.parse_args()
    for v in args.corners:  # a bad variant fails now, not after training
        try:
            corner_variant(v)
        except argparse.ArgumentTypeError as e:
            ap.error(str(e))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = sorted(p.name for p in Path(args.images).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    test = names[:: args.test_every]
    train_names = [n for n in names if n not in test]
    train_dir = out / "train_images"
    train_dir.mkdir(exist_ok=True)
    for n in train_names:
        link = train_dir / n
        if not link.exists():
            os.symlink(Path(args.images, n).resolve(), link)
    t0 = time.time()
    if not (out / "map_all" / "map.json").exists():
        map_images(args.images, out / "map_all", mapper="global")
    if not (out / "map_train" / "map.json").exists():
        map_images(train_dir, out / "map_train", mapper="global")
    map_s = time.time() - t0
    full, part = load_map(out / "map_all"), load_map(out / "map_train")
    ref, alignment_rms = reference_in_train_frame(full, part)
    centres = np.array([camera_center(im.cam_from_world) for im in part.images if im.registered])
    spread = float(np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, 1))))
    full_by_name = {im.name: im for im in full.images}
    queries = [(n, full_by_name[n]) for n in test if n in full_by_name and full_by_name[n].registered]
    print(f"{len(names)} images: {len(train_names)} train, {len(test)} test ({len(queries)} with a reference pose); "
          f"maps in {map_s:.0f} s; alignment RMS {alignment_rms / spread:.2%} of the camera spread", flush=True)

    def raw_errors(results) -> tuple[np.ndarray, np.ndarray]:  # every pose's error, trusted or not
        t_m, r_deg = frame_errors([x.cam_from_world for x in results], [ref[n] for n, _ in queries])
        return t_m / spread, r_deg

    def score(poses: list[np.ndarray | None], results=None, query_ms: list[float] | None = None) -> dict:
        t_m, r_deg = frame_errors(poses, [ref[n] for n, _ in queries])  # SfM units, not metres
        t_rel = t_m / spread
        query_ms = query_ms if query_ms is not None else [x.time_ms for x in results]
        out = {"localized": int(sum(p is not None for p in poses)), "test": len(queries),
               "right": int(np.sum(t_rel <= RIGHT_T_REL)),
               "query_ms_median": round(float(np.median(query_ms)), 1) if query_ms else None,
               "t_rel_per_image": t_rel.round(4).tolist(), "r_deg_per_image": r_deg.round(3).tolist(),
               "median_t_rel": float(np.median(t_rel)), "median_r_deg": float(np.median(r_deg)),
               # a confident wrong pose, in SfM units: more than 5% of the camera spread or 10 degrees off
               "wrong_ok": int(np.sum(np.isfinite(t_rel) & ((t_rel > WRONG_T_REL) | (r_deg > WRONG_R_DEG))))}
        if results is not None:  # what a trust rule can look at, per image
            out["keyframes_ms_median"] = round(float(np.median([x.time_ms_keyframes for x in results])), 1)
            out["evidence_per_image"] = [{"status": x.status, "t_rel": _num(x_t), "r_deg": _num(x_r), "inliers": x.inliers, "points": x.points,
                                          "refinement": x.refinement, "keyframe_mode": x.keyframe_mode,
                                          "keyframe_inliers": x.keyframe_inliers, "reason": x.reason,
                                          "network_agreement": x.network_agreement}
                                         for x, x_t, x_r in zip(results, *raw_errors(results))]
        return out

    def score_twice(results, trusted) -> dict:
        """:func:`score` of the poses that stand under the trust rules, with every result's evidence."""
        return score([x.cam_from_world if x.ok else None for x in trusted], results, [x.time_ms for x in trusted])

    undistorted = [(im.path, im.K) for _, im in queries]
    raw = [Path(args.images, n) for n, _ in queries]
    rows = {}
    for enc, minutes in ((e, m) for e in args.encoder for m in args.minutes):
        tag = "auto" if minutes == "auto" else f"{minutes:g}min"
        model = out / f"model_{enc}_{tag}.pt"
        t_build = time.time()
        r = train(out / "map_train", model, minutes=minutes, encoder=enc, device="cpu", threads=args.threads)
        build = {"iterations": r.iterations, "build_s": round(time.time() - t_build, 1), "stop": r.stop,
                 "excluded": [e["name"] for e in r.excluded], "held_out": r.held_out}
        name = f"sceneloc {enc}" + ("" if len(args.minutes) == 1 else f" {tag}")
        for refine in ("auto", "none"):  # with the keyframes (where the model has them) and the network alone
            results, trusted, used = localize_twice(model, undistorted, refine=refine)
            key = name + (", network alone" if refine == "none" else ", keyframes" if used == "keyframes" else "")
            rows[key] = {**build, **score_twice(results, trusted)}
            print(key, {k: v for k, v in rows[key].items() if k != "evidence_per_image"}, flush=True)
        if args.raw:
            for lens in ("auto", "none"):  # the raw photo through the map's lens, or as a pinhole photo
                results, trusted, _ = localize_twice(model, raw, lens=lens)
                key = name + ", raw photos, " + ("through the map's lens" if lens == "auto" else "no lens")
                rows[key] = {**build, "intrinsics": sorted({x.intrinsics_source for x in results}),
                             **score_twice(results, trusted)}
                print(key, {k: v for k, v in rows[key].items() if k != "evidence_per_image"}, flush=True)
            # the network alone as users get it: the raw photos through the map's lens
            results, trusted, _ = localize_twice(model, raw, lens="auto", refine="none")
            key = name + ", network alone, raw photos, through the map's lens"
            rows[key] = {**build, **score_twice(results, trusted)}
            print(key, {k: v for k, v in rows[key].items() if k != "evidence_per_image"}, flush=True)
        for kind in args.corners:  # the same network, keyframes of other corners
            other, secs, points = with_corners(model, out / "map_train", kind,
                                               set(build["excluded"]) | set(build["held_out"]))
            kf_build = {"keyframes_s": round(secs, 1), "keyframe_points": points}
            results, trusted, _ = localize_twice(other, undistorted)
            rows[f"{name}, {kind} keyframes"] = {**build, **kf_build, **score_twice(results, trusted)}
            if args.raw:
                results, trusted, _ = localize_twice(other, raw, lens="auto")
                rows[f"{name}, {kind} keyframes, raw photos, through the map's lens"] = {
                    **build, **kf_build, **score_twice(results, trusted)}
            for key in [k for k in rows if k.startswith(f"{name}, {kind} keyframes")]:
                print(key, {k: v for k, v in rows[key].items() if k != "evidence_per_image"}, flush=True)
    sift = SiftBaseline(out / "map_train")
    poses, times = [], []
    for _, im in queries:
        res = sift.localize(read_color(im.path), im.K)
        poses.append(res.cam_from_world if res.status == "ok" else None)
        times.append(res.time_ms)
    rows["sift"] = score(poses, query_ms=times)
    print("sift", rows["sift"], flush=True)
    if args.raw:  # the raw photos through the training map's camera, as sceneloc's --camera auto sees them
        lenses = [MapCamera.from_meta(d) for d in map_lenses(part)]
        poses, times = [], []
        for n, _ in queries:
            t = time.perf_counter()
            rgb = read_color(Path(args.images, n))
            cam = camera_for_size(lenses, rgb.shape[1], rgb.shape[0])
            res = sift.localize(cam.undistort(rgb), cam.K) if cam is not None else None
            poses.append(res.cam_from_world if res is not None and res.status == "ok" else None)
            times.append(1000 * (time.perf_counter() - t))  # reading and undistorting too, as sceneloc's time_ms
        rows["sift, raw photos, through the map's lens"] = score(poses, query_ms=times)
        print("sift raw", rows["sift, raw photos, through the map's lens"], flush=True)
    path = common.write_results(common.results_path("bench_real", args.results), {
        "images": args.images, "train": train_names, "test": [n for n, _ in queries], "minutes": args.minutes,
        "map_s": round(map_s, 1),
        "threads": args.threads, "camera_spread": spread, "alignment_rms_rel": alignment_rms / spread, "rows": rows})
    lines = ["| method | localized | right (1%) | median t (% of camera spread) | median r (deg) | wrong ok | "
             "query ms | build s |", "|---|---|---|---|---|---|---|---|"]
    for k, v in rows.items():
        lines.append(f"| {k} | {v['localized']}/{v['test']} | {v['right']} | {100 * v['median_t_rel']:.2f} "
                     f"| {v['median_r_deg']:.2f} | {v['wrong_ok']} | {v['query_ms_median']} | {v.get('build_s', '')} |")
    (out / "bench_real.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"result: {path}")


if __name__ == "__main__":
    main()
