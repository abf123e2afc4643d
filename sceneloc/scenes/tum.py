"""Reading TUM RGB-D sequences in the dataset's own layout (see docs/formats/tum_layout.md).

A sequence folder holds ``rgb.txt`` and ``groundtruth.txt`` (``depth.txt`` optional): ``timestamp filename``
lines, and the motion capture's ``timestamp tx ty tz qx qy qz qw`` (world_from_cam, metres, quat_xyzw). Each
colour frame takes the ground truth interpolated at its timestamp (centre linearly, rotation by slerp) where
samples on both sides lie within :data:`ASSOC_TOLERANCE_S`; frames without are left out and counted. Depth is the
nearest ``depth.txt`` entry within the same tolerance, value / 5000 = metres, registered to colour pixel for pixel.

A single sequence is split into time blocks (:func:`default_test_blocks`, or ``split.txt``); a folder of sequences
of one place with ``test_sequences.txt`` is one scene whose named sequences are its test split.

The frames' lens (TUM's published calibration, chosen by the folder's name) is undistorted on loading through
COLMAP's camera model, with the tables :func:`sceneloc.geometry.undistortion_maps` gives, the same the localizer's
map lens uses: :meth:`TumScene.lenses` hands it to the model file, so a raw frame given to ``sceneloc localize``
is undistorted as training did.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sceneloc.errors import InputError
from sceneloc.geometry import (
    interpolate_world_from_cam,
    intrinsics_matrix,
    make_rigid,
    matrix_from_quat_wxyz,
    quat_wxyz_from_matrix,
    quat_wxyz_from_xyzw,
    quat_xyzw_from_wxyz,
    undistortion_maps,
)
from sceneloc.scenes.sevenscenes import Frame, Scene, read_color, read_intrinsics

RGB_FILE, DEPTH_FILE, GT_FILE = "rgb.txt", "depth.txt", "groundtruth.txt"
SPLIT_FILE, TEST_SEQUENCES_FILE, INTRINSICS_FILE = "split.txt", "test_sequences.txt", "intrinsics.txt"
ASSOC_TOLERANCE_S = 0.02  # TUM's associate.py default max_difference
DEPTH_SCALE = 5000.0  # depth PNG value per metre
TEST_BLOCK_FRACTION = 1 / 8  # each default test block holds this fraction of the sequence's frames
TEST_BLOCK_CENTRES = (1 / 3, 2 / 3)  # ... centred at these fractions of it
CALIBRATED_SIZE = (640, 480)

# TUM's published colour calibrations (fx, fy, cx, cy; OpenCV k1 k2 p1 p2 k3 or None) in TUM's pixel convention,
# that of ROS/OpenCV calibration: the first pixel's centre at 0 (sceneloc's is 0.5: see _colmap_camera).
CALIBRATIONS = {
    "fr1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": ((535.4, 539.2, 320.1, 247.6), None),
}
_SEQ_RE = re.compile(r"(?:^|[^a-z0-9])(?:freiburg|fr)([123])(?![0-9])")


# --- the camera -----------------------------------------------------------------------------------

def calibration_for(name: str) -> str | None:
    """``"fr1"``/``"fr2"``/``"fr3"`` from a sequence folder's name (``rgbd_dataset_freiburg1_rpy``, ``tum_fr1_rpy``)."""
    m = _SEQ_RE.search(name.lower())
    return f"fr{m.group(1)}" if m else None


def colmap_camera(key: str, width: int, height: int) -> tuple[str, list[float]]:
    """TUM's calibration ``key`` as a COLMAP camera (model, params) at ``width`` x ``height``: the principal point
    moved by +0.5 px into COLMAP's convention, then scaled with the image; distortion terms act on normalised
    coordinates and do not scale. FULL_OPENCV takes k3 (params fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6)."""
    (fx, fy, cx, cy), dist = CALIBRATIONS[key]
    sx, sy = width / CALIBRATED_SIZE[0], height / CALIBRATED_SIZE[1]
    pinhole = [fx * sx, fy * sy, (cx + 0.5) * sx, (cy + 0.5) * sy]
    if dist is None:
        return "PINHOLE", pinhole
    k1, k2, p1, p2, k3 = dist
    return "FULL_OPENCV", pinhole + [k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]


# --- files ----------------------------------------------------------------------------------------

def _lines(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, fields) of every non-comment, non-blank line."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    return [(i, line.split()) for i, line in enumerate(text.splitlines(), 1)
            if line.strip() and not line.lstrip().startswith("#")]


def _timestamp(path: Path, line: int, text: str) -> float:
    try:
        t = float(text)
    except ValueError:
        raise InputError(f"{path}:{line}: timestamp {text[:40]!r} is not a number") from None
    if not np.isfinite(t):
        raise InputError(f"{path}:{line}: timestamp must be finite")
    return t


def _check_order(path: Path, rows: list[tuple[float, int]]) -> None:
    for (t0, _), (t1, line) in zip(rows, rows[1:]):
        if t1 == t0:
            raise InputError(f"{path}:{line}: duplicate timestamp {t1:.6f}")
        if t1 < t0:
            raise InputError(f"{path}:{line}: timestamp {t1:.6f} is earlier than the line before ({t0:.6f}); "
                             "timestamps must increase")


def read_file_list(path: Path) -> list[tuple[float, str, str, int]]:
    """``(timestamp, timestamp as written, file name, line number)`` of an ``rgb.txt`` / ``depth.txt``."""
    out = []
    for i, parts in _lines(path):
        if len(parts) != 2:
            raise InputError(f"{path}:{i}: expected 'timestamp filename', got {' '.join(parts)[:80]!r}")
        out.append((_timestamp(path, i, parts[0]), parts[0], parts[1], i))
    _check_order(path, [(t, i) for t, _, _, i in out])
    return out


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (n,) and world_from_cam (n, 4, 4) of a ``groundtruth.txt``."""
    ts, poses, rows = [], [], []
    for i, parts in _lines(path):
        if len(parts) != 8:
            raise InputError(f"{path}:{i}: expected 'timestamp tx ty tz qx qy qz qw', got {' '.join(parts)[:80]!r}")
        t = _timestamp(path, i, parts[0])
        try:
            v = np.array([float(x) for x in parts[1:]])
        except ValueError:
            raise InputError(f"{path}:{i}: a pose value is not a number") from None
        if not np.all(np.isfinite(v)):
            raise InputError(f"{path}:{i}: pose values must be finite")
        quat_xyzw = v[3:]
        norm = np.linalg.norm(quat_xyzw)
        if not 0.9 < norm < 1.1:
            raise InputError(f"{path}:{i}: quaternion qx qy qz qw has norm {norm:.3g}, not 1")
        ts.append(t)
        rows.append((t, i))
        poses.append(make_rigid(matrix_from_quat_wxyz(quat_wxyz_from_xyzw(quat_xyzw)), v[:3]))
    if not ts:
        raise InputError(f"{path}: no ground-truth lines")
    _check_order(path, rows)
    return np.array(ts), np.stack(poses)


def interpolate_groundtruth(t: float, gt_t: np.ndarray, gt_world_from_cam: np.ndarray,
                            tolerance_s: float = ASSOC_TOLERANCE_S) -> np.ndarray | None:
    """world_from_cam at time ``t``: a sample at ``t`` itself, else interpolated between the samples either side
    when both lie within ``tolerance_s``; None otherwise (never extrapolated)."""
    i = int(np.searchsorted(gt_t, t))
    if i < len(gt_t) and gt_t[i] == t:
        return gt_world_from_cam[i].copy()
    if i == 0 or i == len(gt_t) or t - gt_t[i - 1] > tolerance_s or gt_t[i] - t > tolerance_s:
        return None
    alpha = (t - gt_t[i - 1]) / (gt_t[i] - gt_t[i - 1])
    return interpolate_world_from_cam(gt_world_from_cam[i - 1], gt_world_from_cam[i], alpha)


def nearest_within(t: float, times: np.ndarray, tolerance_s: float = ASSOC_TOLERANCE_S) -> int | None:
    """Index of the entry of sorted ``times`` nearest ``t`` if within ``tolerance_s``."""
    if not len(times):
        return None
    i = int(np.searchsorted(times, t))
    best = min((j for j in (i - 1, i) if 0 <= j < len(times)), key=lambda j: abs(times[j] - t))
    return best if abs(times[best] - t) <= tolerance_s else None


def default_test_blocks(n: int) -> list[tuple[int, int]]:
    """The test blocks (first, last frame index, inclusive) of an ``n``-frame sequence: each 1/8 of the frames,
    centred at 1/3 and 2/3 of it; whole stretches of video, since neighbouring frames are near-duplicates."""
    size = max(1, round(n * TEST_BLOCK_FRACTION))
    blocks = []
    for c in TEST_BLOCK_CENTRES:
        first = min(max(0, int(round(c * n - size / 2))), max(0, n - size))
        blocks.append((first, first + size - 1))
    return blocks


def read_split(path: Path, timestamps: list[float]) -> list[tuple[int, int]]:
    """Test blocks from a ``split.txt``: ``test FIRST LAST`` (frame indices in ``rgb.txt`` order, from 0,
    inclusive) or ``test_time T0 T1`` (timestamps in seconds, inclusive), one block a line."""
    blocks = []
    ts = np.asarray(timestamps)
    for i, parts in _lines(path):
        if len(parts) != 3 or parts[0] not in ("test", "test_time"):
            raise InputError(f"{path}:{i}: expected 'test FIRST LAST' (frame indices) or 'test_time T0 T1' "
                             f"(timestamps), got {' '.join(parts)[:80]!r}")
        if parts[0] == "test":
            try:
                a, b = int(parts[1]), int(parts[2])
            except ValueError:
                raise InputError(f"{path}:{i}: frame indices must be whole numbers") from None
        else:
            t0, t1 = _timestamp(path, i, parts[1]), _timestamp(path, i, parts[2])
            inside = np.nonzero((ts >= t0) & (ts <= t1))[0]
            if not len(inside):
                raise InputError(f"{path}:{i}: no frame of rgb.txt lies between {t0:.6f} and {t1:.6f}")
            a, b = int(inside[0]), int(inside[-1])
        if not 0 <= a <= b < len(ts):
            raise InputError(f"{path}:{i}: block {a}-{b} is not within the {len(ts)} frames (0-{len(ts) - 1})")
        blocks.append((a, b))
    if not blocks:
        raise InputError(f"{path}: no 'test' lines")
    return blocks


def is_tum_sequence(path: Path) -> bool:
    path = Path(path)
    return path.is_dir() and (path / RGB_FILE).is_file() and (path / GT_FILE).is_file()


def is_tum_scene(path: Path) -> bool:
    """A TUM sequence folder, or a folder of sequences of one place that names its test sequences."""
    path = Path(path)
    return is_tum_sequence(path) or (path.is_dir() and (path / TEST_SEQUENCES_FILE).is_file())


# --- the scene ------------------------------------------------------------------------------------

@dataclass
class Sequence:
    """One sequence's frames with ground truth, in time order, and what was left out."""

    name: str
    frames: list[Frame]
    indices: list[int]  # each frame's index among rgb.txt's frames
    total: int  # frames rgb.txt lists
    without_groundtruth: list[str]
    without_depth: int


@dataclass
class TumScene(Scene):
    """A TUM RGB-D scene: frames undistorted through ``lens`` (a COLMAP camera) on loading, where it has one."""

    lens: dict | None = None  # {"model", "width", "height", "params"}: the raw frames' camera
    intrinsics_source: str = ""
    split_record: dict = field(default_factory=dict)
    without_groundtruth: list[str] = field(default_factory=list)
    without_depth: int = 0
    _maps: tuple | None = field(default=None, repr=False)

    def _tables(self) -> tuple:
        if self._maps is None:
            lens = self.lens
            _, map_x, map_y = undistortion_maps(lens["model"], lens["width"], lens["height"], lens["params"])
            # colour as lens.MapCamera.undistort does it (fixed-point tables), so both give the same pixels
            self._maps = (cv2.convertMaps(map_x, map_y, cv2.CV_16SC2), (map_x, map_y))
        return self._maps

    def _check_raw(self, frame: Frame, image: np.ndarray) -> None:
        if (image.shape[1], image.shape[0]) != (self.lens["width"], self.lens["height"]):
            raise InputError(f"{frame.color_path}: image is {image.shape[1]}x{image.shape[0]}, the sequence's "
                             f"camera {self.lens['width']}x{self.lens['height']}")

    def load_color(self, frame: Frame) -> np.ndarray:
        rgb = read_color(frame.color_path)
        if self.lens is None or self.lens["model"] == "PINHOLE":
            return rgb
        self._check_raw(frame, rgb)
        return cv2.remap(rgb, *self._tables()[0], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def load_depth(self, frame: Frame) -> np.ndarray | None:
        """Metres (0 = none) in the undistorted colour camera: the same geometry, nearest neighbour (a blend of
        two depths is a depth of neither surface)."""
        if frame.depth_path is None:
            return None
        depth = read_tum_depth(frame.depth_path)
        if self.lens is None or self.lens["model"] == "PINHOLE":
            return depth
        self._check_raw(frame, depth)
        return cv2.remap(depth, *self._tables()[1], interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)

    def lenses(self) -> list[dict]:
        if self.lens is None or self.lens["model"] == "PINHOLE":
            return []
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        return [{**self.lens, "images": len(self.train),
                 "undistorted": {"width": self.width, "height": self.height, "fx": float(fx), "fy": float(fy),
                                 "cx": float(cx), "cy": float(cy)}}]

    def summary(self) -> dict:
        out = super().summary()
        out.update({"layout": "tum", "intrinsics": self.intrinsics_source, "lens": self.lens,
                    "association_tolerance_s": ASSOC_TOLERANCE_S, "split": self.split_record,
                    "frames_without_groundtruth": len(self.without_groundtruth),
                    "frames_without_depth": self.without_depth})
        return out


def read_tum_depth(path: Path) -> np.ndarray:
    """A TUM depth PNG (uint16, value / 5000 = metres, 0 = none) as float32 metres."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.ndim != 2 or d.dtype != np.uint16:
        raise InputError(f"{path}: not a 16-bit single-channel depth PNG")
    return d.astype(np.float32) / DEPTH_SCALE


def read_sequence(folder: Path) -> Sequence:
    """A sequence's colour frames with their interpolated ground truth and nearest depth (see module docstring)."""
    rgb_path, depth_path, gt_path = folder / RGB_FILE, folder / DEPTH_FILE, folder / GT_FILE
    rgb = read_file_list(rgb_path)
    if not rgb:
        raise InputError(f"{rgb_path}: no frames")
    depth = read_file_list(depth_path) if depth_path.is_file() else []
    depth_t = np.array([t for t, *_ in depth])
    gt_t, gt_world_from_cam = read_groundtruth(gt_path)
    for t, _, name, line in depth:
        if not (folder / name).is_file():
            raise InputError(f"{depth_path}:{line}: depth file {name} does not exist")
    frames, indices, without_gt, without_depth = [], [], [], 0
    for idx, (t, text, name, line) in enumerate(rgb):
        color = folder / name
        if not color.is_file():
            raise InputError(f"{rgb_path}:{line}: image {name} does not exist")
        frame_name = f"{folder.name}/{text}"
        world_from_cam = interpolate_groundtruth(t, gt_t, gt_world_from_cam)
        if world_from_cam is None:
            without_gt.append(frame_name)
            continue
        j = nearest_within(t, depth_t)
        without_depth += j is None and bool(depth)
        frames.append(Frame(name=frame_name, color_path=color, world_from_cam=world_from_cam,
                            depth_path=folder / depth[j][2] if j is not None else None, timestamp=t))
        indices.append(idx)
    return Sequence(folder.name, frames, indices, len(rgb), without_gt, without_depth)


def _camera(folders: list[Path], root: Path, K: np.ndarray | None, width: int, height: int
            ) -> tuple[np.ndarray, int, int, dict | None, str]:
    """(K, width, height of the images the stages see, the raw lens or None, where the intrinsics came from)."""
    if K is not None:
        return np.asarray(K, float), width, height, None, "given (K)"
    if (root / INTRINSICS_FILE).is_file():
        return read_intrinsics(root / INTRINSICS_FILE), width, height, None, INTRINSICS_FILE
    keys = {calibration_for(f.name) or calibration_for(root.name) for f in folders}
    if None in keys:
        raise InputError(f"{root}: no intrinsics: the folder name names no TUM camera (freiburg1/fr1, fr2, fr3) "
                         f"and there is no {INTRINSICS_FILE}; pass the intrinsics (--intrinsics)")
    if len(keys) > 1:
        raise InputError(f"{root}: the sequences come from different cameras ({', '.join(sorted(keys))}); "
                         "one scene needs one camera")
    key = keys.pop()
    model, params = colmap_camera(key, width, height)
    lens = {"model": model, "width": width, "height": height, "params": params}
    source = f"TUM {key} calibration (published)"
    if model == "PINHOLE":
        return intrinsics_matrix(*params), width, height, lens, source
    pin, _, _ = undistortion_maps(model, width, height, params)
    return np.asarray(pin.calibration_matrix(), float), int(pin.width), int(pin.height), lens, source


def load_tum(root: Path, K: np.ndarray | None = None) -> TumScene:
    """Read a TUM sequence folder, or a folder of sequences with ``test_sequences.txt``. ``K`` (sceneloc's 3x3,
    COLMAP pixel convention, images taken as pinhole) overrides ``intrinsics.txt`` and TUM's calibrations."""
    root = Path(root)
    if not is_tum_scene(root):
        raise InputError(f"{root}: not a TUM RGB-D sequence (no rgb.txt and groundtruth.txt) nor a folder of "
                         f"sequences with {TEST_SEQUENCES_FILE}")
    train: list[Frame] = []
    test: list[Frame] = []
    without_gt, without_depth = [], 0
    if is_tum_sequence(root):
        seq = read_sequence(root)
        folders = [root]
        if (root / SPLIT_FILE).is_file():
            blocks = read_split(root / SPLIT_FILE, [t for t, *_ in read_file_list(root / RGB_FILE)])
            rule = f"{SPLIT_FILE}: test blocks of frame indices in rgb.txt order"
        else:
            blocks = default_test_blocks(seq.total)
            rule = (f"default: {len(TEST_BLOCK_CENTRES)} test blocks of 1/8 of the frames each, centred at 1/3 and "
                    "2/3 of the sequence (frame indices in rgb.txt order, inclusive); the rest train")
        for frame, idx in zip(seq.frames, seq.indices):
            (test if any(a <= idx <= b for a, b in blocks) else train).append(frame)
        without_gt, without_depth = seq.without_groundtruth, seq.without_depth
        stamps = [t for t, *_ in read_file_list(root / RGB_FILE)]
        split_record = {"rule": rule, "frames": seq.total,
                        "test_blocks": [{"first": a, "last": b, "t_first": round(stamps[a], 6),
                                         "t_last": round(stamps[b], 6)} for a, b in blocks]}
    else:
        names = [parts[0] for _, parts in _lines(root / TEST_SEQUENCES_FILE)]
        folders = sorted(p for p in root.iterdir() if is_tum_sequence(p))
        known = {p.name for p in folders}
        for i, parts in _lines(root / TEST_SEQUENCES_FILE):
            if len(parts) != 1 or parts[0] not in known:
                raise InputError(f"{root / TEST_SEQUENCES_FILE}:{i}: {' '.join(parts)[:80]!r} is not a sequence "
                                 f"folder (rgb.txt + groundtruth.txt) in {root}")
        if not names:
            raise InputError(f"{root / TEST_SEQUENCES_FILE}: names no test sequence")
        for folder in folders:
            seq = read_sequence(folder)
            (test if folder.name in names else train).extend(seq.frames)
            without_gt += seq.without_groundtruth
            without_depth += seq.without_depth
        split_record = {"rule": f"{TEST_SEQUENCES_FILE}: the named sequences test, the others train",
                        "test_sequences": names, "train_sequences": sorted(known - set(names))}
    if not train and not test:
        raise InputError(f"{root}: no colour frame has ground truth within {ASSOC_TOLERANCE_S * 1000:g} ms")
    first = (train or test)[0]
    h, w = read_color(first.color_path).shape[:2]
    K, width, height, lens, source = _camera(folders, root, K, w, h)
    split_record.update({"train_frames": len(train), "test_frames": len(test)})
    return TumScene(root=root, K=K, width=width, height=height, train=train, test=test, depth_K=K,
                    depth_registered=True, lens=lens, intrinsics_source=source, split_record=split_record,
                    without_groundtruth=without_gt, without_depth=without_depth)


# --- trajectories in the TUM format -----------------------------------------------------------------

def format_tum_line(timestamp: float, world_from_cam: np.ndarray) -> str:
    """``timestamp tx ty tz qx qy qz qw``: the camera's centre and orientation in the world (world_from_cam,
    quat_xyzw), as evo and the TUM benchmark's tools read trajectories."""
    quat_xyzw = quat_xyzw_from_wxyz(quat_wxyz_from_matrix(world_from_cam[:3, :3]))
    return f"{timestamp:.6f} " + " ".join(repr(float(v)) for v in (*world_from_cam[:3, 3], *quat_xyzw))


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps and world_from_cam of a trajectory in the TUM format (the ground truth's own format)."""
    return read_groundtruth(Path(path))


def timestamp_of(name: str) -> float | None:
    """A timestamp from an image's file stem where it is a number (TUM names its frames so), else None."""
    stem = Path(name).stem
    try:
        t = float(stem)
    except ValueError:
        return None
    return t if np.isfinite(t) else None

