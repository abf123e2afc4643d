"""Reading (and writing) scenes in the 12-Scenes layout (see docs/formats/12scenes_layout.md).

A scene folder (one room, e.g. ``apt1_kitchen``) holds ``info.txt`` (colour and depth sizes and 4x4
intrinsics, the depth unit ``m_depthShift``), ``split.txt`` (one line per recorded sequence,
``sequenceK [frames=N]  [start=A ; end=B]``) and ``data/frame-XXXXXX.{color.jpg,depth.png,pose.txt}``.
As the dataset's authors (and DSAC*) split it, the first sequence's frames are the test set, all others
training. Poses are world_from_cam; a pose file holding INF or NaN marks a frame the tracker lost: skipped.
Depth comes from another sensor at another resolution: it is re-projected into the colour camera through
both intrinsics (:func:`sceneloc.scenes.sevenscenes.register_depth`), scaled by ``m_depthShift``.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sceneloc.errors import InputError
from sceneloc.scenes.sevenscenes import Frame, Scene, read_color, read_pose, register_depth, write_matrix

INFO_FILE = "info.txt"
SPLIT_FILE = "split.txt"
_SPLIT_RE = re.compile(r"^\s*sequence(\d+)\s+\[frames=(\d+)\]\s+\[start=(\d+)\s*;\s*end=(\d+)\]\s*$")
_FRAME_RE = re.compile(r"^frame-(\d+)\.color\.(jpg|png)$")
_INFO_KEYS = ("m_colorWidth", "m_colorHeight", "m_depthWidth", "m_depthHeight", "m_depthShift",
              "m_calibrationColorIntrinsic", "m_calibrationDepthIntrinsic")


@dataclass
class TwelveScene(Scene):
    """A 12-Scenes room: depth in ``1/depth_shift`` metres from a depth camera of its own size."""

    depth_shift: float = 1000.0
    depth_size: tuple[int, int] = (640, 480)
    skipped: list[str] = field(default_factory=list)  # frames without a valid pose

    def load_depth(self, frame: Frame) -> np.ndarray | None:
        if frame.depth_path is None:
            return None
        d = cv2.imread(str(frame.depth_path), cv2.IMREAD_UNCHANGED)
        if d is None or d.ndim != 2 or d.dtype != np.uint16:
            raise InputError(f"{frame.depth_path}: not a 16-bit single-channel depth PNG")
        depth = d.astype(np.float32) / self.depth_shift
        depth[d >= 65535] = 0
        if self.depth_registered:
            return depth
        return register_depth(depth, self.depth_K, self.K, self.width, self.height)

    def summary(self) -> dict:
        out = super().summary()
        out.update({"layout": "12scenes", "depth_size": list(self.depth_size), "skipped_frames": len(self.skipped)})
        return out


def read_info(path: Path) -> dict:
    """The keys of ``info.txt`` that sceneloc uses: sizes, depth shift, 3x3 colour and depth intrinsics."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    raw: dict[str, tuple[str, int]] = {}
    for i, line in enumerate(text.splitlines(), 1):
        if "=" in line:
            k, v = line.split("=", 1)
            raw[k.strip()] = (v.strip(), i)
    missing = [k for k in _INFO_KEYS if k not in raw]
    if missing:
        raise InputError(f"{path}: missing {', '.join(missing)}")
    info: dict = {}
    for k in _INFO_KEYS:
        value, line = raw[k]
        try:
            nums = [float(x) for x in value.split()]
        except ValueError:
            raise InputError(f"{path}:{line}: {k} is not numeric ({value[:60]!r})") from None
        if k.startswith("m_calibration"):
            if len(nums) != 16:
                raise InputError(f"{path}:{line}: {k} must hold 16 numbers (a 4x4 matrix), got {len(nums)}")
            K = np.array(nums).reshape(4, 4)[:3, :3]
            if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise InputError(f"{path}:{line}: {k} needs positive focal lengths")
            info[k] = K
        else:
            if len(nums) != 1 or nums[0] <= 0:
                raise InputError(f"{path}:{line}: {k} must be one positive number")
            info[k] = nums[0]
    return info


def read_split(path: Path) -> list[tuple[int, int]]:
    """Frame ranges ``(start, end)`` (inclusive) of the sequences in ``split.txt``, in file order."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    ranges = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        m = _SPLIT_RE.match(line)
        if not m:
            raise InputError(f"{path}:{i}: expected 'sequenceK [frames=N]  [start=A ; end=B]', got {line.strip()[:80]!r}")
        n, a, b = int(m.group(2)), int(m.group(3)), int(m.group(4))
        if b - a + 1 != n:
            raise InputError(f"{path}:{i}: frames={n} does not match start={a}, end={b}")
        ranges.append((a, b))
    if not ranges:
        raise InputError(f"{path}: no sequence lines")
    return ranges


def is_twelve_scene(path: Path) -> bool:
    path = Path(path)
    return path.is_dir() and (path / INFO_FILE).exists() and (path / "data").is_dir()


def _valid_pose(path: Path) -> np.ndarray | None:
    """world_from_cam, or None when the file marks a lost frame (INF / NaN)."""
    text = path.read_text() if path.exists() else ""
    if re.search(r"(?i)\b(inf|nan)\b|-inf", text):
        return None
    return read_pose(path)


def load_twelve(root: Path, K: np.ndarray | None = None) -> TwelveScene:
    """Read a 12-Scenes room folder; ``K`` overrides the colour intrinsics of ``info.txt``."""
    root = Path(root)
    if not is_twelve_scene(root):
        raise InputError(f"{root}: not a 12-Scenes scene (needs info.txt and data/)")
    info = read_info(root / INFO_FILE)
    split_path = root / SPLIT_FILE
    if not split_path.exists():
        raise InputError(f"{split_path}: missing (it defines the test frames)")
    ranges = read_split(split_path)
    test_start, test_end = ranges[0]  # the authors' split: the first sequence is the test set
    data = root / "data"
    splits: dict[str, list[Frame]] = {"train": [], "test": []}
    skipped = []
    for p in sorted(data.iterdir()):
        m = _FRAME_RE.match(p.name)
        if not m:
            continue
        idx, stem = int(m.group(1)), f"frame-{m.group(1)}"
        pose_path = data / f"{stem}.pose.txt"
        if not pose_path.exists():
            raise InputError(f"{p}: frame has no pose file ({pose_path.name} missing)")
        world_from_cam = _valid_pose(pose_path)
        if world_from_cam is None:
            skipped.append(stem)
            continue
        depth = data / f"{stem}.depth.png"
        which = "test" if test_start <= idx <= test_end else "train"
        splits[which].append(Frame(name=f"data/{stem}", color_path=p, world_from_cam=world_from_cam,
                                   depth_path=depth if depth.exists() else None))
    frames = splits["train"] + splits["test"]
    if not frames:
        raise InputError(f"{data}: no frames with a valid pose (expected frame-XXXXXX.color.jpg)")
    h, w = read_color(frames[0].color_path).shape[:2]
    cw, ch = int(info["m_colorWidth"]), int(info["m_colorHeight"])
    if (w, h) != (cw, ch):
        raise InputError(f"{frames[0].color_path}: image is {w}x{h}, {INFO_FILE} says {cw}x{ch}")
    K = info["m_calibrationColorIntrinsic"] if K is None else np.asarray(K, float)
    depth_K = info["m_calibrationDepthIntrinsic"]
    depth_size = (int(info["m_depthWidth"]), int(info["m_depthHeight"]))
    registered = bool(np.allclose(depth_K, K) and depth_size == (w, h))
    return TwelveScene(root=root, K=K, width=w, height=h, train=splits["train"], test=splits["test"],
                       depth_K=depth_K, depth_registered=registered, depth_shift=float(info["m_depthShift"]),
                       depth_size=depth_size, skipped=skipped)


# --- writing (synthetic scenes in this layout, for tests and benchmarks) -------------------------------

def _mat16(K: np.ndarray) -> str:
    M = np.eye(4)
    M[:3, :3] = K
    return " ".join(f"{x:.9g}" for x in M.ravel())


def write_twelve(scene: Scene, out: Path, depth_scale: float = 0.5, depth_shift: float = 1000.0) -> Path:
    """Write ``scene`` (with depth registered to colour) into ``out`` in the 12-Scenes layout.

    As in the real dataset, the test sequences come first and depth is stored at another resolution
    (``depth_scale`` of the colour size, intrinsics scaled alike) in ``1/depth_shift`` metres.
    """
    out = Path(out)
    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    dw, dh = int(round(scene.width * depth_scale)), int(round(scene.height * depth_scale))
    depth_K = scene.K.copy()
    depth_K[0] *= dw / scene.width
    depth_K[1] *= dh / scene.height
    seqs: dict[str, list[Frame]] = {}
    for frame in scene.test + scene.train:  # test first: the authors' split takes the first sequence
        seqs.setdefault(frame.name.split("/")[0], []).append(frame)
    idx, lines = 0, []
    for k, frames in enumerate(seqs.values()):
        lines.append(f"sequence{k} [frames={len(frames)}]  [start={idx} ; end={idx + len(frames) - 1}]")
        for frame in frames:
            stem = data / f"frame-{idx:06d}"
            cv2.imwrite(f"{stem}.color.jpg", cv2.cvtColor(scene.load_color(frame), cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_JPEG_QUALITY, 97])
            depth = scene.load_depth(frame)
            if depth is not None:
                small = cv2.resize(depth, (dw, dh), interpolation=cv2.INTER_NEAREST)
                cv2.imwrite(f"{stem}.depth.png", np.where(small > 0, np.clip(np.round(small * depth_shift), 1, 65534),
                                                          0).astype(np.uint16))
            write_matrix(Path(f"{stem}.pose.txt"), frame.world_from_cam)
            idx += 1
    (out / SPLIT_FILE).write_text("\n".join(lines) + "\n")
    (out / INFO_FILE).write_text(
        "m_versionNumber = 4\nm_sensorName = StructureSensor\n"
        f"m_colorWidth = {scene.width}\nm_colorHeight = {scene.height}\nm_depthWidth = {dw}\nm_depthHeight = {dh}\n"
        f"m_depthShift = {depth_shift:g}\nm_calibrationColorIntrinsic = {_mat16(scene.K)}\n"
        f"m_calibrationColorExtrinsic = {_mat16(np.eye(3))}\nm_calibrationDepthIntrinsic = {_mat16(depth_K)}\n"
        f"m_calibrationDepthExtrinsic = {_mat16(np.eye(3))}\nm_frames.size = {idx}\n")
    return out
