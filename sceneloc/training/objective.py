"""The training objective: output cells as the losses see them, and the loss of one step's predictions.

The angle loss (Li et al. 2018) in the cell's own view, the same loss in other views of its SfM point
(multi-view tracks), and a 3D-target term (depth or SfM points) that hands over to the angle loss, or a
constant-depth warm start with poses only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sceneloc.training.config import TrainConfig
from sceneloc.training.losses import (
    angle_error_px,
    angle_error_world_px,
    coord_error_px,
    robust,
    tau_schedule,
    world_rays,
)
from sceneloc.training.trainset import TrainingSet


@dataclass
class Cells:
    """Output cells as the losses see them: one row per cell, tensors on the training device."""
    centre: torch.Tensor  # (n, 3) camera centre of the cell's view, world
    ray: torch.Tensor  # (n, 3) unit viewing direction of its source pixel, world
    ray_length: torch.Tensor  # (n,) |K^-1 [u, v, 1]|: camera depth d lies d * ray_length along the ray
    focal: torch.Tensor  # (n,) pixels
    target: torch.Tensor  # (n, 3) world target, NaN where none
    depth: torch.Tensor  # (n,) camera depth of the target (1 where none)
    frame: np.ndarray  # (n,) view index, for multi-view track lookups
    uv: np.ndarray  # (n, 2) source pixel

    def take(self, idx: np.ndarray) -> "Cells":
        i = torch.from_numpy(idx).to(self.centre.device)
        return Cells(self.centre[i], self.ray[i], self.ray_length[i], self.focal[i], self.target[i], self.depth[i],
                     self.frame[idx], self.uv[idx])


def make_cells(frame: np.ndarray, uv: np.ndarray, target: np.ndarray, depth: np.ndarray, tens, dev) -> Cells:
    """:class:`Cells` of source pixels ``uv`` in views ``frame``, with ``tens`` = the views' camera tensors."""
    f_idx = torch.from_numpy(frame).to(dev)
    R, t, Kinv, focal = (a[f_idx] for a in tens)
    centre, ray, length = world_rays(torch.from_numpy(uv).float().to(dev), R, t, Kinv)
    return Cells(centre, ray, length, focal, torch.from_numpy(target).float().to(dev),
                 torch.from_numpy(depth).float().to(dev), frame, uv)


@dataclass
class PhaseContext:
    """What every phase's steps read: the views, their cameras on ``dev``, the config and the loss's scales."""

    ts: TrainingSet
    tens: tuple[torch.Tensor, ...]  # the views' (R, t, K^-1, focal) on dev (TrainingSet.camera_tensors)
    cfg: TrainConfig
    dev: torch.device
    px: float  # pixels at the training resolution per pixel at 640 width
    prior_depth: float  # metres along each ray for the poses-only warm start


def scene_loss(xyz: torch.Tensor, cells: Cells, p: float, ctx: PhaseContext, state: dict,
               rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, float]:
    """The training loss of predicted coordinates (n, 3) for ``cells`` at progress ``p`` (0..1) of the phase.

    Returns (loss, angle errors of the cells in px, soft-clamp threshold used).
    """
    ts, tens, cfg, px, dev = ctx.ts, ctx.tens, ctx.cfg, ctx.px, ctx.dev
    ang = angle_error_world_px(xyz, cells.centre, cells.ray, cells.focal)
    if state.get("tau_start") is None:
        state["tau_start"] = float(np.clip(ang.median().item(), 50 * px, 1000 * px))
    # the clamp follows the schedule but never drops below the batch's median error: a threshold far below
    # the errors leaves no gradient (tanh saturates), which stalls short CPU runs
    tau = max(tau_schedule(p, state["tau_start"], cfg.tau_end_px * px), float(ang.detach().median()))
    loss = robust(ang, tau).mean()
    mv = ts.track_views(cells.frame, cells.uv, rng)
    if mv is not None:  # multi-view: the same SfM point's angle in another view
        idx, f2 = torch.from_numpy(mv[0]).to(dev), torch.from_numpy(mv[1]).to(dev)
        e_mv = angle_error_px(xyz[idx], torch.from_numpy(mv[2]).float().to(dev), *(a[f2] for a in tens))
        loss = loss + robust(e_mv, max(tau, float(e_mv.detach().median()))).mean()
    if ts.supervision in ("depth", "sfm"):
        has = torch.isfinite(cells.target[:, 0])
        # hand over to the angle loss: weight 1 until `coord_handover` of the phase, then linearly to `coord_weight_end`
        h = cfg.coord_handover
        w3d = 1.0 if p < h else 1.0 - (1.0 - cfg.coord_weight_end) * (p - h) / max(1e-9, 1.0 - h)
        e3d = coord_error_px(xyz[has], cells.target[has], cells.depth[has], cells.focal[has])
        if len(e3d):
            loss = loss + w3d * e3d.mean()  # L1-like: a constant pull however far off
    elif ts.supervision == "none" and p < 0.15:  # warm start: a constant-depth point along each ray (DSAC*)
        prior = cells.centre + cells.ray * (ctx.prior_depth * cells.ray_length)[:, None]
        e0 = coord_error_px(xyz, prior, torch.full_like(cells.focal, ctx.prior_depth), cells.focal)
        loss = loss + (1 - p / 0.15) * robust(e0, 1000 * px).mean()
    return loss, ang, tau


def phase_context(ts: TrainingSet, cfg: TrainConfig, dev: torch.device) -> PhaseContext:
    return PhaseContext(ts, ts.camera_tensors(dev), cfg, dev, ts.images[0].shape[1] / 640.0,
                        cfg.prior_depth_m or ts.typical_depth())
