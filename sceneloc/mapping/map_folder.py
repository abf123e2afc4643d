"""The map folder format (docs/formats/map_folder.md): ``map.json`` with cameras, poses and points, written
by :func:`sceneloc.mapping.build.map_images`, read by :func:`load_map`."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from sceneloc.errors import InputError
from sceneloc.files import write_text_atomic
from sceneloc.geometry import camera_center, from_rigid3d, quat_wxyz_from_matrix

MAP_FORMAT = "sceneloc-map"
MAP_VERSION = 1
PIXEL_CONVENTION = "COLMAP: the centre of the top-left pixel is (0.5, 0.5)"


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
    # the photo's lens before undistortion: {"model", "width", "height", "params"} (COLMAP); None in older maps
    source_camera: dict | None = None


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


def load_map(out: str | Path) -> MapData:
    """Read ``OUT/map.json`` (or the file itself) into arrays for the trainer."""
    path = Path(out)
    path = path / "map.json" if path.is_dir() else path
    doc = read_json(path)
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
            keypoints_xy=np.array(obs["xy"], float).reshape(-1, 2), point_ids=np.array(obs["point_id"], np.int64),
            source_camera=im.get("source_camera")))
    pts = doc["points"]
    return MapData(root=path.parent, images=images, point_ids=np.array(pts["point_id"], np.int64),
                   xyz=np.array(pts["xyz"], float).reshape(-1, 3), point_errors=np.array(pts["error"], float),
                   tracks=[np.array(t, np.int64).reshape(-1, 2) for t in pts["track"]], stats=doc["stats"],
                   meta={k: doc[k] for k in ("options", "bounds", "alignment", "pixel_convention", "undistorted")})


def describe_map(path: str | Path) -> dict:
    """A short summary of a map folder (what ``sceneloc info`` prints)."""
    doc = read_json(Path(path) / "map.json")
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
        src = _camera_of(rec, db_path, name)  # the lens as estimated, before undistortion
        K = cam.calibration_matrix()
        entry = {"name": name, "path": str((undist_dir / "images" / name if registered and undist_dir else
                                             image_list.root / name).resolve()),
                 "source_path": str((image_list.root / name).resolve()), "registered": registered,
                 "camera": {"model": cam.model_name, "width": cam.width, "height": cam.height, "fx": K[0, 0],
                            "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "params": np.asarray(cam.params).tolist()},
                 "source_camera": {"model": src.model_name, "width": src.width, "height": src.height,
                                   "params": np.asarray(src.params).tolist()},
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


def read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def write_json(path: Path, obj) -> None:
    write_text_atomic(path, json.dumps(obj, separators=(",", ":")))


def map_lenses(m: MapData) -> list[dict]:
    """The distinct cameras of a map's registered images: each lens (COLMAP model, size, parameters as SfM
    estimated them), the undistorted pinhole camera the trainer saw for it, and how many images it took."""
    out: dict[tuple, dict] = {}
    for im in m.images:
        src = im.source_camera
        if not im.registered or src is None:
            continue
        key = (src["model"], src["width"], src["height"], tuple(round(float(v), 9) for v in src["params"]))
        if key not in out:
            out[key] = {"model": src["model"], "width": int(src["width"]), "height": int(src["height"]),
                        "params": [float(v) for v in src["params"]], "images": 0,
                        "undistorted": {"width": im.width, "height": im.height, "fx": float(im.K[0, 0]),
                                        "fy": float(im.K[1, 1]), "cx": float(im.K[0, 2]), "cy": float(im.K[1, 2])}}
        out[key]["images"] += 1
    return sorted(out.values(), key=lambda c: -c["images"])
