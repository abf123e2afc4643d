"""Which layout a folder is in (7-Scenes, 12-Scenes, Cambridge Landmarks, TUM RGB-D), and reading it with the right reader.

Every stage reads scenes through :func:`load_scene` and :func:`is_scene_folder` here, so the three layouts give
the same in-memory :class:`~sceneloc.scenes.sevenscenes.Scene`. A dataset root is a folder of scene folders of
any of these layouts (mixed layouts are allowed).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from sceneloc.errors import InputError
from sceneloc.scenes import cambridge, sevenscenes, tum, twelvescenes
from sceneloc.scenes.sevenscenes import Scene

LAYOUTS = ("7scenes", "12scenes", "cambridge", "tum")


def scene_layout(path: str | Path) -> str | None:
    """``"7scenes"``, ``"12scenes"``, ``"cambridge"``, ``"tum"``, or None when ``path`` is no scene folder."""
    path = Path(path)
    if tum.is_tum_scene(path):
        return "tum"
    if sevenscenes.is_scene_folder(path):
        return "7scenes"
    if cambridge.is_cambridge_scene(path):
        return "cambridge"
    if twelvescenes.is_twelve_scene(path):
        return "12scenes"
    return None


def is_scene_folder(path: str | Path) -> bool:
    return scene_layout(path) is not None


def load_scene(root: str | Path, K: np.ndarray | None = None) -> Scene:
    """Read a scene folder of any of the three layouts; ``K`` overrides its colour intrinsics."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such folder")
    layout = scene_layout(root)
    if layout == "cambridge":
        return cambridge.load_cambridge(root, K)
    if layout == "12scenes":
        return twelvescenes.load_twelve(root, K)
    if layout == "7scenes":
        return sevenscenes.load_scene(root, K)
    if layout == "tum":
        return tum.load_tum(root, K)
    raise InputError(f"{root}: not a scene folder (no TrainSplit.txt/TestSplit.txt of 7-Scenes, "
                     "dataset_train.txt/dataset_test.txt of Cambridge Landmarks, info.txt + data/ of 12-Scenes, "
                     "or rgb.txt + groundtruth.txt of TUM RGB-D)")


def list_scenes(root: str | Path) -> list[Path]:
    """A scene folder itself, or the scene folders inside a dataset root (sorted by name)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such folder")
    if is_scene_folder(root):
        return [root]
    scenes = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and is_scene_folder(p))
    if not scenes:
        raise InputError(f"{root}: neither a scene folder (7-Scenes, 12-Scenes, Cambridge Landmarks or TUM RGB-D "
                         "layout) nor a "
                         "folder of scenes")
    return scenes


def describe_layouts(root: str | Path) -> dict[str, str]:
    """``{scene name: layout}`` of a scene folder or dataset root."""
    return {p.name: scene_layout(p) for p in list_scenes(root)}
