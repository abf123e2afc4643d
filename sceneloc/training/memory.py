"""How many training views fit a memory budget, decided before any view is loaded.

Training holds each view it uses in memory (grayscale image, depth map or SfM rasters) and puts every output
cell of it into the feature buffer once per pass (bf16 features and each cell's geometry). That is about 1.8 MB
a view at 320x240 with two passes; 7-Scenes' 7,000 views would need 13 GB. A scene with more views than the
budget holds trains on an evenly spread subset: training touches a few thousand crops and buffer views in its
minutes anyway, so beyond a thousand or so views more of them add loading time, not accuracy
(docs/experiments/2026-12-21_scenes-of-real-size.md).
"""
from __future__ import annotations

import os
from pathlib import Path

from sceneloc.errors import InputError
from sceneloc.network.model import OUTPUT_STRIDE

# of the machine's memory (or its cgroup's limit): 15% is 3.5 GB on a 24 GB machine, under the 4 GB a 7,000-view
# scene may take there (issue 34)
DEFAULT_SHARE = 0.15
# what a training process holds before its views: Python, torch, pycolmap, OpenCV, the network and its optimiser,
# the encoder's activations of a batch (measured: docs/experiments/2026-12-21_scenes-of-real-size.md)
FIXED_BYTES = 900 * 2**20
MIN_VIEWS = 8  # fewer cannot train a network (nor hold out views to validate it)
FEATURE_CHANNELS = 256
# per buffer cell beyond its features: buffer frame/uv/target/depth (40 bytes) and the cell's geometry on the
# device (centre, ray, length, focal, target, depth in float32, frame and uv: 72 bytes)
CELL_EXTRA_BYTES = 112


def machine_memory_bytes() -> int:
    """Physical memory, or the cgroup's limit where that is lower (a container's share of the machine)."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(path).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and 0 < int(text) < total:
            total = int(text)
    return total


def budget_bytes(memory_gb: float | None) -> int:
    """The training's budget: ``memory_gb`` gigabytes, or :data:`DEFAULT_SHARE` of the machine's memory."""
    if memory_gb is None:
        return int(DEFAULT_SHARE * machine_memory_bytes())
    if not memory_gb > 0:
        raise InputError(f"train: --memory-gb must be positive, got {memory_gb}")
    return int(memory_gb * 2**30)


def view_bytes(width: int, height: int, supervision: str, passes: int) -> int:
    """Memory one training view costs at ``width`` x ``height``: its image, its targets and its buffer cells."""
    image = width * height
    if supervision == "depth":
        targets = 2 * width * height  # uint16 millimetres
    elif supervision == "sfm":
        cells4 = (width // 4 + 1) * (height // 4 + 1)
        targets = cells4 * (12 + 4)  # SfM point per 4x4 pixels: xyz float32 and its row
    else:
        targets = 0
    cells = (width // OUTPUT_STRIDE) * (height // OUTPUT_STRIDE)
    buffer = max(1, passes) * cells * (2 * FEATURE_CHANNELS + CELL_EXTRA_BYTES)
    return image + targets + buffer + 40_000  # the view check's corners and descriptors


def views_that_fit(source: str | Path, n_views: int, width: int, height: int, supervision: str, passes: int,
                   memory_gb: float | None) -> int:
    """How many of ``n_views`` training views fit the budget (all of them where they do).

    Raises InputError, before anything is loaded, where not even :data:`MIN_VIEWS` fit."""
    budget = budget_bytes(memory_gb)
    per_view = view_bytes(width, height, supervision, passes)
    fit = (budget - FIXED_BYTES) // per_view
    need = min(n_views, MIN_VIEWS)
    if fit < need:
        least = (FIXED_BYTES + need * per_view) / 2**30
        raise InputError(f"{source}: training at {width}x{height} needs at least {least:.2f} GB "
                         f"({need} views of {per_view / 2**20:.1f} MB and {FIXED_BYTES / 2**30:.2f} GB for the "
                         f"network); the budget is {budget / 2**30:.2f} GB (--memory-gb)")
    return int(min(n_views, fit))
