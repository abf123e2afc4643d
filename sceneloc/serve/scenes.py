"""The scenes a service answers for: one model file each, loaded once (with the CLI's ``weights_only`` checks)."""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from sceneloc.errors import InputError
from sceneloc.localization.localizer import Localizer
from sceneloc.network.model_file import folder_model_files

SCENE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")  # a URL path segment as it is, no escaping


@dataclass
class Scene:
    """A scene's name (its model file's stem), its localizer and what ``GET /v1/scenes`` says about it."""

    name: str
    path: Path
    localizer: Localizer

    def describe(self) -> dict:
        """Sizes and model metadata; nothing that names the server's files beyond the model's file name."""
        model = self.localizer.model
        meta = model.meta
        training = meta.get("training") or {}
        w, h = model.train_size
        return {"name": self.name, "model": self.path.name, "width": int(w), "height": int(h),
                "map_bytes": self.path.stat().st_size, "precision": self.localizer.precision,
                "refine": self.localizer.refine, "keyframes": len(model.keyframes) if model.keyframes else 0,
                "metadata": {"sceneloc_version": meta.get("sceneloc_version"), "supervision": meta.get("supervision"),
                             "arch": meta.get("arch"), "training_seconds": training.get("seconds"),
                             "training_iterations": training.get("iterations"),
                             "training_frames": training.get("frames"), "int8": bool(meta.get("int8")),
                             "map_cameras": len(meta.get("cameras") or [])}}


def model_files(model_or_dir: str | Path) -> list[Path]:
    """The model file given, or every complete model file in the folder given (sorted; checked by content, a
    warning line for each other ``*.pt*`` file: :func:`~sceneloc.network.model_file.folder_model_files`);
    InputError where there is none or a name is not a usable scene name."""
    p = Path(model_or_dir)
    if p.is_dir():
        files = folder_model_files(p)
    elif p.is_file():
        files = [p]
    else:
        raise InputError(f"{p}: no such model file or folder")
    for f in files:
        if not SCENE_NAME.match(f.stem):
            raise InputError(f"{f}: {f.stem!r} cannot name a scene (letters, digits, '_', '.', '-'; at most 64)")
    return files


def load_scenes(model_or_dir: str | Path, device: str = "auto", precision: str = "auto", refine: str = "auto",
                threshold_px: float | None = None) -> dict[str, Scene]:
    """Every scene of ``model_or_dir`` by name, each model loaded once; InputError on any file that is not a
    sceneloc model (a pickle that would run code included: the files load with ``weights_only=True``)."""
    scenes = {}
    for f in model_files(model_or_dir):
        kw = {} if threshold_px is None else {"threshold_px": threshold_px}
        # "refine auto" on a folder: each model refines with its keyframes where it has them
        scenes[f.stem] = Scene(f.stem, f, Localizer(f, device=device, precision=precision, refine=refine, **kw))
    return scenes
