"""``sceneloc export``: what a model believes the scene looks like, as a coloured point cloud (PLY).

Each output cell of the network gives a world point; its colour is the image pixel it stands for. The
frames are those of a 7-Scenes-format scene (by default the one the model was trained on, from its
metadata), so the cloud can be overlaid on the scene's own geometry to see where the model is wrong.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from sceneloc.errors import InputError
from sceneloc.files import write_bytes_atomic
from sceneloc.network.model_file import load_model
from sceneloc.network.predict import predict_coords
from sceneloc.runtime import pick_device
from sceneloc.scenes.detect import load_scene


def scene_point_cloud(model, scene, max_frames: int = 100, split: str = "train") -> tuple[np.ndarray, np.ndarray]:
    """(xyz_n3 world metres, rgb_n3 uint8) predicted for up to ``max_frames`` frames spread over ``split``."""
    frames = scene.split(split) or scene.train + scene.test
    if not frames:
        raise InputError(f"{scene.root}: scene has no frames")
    pick = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))
    xyz_all, rgb_all = [], []
    for i in pick:
        rgb = scene.load_color(frames[i])
        xyz, uv = predict_coords(model, rgb, scene.K)
        h, w = rgb.shape[:2]
        # uv follows COLMAP's convention (pixel centres at +0.5): floor gives the pixel index
        col = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 1)
        row = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 1)
        ok = np.isfinite(xyz).all(1)
        xyz_all.append(xyz[ok])
        rgb_all.append(rgb[row[ok], col[ok]])
    return np.concatenate(xyz_all), np.concatenate(rgb_all)


def write_ply(path: Path, xyz_n3: np.ndarray, rgb_n3: np.ndarray) -> None:
    """Binary PLY with per-vertex colour, written via a temporary file and a rename."""
    path = Path(path)
    colors = np.concatenate([rgb_n3.astype(np.uint8), np.full((len(rgb_n3), 1), 255, np.uint8)], 1)
    data = trimesh.PointCloud(np.asarray(xyz_n3, np.float64), colors=colors).export(file_type="ply")
    write_bytes_atomic(path, data)


def export_point_cloud(model_path: str | Path, out: str | Path, scene: str | Path | None = None,
                       max_frames: int = 100, device: str = "auto", split: str = "train") -> int:
    """Write the model's view of ``scene`` (default: its training scene) to ``out`` (.ply). Returns the point count."""
    out = Path(out)
    if out.suffix.lower() != ".ply":
        raise InputError(f"{out}: the point cloud is written as PLY; name the file *.ply")
    if max_frames < 1:
        raise InputError(f"--max-frames {max_frames}: must be at least 1")
    model = load_model(model_path, pick_device(device))
    if scene is None:
        scene = model.meta.get("scene")
        if not scene:
            raise InputError(f"{model_path}: the model does not name its training scene; pass --scene SCENE")
        if not Path(scene).is_dir():
            raise InputError(f"{model_path}: its training scene {scene} is not here; pass --scene SCENE")
    xyz, rgb = scene_point_cloud(model, load_scene(Path(scene)), max_frames=max_frames, split=split)
    write_ply(out, xyz, rgb)
    return len(xyz)


