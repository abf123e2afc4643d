"""``sceneloc map``: camera poses, intrinsics and sparse 3D points with tracks from a folder of images.

Output layout (docs/formats/map_folder.md): ``OUT/database.db`` (COLMAP features and matches),
``OUT/sfm/`` (COLMAP binary model), ``OUT/images_undistorted/`` (only for distortion models) and
``OUT/map.json``, which the trainer reads through ``load_map``. Stages that finished are reused on a re-run.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from sceneloc.errors import InputError
from sceneloc.mapping import sfm
from sceneloc.mapping.config import FIRST_OCTAVES, MAPPERS, MATCHERS, MapConfig
from sceneloc.mapping.map_folder import map_document, read_json, write_json
from sceneloc.scenes.detect import is_scene_folder, load_scene


@dataclass
class MapResult:
    """What ``map_images`` produced: paths, counts, statistics and (with ``align_to``) alignment residuals."""

    out: Path
    map_json: Path
    sfm_dir: Path
    database: Path
    registered: int
    total: int
    num_points: int
    mean_track_length: float
    mean_reprojection_error_px: float
    undistorted_dir: Path | None = None
    alignment: dict | None = None
    timings_s: dict = field(default_factory=dict)


# --- API -----------------------------------------------------------------------------------------

def known_pose_options(width: int, height: int) -> dict:
    """``map_images`` options for triangulating a scene from its known poses, as the SIFT baseline builds its map
    and as training does for a scene without depth maps (so that the benchmark builds it once for both).

    From 640x480 up, SIFT starts at each image's own size (first octave 0, hloc's setting) instead of COLMAP's
    2x upsampled start: more frames localized, a map built in a third of the time and faster queries. Smaller
    images keep the upsampled octave (too few features otherwise). 8 nearby cameras are matched per image
    (``sceneloc map`` uses 15) at the same accuracy in less time. Figures: docs/method.md, "Figures behind the
    code".
    """
    return {"first_octave": 0 if width * height >= 640 * 480 else -1, "pose_neighbours": 8}


def map_images(images: str | Path, out: str | Path, *, config: MapConfig | None = None, progress: bool = True,
               verbose: bool = False, **options) -> MapResult:
    """Build a map (see module docstring) from a folder of images or a 7-Scenes-format scene's training split.

    The options are :class:`~sceneloc.mapping.config.MapConfig`'s fields (each field's help says what it does), given
    as ``config``, as keywords (``map_images(images, out, poses_from=scene)``), or both: a keyword replaces the
    config's value; an unknown keyword is a TypeError.
    ``poses_from`` skips pose estimation: points are triangulated from the scene's poses and K (the map is then
    in the scene's frame and units). ``align_to`` moves an SfM map into a scene's frame (robust sim3).
    ``first_octave``: SIFT's first octave (-1, COLMAP's default, upsamples 2x; 0 is about 3x faster).
    ``pose_neighbours``: with known poses, how many nearby cameras each image is matched with.
    Raises InputError for bad input and for a set where fewer than ``min_registered`` of the images register.
    """
    c = dataclasses.replace(config or MapConfig(), **options)
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 2  # COLMAP's INFO lines would bury the status lines
    try:
        return _map_images(Path(images), Path(out), c.camera_model, c.focal, c.intrinsics, c.single_camera, c.matcher,
                           c.max_image_size, c.max_features, c.first_octave, c.mapper, c.align_to, c.poses_from,
                           c.pose_neighbours, c.min_registered, progress)
    finally:
        pycolmap.logging.minloglevel = level


def _map_images(images, out, camera_model, focal, intrinsics, single_camera, matcher, max_image_size, max_features,
                first_octave, mapper, align_to, poses_from, pose_neighbours, min_registered, progress) -> MapResult:
    if matcher not in MATCHERS:
        raise InputError(f"--matcher {matcher}: unknown (auto, exhaustive, sequential, vocabtree or poses)")
    if matcher == "poses" and poses_from is None:
        raise InputError("--matcher poses needs --poses-from (it pairs cameras by their known poses)")
    if mapper not in MAPPERS:
        raise InputError(f"--mapper {mapper}: unknown (incremental or global)")
    if focal is not None and intrinsics is not None:
        raise InputError("--focal and --intrinsics exclude each other")
    if first_octave not in FIRST_OCTAVES:
        raise InputError(f"--first-octave {first_octave}: must be -1, 0 or 1")
    if pose_neighbours < 1:
        raise InputError(f"--pose-neighbours {pose_neighbours}: must be at least 1")
    timings: dict[str, float] = {}
    t_start, cpu_start = time.perf_counter(), time.process_time()

    scene = load_scene(images) if is_scene_folder(images) else None
    pose_scene = load_scene(poses_from) if poses_from is not None else None
    align_scene = load_scene(align_to) if align_to is not None else None
    image_list = sfm.scene_images(scene, out) if scene is not None else sfm.list_folder_images(images, exclude=out)
    K_known = (pose_scene or scene).K if (pose_scene or scene) is not None and focal is None and intrinsics is None \
        else None
    if K_known is not None:
        intrinsics = (K_known[0, 0], K_known[1, 1], K_known[0, 2], K_known[1, 2])
    fixed = intrinsics is not None
    camera_model = sfm.check_camera_model(camera_model or sfm.default_camera_model(intrinsics))
    sfm.check_images(image_list, single_camera, fixed or focal is not None)
    n = len(image_list.names)
    known = None
    if pose_scene is not None:
        known = sfm.reference_poses(image_list.names, pose_scene)
        if len(known) < n:
            missing = [nm for nm in image_list.names if nm not in known]
            raise InputError(f"--poses-from {pose_scene.root}: {len(missing)} of {n} images have no frame of that name "
                             f"(e.g. {missing[0]})")
    params = sfm.camera_params(camera_model, image_list.sizes[0], focal, intrinsics)
    status = sfm.status
    status(f"{n} images in {image_list.root} -> {out}")

    # Stage 1: features, into a fresh database renamed into place when complete.
    out.mkdir(parents=True, exist_ok=True)
    db_path, stages_path = out / "database.db", out / "database.db.stages.json"
    stages = read_json(stages_path) or {}
    feature_key = _fingerprint({"names": image_list.names, "sizes": image_list.sizes, "root": str(image_list.root.resolve()),
                                "model": camera_model, "params": params, "single": single_camera,
                                "max_size": max_image_size, "max_features": max_features,
                                # absent at COLMAP's -1, so that databases extracted before the option still match
                                **({"first_octave": first_octave} if first_octave != -1 else {})})
    if stages.get("features") == feature_key and db_path.exists():
        status("[1/4] features: reusing the database")
    else:
        tmp_db = out / "database.db.tmp"
        for p in (tmp_db, stages_path, db_path, out / "vocab_tree.bin"):
            p.unlink(missing_ok=True)
        with _timed(timings, "extract"):
            sfm.extract(tmp_db, image_list, camera_model, params, single_camera, max_image_size, max_features,
                        first_octave)
        os.replace(tmp_db, db_path)
        stages = {"features": feature_key, "matches": []}
        write_json(stages_path, stages)
    counts = sfm.database_counts(db_path)
    if counts["images"] != n:
        raise InputError(f"{image_list.root}: COLMAP read {counts['images']} of {n} images (unsupported files?)")
    status(f"      features: {counts['images']} images, {counts['keypoints']} keypoints")

    # Stage 2: matching; each matcher that completed is recorded and not run again.
    chosen = sfm.choose_matcher(matcher, n, poses_known=known is not None)

    def stage_key(m: str) -> str:  # pairs from poses depend on how many neighbours
        return f"poses:{pose_neighbours}" if m == "poses" else m

    if stage_key(chosen) in stages.get("matches", []):
        status(f"[2/4] {chosen} matching: reusing the database")
    else:
        with _timed(timings, "match"):
            ran, _ = sfm.match(db_path, chosen, n, out / "vocab_tree.bin", known, pose_neighbours)
        stages["matches"] = sorted(set(stages.get("matches", [])) | {stage_key(chosen), stage_key(ran)})
        write_json(stages_path, stages)
    counts = sfm.database_counts(db_path)
    status(f"      matches: {counts['verified_pairs']} verified image pairs")

    # Stage 3: poses and points. The old map goes first: until the new one is written, OUT is not a map.
    (out / "map.json").unlink(missing_ok=True)
    for old in [out / "sfm", out / "images_undistorted", *out.glob(".work-*")]:
        shutil.rmtree(old, ignore_errors=True)
    work = Path(tempfile.mkdtemp(prefix=".work-", dir=out))
    try:
        with _timed(timings, "map"):
            if known is not None:
                rec = sfm.triangulate(db_path, image_list.root, work / "tri", known)
                log = ["triangulated from known poses"]
            else:
                rec, log = sfm.run_mapper(db_path, image_list.root, work, mapper, n, fixed, progress)
        registered = rec.num_reg_images() if rec is not None else 0
        if registered < max(2, min_registered * n) or rec.num_points3D() == 0:
            raise InputError(f"{image_list.root}: the images could not be reconstructed: the best model registers "
                             f"{registered} of {n} images (need {min_registered:.0%}; {'; '.join(log)}); "
                             "try --mapper global, --matcher exhaustive or more overlapping images")
        alignment = None
        if align_scene is not None:
            scale_m = float(np.linalg.norm(np.ptp([f.world_from_cam[:3, 3] for f in align_scene.train +
                                                                            align_scene.test], axis=0)))
            alignment = sfm.align(rec, align_scene, max_error_m=max(0.01, 0.05 * scale_m))
            status(f"      aligned to {align_scene.root}: median centre error "
                   f"{100 * alignment['center_error_m']['median']:.2f} cm, rotation "
                   f"{alignment['rotation_error_deg']['median']:.3f} deg ({alignment['inliers']} inliers)")
        # Stage 4: write the model (temp + rename), undistort if needed, then map.json last.
        status("[4/4] writing the map ...")
        sfm_tmp = work / "sfm"
        sfm_tmp.mkdir()
        rec.write_binary(sfm_tmp)
        sfm.replace_dir(sfm_tmp, out / "sfm")
        train_rec, undist_dir = rec, None
        if sfm.needs_undistortion(rec):
            undist_dir = out / "images_undistorted"
            train_rec = sfm.undistort(out / "sfm", image_list.root, undist_dir)
        else:
            shutil.rmtree(out / "images_undistorted", ignore_errors=True)
        timings["total"] = time.perf_counter() - t_start
        timings["total_cpu"] = time.process_time() - cpu_start
        doc = map_document(rec, train_rec, image_list, undist_dir, db_path, alignment, timings, log,
                           options={"camera_model": camera_model, "camera_params": params, "single_camera": single_camera,
                                    "matcher": chosen, "max_image_size": max_image_size, "max_features": max_features,
                                    "first_octave": first_octave,
                                    "pose_neighbours": pose_neighbours if chosen == "poses" else None,
                                    "mapper": "known poses" if known is not None else mapper,
                                    "fixed_intrinsics": fixed, "align_to": str(align_to) if align_to else None,
                                    "poses_from": str(poses_from) if poses_from else None,
                                    "source": "7scenes-train" if scene is not None else "folder"})
        write_json(out / "map.json", doc)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    st = doc["stats"]
    status(f"done: {st['registered']}/{st['total']} images registered, {st['points']} points, mean track "
           f"{st['mean_track_length']:.2f}, mean reprojection error {st['mean_reprojection_error_px']:.3f} px "
           f"({timings['total']:.1f} s) -> {out / 'map.json'}")
    return MapResult(out=out, map_json=out / "map.json", sfm_dir=out / "sfm", database=db_path,
                     registered=st["registered"], total=st["total"], num_points=st["points"],
                     mean_track_length=st["mean_track_length"],
                     mean_reprojection_error_px=st["mean_reprojection_error_px"], undistorted_dir=undist_dir,
                     alignment=alignment, timings_s=timings)


# --- map.json ------------------------------------------------------------------------------------


# --- files ---------------------------------------------------------------------------------------

@contextmanager
def _timed(timings: dict, key: str):
    """Wall seconds under ``key`` and CPU seconds of all threads under ``key_cpu`` (the machine may be shared)."""
    t, cpu = time.perf_counter(), time.process_time()
    try:
        yield
    finally:
        timings[key] = time.perf_counter() - t
        timings[f"{key}_cpu"] = time.process_time() - cpu


def _fingerprint(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]
