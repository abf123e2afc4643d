"""What the trainer reads: images, cameras, poses and 3D targets of a scene's training views.

Targets come from depth maps (7-Scenes or synthetic; dense) or from SfM points of a ``sceneloc map``
folder (sparse, with tracks for the multi-view loss). Both are looked up per output cell by the source
pixel the cell stands for, so augmentation never has to touch them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from sceneloc.geometry import camera_center

SPARSE_CELL = 4  # SfM points are rasterised on a grid of this many pixels


@dataclass
class TrainingSet:
    images: list[np.ndarray]  # grayscale uint8 (H, W), all the same size
    Ks: np.ndarray  # (N, 3, 3) at training resolution
    cam_from_world: np.ndarray  # (N, 4, 4)
    names: list[str]
    supervision: str  # "depth" | "sfm" | "none"
    depth_mm: np.ndarray | None = None  # (N, H, W) uint16 millimetres, 0 = invalid
    sparse_xyz: np.ndarray | None = None  # (N, H/4, W/4, 3) float32, NaN where no point
    sparse_id: np.ndarray | None = None  # (N, H/4, W/4) int32 row of the point (tracks), -1 where none
    tracks: dict = field(default_factory=dict)  # ptr, frame, uv (CSR over point ids)
    # a map folder's lenses (mapping.map_folder.map_lenses): recorded in the model file, so that queries from
    # those cameras are undistorted as these views were
    cameras: list[dict] = field(default_factory=list)
    views_in_source: int = 0  # training views the scene or map has; more than ``images`` where they did not fit
    triangulation_s: float = 0.0  # a scene without depth: seconds spent triangulating its SIFT points (sources.py)

    @property
    def centers(self) -> np.ndarray:
        return np.array([camera_center(T) for T in self.cam_from_world])

    def reference_K(self) -> np.ndarray:
        return self.Ks[0]

    def camera_tensors(self, device) -> tuple[torch.Tensor, ...]:
        R = torch.tensor(self.cam_from_world[:, :3, :3], dtype=torch.float32, device=device)
        t = torch.tensor(self.cam_from_world[:, :3, 3], dtype=torch.float32, device=device)
        Kinv = torch.tensor(np.linalg.inv(self.Ks), dtype=torch.float32, device=device)
        focal = torch.tensor(np.sqrt(self.Ks[:, 0, 0] * self.Ks[:, 1, 1]), dtype=torch.float32, device=device)
        return R, t, Kinv, focal

    def targets_at(self, frame: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """3D world targets (n, 3; NaN where none) and their camera depths (n,) at source pixels."""
        n = len(frame)
        target = np.full((n, 3), np.nan, np.float32)
        depth = np.ones(n, np.float32)
        if self.supervision == "depth":
            _, H, W = self.depth_mm.shape
            ui = np.clip(uv[:, 0].astype(int), 0, W - 1)
            vi = np.clip(uv[:, 1].astype(int), 0, H - 1)
            d = self.depth_mm[frame, vi, ui].astype(np.float32) / 1000.0
            ok = d > 0
            # world = d R^T K^-1 (u, v, 1) + centre, with R^T K^-1 once per view: a buffer holds about a million
            # cells, and inverting and gathering their 4x4 poses one by one took 5-6 s of a 2-minute build
            R, f = self.cam_from_world[:, :3, :3], frame[ok]
            M = np.take(np.einsum("nji,njk->nik", R, np.linalg.inv(self.Ks)).astype(np.float32), f, axis=0)
            centre = np.take(-np.einsum("nji,nj->ni", R, self.cam_from_world[:, :3, 3]).astype(np.float32), f, axis=0)
            u, v = uv[ok, 0:1].astype(np.float32), uv[ok, 1:2].astype(np.float32)
            target[ok] = (M[:, :, 0] * u + M[:, :, 1] * v + M[:, :, 2]) * d[ok, None] + centre
            depth[ok] = d[ok]
        elif self.supervision == "sfm":
            _, h, w = self.sparse_id.shape
            ui = np.clip((uv[:, 0] / SPARSE_CELL).astype(int), 0, w - 1)
            vi = np.clip((uv[:, 1] / SPARSE_CELL).astype(int), 0, h - 1)
            target[:] = self.sparse_xyz[frame, vi, ui]
            ok = np.isfinite(target[:, 0])
            z_row = np.take(self.cam_from_world[:, 2, :], frame[ok], axis=0)  # only the row that gives camera depth
            depth[ok] = np.einsum("nj,nj->n", z_row[:, :3], target[ok]) + z_row[:, 3]
        return target, depth

    def track_views(self, frame: np.ndarray, uv: np.ndarray, rng: np.random.Generator):
        """For cells on an SfM point: (cell index, another view of that point, its pixel there)."""
        if self.sparse_id is None or not len(self.tracks.get("frame", ())):
            return None
        _, h, w = self.sparse_id.shape
        ui = np.clip((uv[:, 0] / SPARSE_CELL).astype(int), 0, w - 1)
        vi = np.clip((uv[:, 1] / SPARSE_CELL).astype(int), 0, h - 1)
        rows = self.sparse_id[frame, vi, ui].astype(np.int64)
        cells = np.nonzero(rows >= 0)[0]
        if not len(cells):
            return None
        ptr = self.tracks["ptr"]
        start, count = ptr[rows[cells]], ptr[rows[cells] + 1] - ptr[rows[cells]]
        pick = start + (rng.random(len(cells)) * count).astype(np.int64)
        return cells, self.tracks["frame"][pick], self.tracks["uv"][pick]

    def _sample_targets(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng(0)
        H, W = self.images[0].shape
        frame = rng.integers(0, len(self.images), n)
        uv = np.stack([rng.uniform(0, W, n), rng.uniform(0, H, n)], 1)
        target, depth = self.targets_at(frame, uv)
        ok = np.isfinite(target[:, 0])
        return target[ok].astype(np.float64), depth[ok]

    def sample_points(self, n: int) -> np.ndarray:
        """Up to n 3D target points, for the scene's centre and scale (none without supervision)."""
        return self._sample_targets(n)[0] if self.supervision != "none" else np.zeros((0, 3))

    def typical_depth(self) -> float:
        """Median target depth (camera to the scene point it sees); 2 m (a room) without 3D targets."""
        if self.supervision == "none":
            return 2.0
        if self.supervision == "sfm":
            # SfM points cover a few cells of a view: random pixels miss them (8 Strecha views gave under 50
            # hits in 5000), so take every cell that holds one
            frame, vi, ui = np.nonzero(self.sparse_id >= 0)
            xyz = self.sparse_xyz[frame, vi, ui].astype(np.float64)
            z_row = self.cam_from_world[frame, 2, :]
            d = np.einsum("nj,nj->n", z_row[:, :3], xyz) + z_row[:, 3]
        else:
            d = self._sample_targets(5000)[1]
        d = d[np.isfinite(d) & (d > 0)]
        return float(np.median(d)) if len(d) >= 50 else 2.0


def training_size(width: int, height: int, scale: float | None, target_width: int) -> tuple[int, int]:
    """Training image size: ``scale`` times the image, or (None) about ``target_width`` wide, never larger."""
    s = min(1.0, target_width / width) if scale is None else scale
    return max(8, int(round(width * s))), max(8, int(round(height * s)))


def resize(img: np.ndarray, size: tuple[int, int], interp) -> np.ndarray:
    if (img.shape[1], img.shape[0]) == size:
        return img
    return cv2.resize(img, size, interpolation=interp)


def gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


