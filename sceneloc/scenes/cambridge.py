"""Reading (and writing) scenes in the Cambridge Landmarks layout (see docs/formats/cambridge_layout.md).

A scene folder holds ``dataset_train.txt`` / ``dataset_test.txt`` (3 header lines, then ``seqN/frameNNNNN.png
X Y Z W P Q R``: the camera centre in the world and the world-to-camera rotation as quat_wxyz, as in
PoseNet, VisualSFM and COLMAP), the images ``seqN/frameNNNNN.png`` and ``reconstruction.nvm`` (VisualSFM), whose
camera block gives every image its focal length and one radial distortion term. There is no depth.

The scene is read into the same :class:`~sceneloc.scenes.sevenscenes.Scene` as a 7-Scenes folder, with one
pinhole camera (the median focal, principal point at the image centre): :meth:`CambridgeScene.load_color`
resamples each image from its own camera (focal, radial term) into that one, so every stage sees a pinhole
camera. Consumers that read the files themselves (the SIFT baseline's map, ``sceneloc localize`` on the
folder) see the raw images with that common K: a difference of the per-image focal (well under 1% on the real
scenes) and of the radial term.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sceneloc.errors import InputError
from sceneloc.geometry import (
    camera_center,
    intrinsics_matrix,
    invert_rigid,
    make_rigid,
    matrix_from_quat_wxyz,
    quat_wxyz_from_matrix,
)
from sceneloc.scenes.sevenscenes import Frame, Scene, read_color

SPLIT_FILES = {"train": "dataset_train.txt", "test": "dataset_test.txt"}
NVM_FILE = "reconstruction.nvm"
HEADER_LINES = 3
# DSAC* skips the few training images whose positions are wildly off (> 10 km): failed registrations
MAX_CENTER_M = 1e4
_NAME_RE = re.compile(r"^[^/\\]+/[^/\\]+\.(png|jpg|jpeg)$", re.IGNORECASE)


@dataclass
class CameraParams:
    """One image's camera in the reconstruction: focal (px) and VisualSFM's radial term ``r``.

    VisualSFM's model acts on measurements relative to the image centre, normalised by the focal:
    undistorted = distorted * (1 + r * |distorted / f|^2).
    """

    focal: float
    radial: float = 0.0


@dataclass
class CambridgeScene(Scene):
    """A Cambridge Landmarks scene: frames carry their own cameras, resampled into ``K`` on loading."""

    cameras: dict[str, CameraParams] = field(default_factory=dict)  # frame name -> its camera
    skipped: list[str] = field(default_factory=list)  # frames left out (outlier positions)

    def load_color(self, frame: Frame) -> np.ndarray:
        rgb = read_color(frame.color_path)
        cam = self.cameras.get(frame.name)
        if cam is None or (cam.radial == 0.0 and abs(cam.focal - self.K[0, 0]) < 1e-6 * cam.focal):
            return rgb
        return undistort_image(rgb, cam, self.K)

    def summary(self) -> dict:
        out = super().summary()
        focals = [c.focal for c in self.cameras.values()]
        out.update({"layout": "cambridge", "focal_px_range": [round(min(focals), 3), round(max(focals), 3)] if focals
                    else None, "skipped_frames": len(self.skipped)})
        return out


# --- the camera model ------------------------------------------------------------------------------

def _pixel_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64) + 0.5, np.arange(height, dtype=np.float64) + 0.5)
    return u, v


def undistort_image(rgb: np.ndarray, cam: CameraParams, K: np.ndarray) -> np.ndarray:
    """The image as the pinhole camera ``K`` would see it, from an image of camera ``cam`` (same centre)."""
    h, w = rgb.shape[:2]
    u, v = _pixel_grid(w, h)
    cx, cy = w / 2, h / 2
    # a pixel of K is the undistorted measurement m_u = f_i * (normalised ray); find the distorted radius
    mx = (u - K[0, 2]) / K[0, 0] * cam.focal
    my = (v - K[1, 2]) / K[1, 1] * cam.focal
    rho_u = np.hypot(mx, my)
    rho_d = rho_u.copy()
    for _ in range(20):  # fixed point of rho_u = rho_d (1 + r rho_d^2 / f^2); converges for |r| < ~0.3
        rho_d = rho_u / (1 + cam.radial * (rho_d / cam.focal) ** 2)
    s = np.where(rho_u > 0, rho_d / np.maximum(rho_u, 1e-12), 1.0)
    map_x = (mx * s + cx - 0.5).astype(np.float32)  # remap indexes pixels: centres at integers
    map_y = (my * s + cy - 0.5).astype(np.float32)
    return cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def distort_image(rgb: np.ndarray, cam: CameraParams, K: np.ndarray) -> np.ndarray:
    """The inverse of :func:`undistort_image`: what camera ``cam`` sees, from an image of pinhole ``K``."""
    h, w = rgb.shape[:2]
    u, v = _pixel_grid(w, h)
    mx, my = u - w / 2, v - h / 2  # distorted measurements
    g = 1 + cam.radial * (mx ** 2 + my ** 2) / cam.focal ** 2
    map_x = (mx * g / cam.focal * K[0, 0] + K[0, 2] - 0.5).astype(np.float32)
    map_y = (my * g / cam.focal * K[1, 1] + K[1, 2] - 0.5).astype(np.float32)
    return cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


# --- files -----------------------------------------------------------------------------------------

def parse_pose_file(path: Path) -> list[tuple[str, np.ndarray, int]]:
    """``(image name, cam_from_world, line number)`` for each image line of a ``dataset_*.txt``."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    out = []
    for i, line in enumerate(lines[HEADER_LINES:], HEADER_LINES + 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 8 or not _NAME_RE.match(parts[0]):
            raise InputError(f"{path}:{i}: expected 'seqN/frameNNNNN.png X Y Z W P Q R', got {line.strip()[:80]!r}")
        try:
            values = np.array([float(x) for x in parts[1:]])
        except ValueError:
            raise InputError(f"{path}:{i}: a pose value is not a number ({line.strip()[:80]!r})") from None
        if not np.all(np.isfinite(values)):
            raise InputError(f"{path}:{i}: pose values must be finite")
        center, quat_wxyz = values[:3], values[3:]
        norm = np.linalg.norm(quat_wxyz)
        if not 0.9 < norm < 1.1:
            raise InputError(f"{path}:{i}: quaternion W P Q R has norm {norm:.3g}, not 1")
        R = matrix_from_quat_wxyz(quat_wxyz / norm)  # world -> camera
        out.append((parts[0], make_rigid(R, -R @ center), i))
    return out


def read_nvm(path: Path) -> dict[str, CameraParams]:
    """Cameras of a VisualSFM ``.nvm`` by image name without its suffix (the file names ``.jpg`` what the
    pose files call ``.png``)."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None
    i = 0
    if not lines or not lines[0].startswith("NVM_V3"):
        raise InputError(f"{path}:1: not a VisualSFM NVM_V3 file")
    i = 1
    while i < len(lines) and not lines[i].strip():
        i += 1
    try:
        n = int(lines[i].split()[0])
    except (IndexError, ValueError):
        raise InputError(f"{path}:{i + 1}: expected the number of cameras") from None
    cams = {}
    for j in range(i + 1, i + 1 + n):
        parts = lines[j].split() if j < len(lines) else []
        try:
            focal, radial = float(parts[1]), float(parts[9])
        except (IndexError, ValueError):
            raise InputError(f"{path}:{j + 1}: expected 'name focal qw qx qy qz cx cy cz radial 0'") from None
        if not (np.isfinite(focal) and focal > 0 and np.isfinite(radial)):
            raise InputError(f"{path}:{j + 1}: focal must be positive and the radial term finite")
        cams[str(Path(parts[0]).with_suffix("")).replace("\\", "/")] = CameraParams(focal, radial)
    return cams


def is_cambridge_scene(path: Path) -> bool:
    path = Path(path)
    return path.is_dir() and any((path / f).exists() for f in SPLIT_FILES.values())


def load_cambridge(root: Path, K: np.ndarray | None = None) -> CambridgeScene:
    """Read a Cambridge Landmarks scene folder. ``K`` overrides the reconstruction's cameras (then no
    resampling happens and ``reconstruction.nvm`` is not needed)."""
    root = Path(root)
    if not is_cambridge_scene(root):
        raise InputError(f"{root}: not a Cambridge Landmarks scene (no dataset_train.txt or dataset_test.txt)")
    nvm = root / NVM_FILE
    cams = None
    if K is None:
        if not nvm.exists():
            raise InputError(f"{nvm}: missing (the focal lengths come from the reconstruction)")
        cams = read_nvm(nvm)
    splits: dict[str, list[Frame]] = {"train": [], "test": []}
    cameras: dict[str, CameraParams] = {}
    skipped = []
    for which, fname in SPLIT_FILES.items():
        path = root / fname
        if not path.exists():
            continue
        entries = parse_pose_file(path)
        if not entries:
            raise InputError(f"{path}: no image lines after the {HEADER_LINES} header lines")
        for name, cam_from_world, line in entries:
            stem = str(Path(name).with_suffix(""))
            if np.abs(camera_center(cam_from_world)).max() > MAX_CENTER_M:
                skipped.append(stem)
                continue
            color = root / name
            if not color.exists():
                raise InputError(f"{path}:{line}: image {name} does not exist")
            if cams is not None:
                if stem not in cams:
                    raise InputError(f"{path}:{line}: image {name} has no camera in {nvm.name}")
                cameras[stem] = cams[stem]
            splits[which].append(Frame(name=stem, color_path=color, world_from_cam=invert_rigid(cam_from_world)))
    first = (splits["train"] or splits["test"] or [None])[0]
    if first is None:
        raise InputError(f"{root}: every image was skipped (camera positions beyond {MAX_CENTER_M:g} m)")
    h, w = read_color(first.color_path).shape[:2]
    if K is None:
        f = float(np.median([c.focal for c in cameras.values()]))
        K = intrinsics_matrix(f, f, w / 2, h / 2)
    return CambridgeScene(root=root, K=np.asarray(K, float), width=w, height=h, train=splits["train"],
                          test=splits["test"], depth_K=None, depth_registered=False,
                          cameras=cameras if cams is not None else {}, skipped=skipped)


# --- writing (synthetic scenes in this layout, for tests and benchmarks) -------------------------------

def _cambridge_name(frame: Frame) -> str:
    """``seq-02/frame-000004`` -> ``seq2/frame00005.png`` (Cambridge counts sequences and frames from 1)."""
    seq, stem = frame.name.split("/")
    return f"seq{int(seq.removeprefix('seq-'))}/frame{int(stem.removeprefix('frame-')) + 1:05d}.png"


def write_cambridge(scene: Scene, out: Path, focal_jitter: float = 0.0, radial: float = 0.0, seed: int = 0) -> Path:
    """Write ``scene`` (pinhole, any layout) into ``out`` in the Cambridge layout, without depth.

    Each image gets its own camera: focal ``f * (1 + U(-focal_jitter, focal_jitter))`` and radial term
    ``radial``, and is resampled into it, so that reading it back exercises the reader's camera handling.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    f0 = float(scene.K[0, 0])
    cam_lines = []
    for which, fname in SPLIT_FILES.items():
        rows = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""]
        for frame in scene.split(which):
            name = _cambridge_name(frame)
            cam = CameraParams(f0 * (1 + rng.uniform(-focal_jitter, focal_jitter)), radial)
            rgb = scene.load_color(frame)
            if cam.radial or cam.focal != f0:
                rgb = distort_image(rgb, cam, scene.K)
            (out / name).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(out / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            cam_from_world = frame.cam_from_world
            q = quat_wxyz_from_matrix(cam_from_world[:3, :3])
            c = camera_center(cam_from_world)
            rows.append(f"{name} " + " ".join(f"{x:.9g}" for x in (*c, *q)))
            cam_lines.append(f"{Path(name).with_suffix('.jpg').as_posix()} {cam.focal:.9g} "
                             + " ".join(f"{x:.9g}" for x in (*q, *c)) + f" {cam.radial:.9g} 0")
        if scene.split(which):
            (out / fname).write_text("\n".join(rows) + "\n")
    (out / NVM_FILE).write_text(f"NVM_V3\n\n{len(cam_lines)}\n" + "\n".join(cam_lines) + "\n\n0\n")
    return out
