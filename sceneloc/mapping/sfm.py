"""The pycolmap stages behind ``sceneloc map``: image listing, SIFT, matching, mapping, alignment.

Kept apart from ``sceneloc.mapping.build`` (API, map.json, CLI) so that each file stays small. Everything here
works on COLMAP objects; conversions to sceneloc's 4x4 matrices go through ``sceneloc.geometry``.
"""
from __future__ import annotations

import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from sceneloc.errors import InputError
from sceneloc.files import write_bytes_atomic
from sceneloc.geometry import camera_center, from_rigid3d, pose_error, to_rigid3d
from sceneloc.runtime import cpu_threads
from sceneloc.scenes.sevenscenes import Scene

READABLE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
UNDISTORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
MAX_SIZE_RATIO = 4.0  # per-image cameras: longest sides may differ by this factor at most


def status(msg: str) -> None:
    """One progress line on stdout (stderr stays for warnings and errors)."""
    print(f"map: {msg}", flush=True)


def warn(msg: str) -> None:
    print(f"sceneloc: warning: {msg}", file=sys.stderr, flush=True)


# --- input images --------------------------------------------------------------------------------

@dataclass
class ImageList:
    root: Path  # folder the names are relative to (what pycolmap gets as image_path)
    names: list[str]  # relative, forward slashes, sorted
    sizes: list[tuple[int, int]]  # (width, height) per name


def list_folder_images(folder: Path, exclude: Path | None = None) -> ImageList:
    """Readable images under ``folder`` (recursive, sorted); other files are skipped with a warning."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    exclude = exclude.resolve() if exclude is not None else None
    names, sizes, skipped = [], [], []
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder)
        if not p.is_file() or any(part.startswith(".") for part in rel.parts):
            continue
        if exclude is not None and p.resolve().is_relative_to(exclude):
            continue  # the output folder may live inside IMAGES
        size = image_size(p) if p.suffix.lower() in READABLE_SUFFIXES else None
        if size is None:
            skipped.append(rel.as_posix())
            continue
        names.append(rel.as_posix())
        sizes.append(size)
    if skipped:
        shown = ", ".join(skipped[:5]) + (", ..." if len(skipped) > 5 else "")
        warn(f"{folder}: skipped {len(skipped)} of {len(skipped) + len(names)} files that are not readable images "
             f"({shown})")
    return ImageList(folder, names, sizes)


def image_size(path: Path) -> tuple[int, int] | None:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim < 2 or img.size == 0:
        return None
    return int(img.shape[1]), int(img.shape[0])


SCENE_IMAGES_DIR = "scene_images"


def scene_images(scene: Scene, out: Path | None = None) -> ImageList:
    """The training split of a scene. A scene whose frames pass through a lens (``scene.lenses()``: TUM RGB-D) is
    mapped from its undistorted frames, written once into ``out/scene_images/<frame name>.png``, so that the map
    (the SIFT baseline's, or triangulated targets) sees the pixels and the K that every other stage sees."""
    if not scene.train:
        raise InputError(f"{scene.root}: the scene has no training frames (TrainSplit.txt missing or empty)")
    if not scene.lenses() or out is None:
        names = [f.color_path.relative_to(scene.root).as_posix() for f in scene.train]
        return ImageList(scene.root, names, [(scene.width, scene.height)] * len(names))
    folder = Path(out) / SCENE_IMAGES_DIR
    names = []
    for f in scene.train:
        name = f"{f.name}.png"
        path = folder / name
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            _, png = cv2.imencode(".png", cv2.cvtColor(scene.load_color(f), cv2.COLOR_RGB2BGR))
            write_bytes_atomic(path, png.tobytes())
        names.append(name)
    return ImageList(folder, names, [(scene.width, scene.height)] * len(names))


def check_images(images: ImageList, single_camera: bool, fixed_intrinsics: bool) -> None:
    """Refuse sets that cannot make one map: too few images, mixed sizes a single camera cannot have."""
    n = len(images.names)
    if n < 2:
        raise InputError(f"{images.root}: found {n} readable image{'s' if n != 1 else ''}; mapping needs at least 2")
    counts: dict[tuple[int, int], int] = {}
    for s in images.sizes:
        counts[s] = counts.get(s, 0) + 1
    if len(counts) == 1:
        return
    top = sorted(counts.items(), key=lambda kv: -kv[1])
    listed = ", ".join(f"{w}x{h} ({c} images)" for (w, h), c in top[:4]) + (", ..." if len(top) > 4 else "")
    if single_camera or fixed_intrinsics:
        raise InputError(f"{images.root}: {n} images come in {len(counts)} sizes ({listed}); one camera needs one size "
                         "(use --per-image-camera without --focal/--intrinsics, or resize the images)")
    longest = [max(s) for s in images.sizes]
    if max(longest) > MAX_SIZE_RATIO * min(longest):
        raise InputError(f"{images.root}: image sizes differ wildly ({listed}; longest sides {min(longest)} to "
                         f"{max(longest)} px); resize them to comparable sizes")


# --- cameras -------------------------------------------------------------------------------------

def default_camera_model(intrinsics: tuple[float, ...] | None) -> str:
    """SIMPLE_RADIAL to be estimated; with fixed intrinsics PINHOLE, or OPENCV / FULL_OPENCV where OpenCV's
    distortion coefficients (k1, k2, p1, p2[, k3]) come with them."""
    if intrinsics is None:
        return "SIMPLE_RADIAL"
    return {4: "PINHOLE", 8: "OPENCV", 9: "FULL_OPENCV"}[len(intrinsics)]


def camera_params(model: str, size: tuple[int, int], focal: float | None,
                  intrinsics: tuple[float, ...] | None) -> str:
    """COLMAP's parameter string for ``model`` with a known focal or full intrinsics, with OpenCV's distortion
    coefficients after fx, fy, cx, cy where given ('' = unknown)."""
    if focal is None and intrinsics is None:
        return ""
    w, h = size
    try:
        cam = pycolmap.Camera.create_from_model_name(1, model, float(focal or intrinsics[0]), w, h)
    except Exception as e:  # noqa: BLE001 - pycolmap raises plain exceptions for unknown models
        raise InputError(f"--camera-model {model}: not a COLMAP camera model ({e})") from None
    if intrinsics is not None:
        fx, fy, cx, cy = intrinsics[:4]
        if len(cam.focal_length_idxs()) == 1:
            if abs(fx - fy) > 1e-6 * max(fx, fy):
                raise InputError(f"--intrinsics: fx={fx} differs from fy={fy}, but {model} has one focal length "
                                 "(use PINHOLE or OPENCV)")
            cam.focal_length = fx
        else:
            cam.focal_length_x, cam.focal_length_y = fx, fy
        cam.principal_point_x, cam.principal_point_y = cx, cy
        dist = list(intrinsics[4:])
        if dist:
            want = {"OPENCV": 4, "FULL_OPENCV": 8}.get(model)
            if want is None:
                raise InputError(f"--intrinsics with distortion coefficients needs --camera-model OPENCV or "
                                 f"FULL_OPENCV, not {model}")
            params = np.asarray(cam.params, float)
            params[4:4 + len(dist)] = dist[:want] if model == "OPENCV" else dist + [0.0] * (want - len(dist))
            if model == "OPENCV" and len(dist) > 4 and dist[4]:
                raise InputError("--intrinsics: k3 needs --camera-model FULL_OPENCV")
            cam.params = params
    return cam.params_to_string()


def check_camera_model(model: str) -> str:
    try:
        pycolmap.Camera.create_from_model_name(1, model, 1.0, 2, 2)
    except Exception:  # noqa: BLE001
        raise InputError(f"--camera-model {model}: not a COLMAP camera model (e.g. SIMPLE_RADIAL, PINHOLE, OPENCV)") from None
    return model


# --- features and matching -----------------------------------------------------------------------

def extract(db_path: Path, images: ImageList, model: str, params: str, single_camera: bool,
            max_image_size: int, max_features: int = 8192, first_octave: int = -1) -> float:
    """SIFT on the CPU into a new database; returns seconds. ``first_octave`` -1 (COLMAP's default) detects on
    a 2x upsampled image; 0 (hloc's setting) starts at the image's own size, about 3x faster."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = model
    reader.camera_params = params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(max_image_size)
    extraction.sift.max_num_features = int(max_features)
    extraction.sift.first_octave = int(first_octave)
    extraction.num_threads = cpu_threads()
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
    status(f"[1/4] SIFT features of {len(images.names)} images (max size {max_image_size} px) ...")
    t = time.perf_counter()
    pycolmap.extract_features(db_path, images.root, image_names=images.names, camera_mode=mode,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    return time.perf_counter() - t


def choose_matcher(matcher: str, n_images: int, poses_known: bool = False) -> str:
    """``auto``: exhaustive up to 40 images (780 pairs); above, pairs from known poses if there are any,
    else sequential with loop detection."""
    if matcher == "poses" and not poses_known:
        raise InputError("--matcher poses needs --poses-from")
    if matcher != "auto":
        return matcher
    return "exhaustive" if n_images <= 40 else ("poses" if poses_known else "sequential")


def pose_pairs(cam_from_world_by_name: dict[str, np.ndarray], neighbours: int = 15,
               max_angle_deg: float = 60.0) -> list[tuple[str, str]]:
    """For each image its nearest cameras (by centre) that look in a similar direction: the pairs worth
    matching when poses are known, across sequences too (which sequential matching misses)."""
    names = sorted(cam_from_world_by_name)
    centers = np.array([camera_center(cam_from_world_by_name[n]) for n in names])
    dirs = np.array([cam_from_world_by_name[n][2, :3] for n in names])  # optical axis in world coordinates
    cos_max = np.cos(np.radians(max_angle_deg))
    pairs = set()
    for i in range(len(names)):
        d = np.linalg.norm(centers - centers[i], axis=1)
        d[(dirs @ dirs[i]) < cos_max] = np.inf
        d[i] = np.inf
        for j in np.argsort(d)[:neighbours]:
            if np.isfinite(d[j]):
                pairs.add((min(i, j), max(i, j)))
    return [(names[i], names[j]) for i, j in sorted(pairs)]


def build_vocab_tree(db_path: Path, tree_path: Path, max_descriptors: int = 30_000) -> bool:
    """A small vocabulary tree from the database's own descriptors (pycolmap's default one needs a download).

    Returns False, with a message, where there are too few descriptors to cluster.
    """
    db = pycolmap.Database.open(db_path)
    try:
        descs = [db.read_descriptors(im.image_id).to_float().data for im in db.read_all_images()]
    finally:
        db.close()
    all_desc = np.concatenate([d for d in descs if len(d)]) if descs else np.zeros((0, 128), np.float32)
    if len(all_desc) < 256 * 40:
        status(f"      only {len(all_desc)} descriptors: too few to build a vocabulary tree")
        return False
    rng = np.random.default_rng(0)
    if len(all_desc) > max_descriptors:
        all_desc = all_desc[rng.choice(len(all_desc), max_descriptors, replace=False)]
    # k-means cost grows with descriptors x words; 30k x 512 clusters in seconds and suffices for retrieval
    # among hundreds of images of one place.
    words = int(2 ** np.clip(np.floor(np.log2(len(all_desc) / 40)), 8, 9))
    options = pycolmap.VisualIndex.BuildOptions()
    options.num_visual_words = words
    options.num_iterations = 20
    options.num_rounds = 1
    options.num_threads = cpu_threads()
    status(f"      building a vocabulary tree: {words} words from {len(all_desc)} descriptors ...")
    index = pycolmap.VisualIndex.create(128, 64)
    index.build(options, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT,
                                                          np.ascontiguousarray(all_desc, np.float32)))
    tmp = tree_path.with_name(tree_path.name + ".tmp")
    index.write(tmp)
    os.replace(tmp, tree_path)
    return True


def match(db_path: Path, matcher: str, n_images: int, tree_path: Path,
          known: dict[str, np.ndarray] | None = None, pose_neighbours: int = 15) -> tuple[str, float]:
    """Match features into the database; returns (what ran, seconds). Pairs matched before are skipped."""
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = cpu_threads()
    t = time.perf_counter()
    if matcher in ("vocabtree", "sequential") and not tree_path.exists():
        if not build_vocab_tree(db_path, tree_path):
            fallback = "exhaustive" if matcher == "vocabtree" else "sequential without loop detection"
            status(f"      {matcher}: no vocabulary tree, falling back to {fallback}")
            matcher = "exhaustive" if matcher == "vocabtree" else "sequential-noloop"
    if matcher == "exhaustive":
        status(f"[2/4] exhaustive matching of {n_images * (n_images - 1) // 2} pairs ...")
        pycolmap.match_exhaustive(db_path, matching_options=options, device=pycolmap.Device.cpu)
    elif matcher.startswith("sequential"):
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = 10
        # Offsets 2^k reach far along short sequences; on long ones they cost ~10 pairs per image that mostly
        # fail, and loop detection covers revisits.
        pairing.quadratic_overlap = n_images <= 150
        loop = matcher == "sequential" and tree_path.exists()
        if loop:  # only with a local tree: the default path means a download, which aborts offline
            pairing.loop_detection = True
            pairing.vocab_tree_path = tree_path
            pairing.loop_detection_period = 10
            pairing.loop_detection_num_images = 20
        status(f"[2/4] sequential matching of {n_images} images (overlap 10{', quadratic' if pairing.quadratic_overlap else ''}"
               f"{', loop detection' if loop else ''}) ...")
        pycolmap.match_sequential(db_path, matching_options=options, pairing_options=pairing,
                                  device=pycolmap.Device.cpu)
    elif matcher == "vocabtree":
        pairing = pycolmap.VocabTreePairingOptions()
        pairing.vocab_tree_path = tree_path  # local file: never the downloading default
        pairing.num_images = min(30, n_images - 1)
        status(f"[2/4] vocabulary-tree matching of {n_images} images ({pairing.num_images} neighbours each) ...")
        pycolmap.match_vocabtree(db_path, matching_options=options, pairing_options=pairing,
                                 device=pycolmap.Device.cpu)
    elif matcher == "poses":
        pairs = pose_pairs(known, neighbours=pose_neighbours)
        pair_file = tree_path.with_name("pairs_from_poses.txt")
        pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        status(f"[2/4] matching {len(pairs)} pairs of nearby cameras with similar view directions ...")
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = pair_file
        pycolmap.match_image_pairs(db_path, matching_options=options, pairing_options=pairing,
                                   device=pycolmap.Device.cpu)
    else:
        raise InputError(f"--matcher {matcher}: unknown (auto, exhaustive, sequential, vocabtree or poses)")
    return matcher, time.perf_counter() - t


def database_counts(db_path: Path) -> dict:
    db = pycolmap.Database.open(db_path)
    try:
        return {"images": db.num_images(), "keypoints": db.num_keypoints(),
                "matched_pairs": db.num_matched_image_pairs(), "verified_pairs": db.num_verified_image_pairs()}
    finally:
        db.close()


# --- mapping -------------------------------------------------------------------------------------

def _incremental_options(fixed_intrinsics: bool, relaxed: bool) -> pycolmap.IncrementalPipelineOptions:
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = cpu_threads()
    options.random_seed = 0
    if fixed_intrinsics:  # known K (a scene's, or --intrinsics): keep it
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
    if relaxed:  # weakly connected sets (street photos, rotation-heavy video) need easier thresholds
        options.mapper.init_min_tri_angle = 4.0
        options.mapper.init_min_num_inliers = 50
        options.mapper.init_max_forward_motion = 0.99
        options.mapper.abs_pose_min_num_inliers = 15
        options.mapper.abs_pose_min_inlier_ratio = 0.1
        options.mapper.max_reg_trials = 5
    return options


def run_mapper(db_path: Path, image_root: Path, work: Path, mapper: str, n_images: int,
               fixed_intrinsics: bool, progress: bool) -> tuple[pycolmap.Reconstruction | None, list[str]]:
    """The largest model of incremental or global mapping, and a log.

    Incremental mapping is retried with relaxed initial-pair thresholds, then handed to global mapping,
    while the best model so far registers under 95% of the images: on street photos (../shared/data/lund)
    incremental mapping is multi-threaded and not repeatable, and its two tries register anything from
    2 to 29 of 29 images from run to run, where global mapping registers all of them.
    """
    log = []
    best = None
    attempts = ["default", "relaxed", "global"] if mapper == "incremental" else ["global"]
    for attempt in attempts:
        out = work / attempt
        out.mkdir(parents=True, exist_ok=True)
        if attempt != "global":
            bar = tqdm(total=n_images, desc=f"map: [3/4] incremental mapping ({attempt})", unit="image",
                       disable=not progress, file=sys.stdout)
            models = pycolmap.incremental_mapping(db_path, image_root, out, _incremental_options(fixed_intrinsics,
                                                  attempt == "relaxed"), next_image_callback=lambda: bar.update(1))
            bar.close()
        else:
            status(f"[3/4] global mapping (GLOMAP) of {n_images} images ...")
            options = pycolmap.GlobalPipelineOptions()
            options.num_threads = cpu_threads()
            options.random_seed = 0
            models = pycolmap.global_mapping(db_path, image_root, out, options)
        sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
        log.append(f"{attempt}: {len(sizes)} model(s), registered {sizes[:5]} of {n_images}")
        status("      " + log[-1])
        if models:
            largest = max(models.values(), key=lambda m: m.num_reg_images())
            if best is None or largest.num_reg_images() > best.num_reg_images():
                best = largest
        if best is not None and best.num_reg_images() >= 0.95 * n_images:
            break
    return best, log


def known_poses_model(db_path: Path, cam_from_world_by_name: dict[str, np.ndarray]) -> pycolmap.Reconstruction:
    """A reconstruction without points whose every image has the given pose (for triangulation)."""
    db = pycolmap.Database.open(db_path)
    try:
        rec = pycolmap.Reconstruction()
        for camera in db.read_all_cameras():
            rec.add_camera(camera)
        for rig in db.read_all_rigs():
            rec.add_rig(rig)
        images = db.read_all_images()
        frames = db.read_all_frames()
    finally:
        db.close()
    image_of_frame = {im.frame_id: im for im in images}
    for frame in frames:
        rec.add_frame(frame)
        im = image_of_frame[frame.frame_id]
        rec.frames[frame.frame_id].set_cam_from_world(im.camera_id, to_rigid3d(cam_from_world_by_name[im.name]))
    for im in images:
        rec.add_image(im)
    for frame in frames:
        rec.register_frame(frame.frame_id)
    return rec


def triangulate(db_path: Path, image_root: Path, work: Path, cam_from_world_by_name: dict[str, np.ndarray]
                ) -> pycolmap.Reconstruction:
    """Points from known poses and intrinsics; neither is refined."""
    status(f"[3/4] triangulating points from {len(cam_from_world_by_name)} known poses ...")
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = cpu_threads()
    work.mkdir(parents=True, exist_ok=True)
    return pycolmap.triangulate_points(known_poses_model(db_path, cam_from_world_by_name), db_path, image_root,
                                       work, clear_points=True, options=options, refine_intrinsics=False)


# --- alignment to a reference scene --------------------------------------------------------------

def frame_key(name: str) -> str:
    """``seq-01/frame-000000.color.png`` -> ``seq-01/frame-000000`` (how scene frames are named)."""
    stem = name.rsplit(".", 1)[0]
    return stem[: -len(".color")] if stem.endswith(".color") else stem


def reference_poses(names: list[str], scene: Scene) -> dict[str, np.ndarray]:
    """cam_from_world of the scene frame that each image name refers to (by frame name, else by file name)."""
    frames = scene.train + scene.test
    by_name = {f.name: f for f in frames}
    by_base: dict[str, list] = {}
    for f in frames:
        by_base.setdefault(f.name.rsplit("/", 1)[-1], []).append(f)
    out = {}
    for name in names:
        key = frame_key(name)
        f = by_name.get(key)
        if f is None and len(by_base.get(key.rsplit("/", 1)[-1], [])) == 1:
            f = by_base[key.rsplit("/", 1)[-1]][0]
        if f is not None:
            out[name] = f.cam_from_world
    return out


def align(rec: pycolmap.Reconstruction, scene: Scene, max_error_m: float) -> dict:
    """Move ``rec`` into the scene's frame: robust sim3 on camera centres, then rotation from orientations.

    Centres alone fix the rotation poorly when cameras lie on a small arc (1 cm of centre noise on a 0.6 m
    radius is ~1 degree), so the rotation is re-estimated from the inliers' orientations (chordal mean) and
    scale and translation from their centres. Returns residuals in metres and degrees.
    """
    reg = {rec.images[i].name: i for i in rec.reg_image_ids()}
    ref = reference_poses(sorted(reg), scene)
    if len(ref) < 3:
        raise InputError(f"--align-to {scene.root}: only {len(ref)} of {len(reg)} registered images match a scene "
                         "frame by name; need at least 3")
    names = sorted(ref)
    src = np.array([rec.images[reg[n]].projection_center() for n in names])
    tgt = np.array([camera_center(ref[n]) for n in names])
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = max_error_m
    sim = pycolmap.estimate_sim3d_robust(src, tgt, ransac)
    if sim is None:
        raise InputError(f"--align-to {scene.root}: no similarity transform fits the {len(names)} camera centres")
    tgt_from_src = sim["tgt_from_src"] if isinstance(sim, dict) else sim
    mask = np.asarray(sim.get("inlier_mask", np.ones(len(names), bool)) if isinstance(sim, dict)
                      else np.ones(len(names), bool), bool)
    if mask.sum() < 3:
        raise InputError(f"--align-to {scene.root}: only {int(mask.sum())} of {len(names)} camera centres agree "
                         f"within {max_error_m} m")
    # Rotation: R = R_ref^T R_model for every inlier (model world -> reference world), averaged.
    R_sum = np.zeros((3, 3))
    for n, ok in zip(names, mask):
        if ok:
            R_sum += ref[n][:3, :3].T @ from_rigid3d(rec.images[reg[n]].cam_from_world())[:3, :3]
    U, _, Vt = np.linalg.svd(R_sum)
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    a, b = src[mask] @ R.T, tgt[mask]
    a0, b0 = a - a.mean(0), b - b.mean(0)
    scale = float((a0 * b0).sum() / (a0 * a0).sum())
    t = b.mean(0) - scale * a.mean(0)
    rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), t))
    errs = np.array([pose_error(from_rigid3d(rec.images[reg[n]].cam_from_world()), ref[n]) for n in names])
    return {
        "reference": str(scene.root), "matched_images": len(names), "inliers": int(mask.sum()),
        "ransac_max_error_m": max_error_m, "scale": scale,
        "sim3_centres_only_scale": float(tgt_from_src.scale),
        "center_error_m": {"median": float(np.median(errs[:, 0])), "mean": float(errs[:, 0].mean()),
                           "max": float(errs[:, 0].max())},
        "rotation_error_deg": {"median": float(np.degrees(np.median(errs[:, 1]))),
                               "mean": float(np.degrees(errs[:, 1].mean())), "max": float(np.degrees(errs[:, 1].max()))},
    }


# --- undistortion --------------------------------------------------------------------------------

def needs_undistortion(rec: pycolmap.Reconstruction) -> bool:
    return any(c.model_name not in UNDISTORTED_MODELS for c in rec.cameras.values())


def undistort(sfm_dir: Path, image_root: Path, out_dir: Path) -> pycolmap.Reconstruction:
    """Undistorted images and a pinhole model (points2D moved with them) in ``out_dir`` (temp + rename)."""
    status(f"      undistorting images into {out_dir} ...")
    tmp = out_dir.with_name(out_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    pycolmap.undistort_images(tmp, sfm_dir, image_root)
    replace_dir(tmp, out_dir)
    return pycolmap.Reconstruction(out_dir / "sparse")


def replace_dir(src: Path, dst: Path) -> None:
    """Put ``src`` at ``dst``; an old ``dst`` is moved aside first and removed last."""
    old = dst.with_name(dst.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if dst.exists():
        os.replace(dst, old)
    os.replace(src, dst)
    shutil.rmtree(old, ignore_errors=True)
