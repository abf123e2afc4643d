"""Head-only training on a shuffled feature buffer (ACE's recipe).

The encoder is frozen; its features for every output cell of every training view (plus augmented copies)
go into one buffer, and each step trains the head on thousands of cells drawn from all views at once.
A step costs a small MLP instead of a CNN forward and backward pass, which is where the minutes go on a CPU.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from sceneloc.network.model import OUTPUT_STRIDE, Head, fuse_conv_bn, normalise_gray, output_pixel_centers
from sceneloc.runtime import autocast
from sceneloc.training.trainset import TrainingSet
from sceneloc.training.warp import map_points, warp_to, with_tilt

MIN_VIEWS = 8  # a time-capped buffer still holds at least this many views


@dataclass
class FeatureBuffer:
    features: torch.Tensor  # (N, C) bf16/fp16
    frame: np.ndarray  # (N,) training view index
    uv: np.ndarray  # (N, 2) source pixel (COLMAP convention)
    target: np.ndarray  # (N, 3) world target, NaN where none
    depth: np.ndarray  # (N,) camera depth of the target (1 where none)

    def __len__(self) -> int:
        return len(self.frame)


def _affine(rng: np.random.Generator, W: int, H: int) -> np.ndarray:
    """Source-from-output 2x3 map: a random zoom (2/3..3/2) and rotation (+-15 deg) about the image centre."""
    s = math.exp(rng.uniform(math.log(2 / 3), math.log(3 / 2)))
    a = math.radians(rng.uniform(-15, 15))
    L = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) / s
    c = np.array([W / 2, H / 2])
    return np.hstack([L, (c - L @ c)[:, None]])


@torch.no_grad()
def build_buffer(encoder: torch.nn.Module, ts: TrainingSet, device: torch.device, passes: int = 2, seed: int = 0,
                 progress: bool = True, max_seconds: float | None = None, tilt_deg: float = 0.0) -> FeatureBuffer:
    """Encoder features of every view: pass 0 as is, further passes randomly zoomed, rotated and re-lit.

    ``max_seconds`` stops early, after at least ``MIN_VIEWS`` views (views in random order within each pass,
    so the buffer still spans the scene): on a CPU without fast bf16 a full buffer of 600 views x 2 passes costs about 100 s on one
    thread, more than a short phase's whole budget.
    """
    rng = np.random.default_rng(seed)
    encoder.eval()
    encoder = fuse_conv_bn(encoder)  # a frozen copy with BatchNorm folded into the convolutions (faster)
    H, W = ts.images[0].shape
    cells = output_pixel_centers(H, W).reshape(-1, 2)
    # written in place: torch.cat of about a thousand per-view chunks (1.3M x 256 bf16) took 6-7 s on 2 cores
    store, count = None, 0
    frames, uvs = [], []
    bar = tqdm(total=passes * len(ts.images), desc="train: feature buffer", unit="view", disable=not progress)
    t0 = time.monotonic()
    order = [(p, int(i)) for p in range(passes) for i in rng.permutation(len(ts.images))]
    for n, (p, i) in enumerate(order):
        if max_seconds is not None and n >= MIN_VIEWS and time.monotonic() - t0 > max_seconds:
            break
        img = ts.images[i]
        A = np.array([[1.0, 0, 0], [0, 1.0, 0]]) if p == 0 else _affine(rng, W, H)
        g = img.astype(np.float32)
        if p > 0:
            A = with_tilt(A, rng, ts.Ks[i], tilt_deg)
            g = warp_to(g, A, (W, H)) * rng.uniform(0.9, 1.1) + rng.uniform(-8, 8)
        x = torch.from_numpy(normalise_gray(g))[None, None].to(device).contiguous(memory_format=torch.channels_last)
        with autocast(device):
            f = encoder(x)[0, :, : H // OUTPUT_STRIDE, : W // OUTPUT_STRIDE]  # sizes not divisible by 8
        uv = map_points(A, cells)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        f = f.reshape(f.shape[0], -1).T[torch.from_numpy(inside).to(device)].to(torch.bfloat16).cpu()
        if store is None:  # untouched pages cost nothing: a time-capped buffer only fills its start
            store = torch.empty((len(order) * len(cells), f.shape[1]), dtype=torch.bfloat16)
        store[count:count + len(f)] = f
        count += len(f)
        frames.append(np.full(int(inside.sum()), i, np.int64))
        uvs.append(uv[inside])
        bar.update()
    bar.close()
    frame, uv = np.concatenate(frames), np.concatenate(uvs)
    target, depth = ts.targets_at(frame, uv)
    return FeatureBuffer(store[:count], frame, uv, target, depth)


def head_flat(head: Head, x_nc: torch.Tensor) -> torch.Tensor:
    """The head's 1x1 convolutions as linear layers on (N, C) features (same weights, no image layout)."""
    def lin(conv, x):
        return F.linear(x, conv.weight.view(conv.out_channels, conv.in_channels), conv.bias)

    h = F.relu(lin(head.inp[0], x_nc))
    h = h + lin(head.block[2], F.relu(lin(head.block[0], h)))
    h = F.relu(lin(head.out[1], F.relu(h)))
    return lin(head.out[3], h)
