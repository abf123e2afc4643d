"""Checks and models several test modules share (importable as ``helpers``: pytest puts tests/ on the path for its
conftest)."""
from pathlib import Path

import numpy as np
import torch

from sceneloc.geometry import backproject_depth
from sceneloc.network.model import OUTPUT_STRIDE, SceneCoordNet, to_network_input
from sceneloc.network.model_file import save_model
from sceneloc.network.predict import predict_coords
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.training.losses import angle_error_px


def median_angle_error(model, scene, frames) -> float:
    """Median angle error (px) of a model's coordinates in the frames' own ground-truth cameras."""
    errs = []
    for f in frames:
        xyz, uv = predict_coords(model, scene.load_color(f), scene.K)
        n = len(xyz)
        T = torch.tensor(f.cam_from_world, dtype=torch.float32)
        e = angle_error_px(torch.tensor(xyz, dtype=torch.float32), torch.tensor(uv, dtype=torch.float32),
                           T[:3, :3].expand(n, 3, 3), T[:3, 3].expand(n, 3),
                           torch.tensor(np.linalg.inv(scene.K), dtype=torch.float32).expand(n, 3, 3),
                           torch.full((n,), float(scene.K[0, 0])))
        errs.append(e.numpy())
    return float(np.median(np.concatenate(errs)))


def train_small_model(scene_root: Path, path: Path, iterations: int = 1200, seed: int = 0) -> Path:
    """A small network fitted to the scene's depth (L1 on world points), independent of sceneloc.training.trainer,
    so that these tests check localization, not the trainer. About a minute on 2 busy cores."""
    torch.manual_seed(seed)
    scene = load_scene(scene_root)
    s = OUTPUT_STRIDE
    x = torch.stack([to_network_input(scene.load_color(f))[0] for f in scene.train])
    y = torch.from_numpy(np.stack([backproject_depth(scene.load_depth(f), scene.K, f.world_from_cam)[s // 2::s, s // 2::s]
                                   for f in scene.train])).float().permute(0, 3, 1, 2)
    pts = y.permute(0, 2, 3, 1).reshape(-1, 3)
    pts = pts[torch.isfinite(pts).all(1)]
    center = pts.median(0).values
    arch = {"encoder_width": 8, "channels": 64, "head_hidden": 64}
    net = SceneCoordNet(center=center.tolist(), scale=float((pts - center).norm(dim=1).mean()), **arch)
    opt = torch.optim.AdamW(net.parameters(), 5e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 5e-3, total_steps=iterations)
    rng = np.random.default_rng(seed)
    net.train()
    for _ in range(iterations):
        b = rng.choice(len(x), 8, replace=False)
        valid = torch.isfinite(y[b]).all(1)
        loss = (net(x[b]) - torch.nan_to_num(y[b])).norm(dim=1)[valid].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    meta = {"arch": arch, "train_size": [scene.width, scene.height], "K": scene.K.tolist(), "scene": str(scene_root)}
    save_model(path, net.eval(), meta)
    return path


def replace_line(path: Path, lineno: int, text: str) -> None:
    """Line ``lineno`` (1-based) of a text file replaced by ``text``: a malformed file for reader tests."""
    lines = path.read_text().splitlines()
    lines[lineno - 1] = text
    path.write_text("\n".join(lines) + "\n")


def load_error(scene_root: Path, tmp_path: Path, edit) -> str:
    """The one-line InputError of loading a copy of ``scene_root`` after ``edit(copy)``."""
    import shutil

    import pytest

    from sceneloc.errors import InputError
    from sceneloc.scenes.detect import load_scene

    root = tmp_path / "s"
    shutil.copytree(scene_root, root)
    edit(root)
    with pytest.raises(InputError) as e:
        load_scene(root)
    return str(e.value)
