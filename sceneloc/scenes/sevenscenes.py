"""Reading scenes in the 7-Scenes layout (see docs/formats/7scenes_layout.md).

A scene folder holds ``seq-XX/frame-XXXXXX.color.{png,jpg}``, optional ``.depth.png`` (uint16 mm,
0 and 65535 invalid) and ``.pose.txt`` (4x4 world_from_cam), ``TrainSplit.txt`` / ``TestSplit.txt``
(``sequence1`` means ``seq-01``), and optionally ``intrinsics.txt`` (colour 3x3 K) and
``depth_intrinsics.txt`` (depth 3x3 K). A dataset root holds several scene folders.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sceneloc.errors import InputError
from sceneloc.geometry import intrinsics_matrix, invert_rigid, is_rigid, orthonormalize

SEVEN_SCENES_COLOR_F = 525.0
SEVEN_SCENES_DEPTH_F = 585.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_FRAME_RE = re.compile(r"^(frame-\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)


@dataclass
class Frame:
    """One frame of a scene. ``name`` keeps the sequence, e.g. ``seq-01/frame-000000``."""

    name: str
    color_path: Path
    world_from_cam: np.ndarray
    depth_path: Path | None = None
    timestamp: float | None = None  # seconds, where the layout has them (TUM RGB-D)

    @property
    def cam_from_world(self) -> np.ndarray:
        return invert_rigid(self.world_from_cam)


@dataclass
class Scene:
    """A scene in the 7-Scenes layout: colour intrinsics, image size and the two splits."""

    root: Path
    K: np.ndarray
    width: int
    height: int
    train: list[Frame] = field(default_factory=list)
    test: list[Frame] = field(default_factory=list)
    depth_K: np.ndarray | None = None
    depth_registered: bool = False

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def train_has_depth(self) -> bool:
        """Whether every training frame has a depth map (what depth supervision and lifted keyframes need)."""
        return bool(self.train) and all(f.depth_path is not None for f in self.train)

    def split(self, which: str) -> list[Frame]:
        if which not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', not {which!r}")
        return self.train if which == "train" else self.test

    def load_color(self, frame: Frame) -> np.ndarray:
        """RGB uint8 (h, w, 3)."""
        return read_color(frame.color_path)

    def load_depth(self, frame: Frame) -> np.ndarray | None:
        """Depth in metres registered to the colour camera (0 = invalid), or None without depth.

        Synthetic scenes (``depth_intrinsics.txt`` equal to the colour K) are registered already. Real
        7-Scenes depth comes from another camera (f=585): sceneloc re-projects it into the colour camera,
        ignoring the small baseline between the two sensors (the approximation DSAC* uses too).
        """
        if frame.depth_path is None:
            return None
        depth = read_depth(frame.depth_path)
        if self.depth_registered:
            return depth
        return register_depth(depth, self.depth_K, self.K, self.width, self.height)

    def lenses(self) -> list[dict]:
        """Lenses that :meth:`load_color` undistorts raw images of, as a model file's ``meta["cameras"]`` records
        them (queries from such a camera are then undistorted alike); none for pinhole layouts."""
        return []

    def summary(self) -> dict:
        return {
            "scene": str(self.root), "width": self.width, "height": self.height,
            "K": self.K.round(4).tolist(), "train_frames": len(self.train), "test_frames": len(self.test),
            "depth": all(f.depth_path is not None for f in self.train + self.test),
            "depth_registered": self.depth_registered,
        }


def read_color(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: cannot read image (missing, empty or not an image)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(path: Path) -> np.ndarray:
    """Depth PNG (uint16 mm) as float32 metres with 0 for invalid (0 and 65535)."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.ndim != 2 or d.dtype != np.uint16:
        raise InputError(f"{path}: not a 16-bit single-channel depth PNG")
    d = d.astype(np.float32)
    d[d >= 65535] = 0
    return d / 1000.0


def read_pose(path: Path) -> np.ndarray:
    """A 4x4 rigid world_from_cam from text; the rotation is re-orthonormalised (files keep few digits)."""
    try:
        T = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read pose ({e})") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{path}: pose must be a finite 4x4 matrix, got shape {T.shape}")
    if not is_rigid(T, tol=1e-2):
        raise InputError(f"{path}: pose is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    T[:3, :3] = orthonormalize(T[:3, :3])
    return T


def read_intrinsics(path: Path) -> np.ndarray:
    try:
        K = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read intrinsics ({e})") from None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{path}: intrinsics must be a 3x3 matrix with positive focal lengths")
    return K


def write_matrix(path: Path, M: np.ndarray) -> None:
    np.savetxt(path, M, fmt="%.9g")


def register_depth(depth: np.ndarray, depth_K: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Re-project a depth map from the depth camera into the colour camera (same centre assumed)."""
    h, w = depth.shape
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    rays = np.stack([u + 0.5, v + 0.5, np.ones_like(z)], 0)
    X = (np.linalg.inv(depth_K) @ rays) * z
    uvw = K @ X
    uc = np.floor(uvw[0] / uvw[2]).astype(int)
    vc = np.floor(uvw[1] / uvw[2]).astype(int)
    ok = (uc >= 0) & (uc < width) & (vc >= 0) & (vc < height)
    out = np.full((height, width), np.inf, np.float32)
    np.minimum.at(out, (vc[ok], uc[ok]), X[2, ok].astype(np.float32))
    out[~np.isfinite(out)] = 0
    return out


def parse_split(path: Path) -> list[str]:
    """Sequence folder names (``seq-01``) from a 7-Scenes split file (``sequence1`` lines)."""
    seqs = []
    for line in path.read_text().split():
        m = re.fullmatch(r"sequence(\d+)", line.strip(), re.IGNORECASE)
        if not m:
            raise InputError(f"{path}: unexpected entry {line!r} (expected lines like 'sequence1')")
        seqs.append(f"seq-{int(m.group(1)):02d}")
    return seqs


def is_scene_folder(path: Path) -> bool:
    path = Path(path)
    return path.is_dir() and ((path / "TrainSplit.txt").exists() or (path / "TestSplit.txt").exists())


def list_scenes(root: Path) -> list[Path]:
    """A scene folder itself, or the scene folders inside a dataset root (sorted)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such folder")
    if is_scene_folder(root):
        return [root]
    scenes = sorted(p for p in root.iterdir() if is_scene_folder(p))
    if not scenes:
        raise InputError(f"{root}: neither a 7-Scenes-format scene (no TrainSplit.txt/TestSplit.txt) nor a folder of scenes")
    return scenes


def _read_sequence(root: Path, seq: str, split_file: Path) -> list[Frame]:
    folder = root / seq
    if not folder.is_dir():
        raise InputError(f"{split_file}: lists {seq}, but {folder} does not exist")
    frames = []
    for p in sorted(folder.iterdir()):
        m = _FRAME_RE.match(p.name)
        if not m:
            continue
        stem = m.group(1)
        pose_path = folder / f"{stem}.pose.txt"
        if not pose_path.exists():
            raise InputError(f"{p}: frame has no pose file ({pose_path.name} missing)")
        depth_path = folder / f"{stem}.depth.png"
        frames.append(Frame(name=f"{seq}/{stem}", color_path=p, world_from_cam=read_pose(pose_path),
                            depth_path=depth_path if depth_path.exists() else None))
    if not frames:
        raise InputError(f"{folder}: no frames (expected frame-XXXXXX.color.png or .color.jpg)")
    return frames


def load_scene(root: Path, K: np.ndarray | None = None) -> Scene:
    """Read a scene folder. ``K`` overrides ``intrinsics.txt`` and the 7-Scenes default (f=525)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such folder")
    if not is_scene_folder(root):
        raise InputError(f"{root}: not a 7-Scenes-format scene (no TrainSplit.txt or TestSplit.txt)")
    splits = {}
    for which, fname in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
        split_file = root / fname
        frames = []
        if split_file.exists():
            seqs = parse_split(split_file)
            if not seqs:
                raise InputError(f"{split_file}: empty split (no 'sequenceN' lines)")
            for seq in seqs:
                frames += _read_sequence(root, seq, split_file)
        splits[which] = frames
    first = (splits["train"] or splits["test"])[0]
    h, w = read_color(first.color_path).shape[:2]
    f_scale = w / 640.0
    if K is None:
        K = read_intrinsics(root / "intrinsics.txt") if (root / "intrinsics.txt").exists() else \
            intrinsics_matrix(SEVEN_SCENES_COLOR_F * f_scale, SEVEN_SCENES_COLOR_F * f_scale, w / 2, h / 2)
    depth_file = root / "depth_intrinsics.txt"
    if depth_file.exists():
        depth_K = read_intrinsics(depth_file)
    else:
        depth_K = intrinsics_matrix(SEVEN_SCENES_DEPTH_F * f_scale, SEVEN_SCENES_DEPTH_F * f_scale, w / 2, h / 2)
    return Scene(root=root, K=np.asarray(K, float), width=w, height=h, train=splits["train"], test=splits["test"],
                 depth_K=depth_K, depth_registered=bool(np.allclose(depth_K, K)))


def write_frame(folder: Path, idx: int, rgb: np.ndarray, depth: np.ndarray, world_from_cam: np.ndarray) -> None:
    """One frame in the 7-Scenes layout: colour PNG, depth PNG (uint16 mm, 0 = none; ``depth`` in metres), pose."""
    stem = folder / f"frame-{idx:06d}"
    cv2.imwrite(f"{stem}.color.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    depth_mm = np.where(depth > 0, np.clip(np.round(depth * 1000), 1, 65534), 0).astype(np.uint16)
    cv2.imwrite(f"{stem}.depth.png", depth_mm)
    write_matrix(Path(f"{stem}.pose.txt"), world_from_cam)


def write_scene_files(root: Path, train_seqs, test_seqs, K: np.ndarray, depth_K: np.ndarray | None = None) -> None:
    """The split files (0-based sequence indices: ``seq-01`` is 0) and the intrinsics of a scene folder."""
    for fname, ids in (("TrainSplit.txt", list(train_seqs)), ("TestSplit.txt", list(test_seqs))):
        if ids:
            (root / fname).write_text("".join(f"sequence{s + 1}\n" for s in ids))
    write_matrix(root / "intrinsics.txt", K)
    if depth_K is not None:
        write_matrix(root / "depth_intrinsics.txt", depth_K)
