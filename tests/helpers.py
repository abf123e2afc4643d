"""Checks several test modules share (importable as ``helpers``: pytest puts tests/ on the path for its conftest)."""
import numpy as np
import torch

from sceneloc.network.predict import predict_coords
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
