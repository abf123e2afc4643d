"""``sceneloc localize MODEL IMAGE...``: camera poses of photos from a trained model, or from a folder of models
(one per scene: the scene is picked per image, :mod:`sceneloc.localization.selection`)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import uuid
from pathlib import Path

import torch
from tqdm import tqdm

from sceneloc.cli.common import add_config_argument, add_config_arguments, add_device_argument, config_values, flag_of
from sceneloc.errors import InputError
from sceneloc.files import write_text_atomic
from sceneloc.localization.config import LocalizerConfig
from sceneloc.localization.localizer import LocalizationResult, Localizer
from sceneloc.localization.output import query_timestamps, selection_json, table, to_json, tum_lines, txt_lines
from sceneloc.localization.queries import CameraOption, Query, gather_queries, parse_intrinsics
from sceneloc.localization.selection import DEFAULT_TOP_K, SceneSelector
from sceneloc.localization.tracking import localize_sequence


def add_parser(sub) -> None:
    p = sub.add_parser("localize", help="camera poses of photos from a trained model (or a folder of models)",
                       description="Localize images with a trained sceneloc model: scene coordinates, RANSAC PnP, "
                                   "refinement. Output format: docs/formats/localization_output.md.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("model", help="model file written by `sceneloc train`, or a folder of <scene>.pt models (the "
                                 "scene is picked per image); with --server: the scene's name on the service")
    p.add_argument("images", nargs="+", metavar="IMAGE",
                   help="image files, folders of images, 7-Scenes sequence folders (colour frames) or scene folders "
                        "(test split)")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--focal", type=float, help="focal length in pixels of the given images (principal point at "
                                                 "the centre); default: the map's camera, scene intrinsics, EXIF, or the "
                                                 "model's camera")
    cam.add_argument("--intrinsics", metavar="FX,FY,CX,CY[,K1,K2,P1,P2[,K3]]",
                     help="intrinsics in pixels of the given images, optionally with OpenCV's distortion "
                          "coefficients (the images are then undistorted by OpenCV)")
    add_config_argument(p, LocalizerConfig, "lens")  # --camera, next to the other camera flags
    p.add_argument("--out", help="output file (written atomically); without it a table is printed")
    p.add_argument("--format", choices=["json", "txt", "tum"],
                   help="output format (default: from --out's suffix, else json); tum = 'timestamp tx ty tz qx qy qz "
                        "qw' camera-to-world lines (TUM RGB-D, evo), timestamps from TUM frames or numeric file names")
    add_config_arguments(p, LocalizerConfig, skip=("lens",))  # the localizer's options: LocalizerConfig's fields
    p.add_argument("--threads", type=int, default=None,
                   help="CPU threads for the network (default: torch's choice); on cores shared with other jobs "
                        "1 can be much faster (benchmarks/bench_localize.py)")
    p.add_argument("--sequence", action="store_true",
                   help="the images are consecutive frames of one camera, in the order given: each is localized "
                        "with a motion prior from the poses before it (falling back to full relocalization where "
                        "the prior disagrees), as the service does in a session")
    p.add_argument("--server", metavar="URL", help="localize on a running `sceneloc serve` (e.g. http://127.0.0.1:8000) "
                                                   "instead of loading the model here; MODEL is then the scene's name")
    p.add_argument("--token", help=f"bearer token for --server (default: the {TOKEN_ENV} environment variable)")
    p.add_argument("--top-scenes", type=int, default=DEFAULT_TOP_K,
                   help="with a folder of models: localize in this many scenes best ranked by their keyframes' "
                        "descriptors, keep the best verified pose")
    add_device_argument(p)
    p.set_defaults(func=run)


TOKEN_ENV = "SCENELOC_TOKEN"
# what a service decides for itself: with --server these (and every LocalizerConfig flag) must keep their defaults
_LOCAL_ONLY = {"threads": None, "device": "auto"}


def run(args) -> int:
    if args.threads is not None:
        if args.threads < 1:
            raise InputError(f"--threads {args.threads}: must be at least 1")
        torch.set_num_threads(args.threads)

    if args.focal is not None and not (math.isfinite(args.focal) and args.focal > 0):
        raise InputError(f"--focal {args.focal:g}: must be a positive number of pixels")
    if not (math.isfinite(args.threshold_px) and args.threshold_px > 0):
        raise InputError(f"--threshold {args.threshold_px:g}: must be a positive number of pixels")
    K, dist = parse_intrinsics(args.intrinsics) if args.intrinsics else (None, None)
    camera = CameraOption(focal=args.focal, K=K, dist=dist)
    fmt = args.format or ("txt" if args.out and args.out.lower().endswith(".txt") else "json")
    queries = gather_queries(args.images)
    timestamps = query_timestamps(queries) if fmt == "tum" else None
    if not 0 <= args.min_inlier_ratio < 1:
        raise InputError(f"--min-inlier-ratio {args.min_inlier_ratio:g}: must be in [0, 1)")
    options = dict(device=args.device, camera=camera, config=LocalizerConfig(**config_values(args, LocalizerConfig)))
    show = len(queries) > 1 and sys.stderr.isatty()
    if args.server:
        results, settings, extra = *_on_server(args, queries, show), {"server": args.server, "scene": args.model}
    else:
        if Path(args.model).is_dir():
            if args.sequence:
                raise InputError("--sequence: give one scene's model file, not a folder of models")
            return _run_selection(args, queries, options, fmt, show, timestamps)
        loc = Localizer(args.model, **options)
        bar = tqdm(queries, desc="localize", unit="img", disable=not show)
        results = list(localize_sequence(loc, bar) if args.sequence else
                       (loc.localize(q.path, name=q.name, query=q) for q in bar))
        settings, extra = (args.model, args.threshold_px, loc.precision, loc.refine), {}
    _check_bad_input(results)
    n_ok = sum(r.ok for r in results)
    if args.out:
        text = json.dumps({**to_json(results, *settings), **extra}, indent=1) + "\n" if fmt == "json" else \
            "".join(line + "\n" for line in (tum_lines(results, timestamps) if fmt == "tum" else txt_lines(results)))
        write_text_atomic(args.out, text)
        print(f"localized {n_ok}/{len(results)} images -> {args.out}")
    elif args.format == "json":
        print(json.dumps({**to_json(results, *settings), **extra}, indent=1))
    elif args.format == "txt":
        print("\n".join(txt_lines(results)))
    elif args.format == "tum":
        print("\n".join(tum_lines(results, timestamps)))
    else:
        print(table(results))
        print(f"localized {n_ok}/{len(results)} images")
    if args.sequence:
        used, fell = sum(r.prior_used for r in results), sum(r.fallback for r in results)
        print(f"sequence: {used} of {len(results)} frames from the motion prior, {fell} fell back to full "
              f"relocalization", file=sys.stderr)
    return 0


def _on_server(args, queries, show: bool) -> tuple[list[LocalizationResult], tuple]:
    """Each image through a running service (sceneloc.client): the results, and the service's settings as
    (model, threshold_px_at_640, precision, refine). An image the service refuses (400, 413, 422) becomes a
    failed result with the service's reason, as a bad image does here; other errors end the command."""
    changed = [flag_of(f) if getattr(args, f.name) or not isinstance(f.default, bool) else f"--no-{flag_of(f)[2:]}"
               for f in dataclasses.fields(LocalizerConfig) if getattr(args, f.name) != f.default]
    changed += [f"--{k}" for k, v in _LOCAL_ONLY.items() if getattr(args, k) != v]
    if changed:
        raise InputError(f"--server: {', '.join(changed)} cannot be set here "
                         f"(the service's own settings hold: see sceneloc serve --help)")
    if args.intrinsics and len(args.intrinsics.split(",")) > 4:
        raise InputError("--server: --intrinsics with distortion coefficients cannot be sent; undistort the images "
                         "first, or give fx,fy,cx,cy")
    # imported here: httpx is part of the optional serve extra, which no other use of this command needs
    try:
        from sceneloc.client import Client, ServiceError
    except ImportError as e:
        raise InputError(f"--server needs httpx ({e.name} is missing): pip install -e \".[serve]\"") from None
    intrinsics = [float(v) for v in args.intrinsics.split(",")] if args.intrinsics else None
    session = f"cli-{uuid.uuid4().hex[:12]}" if args.sequence else None
    results, meta = [], {"model": args.model, "threshold_px_at_640": None, "precision": None, "refine": None}
    with Client(args.server, token=args.token) as client:
        for q in tqdm(queries, desc="localize", unit="img", disable=not show):
            try:
                answer = client.localize(q.path, scene=args.model, session=session, name=q.name,
                                         **_camera_for(q, intrinsics, args.focal))
            except ServiceError as e:
                if e.status not in (400, 413, 422):
                    raise
                results.append(LocalizationResult(q.name, "failed", e.message, bad_input=True))
                continue
            except InputError as e:  # the file could not be read here
                results.append(LocalizationResult(q.name, "failed", str(e), bad_input=True))
                continue
            meta = {k: answer.get(k) for k in meta}
            results.append(LocalizationResult.from_dict(answer["results"][0]))
        if session and any(not r.bad_input for r in results):
            client.close_session(session, scene=args.model)
    return results, tuple(meta.values())


def _camera_for(q: Query, intrinsics: list[float] | None, focal: float | None) -> dict:
    """What the service needs to find the image's intrinsics as the local path would: the command line's, else the
    calibration of a 7-Scenes scene the image is a frame of (which the service weighs as a scene's, not as given)."""
    if intrinsics is not None or focal is not None or q.scene_K is None:
        return {"intrinsics": intrinsics, "focal": focal}
    K = q.scene_K
    return {"intrinsics": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
            "scene_size": q.scene_size}


def _run_selection(args, queries, options: dict, fmt: str, show: bool, timestamps: list[float] | None) -> int:
    selector = SceneSelector(args.model, top_k=args.top_scenes, **options)
    selections = [selector.localize(q.path, name=q.name, query=q)
                  for q in tqdm(queries, desc="localize", unit="img", disable=not show)]
    results = [s.result for s in selections]
    scenes = [s.scene for s in selections]
    _check_bad_input(results)
    first = next(iter(selector.localizers.values()))

    def as_json() -> str:
        return json.dumps(selection_json(selections, args.model, selector.scenes, args.threshold_px, selector.top_k,
                                         first.precision, first.refine), indent=1) + "\n"
    n_ok = sum(s.ok for s in selections)
    if args.out:
        lines = tum_lines(results, timestamps) if fmt == "tum" else txt_lines(results, scenes)
        write_text_atomic(args.out, as_json() if fmt == "json" else "".join(x + "\n" for x in lines))
        print(f"localized {n_ok}/{len(results)} images in {len(selector.scenes)} scenes -> {args.out}")
    elif args.format == "json":
        print(as_json(), end="")
    elif args.format in ("txt", "tum"):
        print("\n".join(tum_lines(results, timestamps) if fmt == "tum" else txt_lines(results, scenes)))
    else:
        print(table(results, scenes))
        print(f"localized {n_ok}/{len(results)} images in {len(selector.scenes)} scenes")
    return 0


def _check_bad_input(results) -> None:
    bad = [r for r in results if r.bad_input]
    if len(bad) == len(results):
        more = f" (and {len(bad) - 1} more images failed the same way or similarly)" if len(bad) > 1 else ""
        raise InputError(f"{bad[0].reason}{more}")
    for r in bad:
        print(f"sceneloc: warning: {r.reason}", file=sys.stderr)
