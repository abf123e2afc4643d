"""``sceneloc info``: what a scene folder, dataset root, map folder or model file contains."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sceneloc.errors import InputError
from sceneloc.geometry import camera_center
from sceneloc.mapping.map_folder import describe_map
from sceneloc.network.model_file import describe_model  # a model file
from sceneloc.scenes.detect import is_scene_folder, list_scenes, load_scene, scene_layout


def describe_scene(root: Path) -> dict:
    scene = load_scene(root)
    info = {"layout": scene_layout(root), **scene.summary()}
    centers = np.array([camera_center(f.cam_from_world) for f in scene.train + scene.test])
    info["camera_centers_min_m"] = centers.min(0).round(3).tolist()
    info["camera_centers_max_m"] = centers.max(0).round(3).tolist()
    if (Path(root) / "synth.json").exists():
        info["synthetic"] = json.loads((Path(root) / "synth.json").read_text())
    return info


def describe(path: str | Path) -> dict:
    """A plain dict describing ``path`` (what ``sceneloc info`` prints)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.is_file():
        return describe_model(path)
    if (path / "map.json").exists():
        return describe_map(path)
    if is_scene_folder(path):
        return describe_scene(path)
    return {"dataset": str(path), "scenes": {p.name: describe_scene(p) for p in list_scenes(path)}}


def add_parser(sub) -> None:
    p = sub.add_parser("info", help="describe a scene, dataset, map or model",
                       description="Print what a scene folder, dataset root, map folder or model file contains.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("path")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=run)


def _print(d: dict, indent: int = 0) -> None:
    for k, v in d.items():
        if isinstance(v, dict):
            print(" " * indent + f"{k}:")
            _print(v, indent + 2)
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):  # e.g. a model's map cameras
            print(" " * indent + f"{k}:")
            for i, x in enumerate(v):
                print(" " * (indent + 2) + f"[{i}]")
                _print(x, indent + 4)
        else:
            print(" " * indent + f"{k}: {v}")


def run(args) -> int:
    d = describe(args.path)
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        _print(d)
    return 0
