"""``sceneloc map``: camera poses, intrinsics and sparse 3D points with tracks from a folder of images.

Output layout (docs/formats/map_folder.md): ``OUT/database.db`` (COLMAP features and matches),
``OUT/sfm/`` (COLMAP binary model), ``OUT/images_undistorted/`` (only for distortion models) and
``OUT/map.json``, which the trainer reads through ``load_map``. Stages that finished are reused on a re-run.
"""
from __future__ import annotations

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
from sceneloc.files import write_text_atomic
from sceneloc.geometry import camera_center, from_rigid3d, quat_wxyz_from_matrix
from sceneloc.mapping import sfm
from sceneloc.scenes.sevenscenes import is_scene_folder, load_scene

MAP_FORMAT = "sceneloc-map"
MAP_VERSION = 1
PIXEL_CONVENTION = "COLMAP: the centre of the top-left pixel is (0.5, 0.5)"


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


@dataclass
class MapImage:
    """One input image as the trainer sees it (``path`` is the undistorted copy where one was written)."""

    name: str
    path: Path
    registered: bool
    K: np.ndarray
    width: int
    height: int
    cam_from_world: np.ndarray | None
    keypoints_xy: np.ndarray  # (n, 2) COLMAP pixel convention, observing ``point_ids``
    point_ids: np.ndarray  # (n,)


@dataclass
class MapData:
    """map.json in arrays: images, and the points table with tracks (image index, observation index)."""

    root: Path
    images: list[MapImage]
    point_ids: np.ndarray  # (P,)
    xyz: np.ndarray  # (P, 3) metres in the map's world frame
    point_errors: np.ndarray  # (P,) mean reprojection error in px
    tracks: list[np.ndarray]  # P arrays (k, 2): [image index, observation index in that image]
    stats: dict
    meta: dict

    def point_index(self) -> dict[int, int]:
        """point id -> row of ``xyz``."""
        return {int(p): i for i, p in enumerate(self.point_ids)}


# --- API -----------------------------------------------------------------------------------------

def map_images(images: str | Path, out: str | Path, *, camera_model: str | None = None, focal: float | None = None,
               intrinsics: tuple[float, float, float, float] | None = None, single_camera: bool = True,
               matcher: str = "auto", max_image_size: int = 1600, max_features: int = 8192, first_octave: int = -1,
               mapper: str = "incremental", align_to: str | Path | None = None, poses_from: str | Path | None = None,
               pose_neighbours: int = 15, min_registered: float = 0.8, progress: bool = True,
               verbose: bool = False) -> MapResult:
    """Build a map (see module docstring) from a folder of images or a 7-Scenes-format scene's training split.

    ``poses_from`` skips pose estimation: points are triangulated from the scene's poses and K (the map is then
    in the scene's frame and units). ``align_to`` moves an SfM map into a scene's frame (robust sim3).
    ``first_octave``: SIFT's first octave (-1, COLMAP's default, upsamples 2x; 0 is about 3x faster).
    ``pose_neighbours``: with known poses, how many nearby cameras each image is matched with.
    Raises InputError for bad input and for a set where fewer than ``min_registered`` of the images register.
    """
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 2  # COLMAP's INFO lines would bury the status lines
    try:
        return _map_images(Path(images), Path(out), camera_model, focal, intrinsics, single_camera, matcher,
                           max_image_size, max_features, first_octave, mapper, align_to, poses_from, pose_neighbours,
                           min_registered, progress)
    finally:
        pycolmap.logging.minloglevel = level


def _map_images(images, out, camera_model, focal, intrinsics, single_camera, matcher, max_image_size, max_features,
                first_octave, mapper, align_to, poses_from, pose_neighbours, min_registered, progress) -> MapResult:
    if matcher not in ("auto", "exhaustive", "sequential", "vocabtree", "poses"):
        raise InputError(f"--matcher {matcher}: unknown (auto, exhaustive, sequential, vocabtree or poses)")
    if matcher == "poses" and poses_from is None:
        raise InputError("--matcher poses needs --poses-from (it pairs cameras by their known poses)")
    if mapper not in ("incremental", "global"):
        raise InputError(f"--mapper {mapper}: unknown (incremental or global)")
    if focal is not None and intrinsics is not None:
        raise InputError("--focal and --intrinsics exclude each other")
    if first_octave not in (-1, 0, 1):
        raise InputError(f"--first-octave {first_octave}: must be -1, 0 or 1")
    if pose_neighbours < 1:
        raise InputError(f"--pose-neighbours {pose_neighbours}: must be at least 1")
    timings: dict[str, float] = {}
    t_start, cpu_start = time.perf_counter(), time.process_time()

    scene = load_scene(images) if is_scene_folder(images) else None
    pose_scene = load_scene(poses_from) if poses_from is not None else None
    align_scene = load_scene(align_to) if align_to is not None else None
    image_list = sfm.scene_images(scene) if scene is not None else sfm.list_folder_images(images, exclude=out)
    K_known = (pose_scene or scene).K if (pose_scene or scene) is not None and focal is None and intrinsics is None \
        else None
    if K_known is not None:
        intrinsics = (K_known[0, 0], K_known[1, 1], K_known[0, 2], K_known[1, 2])
    fixed = intrinsics is not None
    camera_model = sfm.check_camera_model(camera_model or ("PINHOLE" if fixed else "SIMPLE_RADIAL"))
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
    stages = _read_json(stages_path) or {}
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
        _write_json(stages_path, stages)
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
        _write_json(stages_path, stages)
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
        _write_json(out / "map.json", doc)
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


def load_map(out: str | Path) -> MapData:
    """Read ``OUT/map.json`` (or the file itself) into arrays for the trainer."""
    path = Path(out)
    path = path / "map.json" if path.is_dir() else path
    doc = _read_json(path)
    if doc is None:
        raise InputError(f"{path}: no map.json (run 'sceneloc map' first, or it was interrupted)")
    if doc.get("format") != MAP_FORMAT or doc.get("version") != MAP_VERSION:
        raise InputError(f"{path}: not a sceneloc map of version {MAP_VERSION}")
    images = []
    for im in doc["images"]:
        c = im["camera"]
        obs = im.get("observations") or {"xy": [], "point_id": []}
        images.append(MapImage(
            name=im["name"], path=Path(im["path"]), registered=im["registered"],
            K=np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]], float),
            width=c["width"], height=c["height"],
            cam_from_world=np.array(im["cam_from_world"], float) if im["cam_from_world"] is not None else None,
            keypoints_xy=np.array(obs["xy"], float).reshape(-1, 2), point_ids=np.array(obs["point_id"], np.int64)))
    pts = doc["points"]
    return MapData(root=path.parent, images=images, point_ids=np.array(pts["point_id"], np.int64),
                   xyz=np.array(pts["xyz"], float).reshape(-1, 3), point_errors=np.array(pts["error"], float),
                   tracks=[np.array(t, np.int64).reshape(-1, 2) for t in pts["track"]], stats=doc["stats"],
                   meta={k: doc[k] for k in ("options", "bounds", "alignment", "pixel_convention", "undistorted")})


def describe_map(path: str | Path) -> dict:
    """A short summary of a map folder (what ``sceneloc info`` prints)."""
    doc = _read_json(Path(path) / "map.json")
    if doc is None:
        raise InputError(f"{path}: map.json is unreadable")
    info = {"map": str(path), "images_root": doc["images_root"], **doc["stats"],
            "mapper": doc["options"]["mapper"], "camera_model": doc["options"]["camera_model"],
            "undistorted": doc["undistorted"], "bounds_min_m": doc["bounds"]["points_p1"],
            "bounds_max_m": doc["bounds"]["points_p99"]}
    if doc.get("alignment"):
        a = doc["alignment"]
        info["alignment"] = {"reference": a["reference"], "median_center_error_cm": round(100 * a["center_error_m"]["median"], 3),
                             "median_rotation_error_deg": round(a["rotation_error_deg"]["median"], 4)}
    return info


# --- map.json ------------------------------------------------------------------------------------

def map_document(rec, train_rec, image_list, undist_dir: Path | None, db_path: Path, alignment: dict | None,
                 timings: dict, log: list[str], options: dict) -> dict:
    """The content of map.json. ``rec`` is the SfM model, ``train_rec`` the one the trainer uses (undistorted
    where distortion was estimated; same image and point ids)."""
    by_name = {im.name: im for im in train_rec.images.values()}
    images, where = [], {}
    for name in image_list.names:
        im = by_name.get(name)
        registered = im is not None and im.has_pose
        cam = train_rec.cameras[im.camera_id] if registered else _camera_of(rec, db_path, name)
        K = cam.calibration_matrix()
        entry = {"name": name, "path": str((undist_dir / "images" / name if registered and undist_dir else
                                             image_list.root / name).resolve()),
                 "source_path": str((image_list.root / name).resolve()), "registered": registered,
                 "camera": {"model": cam.model_name, "width": cam.width, "height": cam.height, "fx": K[0, 0],
                            "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "params": np.asarray(cam.params).tolist()},
                 "cam_from_world": None, "quat_wxyz": None, "t": None, "observations": None}
        if registered:
            T = from_rigid3d(im.cam_from_world())
            idx = [i for i, p in enumerate(im.points2D) if p.has_point3D()]
            for j, i in enumerate(idx):
                where[(im.image_id, i)] = (len(images), j)
            entry.update(cam_from_world=T.round(10).tolist(), quat_wxyz=quat_wxyz_from_matrix(T[:3, :3]).round(10).tolist(),
                         t=T[:3, 3].round(10).tolist(),
                         observations={"xy": np.array([im.points2D[i].xy for i in idx]).reshape(-1, 2).round(4).tolist(),
                                       "point_id": [int(im.points2D[i].point3D_id) for i in idx], "keypoint_idx": idx})
        images.append(entry)
    ids = sorted(train_rec.points3D)
    xyz = np.array([train_rec.points3D[i].xyz for i in ids]).reshape(-1, 3)
    tracks = [[list(where[(e.image_id, e.point2D_idx)]) for e in train_rec.points3D[i].track.elements] for i in ids]
    centers = np.array([camera_center(np.array(e["cam_from_world"])) for e in images if e["registered"]])
    registered = int(sum(e["registered"] for e in images))
    stats = {"registered": registered, "total": len(images), "points": len(ids),
             "observations": int(sum(len(t) for t in tracks)),
             "mean_track_length": float(rec.compute_mean_track_length()) if ids else 0.0,
             "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()) if ids else 0.0,
             "mean_observations_per_image": float(sum(len(t) for t in tracks) / max(1, registered))}
    bounds = {"points_min": xyz.min(0).tolist(), "points_max": xyz.max(0).tolist(),
              "points_p1": np.percentile(xyz, 1, axis=0).tolist(), "points_p99": np.percentile(xyz, 99, axis=0).tolist(),
              "cameras_min": centers.min(0).tolist(), "cameras_max": centers.max(0).tolist()}
    return {"format": MAP_FORMAT, "version": MAP_VERSION, "pixel_convention": PIXEL_CONVENTION,
            "units": "metres (scene frame with --poses-from/--align-to; arbitrary SfM scale otherwise)",
            "images_root": str(image_list.root.resolve()), "sfm": "sfm", "database": "database.db",
            "undistorted": undist_dir is not None, "options": options, "stats": stats, "bounds": bounds,
            "alignment": alignment, "mapping_log": log, "timings_s": timings, "images": images,
            "points": {"point_id": [int(i) for i in ids], "xyz": xyz.round(7).tolist(),
                       "error": [round(float(train_rec.points3D[i].error), 4) for i in ids], "track": tracks}}


def _camera_of(rec, db_path: Path, name: str):
    """The camera of an unregistered image: from the model if it kept the image, else from the database."""
    im = rec.find_image_with_name(name)
    if im is not None and im.camera_id in rec.cameras:
        return rec.cameras[im.camera_id]
    db = pycolmap.Database.open(db_path)
    try:
        return db.read_camera(db.read_image_with_name(name).camera_id)
    finally:
        db.close()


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


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _write_json(path: Path, obj) -> None:
    write_text_atomic(path, json.dumps(obj, separators=(",", ":")))


# --- CLI -----------------------------------------------------------------------------------------


