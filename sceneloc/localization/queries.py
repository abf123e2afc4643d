"""Where a query image's camera comes from, and which files are queries.

Camera for a photo (:func:`prepare_query`): the command line (with OpenCV distortion coefficients, if given),
else the map's camera where the photo has its size (undistorted as the training images were:
:mod:`sceneloc.localization.lens`), else its 7-Scenes scene, else EXIF, else the model's training camera.
Queries: image files, folders and 7-Scenes scenes expanded to a list of images, each with its scene's camera
where it has one.
"""
from __future__ import annotations

import math
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sceneloc.errors import InputError
from sceneloc.geometry import intrinsics_matrix, scale_intrinsics
from sceneloc.localization.lens import MapCamera, camera_for_size, lens_record, undistort_opencv
from sceneloc.scenes.detect import is_scene_folder, load_scene
from sceneloc.scenes.sevenscenes import IMAGE_SUFFIXES

_COLOR_RE = re.compile(r"\.color\.(png|jpe?g)$", re.IGNORECASE)


# --- intrinsics ------------------------------------------------------------------------------------

@dataclass
class CameraOption:
    """Intrinsics from the command line: a focal length (principal point at the centre) or a full K, and
    optionally OpenCV distortion coefficients (k1, k2, p1, p2[, k3]) that go with K."""

    focal: float | None = None
    K: np.ndarray | None = None
    dist: np.ndarray | None = None

    def for_image(self, width: int, height: int) -> np.ndarray | None:
        if self.K is not None:
            return self.K
        if self.focal is not None:
            return intrinsics_matrix(self.focal, self.focal, width / 2, height / 2)
        return None


def parse_intrinsics(text: str) -> tuple[np.ndarray, np.ndarray | None]:
    """``fx,fy,cx,cy[,k1,k2,p1,p2[,k3]]`` -> (3x3 K, OpenCV distortion coefficients or None)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (4, 8, 9):
        raise InputError(f"--intrinsics {text!r}: expected fx,fy,cx,cy, optionally followed by OpenCV's "
                         "distortion coefficients k1,k2,p1,p2[,k3]")
    fx, fy, cx, cy = values[:4]
    if not all(math.isfinite(v) for v in values) or fx <= 0 or fy <= 0:
        raise InputError(f"--intrinsics {text!r}: focal lengths must be positive and all values finite")
    dist = np.array(values[4:], np.float64) if len(values) > 4 and any(values[4:]) else None
    return intrinsics_matrix(fx, fy, cx, cy), dist


def check_intrinsics(K: np.ndarray, width: int, height: int, what: str) -> None:
    """Refuse intrinsics that cannot belong to this image (typically: given for another resolution)."""
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"{what}: focal lengths must be positive and finite")
    cx, cy = K[0, 2], K[1, 2]
    if not (0 < cx < width and 0 < cy < height):
        raise InputError(f"{what}: principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image "
                         f"(intrinsics for another image size?)")


def model_intrinsics(train_K: np.ndarray, train_size: tuple[int, int], width: int, height: int) -> np.ndarray | None:
    """The training camera for an image of the same size or aspect ratio (scaled); else None."""
    tw, th = train_size
    if (width, height) == (tw, th):
        return np.asarray(train_K, float)
    if abs(width / height - tw / th) < 0.01 * tw / th:
        return scale_intrinsics(np.asarray(train_K, float), width / tw, height / th)
    return None


# --- EXIF (read with OpenCV, which hands over the raw TIFF block; no extra dependency) ---------------

_TAG_EXIF_IFD = 0x8769
_TAG_FOCAL_35MM = 0xA405  # FocalLengthIn35mmFilm, SHORT, millimetres
_DIAGONAL_35MM = math.hypot(36.0, 24.0)


def exif_focal_px(tiff: bytes, width: int, height: int) -> float | None:
    """Focal length in pixels from EXIF's 35 mm-equivalent focal length, or None.

    The 35 mm equivalent is defined over the frame diagonal (36 x 24 mm), so f_px = f35 * diag_px / 43.27;
    it does not depend on the image's orientation or resolution. Anything malformed gives None.
    """
    try:
        if tiff[:4] == b"Exif":  # some writers keep the APP1 prefix
            tiff = tiff[6:]
        end = {b"II": "<", b"MM": ">"}[tiff[:2]]
        if struct.unpack(end + "H", tiff[2:4])[0] != 42:
            return None

        def entries(offset: int) -> dict:
            n = struct.unpack(end + "H", tiff[offset:offset + 2])[0]
            out = {}
            for i in range(min(n, 512)):
                tag, typ, _count, raw = struct.unpack(end + "HHI4s", tiff[offset + 2 + 12 * i:offset + 14 + 12 * i])
                out[tag] = (typ, raw)
            return out

        ifd0 = entries(struct.unpack(end + "I", tiff[4:8])[0])
        tags = dict(ifd0)
        if _TAG_EXIF_IFD in ifd0:
            tags.update(entries(struct.unpack(end + "I", ifd0[_TAG_EXIF_IFD][1])[0]))
        if _TAG_FOCAL_35MM not in tags:
            return None
        typ, raw = tags[_TAG_FOCAL_35MM]
        f35 = struct.unpack(end + "H", raw[:2])[0] if typ == 3 else struct.unpack(end + "I", raw)[0]
    except (KeyError, struct.error, IndexError):
        return None
    if not 1 <= f35 <= 2000:  # 0 means "unknown"
        return None
    return f35 * math.hypot(width, height) / _DIAGONAL_35MM


# --- inputs ----------------------------------------------------------------------------------------

@dataclass
class Query:
    """One image to localize: its name as given, its path, and the intrinsics of its scene if known."""

    name: str
    path: Path
    scene_K: np.ndarray | None = None
    scene_size: tuple[int, int] | None = None
    timestamp: float | None = None  # seconds: a TUM RGB-D frame's, else a numeric file stem's (output --format tum)


def _scene_camera(root: Path, cache: dict) -> tuple[np.ndarray, tuple[int, int]] | None:
    """(K, (width, height)) of a 7-Scenes scene folder, or None if it cannot be read as one."""
    if root not in cache:
        try:
            scene = load_scene(root)
            cache[root] = (scene.K, (scene.width, scene.height))
        except InputError:
            cache[root] = None
    return cache[root]


def gather_queries(args: list[str]) -> list[Query]:
    """Images from files and folders, in the order given.

    A folder contributes its images, sorted (not recursively); a 7-Scenes sequence folder only its
    ``*.color.*`` frames; a 7-Scenes scene folder its test split. Frames inside a scene folder carry
    that scene's intrinsics. A folder without images is an error; a missing file becomes a failed result.
    """
    queries: list[Query] = []
    cache: dict = {}
    for arg in args:
        p = Path(arg)
        if p.is_dir() and is_scene_folder(p):
            scene = load_scene(p)
            if not scene.test:
                raise InputError(f"{p}: scene folder has no test split (TestSplit.txt) to localize")
            cache[p] = (scene.K, (scene.width, scene.height))
            for f in scene.test:
                queries.append(Query(str(p / f.color_path.relative_to(scene.root)), f.color_path, scene.K,
                                     (scene.width, scene.height), f.timestamp))
            continue
        if p.is_dir():
            files = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_SUFFIXES)
            color = [q for q in files if _COLOR_RE.search(q.name)]
            files = color or files  # a 7-Scenes sequence: colour frames only, never depth maps
            if not files:
                raise InputError(f"{p}: folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
            for q in files:
                queries.append(_query_for_file(str(Path(arg) / q.name), q, cache))
            continue
        queries.append(_query_for_file(arg, p, cache))
    if not queries:
        raise InputError("no images given")
    return queries


def _query_for_file(name: str, path: Path, cache: dict) -> Query:
    # a frame of a 7-Scenes scene: <scene>/seq-XX/frame-XXXXXX.color.png
    if _COLOR_RE.search(path.name) and path.parent.name.startswith("seq-") and is_scene_folder(path.parent.parent):
        cam = _scene_camera(path.parent.parent, cache)
        if cam is not None:
            return Query(name, path, cam[0], cam[1])
    return Query(name, path)


def read_image(path: Path) -> tuple[np.ndarray, float | None]:
    """RGB uint8 and the EXIF focal length in pixels (None without one). EXIF orientation is applied."""
    if not path.is_file():
        raise InputError(f"{path}: no such image file")
    if hasattr(cv2, "imreadWithMetadata"):
        img, types, meta = cv2.imreadWithMetadata(str(path), cv2.IMREAD_COLOR)
    else:  # older OpenCV: no metadata
        img, types, meta = cv2.imread(str(path), cv2.IMREAD_COLOR), None, None
    if img is None or img.size == 0:
        raise InputError(f"{path}: cannot read image (empty, damaged or not an image)")
    return rgb_and_exif_focal(img, types, meta)


def rgb_and_exif_focal(bgr: np.ndarray, types, meta) -> tuple[np.ndarray, float | None]:
    """RGB and the EXIF focal length in pixels (or None) from OpenCV's ``im*WithMetadata`` output."""
    exif = None
    for t, m in zip(list(types) if types is not None else [], meta or []):
        if t == cv2.IMAGE_METADATA_EXIF:
            exif = bytes(np.asarray(m).ravel())
    h, w = bgr.shape[:2]
    focal = exif_focal_px(exif, w, h) if exif else None
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), focal


@dataclass
class DecodedImage:
    """An image already decoded (an upload: :func:`sceneloc.localization.uploads.decode_image`), with the focal
    length its EXIF gave (pixels, None without one): intrinsics come from it as from an image file's."""

    rgb: np.ndarray  # (h, w, 3) uint8
    exif_focal_px: float | None = None


@dataclass
class PreparedQuery:
    """An image ready for the network: its name, RGB pixels, intrinsics and where they came from."""

    name: str
    rgb: np.ndarray  # (h, w, 3) uint8, undistorted where ``lens`` says so
    K: np.ndarray  # in pixels of ``rgb``
    intrinsics_source: str  # "given", "cli", "map", "scene", "exif" or "model"
    width: int = 0  # of the photo as read (``rgb`` may differ after undistortion)
    height: int = 0
    lens: dict | None = None  # the lens the photo was undistorted with (lens.lens_record); None: as read


def prepare_query(image: str | Path | np.ndarray | DecodedImage, camera: CameraOption, model_K: np.ndarray,
                  model_size: tuple[int, int], K: np.ndarray | None = None, name: str | None = None,
                  query: Query | None = None, cache: dict | None = None, cameras: Sequence[MapCamera] = (),
                  lens: str = "auto") -> PreparedQuery:
    """The one step from an image (a path, an RGB uint8 array or a decoded upload) to pixels and checked intrinsics.

    Intrinsics, first found first: ``K`` from the caller, the command line (``camera``; with distortion
    coefficients the photo is undistorted by OpenCV), the map's camera (``cameras``, from the model file) where
    the photo has its size and ``lens`` is "auto" or "map" (the photo is then undistorted as the training images
    were; "map" requires such a camera, "none" never uses one), the image's 7-Scenes scene, EXIF, else the
    training camera (``model_K`` at ``model_size``) where the aspect ratio allows. The map's and a scene's
    calibration come before EXIF: EXIF gives the nominal lens focal length only. InputError on bad input.
    """
    if name is None:
        name = "<array>" if isinstance(image, (np.ndarray, DecodedImage)) else str(image)
    if isinstance(image, np.ndarray):
        rgb, exif_focal = _check_array(image), None
    elif isinstance(image, DecodedImage):
        rgb, exif_focal = _check_array(image.rgb), image.exif_focal_px
    else:
        if query is None:  # a frame of a 7-Scenes scene gets that scene's intrinsics
            query = _query_for_file(name, Path(image), {} if cache is None else cache)
        rgb, exif_focal = read_image(Path(image))
    h, w = rgb.shape[:2]
    if K is not None:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise InputError(f"{name}: K must be a 3x3 matrix, got shape {K.shape}")
        check_intrinsics(K, w, h, f"{name}: intrinsics (given)")
        return PreparedQuery(name, rgb, K, "given", w, h)
    cli_K = camera.for_image(w, h)
    if cli_K is None and lens != "none":
        cam = camera_for_size(cameras, w, h)
        if cam is None and lens == "map":
            sizes = ", ".join(f"{c.width}x{c.height}" for c in cameras) or "none (not trained on a map folder)"
            raise InputError(f"{name}: --camera map: the {w}x{h} image has no camera of the map (its cameras: "
                             f"{sizes}); use --camera auto or none")
        if cam is not None and (cam.distorted or lens == "map"):
            record = lens_record(cam.model, cam.params, w, h, cam.undistorted_size) if cam.distorted else None
            rgb = cam.undistort(rgb)
            check_intrinsics(cam.K, *cam.undistorted_size, f"{name}: intrinsics (map)")
            return PreparedQuery(name, rgb, cam.K, "map", w, h, record)
    K, source = _intrinsics(camera, model_K, model_size, query, w, h, exif_focal, name)
    if source == "cli" and camera.dist is not None:
        rgb = undistort_opencv(rgb, K, camera.dist)
        return PreparedQuery(name, rgb, K, source, w, h, lens_record("OPENCV", camera.dist, w, h, (w, h)))
    return PreparedQuery(name, rgb, K, source, w, h)


def _intrinsics(camera: CameraOption, model_K: np.ndarray, model_size: tuple[int, int], query: Query | None,
                width: int, height: int, exif_focal: float | None, what: str) -> tuple[np.ndarray, str]:
    K = camera.for_image(width, height)
    source = "cli"
    if K is None and query is not None and query.scene_K is not None:
        sw, sh = query.scene_size
        K, source = scale_intrinsics(query.scene_K, width / sw, height / sh), "scene"
    if K is None and exif_focal is not None:
        K, source = intrinsics_matrix(exif_focal, exif_focal, width / 2, height / 2), "exif"
    if K is None:
        K, source = model_intrinsics(model_K, model_size, width, height), "model"
    if K is None:
        tw, th = model_size
        raise InputError(f"{what}: no intrinsics for this {width}x{height} image (no EXIF focal length, and the "
                         f"model's training camera is {tw}x{th}, another aspect ratio); pass --focal F or "
                         f"--intrinsics fx,fy,cx,cy")
    check_intrinsics(K, width, height, f"{what}: intrinsics ({source})")
    return K, source


def _check_array(image: np.ndarray) -> np.ndarray:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or min(image.shape[:2]) < 8:
        raise InputError(f"image array must be RGB uint8 (h, w, 3) of at least 8x8 pixels, "
                         f"got {image.dtype} {image.shape}")
    return image
