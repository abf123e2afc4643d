"""Synthetic indoor scenes in the 7-Scenes layout, with exact depth and poses.

A room (about 4 x 4 x 2.5 m, world z up, origin on the floor at the room's centre) holds furniture-like
boxes, wall pictures and columns. Every planar region carries its own seeded procedural texture (noise,
shapes, glyphs), so that nothing repeats. Frames are ray cast with embree (embreex, trimesh's binding; without
it, trimesh's numpy caster) and shaded with a view-independent Lambert model, so a surface point has the same
colour in every view.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import trimesh
from tqdm import tqdm

from sceneloc.errors import InputError
from sceneloc.geometry import intrinsics_matrix, invert_rigid, look_at, scale_intrinsics
from sceneloc.runtime import cpu_threads
from sceneloc.scenes.cambridge import write_cambridge
from sceneloc.scenes.sevenscenes import load_scene, write_frame, write_scene_files
from sceneloc.scenes.twelvescenes import write_twelve

GENERATOR_VERSION = 2  # 2: embree queried directly (edge pixels may pick the other face)
TEXEL_M = 0.004  # texture resolution: about 2 px per texel at 1 m for a 640x480, f=525 camera


@dataclass
class Room:
    """A renderable scene: one triangle mesh, a region per face and a texture atlas."""

    mesh: trimesh.Trimesh
    face_region: np.ndarray  # (F,) region index of each face
    region_axes: np.ndarray  # (R, 2) world axes that map to texture (u, v)
    region_origin: np.ndarray  # (R, 2) world coordinate of texel (0, 0) along those axes
    region_offset: np.ndarray  # (R,) start of the region in the flat atlas
    region_shape: np.ndarray  # (R, 2) (height, width) in texels
    atlas: np.ndarray  # (N, 3) float32 albedo in 0..1, all regions flattened
    lights: np.ndarray  # (L, 4) position xyz and intensity
    ambient: float
    extent: np.ndarray  # (3,) room size in metres
    _caster: object = field(default=None, repr=False)
    _normals32: np.ndarray | None = field(default=None, repr=False)

    @property
    def face_normals32(self) -> np.ndarray:
        """(F, 3) float32 unit normals of the faces."""
        if self._normals32 is None:
            self._normals32 = np.asarray(self.mesh.face_normals, np.float32)
        return self._normals32

    def first_hits(self, origin: np.ndarray, rays_n3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The first face each ray ``origin + t * ray`` hits (-1: none) and its ``t`` (float32; any ray length).

        With embree (embreex, which trimesh uses too) the scene is queried directly, which returns ``t`` with
        the hit and skips trimesh's unit-length copies of the rays; without it, trimesh's pure-numpy caster.
        """
        if self._caster is None:
            self._caster = _EmbreeCaster(self.mesh) if trimesh.ray.has_embree else \
                trimesh.ray.ray_triangle.RayMeshIntersector(self.mesh)
        if isinstance(self._caster, _EmbreeCaster):
            return self._caster.run(origin, rays_n3)
        tri = self._caster.intersects_first(np.broadcast_to(origin, rays_n3.shape), rays_n3)
        t = np.zeros(len(tri), np.float32)
        hit = tri >= 0
        n = self.mesh.face_normals[tri[hit]]
        denom = np.einsum("ij,ij->i", n, rays_n3[hit])
        t[hit] = np.einsum("ij,ij->i", n, self.mesh.triangles[tri[hit], 0] - origin) / \
            np.where(np.abs(denom) < 1e-12, 1e-12, denom)
        return tri, t


class _EmbreeCaster:
    """An embree scene of a mesh, its vertices shifted to their centre for float32 precision."""

    def __init__(self, mesh: trimesh.Trimesh):
        # embreex is optional (no wheel off x86_64): imported only where the renderer uses it
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.centre = np.asarray(mesh.bounds.mean(axis=0), np.float64)
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self.scene, vertices=(np.asarray(mesh.vertices) - self.centre).astype(np.float32),
                     indices=np.asarray(mesh.faces).astype(np.int32))

    def run(self, origin: np.ndarray, rays_n3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        o = np.broadcast_to((np.asarray(origin, np.float64) - self.centre).astype(np.float32), rays_n3.shape)
        res = self.scene.run(np.ascontiguousarray(o), np.ascontiguousarray(rays_n3, np.float32), output=1)
        tri = res["primID"].astype(np.int64)
        tri[res["geomID"] < 0] = -1
        return tri, res["tfar"]


# --- textures --------------------------------------------------------------------------------------

def _noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """Smooth value noise in about [-1, 1] with features about ``cell`` texels wide."""
    gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)


def procedural_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A non-repeating texture (h, w, 3) in 0..1: coloured noise, shapes and glyphs at many scales."""
    base = rng.uniform(0.25, 0.8, 3)
    tint = rng.uniform(-0.35, 0.35, 3)
    n = sum(_noise(rng, h, w, c) * a for c, a in ((120, 0.5), (30, 0.3), (6, 0.2)))
    img = base[None, None, :] + n[..., None] * tint[None, None, :] * 0.8
    img = (np.clip(img, 0, 1) * 255).astype(np.uint8)
    area_m2 = h * w * TEXEL_M ** 2
    count = int(rng.poisson(60 * area_m2)) + 3
    fonts = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_TRIPLEX)
    for _ in range(count):
        col = tuple(int(c) for c in rng.integers(0, 256, 3))
        size_m = float(np.exp(rng.uniform(np.log(0.01), np.log(0.25))))
        s = max(2, int(size_m / TEXEL_M))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        kind = rng.integers(0, 5)
        thick = -1 if rng.random() < 0.6 else int(rng.integers(1, max(2, s // 6) + 1))
        if kind == 0:
            cv2.circle(img, (x, y), s // 2, col, thick, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (x, y), (x + s, y + int(s * rng.uniform(0.3, 2))), col, thick, cv2.LINE_AA)
        elif kind == 2:
            cv2.ellipse(img, (x, y), (s // 2, max(1, int(s * rng.uniform(0.1, 0.5)))), float(rng.uniform(0, 180)),
                        0, 360, col, thick, cv2.LINE_AA)
        elif kind == 3:
            pts = np.array([[x, y]] + [[x + rng.integers(-s, s + 1), y + rng.integers(-s, s + 1)] for _ in range(3)])
            cv2.polylines(img, [pts.astype(np.int32)], bool(rng.random() < 0.5), col, max(1, s // 10), cv2.LINE_AA)
        else:
            text = "".join(chr(int(c)) for c in rng.integers(48, 91, int(rng.integers(1, 6))))
            scale = s / 30.0
            cv2.putText(img, text, (x, y), fonts[int(rng.integers(0, 4))], scale, col, max(1, int(scale * 2)), cv2.LINE_AA)
    grain = rng.standard_normal((h, w, 1)).astype(np.float32) * 6
    return np.clip(img.astype(np.float32) + grain, 0, 255) / 255.0


# --- geometry of the room --------------------------------------------------------------------------

def _box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(bounds=np.stack([lo, hi]))


def make_room(seed: int = 0, size=(4.0, 4.0, 2.5), texture_seed: int | None = None) -> Room:
    """A seeded room with furniture along the walls, leaving the centre free for cameras.

    ``texture_seed`` (default: the layout's own random stream) gives the same layout other textures and lights:
    two rooms that only their appearance tells apart (the hard case of scene selection)."""
    rng = np.random.default_rng(seed)
    sx, sy, sz = (np.asarray(size, float) * rng.uniform(0.93, 1.07, 3)) if seed else np.asarray(size, float)
    hx, hy = sx / 2, sy / 2
    parts = [_box([-hx, -hy, 0.0], [hx, hy, sz])]
    free = 1.25  # cameras stay within this radius of the centre
    placed: list[tuple[np.ndarray, np.ndarray]] = []

    def overlaps(lo, hi):
        return any(np.all(lo[:2] < h2[:2] + 0.05) and np.all(hi[:2] > l2[:2] - 0.05) for l2, h2 in placed)

    for _ in range(200):  # furniture: boxes standing against the walls
        if len(placed) >= 7:
            break
        wall = int(rng.integers(0, 4))
        w, d, h = rng.uniform(0.4, 1.3), rng.uniform(0.3, min(0.7, (hx if wall < 2 else hy) - free)), rng.uniform(0.35, 1.9)
        gap = rng.uniform(0.0, 0.15)
        if wall < 2:  # walls at x = -hx / +hx
            along = rng.uniform(-hy + w / 2, hy - w / 2)
            x0 = -hx + gap if wall == 0 else hx - gap - d
            lo, hi = np.array([x0, along - w / 2, 0]), np.array([x0 + d, along + w / 2, h])
        else:
            along = rng.uniform(-hx + w / 2, hx - w / 2)
            y0 = -hy + gap if wall == 2 else hy - gap - d
            lo, hi = np.array([along - w / 2, y0, 0]), np.array([along + w / 2, y0 + d, h])
        if min(abs(lo[0]), abs(hi[0]), abs(lo[1]), abs(hi[1])) < free and \
                not (np.abs(np.clip(0, lo[:2], hi[:2])) >= free).any():
            continue
        if overlaps(lo, hi):
            continue
        placed.append((lo, hi))
        parts.append(_box(lo, hi))
    for _ in range(4):  # pictures on the walls
        wall = int(rng.integers(0, 4))
        w, h = rng.uniform(0.4, 1.0), rng.uniform(0.3, 0.8)
        z = rng.uniform(1.2, sz - h - 0.1)
        if wall < 2:
            c = rng.uniform(-hy + w, hy - w)
            x = -hx if wall == 0 else hx - 0.03
            parts.append(_box([x, c - w / 2, z], [x + 0.03, c + w / 2, z + h]))
        else:
            c = rng.uniform(-hx + w, hx - w)
            y = -hy if wall == 2 else hy - 0.03
            parts.append(_box([c - w / 2, y, z], [c + w / 2, y + 0.03, z + h]))
    for _ in range(2):  # columns or lamps in the corners' band
        r = rng.uniform(0.08, 0.2)
        ang = rng.uniform(0, 2 * np.pi)
        rad = rng.uniform(free + r + 0.1, min(hx, hy) - r - 0.05)
        cx, cy = rad * np.cos(ang), rad * np.sin(ang)
        h = rng.uniform(0.8, sz)
        cyl = trimesh.creation.cylinder(radius=r, height=h, sections=16)
        cyl.apply_translation([cx, cy, h / 2])
        parts.append(cyl)
    appearance = rng if texture_seed is None else np.random.default_rng([texture_seed, 7919])
    return _texture_room(appearance, parts, np.array([sx, sy, sz]))


def _texture_room(rng, parts: list[trimesh.Trimesh], extent: np.ndarray) -> Room:
    """Give each (part, dominant normal direction) its own texture region, packed into one atlas."""
    mesh = trimesh.util.concatenate(parts)
    face_region = np.zeros(len(mesh.faces), np.int64)
    axes, origins, shapes, textures = [], [], [], []
    start = 0
    for pi, part in enumerate(parts):
        n = part.face_normals
        dom = np.argmax(np.abs(n), axis=1)
        sign = (n[np.arange(len(n)), dom] > 0).astype(int)
        lo, hi = part.bounds
        for a in range(3):
            for s in range(2):
                sel = (dom == a) & (sign == s)
                if not sel.any():
                    continue
                b, c = [i for i in range(3) if i != a]
                w = int(np.ceil((hi[b] - lo[b]) / TEXEL_M)) + 2
                h = int(np.ceil((hi[c] - lo[c]) / TEXEL_M)) + 2
                face_region[start + np.nonzero(sel)[0]] = len(axes)
                axes.append((b, c))
                origins.append((lo[b], lo[c]))
                shapes.append((h, w))
                textures.append(procedural_texture(rng, h, w).reshape(-1, 3))
        start += len(part.faces)
    sizes = np.array([t.shape[0] for t in textures])
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    lights = np.array([[rng.uniform(-1, 1) * extent[0] / 3, rng.uniform(-1, 1) * extent[1] / 3,
                        extent[2] - 0.2, rng.uniform(0.5, 0.9)] for _ in range(2)])
    return Room(mesh=mesh, face_region=face_region, region_axes=np.array(axes), region_origin=np.array(origins),
                region_offset=offsets, region_shape=np.array(shapes), atlas=np.concatenate(textures).astype(np.float32),
                lights=lights, ambient=float(rng.uniform(0.3, 0.45)), extent=extent)


# --- rendering -------------------------------------------------------------------------------------

def render(room: Room, K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 (h, w, 3) and depth float32 metres along z (h, w; 0 where no surface)."""
    world_from_cam = invert_rigid(cam_from_world)
    c = world_from_cam[:3, 3]
    # cv2.transform rather than a BLAS matmul: BLAS threads spin and slow rendering on a busy machine
    rays = cv2.transform(_camera_rays(K, width, height)[:, None, :], world_from_cam[:3, :3].astype(np.float32))[:, 0]
    tri, z = room.first_hits(c, rays)  # rays have z = 1 in the camera, so the ray parameter is the depth
    hit = tri >= 0
    rgb = np.zeros((height * width, 3), np.float32)
    depth = np.zeros(height * width, np.float32)
    tri, z = tri[hit], z[hit]
    p = rays[hit] * z[:, None] + c.astype(np.float32)
    depth[hit] = z
    rgb[hit] = _albedo(room, room.face_region[tri], p) * _shading(room, room.face_normals32[tri], p)[:, None]
    img = cv2.pow(np.clip(rgb, 0, 1), 1 / 1.8) * 255
    return img.reshape(height, width, 3).astype(np.uint8), depth.reshape(height, width)


@lru_cache(maxsize=4)
def _camera_rays_cached(K_key: tuple, width: int, height: int) -> np.ndarray:
    K = np.array(K_key).reshape(3, 3)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64) + 0.5, np.arange(height, dtype=np.float64) + 0.5)
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    rays = np.stack([x, y, np.ones_like(u)], -1).reshape(-1, 3).astype(np.float32)
    rays.setflags(write=False)
    return rays


def _camera_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Viewing rays K^-1 [u, v, 1] of every pixel centre, (h*w, 3), z = 1."""
    return _camera_rays_cached(tuple(np.asarray(K, float).ravel()), width, height)


def _albedo(room: Room, region: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Bilinear albedo (N, 3) of points ``p`` on faces of ``region``. np.take, not fancy indexing: it gathers
    rows about 3x faster, and these gathers are most of a frame's shading."""
    take = np.take
    uv = (np.take_along_axis(p, take(room.region_axes, region, axis=0), 1) - take(room.region_origin, region, axis=0)) \
        / TEXEL_M
    h, w = take(room.region_shape[:, 0], region), take(room.region_shape[:, 1], region)
    u = np.clip(uv[:, 0], 0, w - 1.001)
    v = np.clip(uv[:, 1], 0, h - 1.001)
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = (u - u0)[:, None].astype(np.float32), (v - v0)[:, None].astype(np.float32)
    i00 = take(room.region_offset, region) + v0 * w + u0
    a = room.atlas
    top = take(a, i00, axis=0) * (1 - fu) + take(a, i00 + 1, axis=0) * fu
    bottom = take(a, i00 + w, axis=0) * (1 - fu) + take(a, i00 + w + 1, axis=0) * fu
    return top * (1 - fv) + bottom * fv


def _shading(room: Room, n: np.ndarray, p: np.ndarray) -> np.ndarray:
    s = np.full(len(p), room.ambient, np.float32)
    for lx, ly, lz, power in room.lights:
        L = np.array([lx, ly, lz], np.float32) - p
        dist2 = np.einsum("ij,ij->i", L, L)
        cos = np.abs(np.einsum("ij,ij->i", n, L)) / np.sqrt(dist2)  # two-sided: normals of the room point out
        s += (power * cos / (1 + 0.1 * dist2)).astype(np.float32)
    return s


# --- trajectories ----------------------------------------------------------------------------------

def _smooth(rng: np.random.Generator, t: np.ndarray, cycles=(1, 4)) -> np.ndarray:
    """A smooth random signal in about [-1, 1] over t in [0, 1]."""
    out = np.zeros_like(t)
    for _ in range(3):
        f = rng.uniform(*cycles)
        out += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return out / 2.0


def make_trajectory(seed: int, n: int, room: Room) -> list[np.ndarray]:
    """world_from_cam of ``n`` hand-held-like frames: one lap around the room, looking mostly outwards."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n)
    direction = 1 if rng.random() < 0.5 else -1
    angle = rng.uniform(0, 2 * np.pi) + direction * 2 * np.pi * t + 0.3 * _smooth(rng, t)
    radius = np.clip(rng.uniform(0.45, 0.85) + 0.3 * _smooth(rng, t), 0.2, 1.05)
    height = np.clip(1.45 + 0.3 * _smooth(rng, t), 1.0, 1.9)
    yaw = angle + 0.65 * _smooth(rng, t, (1, 5))
    pitch = -0.15 + 0.3 * _smooth(rng, t, (1, 5))
    roll = 0.06 * _smooth(rng, t, (2, 6))
    sx, sy = room.extent[0] / 4.0, room.extent[1] / 4.0
    poses = []
    for i in range(n):
        c = np.array([radius[i] * np.cos(angle[i]) * sx, radius[i] * np.sin(angle[i]) * sy, height[i]])
        fwd = np.array([np.cos(yaw[i]) * np.cos(pitch[i]), np.sin(yaw[i]) * np.cos(pitch[i]), np.sin(pitch[i])])
        poses.append(look_at(c, c + fwd, roll=roll[i]))
    return poses


# --- nuisances -------------------------------------------------------------------------------------

def add_nuisance(rng: np.random.Generator, rgb: np.ndarray, gain: float) -> np.ndarray:
    """Sensor noise, exposure change and, in some frames, a slight blur."""
    img = rgb.astype(np.float32) * gain
    if rng.random() < 0.3:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.2))
    img += rng.normal(0, 2.5, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


# --- writing a scene -------------------------------------------------------------------------------

LAYOUT_WRITERS = {"7scenes": None, "cambridge": write_cambridge, "12scenes": write_twelve}


_WORKER_ROOM: dict = {}


def _make_room(seed: int, room_size, texture_seed: int | None = None) -> Room:
    return make_room(seed, texture_seed=texture_seed) if room_size is None else \
        make_room(seed, room_size, texture_seed=texture_seed)


def _worker_init(seed: int, room_size, texture_seed: int | None) -> None:
    _WORKER_ROOM["room"] = _make_room(seed, room_size, texture_seed)


def _worker_render(task) -> list[tuple[np.ndarray, np.ndarray]]:
    K, width, height, poses = task
    return [render(_WORKER_ROOM["room"], K, invert_rigid(p), width, height) for p in poses]


def _rendered(room: Room, seed: int, room_size, K: np.ndarray, width: int, height: int,
              seq_poses: list[list[np.ndarray]], workers: int, texture_seed: int | None = None):
    """Yield (sequence, frame, rgb, depth) in order; ``workers`` > 1 renders chunks in that many processes
    (ray casting is single-threaded; each process builds the same seeded room)."""
    if workers <= 1:
        for s, poses in enumerate(seq_poses):
            for i, world_from_cam in enumerate(poses):
                yield (s, i, *render(room, K, invert_rigid(world_from_cam), width, height))
        return

    chunk = 25
    tasks, keys = [], []
    for s, poses in enumerate(seq_poses):
        for i0 in range(0, len(poses), chunk):
            tasks.append((K, width, height, poses[i0:i0 + chunk]))
            keys.append((s, i0))
    with mp.get_context("spawn").Pool(workers, initializer=_worker_init, initargs=(seed, room_size, texture_seed)) as pool:
        for (s, i0), frames in zip(keys, pool.imap(_worker_render, tasks)):
            for j, (rgb, depth) in enumerate(frames):
                yield s, i0 + j, rgb, depth
        # let the workers exit by themselves: the pool's exit terminates them with SIGTERM, and pycolmap's
        # (glog's) signal handler, imported with sceneloc, then prints a stack trace for each into the user's log
        pool.close()
        pool.join()


def _block_depth(depth_hw: np.ndarray, s: int) -> np.ndarray:
    """Depth of each s x s block, centred where the stored pixel is: the samples' mean where they lie on one
    surface (within 1% of each other), else 0 (invalid), so that no depth edge gives a point between surfaces."""
    h, w = depth_hw.shape[0] // s, depth_hw.shape[1] // s
    blocks = depth_hw[:h * s, :w * s].reshape(h, s, w, s)
    lo, hi, mean = blocks.min(axis=(1, 3)), blocks.max(axis=(1, 3)), blocks.mean(axis=(1, 3))
    return np.where((lo > 0) & (hi - lo <= 0.01 * mean), mean, 0.0).astype(depth_hw.dtype)


def is_rendered(folder: str | Path, **params) -> bool:
    """Whether ``folder`` holds a scene from this renderer (``GENERATOR_VERSION``) whose ``synth.json`` has
    these parameters (``seed=0, frames_per_sequence=300, ...``), so that it can be reused instead of rendered."""
    try:
        meta = json.loads((Path(folder) / "synth.json").read_text())
    except (OSError, ValueError):
        return False
    return all(meta.get(k) == v for k, v in {"version": GENERATOR_VERSION, **params}.items())


def synth_scene(out: str | Path, frames: int = 300, train_seqs: int = 2, test_seqs: int = 1, width: int = 640,
                height: int = 480, seed: int = 0, nuisance: bool = False, focal: float | None = None,
                overwrite: bool = False, progress: bool = True, room_size: tuple[float, float, float] | None = None,
                workers: int | None = None, texture_seed: int | None = None, layout: str = "7scenes",
                trajectory_seeds: list[int] | None = None, test_frames: int | None = None,
                supersample: int = 1) -> Path:
    """Render a synthetic scene into ``out`` in the 7-Scenes layout (plus intrinsics files).

    The scene is written to a temporary folder beside ``out`` and renamed at the end, so an interrupted
    run leaves no half-written scene. ``workers`` processes render in parallel (default: one per core for
    scenes of 200 frames or more, else 1); the result is the same either way. ``texture_seed`` re-textures
    the layout of ``seed`` (:func:`make_room`). ``layout`` writes the scene as 7-Scenes (the default),
    ``cambridge`` (no depth; :func:`sceneloc.scenes.cambridge.write_cambridge`) or ``12scenes``
    (:func:`sceneloc.scenes.twelvescenes.write_twelve`). ``trajectory_seeds`` names each sequence's trajectory
    (default: sequence s has trajectory s), so that scenes with more training laps can keep the same test lap;
    ``test_frames`` (default ``frames``) samples the test laps more sparsely. ``supersample`` renders at that many
    times the size and stores the frames area-averaged down to ``width`` x ``height`` (depth: the nearest sample),
    as a camera's optics and a resize do: single ray samples alias the textures. Returns the scene folder.
    """
    out = Path(out)
    if frames < 1 or train_seqs < 0 or test_seqs < 0 or train_seqs + test_seqs < 1:
        raise InputError("synth: need --frames >= 1 and at least one sequence")
    if width < 16 or height < 16:
        raise InputError(f"synth: image size {width}x{height} is too small (at least 16x16)")
    if layout not in LAYOUT_WRITERS:
        raise InputError(f"synth: --layout must be one of {', '.join(LAYOUT_WRITERS)}, not {layout!r}")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise InputError(f"{out}: folder exists and is not empty (pass --overwrite to replace it)")
    f = focal if focal else 525.0 * width / 640.0
    K = intrinsics_matrix(f, f, width / 2, height / 2)
    room = _make_room(seed, room_size, texture_seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        seqs = train_seqs + test_seqs
        if workers is None:
            workers = cpu_threads() if frames * seqs >= 200 else 1
        trajectories = list(trajectory_seeds) if trajectory_seeds is not None else list(range(seqs))
        if len(trajectories) != seqs:
            raise InputError(f"synth: {len(trajectories)} trajectory seeds for {seqs} sequences")
        lengths = [frames if s < train_seqs else (test_frames or frames) for s in range(seqs)]
        seq_poses = [make_trajectory(seed * 1000 + t + 1, n, room) for t, n in zip(trajectories, lengths)]
        rngs = [np.random.default_rng(seed * 1000 + 500 + t) for t in trajectories]
        gains = [1.0 + 0.2 * _smooth(rng, np.linspace(0, 1, n)) for rng, n in zip(rngs, lengths)]
        for s in range(seqs):
            (tmp / f"seq-{s + 1:02d}").mkdir()
        bar = tqdm(total=sum(lengths), desc="synth: rendering", unit="frame", disable=not progress)
        if supersample < 1:
            raise InputError(f"synth: supersample must be at least 1, got {supersample}")
        K_render = scale_intrinsics(K, supersample, supersample)
        for s, i, rgb, depth in _rendered(room, seed, room_size, K_render, width * supersample, height * supersample,
                                          seq_poses, min(workers, sum(lengths)), texture_seed):
            if supersample > 1:
                rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
                depth = _block_depth(depth, supersample)
            if nuisance and s >= train_seqs:  # in frame order, so the noise is the same whatever the workers
                rgb = add_nuisance(rngs[s], rgb, gains[s][i])
            write_frame(tmp / f"seq-{s + 1:02d}", i, rgb, depth, seq_poses[s][i])
            bar.update()
        bar.close()
        write_scene_files(tmp, range(train_seqs), range(train_seqs, seqs), K, depth_K=K)
        meta = {"generator": "sceneloc.scenes.synthetic", "version": GENERATOR_VERSION, "seed": seed, "frames_per_sequence": frames,
                "train_sequences": train_seqs, "test_sequences": test_seqs, "width": width, "height": height,
                "nuisance": nuisance, "room_extent_m": room.extent.round(4).tolist(), "texture_seed": texture_seed,
                "layout": layout}
        if supersample > 1:
            meta["supersample"] = supersample
        if trajectory_seeds is not None or test_frames:
            meta.update(trajectory_seeds=trajectories, test_frames=test_frames or frames)
        (tmp / "synth.json").write_text(json.dumps(meta, indent=2) + "\n")
        if layout != "7scenes":  # rendered as 7-Scenes, then rewritten in the other layout beside it
            converted = tmp.with_name(tmp.name + "-" + layout)
            try:
                LAYOUT_WRITERS[layout](load_scene(tmp), converted)
                shutil.copy(tmp / "synth.json", converted / "synth.json")
            except BaseException:
                shutil.rmtree(converted, ignore_errors=True)
                raise
            shutil.rmtree(tmp)
            tmp = converted
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
