#!/usr/bin/env python3
"""Pretrain sceneloc's scene-agnostic encoder on many synthetic scenes.

Objective: dense cross-view correspondence (InfoNCE). Each step takes, from each of ``--batch`` scenes, a
pair of nearby training views, an augmented crop of each (zoom, rotation, brightness), and asks that the
encoder's feature at a cell of the first crop be closer to the feature at the same 3D point in the second
crop (found with the exact depth and poses, occlusions removed) than to the features of every other point
in the batch, from any scene. Features that identify a surface point across views and scenes are what a
per-scene head needs to map features to coordinates quickly (``sceneloc train --encoder pretrained``).

Why not ACE's objective (one regression head per scene, shared encoder): tried first here and measured: with
40 scenes the heads' median 3D error went from 402 to 386 px (320-px scale) in 2240 steps / 8.5 CPU minutes,
since every head sees only its share of the crops; regression from scratch needs far more steps than a
CPU gives. The contrastive loss gives every cell a target from the first step.

Scenes: ``sceneloc synth`` rooms of varied size (3.8-6 x 3.8-6 x 2.4-3.2 m), furniture, procedural textures
and lighting, seeds from 100 (0, the default scene, and 1-99 are kept for evaluation), rendered at 320x240,
f = 262.5 px: the resolution ``sceneloc train`` uses on a CPU. Resumable (``--resume``; checkpoint every
5 minutes and on Ctrl-C, with a usable snapshot ``OUT.snapshot.pt``), progress with ETA, CUDA when present.
The shipped ``sceneloc/weights/encoder_v1.pt`` was made with the command in README.md ("Pretrained encoder").
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from sceneloc.errors import InputError
from sceneloc.files import atomic_torch_save
from sceneloc.network.encoders import pretrained_encoder, save_encoder
from sceneloc.network.model import ENCODER_ARCH_KEYS, Encoder, encoder_arch
from sceneloc.runtime import autocast, pick_device
from sceneloc.scenes.synthetic import is_rendered, synth_scene
from sceneloc.training.pretraining import correspondences, project_centre, warped_crop
from sceneloc.training.sources import load_training_set
from sceneloc.training.trainer import ARCH

FIRST_SEED = 100  # seeds below are kept for evaluation scenes the encoder never saw


def room_size(seed: int) -> tuple[float, float, float]:
    rng = np.random.default_rng(10_000 + seed)
    return float(rng.uniform(3.8, 6.0)), float(rng.uniform(3.8, 6.0)), float(rng.uniform(2.4, 3.2))


def make_data(data: Path, scenes: int, frames: int) -> list[Path]:
    out = []
    for i in tqdm(range(scenes), desc="pretrain: scenes", unit="scene"):
        seed = FIRST_SEED + i
        folder = data / f"room-{seed}"
        if not is_rendered(folder, seed=seed, frames_per_sequence=frames, width=320, height=240):
            synth_scene(folder, frames=frames, train_seqs=1, test_seqs=0, width=320, height=240, seed=seed,
                        overwrite=True, progress=False, room_size=room_size(seed))
        out.append(folder)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="runs/pretrain_data", help="where the generated scenes are kept")
    ap.add_argument("--out", default="sceneloc/weights/encoder_v1.pt")
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--frames", type=int, default=100, help="frames per scene (one lap)")
    ap.add_argument("--minutes", type=float, default=45.0)
    ap.add_argument("--iterations", type=int, default=None, help="stop after this many steps (with --minutes: first)")
    ap.add_argument("--batch", type=int, default=8, help="view pairs per step, each from another scene")
    ap.add_argument("--crop", type=int, default=128)
    ap.add_argument("--max-gap", type=int, default=12, help="views of a pair are at most this many frames apart")
    ap.add_argument("--temperature", type=float, default=0.07)
    ap.add_argument("--neighbour-m", type=float, default=0.0,
                    help="3D points closer than this (metres) to the anchor's are not used as its negatives")
    ap.add_argument("--soft-m", type=float, default=0.0,
                    help="soft targets: weight every point of the batch by a Gaussian (this sigma, metres) of its 3D "
                         "distance to the anchor's, so that features vary smoothly over surfaces (0: one-hot)")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--gain", type=float, default=0.2, help="brightness jitter: gain in 1 +- this")
    ap.add_argument("--offset", type=float, default=12.0, help="brightness jitter: offset in +- this (grey levels)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--last-kernel", type=int, choices=[1, 3], default=ARCH["encoder_last_kernel"],
                    help="kernel of the encoder's last layer (1: a third fewer multiply-adds, receptive field 59 px)")
    ap.add_argument("--mid-channels", type=int, default=ARCH["encoder_mid_channels"],
                    help="channels of the layer before the last (128: about half the cost of the last two layers)")
    ap.add_argument("--init", default=None,
                    help="start from this encoder file (e.g. the shipped one) instead of random weights")
    args = ap.parse_args()
    if args.soft_m > 0 and args.neighbour_m > 0:  # a masked neighbour with a soft target weight: infinite loss
        ap.error("--soft-m and --neighbour-m exclude each other")
    arch = {k: ARCH[k] for k in ENCODER_ARCH_KEYS}
    arch["encoder_last_kernel"] = args.last_kernel
    arch["encoder_mid_channels"] = args.mid_channels
    init, init_state = None, None
    if args.init:  # checked before minutes of rendering; its pretraining is recorded in the new metadata
        try:
            init_enc, init_hash, init_meta = pretrained_encoder(args.init)
        except InputError as e:
            raise SystemExit(str(e))
        if encoder_arch(init_meta) != arch:
            raise SystemExit(f"{args.init}: encoder architecture {init_meta['arch']} is not sceneloc's {arch}")
        init_state = init_enc.state_dict()
        init = {"file": Path(args.init).name, "hash": init_hash, "pretraining": init_meta.get("pretraining")}
    dev = pick_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    folders = make_data(Path(args.data), args.scenes, args.frames)
    sets = [load_training_set(f, supervision="depth", target_width=320, progress=False) for f in folders]
    enc = Encoder.from_arch(arch).to(dev).to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(enc.parameters(), lr=args.lr, weight_decay=1e-4)
    out = Path(args.out)
    ckpt = Path(str(out) + ".ckpt")
    state = {"step": 0, "elapsed": 0.0}
    if init_state is not None:
        enc.load_state_dict(init_state)
    if args.resume and ckpt.exists():
        saved = torch.load(ckpt, map_location="cpu", weights_only=True)
        enc.load_state_dict(saved["net"])
        opt.load_state_dict(saved["opt"])
        state = saved["state"]
    rng = np.random.default_rng(args.seed + state["step"])
    budget = args.minutes * 60

    def progress() -> float:
        return min(1.0, max(state["elapsed"] / budget, state["step"] / args.iterations if args.iterations else 0.0))

    def save_ckpt():
        atomic_torch_save({"net": enc.state_dict(), "opt": opt.state_dict(), "state": state}, ckpt)
        save_encoder(str(out) + ".snapshot.pt", enc, {"arch": arch, "snapshot_step": state["step"]})

    bar = tqdm(total=1000, desc="pretrain: encoder",
               bar_format="{l_bar}{bar}| {percentage:3.0f}% [{elapsed}<{remaining}{postfix}]")
    recent = {"loss": [], "top1": []}
    t_prev = last = time.monotonic()
    enc.train()
    try:
        while progress() < 1.0:
            p = progress()
            lr = args.lr * min(1.0, p / 0.02 + 0.05) * (0.5 * (1 + math.cos(math.pi * p)) * 0.95 + 0.05)
            for grp in opt.param_groups:
                grp["lr"] = lr
            crops, pairs = [], []
            for s in rng.choice(len(sets), size=min(args.batch, len(sets)), replace=False):
                ts = sets[s]
                i = int(rng.integers(len(ts.images)))
                j = int(np.clip(i + rng.integers(-args.max_gap, args.max_gap + 1), 0, len(ts.images) - 1))
                ci, Ai = warped_crop(ts, i, rng, args.crop, args.gain, args.offset)
                cj, Aj = warped_crop(ts, j, rng, args.crop, args.gain, args.offset,
                                     centre=project_centre(ts, i, j, Ai, args.crop))
                idx, pos, X = correspondences(ts, i, j, Ai, Aj, args.crop)
                pairs.append((len(crops), idx, pos, X + 1000.0 * s))  # scenes far apart: never neighbours
                crops += [ci, cj]
            x = torch.from_numpy(np.stack(crops))[:, None].to(dev).contiguous(memory_format=torch.channels_last)
            with autocast(dev):
                f = enc(x)
            f = F.normalize(f.float(), dim=1)
            g = f.shape[-1]
            anchors, positives, points = [], [], []
            for b, idx, pos, X in pairs:
                if not len(idx):
                    continue
                anchors.append(f[b].flatten(1).T[torch.from_numpy(idx).to(dev)])
                points.append(torch.from_numpy(X).float().to(dev))
                grid = torch.from_numpy(pos / (g - 1) * 2 - 1).float().to(dev).view(1, 1, -1, 2)
                positives.append(F.grid_sample(f[b + 1:b + 2], grid, align_corners=True)[0, :, 0].T)
            if not anchors:
                continue
            a = torch.cat(anchors)
            q = F.normalize(torch.cat(positives), dim=1)
            pts = torch.cat(points)
            if len(a) > 2048:  # keep the similarity matrix small
                keep = torch.from_numpy(rng.choice(len(a), 2048, replace=False)).to(dev)
                a, q, pts = a[keep], q[keep], pts[keep]
            logits = a @ q.T / args.temperature
            labels = torch.arange(len(a), device=dev)
            if args.neighbour_m > 0:  # points this close are not negatives: features may vary smoothly there
                near = torch.cdist(pts, pts) < args.neighbour_m
                near.fill_diagonal_(False)
                logits = logits.masked_fill(near, float("-inf"))
            target = labels
            if args.soft_m > 0:  # symmetric, so the same soft targets serve both directions
                target = torch.softmax(-torch.cdist(pts, pts).square() / (2 * args.soft_m ** 2), dim=1)
            loss = 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            now = time.monotonic()
            state["step"] += 1
            state["elapsed"] += now - t_prev
            t_prev = now
            recent["loss"] = (recent["loss"] + [loss.item()])[-100:]
            recent["top1"] = (recent["top1"] + [(logits.argmax(1) == labels).float().mean().item()])[-100:]
            if state["step"] % 20 == 0:
                bar.n = int(1000 * progress())
                bar.set_postfix_str(f"it={state['step']} loss={np.mean(recent['loss']):.2f} "
                                    f"top1={np.mean(recent['top1']):.2f} n={len(a)} lr={lr:.1e}")
                bar.refresh()
            if now - last > 300:
                save_ckpt()
                last = now
    except KeyboardInterrupt:
        save_ckpt()
        raise
    bar.n = 1000
    bar.close()
    meta = {"arch": arch, "input": "gray (g-127)/64, stride 8", "train_resolution": [320, 240], "focal_px": 262.5,
            "pretraining": {"objective": "cross-view InfoNCE", "scenes": len(sets), "first_seed": FIRST_SEED,
                            "frames_per_scene": args.frames, "steps": state["step"], "seconds": round(state["elapsed"], 1),
                            "batch_pairs": args.batch, "crop": args.crop, "max_gap": args.max_gap,
                            "temperature": args.temperature, "neighbour_m": args.neighbour_m, "soft_m": args.soft_m, "lr": args.lr, "gain": args.gain, "offset": args.offset,
                            "seed": args.seed, "device": str(dev), "torch": str(torch.__version__), "init": init,
                            "final_loss": float(np.mean(recent["loss"])) if recent["loss"] else None,
                            "final_top1": float(np.mean(recent["top1"])) if recent["top1"] else None}}
    out.parent.mkdir(parents=True, exist_ok=True)
    digest = save_encoder(out, enc, meta)
    ckpt.unlink(missing_ok=True)
    print(json.dumps({"out": str(out), "hash": digest, **meta["pretraining"]}, indent=1))


if __name__ == "__main__":
    main()
