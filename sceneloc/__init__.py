"""sceneloc: visual relocalization by scene coordinate regression.

The API mirrors the CLI: ``map_images`` (map), ``train`` (train), ``Localizer`` (localize),
``run_benchmark`` (benchmark). Imports are lazy so that ``import sceneloc`` stays light.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "map_images": "sceneloc.mapping.build", "MapResult": "sceneloc.mapping.build", "load_map": "sceneloc.mapping.build",
    "MapData": "sceneloc.mapping.build",
    "train": "sceneloc.training.trainer", "TrainResult": "sceneloc.training.trainer",
    "Localizer": "sceneloc.localization.localizer", "LocalizationResult": "sceneloc.localization.localizer",
    "run_benchmark": "sceneloc.benchmark.run",
    "synth_scene": "sceneloc.scenes.synthetic", "load_scene": "sceneloc.scenes.sevenscenes",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sceneloc' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
