"""A synthetic building: several synthetic rooms side by side in one map frame, one 7-Scenes-format scene.

Each room is :func:`sceneloc.scenes.synthetic.make_room` of its own seed (room k: seed ``seed + k``, so a
building of one room is that room), walls closed, on a grid ``ROOM_SPACING_M`` apart; its sequences are
rendered as that room's and their poses moved to its place. Coverage then grows with the frames, as it does
in a real building, where more laps of one room only add density (benchmarks/bench_scale.py).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from sceneloc.errors import InputError
from sceneloc.scenes.sevenscenes import read_intrinsics, write_matrix, write_scene_files
from sceneloc.scenes.synthetic import synth_scene

ROOM_SPACING_M = 6.0  # rooms are about 4 x 4 m: 2 m between walls


def room_offsets(rooms: int) -> np.ndarray:
    """(rooms, 3) translation of each room: a grid as square as the count allows, row by row."""
    cols = math.ceil(math.sqrt(rooms))
    return np.array([[ROOM_SPACING_M * (k % cols), ROOM_SPACING_M * (k // cols), 0.0] for k in range(rooms)])


def synth_building(out: str | Path, rooms: int, frames: int = 300, train_seqs: int = 2, test_seqs: int = 1,
                   test_frames: int | None = None, width: int = 640, height: int = 480, seed: int = 0,
                   overwrite: bool = False, progress: bool = True, supersample: int = 1) -> Path:
    """Render ``rooms`` rooms of ``train_seqs`` + ``test_seqs`` sequences each into one scene at ``out``
    (written beside it and renamed at the end). Sequences run room by room: room k's are
    ``seq-{k * (train_seqs + test_seqs) + 1:02d}`` on."""
    out = Path(out)
    if rooms < 1:
        raise InputError(f"synth: a building needs at least one room, got {rooms}")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise InputError(f"{out}: folder exists and is not empty (pass --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    seqs = train_seqs + test_seqs
    offsets = room_offsets(rooms)
    try:
        train_ids, test_ids = [], []
        for k in range(rooms):
            room_dir = synth_scene(tmp / f"room-{k}", frames=frames, train_seqs=train_seqs, test_seqs=test_seqs,
                                   width=width, height=height, seed=seed + k, test_frames=test_frames,
                                   progress=progress, supersample=supersample)
            for s in range(seqs):
                dst = tmp / f"seq-{k * seqs + s + 1:02d}"
                os.replace(room_dir / f"seq-{s + 1:02d}", dst)
                for pose_file in dst.glob("*.pose.txt"):
                    world_from_cam = np.loadtxt(pose_file, dtype=np.float64)
                    world_from_cam[:3, 3] += offsets[k]
                    write_matrix(pose_file, world_from_cam)
                (train_ids if s < train_seqs else test_ids).append(k * seqs + s)
            if k == 0:
                K = read_intrinsics(room_dir / "intrinsics.txt")
            shutil.rmtree(room_dir)
        write_scene_files(tmp, train_ids, test_ids, K, depth_K=K)
        meta = {"generator": "sceneloc.scenes.building", "rooms": rooms, "seed": seed, "frames_per_sequence": frames,
                "train_sequences_per_room": train_seqs, "test_sequences_per_room": test_seqs,
                "test_frames": test_frames or frames, "width": width, "height": height,
                "room_offsets_m": offsets.tolist(), "supersample": supersample}
        (tmp / "synth.json").write_text(json.dumps(meta, indent=2) + "\n")
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
