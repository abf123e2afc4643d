"""sceneloc: visual relocalization by scene coordinate regression.

The API mirrors the CLI: ``synth_scene`` (synth), ``map_images`` (map), ``train`` (train), ``Localizer``
(localize), ``export_point_cloud`` (export), ``run_benchmark`` (benchmark). Imports are lazy so that
``import sceneloc`` stays light (no torch until a network is needed; tests/test_package.py checks it).
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "synth_scene": "sceneloc.scenes.synthetic", "load_scene": "sceneloc.scenes.detect",
    "map_images": "sceneloc.mapping.build", "MapResult": "sceneloc.mapping.build",
    "MapConfig": "sceneloc.mapping.config",
    "load_map": "sceneloc.mapping.map_folder", "MapData": "sceneloc.mapping.map_folder",
    "train": "sceneloc.training.trainer", "TrainConfig": "sceneloc.training.config",
    "TrainResult": "sceneloc.training.trainer",
    "Localizer": "sceneloc.localization.localizer", "LocalizationResult": "sceneloc.localization.localizer",
    "LocalizerConfig": "sceneloc.localization.config",
    "run_benchmark": "sceneloc.benchmark.run",
    "export_point_cloud": "sceneloc.network.export",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sceneloc' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
