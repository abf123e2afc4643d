"""Where training views come from: a 7-Scenes-format scene (its training split, depth where present) or a
``sceneloc map`` folder (registered images, their poses, and SfM points with tracks)."""
from __future__ import annotations

import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from sceneloc.errors import InputError
from sceneloc.geometry import scale_intrinsics
from sceneloc.mapping.build import known_pose_options, map_images
from sceneloc.mapping.map_folder import load_map, map_lenses
from sceneloc.scenes.detect import is_scene_folder, load_scene
from sceneloc.scenes.sevenscenes import read_color
from sceneloc.training.coverage import evenly_spaced
from sceneloc.training.memory import views_that_fit
from sceneloc.training.trainset import SPARSE_CELL, TrainingSet, gray, resize, training_size


def _subset(source: Path, n: int, size: tuple[int, int], supervision: str, passes: int, memory_gb: float | None,
            progress: bool) -> np.ndarray:
    """Indices of the views to load: all of them, or an evenly spread subset where they would not fit the
    memory budget (:mod:`sceneloc.training.memory`; raises before loading where not even a few fit)."""
    keep = views_that_fit(source, n, size[0], size[1], supervision, passes, memory_gb)
    if keep < n and progress:
        tqdm.write(f"train: {keep} of {n} training views, evenly spread, fit the memory budget "
                   "(--memory-gb); keyframes still cover all of them", file=sys.stderr)
    return evenly_spaced(n, keep)


def from_map_folder(root: Path, supervision: str = "auto", scale: float | None = 1.0, target_width: int = 320,
                    progress: bool = True, passes: int = 2, memory_gb: float | None = None) -> TrainingSet:
    """Registered images of a map, resized to one size; SfM points rasterised per view, tracks kept (as many
    views as fit the memory budget, evenly spread)."""
    m = load_map(root)
    regs = [i for i, im in enumerate(m.images) if im.registered]
    if len(regs) < 2:
        raise InputError(f"{root}: the map has {len(regs)} registered images; training needs at least 2")
    if supervision == "auto":
        supervision = "sfm" if len(m.xyz) else "none"
    if supervision == "depth":
        raise InputError(f"{root}: a map folder has no depth maps; use --supervision sfm or none "
                         "(or train on the 7-Scenes scene itself)")
    first = m.images[regs[0]]
    W, H = training_size(first.width, first.height, scale, target_width)
    in_source = len(regs)
    regs = [regs[i] for i in _subset(root, len(regs), (W, H), supervision, passes, memory_gb, progress)]

    def load(i):
        im = m.images[i]
        rgb = read_color(im.path)
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        if (g.shape[1], g.shape[0]) != (im.width, im.height):
            raise InputError(f"{im.path}: image is {g.shape[1]}x{g.shape[0]}, its camera in map.json "
                             f"{im.width}x{im.height}")
        if (g.shape[1], g.shape[0]) != (W, H):
            g = cv2.resize(g, (W, H), interpolation=cv2.INTER_AREA)
        return g, scale_intrinsics(im.K, W / im.width, H / im.height)

    with ThreadPoolExecutor(2) as pool:
        loaded = list(tqdm(pool.map(load, regs), total=len(regs), desc="train: loading views", unit="view",
                           disable=not progress))
    frame_of = {img_idx: f for f, img_idx in enumerate(regs)}
    row_of = m.point_index()
    h, w = H // SPARSE_CELL + 1, W // SPARSE_CELL + 1
    sparse_xyz = np.full((len(regs), h, w, 3), np.nan, np.float32)
    sparse_id = np.full((len(regs), h, w), -1, np.int32)
    Ks = np.stack([K for _, K in loaded])
    for f, i in enumerate(regs):
        im = m.images[i]
        sx, sy = Ks[f][0, 0] / im.K[0, 0], Ks[f][1, 1] / im.K[1, 1]
        rows = np.array([row_of[int(p)] for p in im.point_ids], np.int64)
        if not len(rows):
            continue
        u = np.clip((im.keypoints_xy[:, 0] * sx / SPARSE_CELL).astype(int), 0, w - 1)
        v = np.clip((im.keypoints_xy[:, 1] * sy / SPARSE_CELL).astype(int), 0, h - 1)
        sparse_xyz[f][v, u] = m.xyz[rows]
        sparse_id[f][v, u] = rows
    # tracks as CSR over point rows: for each point its views (training frame index) and pixel there
    obs_frame, obs_uv, ptr = [], [], [0]
    for track in m.tracks:
        for img_idx, obs_idx in track:
            f = frame_of.get(int(img_idx))
            if f is None:
                continue
            im = m.images[int(img_idx)]
            obs_frame.append(f)
            obs_uv.append(im.keypoints_xy[int(obs_idx)] * [Ks[f][0, 0] / im.K[0, 0], Ks[f][1, 1] / im.K[1, 1]])
        ptr.append(len(obs_frame))
    tracks = {"ptr": np.array(ptr, np.int64), "frame": np.array(obs_frame, np.int64),
              "uv": np.array(obs_uv, np.float64).reshape(-1, 2)}
    return TrainingSet(images=[g for g, _ in loaded], Ks=Ks,
                       cam_from_world=np.stack([m.images[i].cam_from_world for i in regs]),
                       names=[m.images[i].name for i in regs], supervision=supervision,
                       sparse_xyz=sparse_xyz, sparse_id=sparse_id, tracks=tracks, cameras=map_lenses(m),
                       views_in_source=in_source)


def from_scene(root: Path, supervision: str = "auto", scale: float | None = 1.0, target_width: int = 320,
               progress: bool = True, passes: int = 2, memory_gb: float | None = None) -> TrainingSet:
    """Training split of a scene (any layout: scenes.detect); the lens its frames were undistorted through goes
    into ``cameras``."""
    scene = load_scene(root)
    frames = scene.train
    if not frames:
        raise InputError(f"{root}: the scene has no training frames (TrainSplit.txt missing or empty)")
    has_depth = scene.train_has_depth
    if supervision == "auto":
        supervision = "depth" if has_depth else "sfm"
    if supervision == "depth" and not has_depth:
        missing = sum(f.depth_path is None for f in frames)
        raise InputError(f"{root}: --supervision depth, but {missing} of {len(frames)} training frames have no depth")
    if supervision == "sfm":
        ts = triangulated(root, scene.width, scene.height, scale, target_width, progress, passes, memory_gb)
        ts.cameras = scene.lenses()  # the map saw the undistorted frames: queries from the raw lens are undistorted
        return ts

    size = training_size(scene.width, scene.height, scale, target_width)
    in_source = len(frames)
    frames = [frames[i] for i in _subset(root, len(frames), size, supervision, passes, memory_gb, progress)]

    def load(f):
        rgb = scene.load_color(f)
        if rgb.shape[:2] != (scene.height, scene.width):
            raise InputError(f"{f.color_path}: image is {rgb.shape[1]}x{rgb.shape[0]}, the scene's first frame "
                             f"{scene.width}x{scene.height}")
        g = resize(gray(rgb), size, cv2.INTER_AREA)
        if supervision != "depth":
            return g, None
        d = resize(scene.load_depth(f), size, cv2.INTER_NEAREST)
        return g, np.clip(np.round(d * 1000), 0, 65535).astype(np.uint16)

    with ThreadPoolExecutor(2) as pool:
        loaded = list(tqdm(pool.map(load, frames), total=len(frames), desc="train: loading views", unit="view",
                           disable=not progress))
    K = scale_intrinsics(scene.K, size[0] / scene.width, size[1] / scene.height)
    return TrainingSet(images=[g for g, _ in loaded], Ks=np.repeat(K[None], len(frames), 0),
                       cam_from_world=np.stack([f.cam_from_world for f in frames]), names=[f.name for f in frames],
                       supervision=supervision,
                       depth_mm=np.stack([d for _, d in loaded]) if supervision == "depth" else None,
                       cameras=scene.lenses(),  # a lens the scene undistorts (TUM): queries from it are undistorted
                       views_in_source=in_source)


def triangulated(root: Path, width: int, height: int, scale: float | None = 1.0, target_width: int = 320,
                 progress: bool = True, passes: int = 2, memory_gb: float | None = None) -> TrainingSet:
    """The training split of a scene with SIFT points triangulated from its known poses (pycolmap, as ``sceneloc
    map SCENE MAP --poses-from SCENE`` with the SIFT baseline's options does) as targets, and their tracks for the
    multi-view loss: 3D supervision for a scene without depth maps. The map is built in a temporary folder; its
    time is ``triangulation_s``."""
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="sceneloc-triangulation-") as tmp:
        map_dir = Path(tmp) / "map"
        map_images(root, map_dir, poses_from=root, progress=progress, **known_pose_options(width, height))
        ts = from_map_folder(map_dir, supervision="sfm", scale=scale, target_width=target_width, progress=progress,
                             passes=passes, memory_gb=memory_gb)
    ts.cameras = []  # the scene's own pinhole camera: nothing for queries to undistort
    ts.triangulation_s = round(time.perf_counter() - t0, 1)
    return ts


def load_training_set(source: str | Path, supervision: str = "auto", scale: float | None = 1.0,
                      target_width: int = 320, progress: bool = True, passes: int = 2,
                      memory_gb: float | None = None) -> TrainingSet:
    """Training views of a scene or map folder, at ``scale`` (None: about ``target_width`` pixels wide): as many
    as fit ``memory_gb`` (None: a share of the machine's memory) with ``passes`` buffer copies each."""
    source = Path(source)
    if not source.is_dir():
        raise InputError(f"{source}: no such folder")
    if (source / "map.json").exists():
        return from_map_folder(source, supervision=supervision, scale=scale, target_width=target_width,
                               progress=progress, passes=passes, memory_gb=memory_gb)
    if is_scene_folder(source):
        return from_scene(source, supervision=supervision, scale=scale, target_width=target_width, progress=progress,
                          passes=passes, memory_gb=memory_gb)
    raise InputError(f"{source}: neither a 7-Scenes-format scene nor a `sceneloc map` folder (no map.json)")
