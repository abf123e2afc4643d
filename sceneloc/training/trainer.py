"""The train stage: fit a scene coordinate regressor to one scene (options: :mod:`sceneloc.training.config`).

Two phases share the budget. End to end: every step mixes crops from many training views (the lesson of
ACE: batches from one view barely move a per-scene network); each crop is a random scale/rotation/brightness
warp of a training image, and every output cell keeps the source pixel it stands for, so the losses use the
source camera and pose unchanged. Head only: the encoder is frozen and the head trains on a shuffled buffer of
its features from all views (:mod:`sceneloc.training.buffer`), which is several times more steps per CPU-minute.
With the pretrained encoder (``finetune``), an optional first head-only phase on the pretrained features
(``head_warmup``) gives the end-to-end phase a head that already points the right way (linear probe, then
fine-tune).
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sceneloc import __version__
from sceneloc.errors import InputError
from sceneloc.files import atomic_torch_save
from sceneloc.localization.trust import SceneExtent
from sceneloc.network import int8
from sceneloc.network.encoders import ENCODERS, FROM_PRETRAINED, FROZEN, fit_batchnorm, pretrained_encoder
from sceneloc.network.keyframes import Keyframes
from sceneloc.network.model import OUTPUT_STRIDE, SceneCoordNet, arch_kwargs, encoder_arch, fuse_conv_bn, normalise_gray
from sceneloc.network.model_file import model_in_memory, save_model
from sceneloc.runtime import autocast, cpu_has_fast_bf16, numpy_without_hugepages, pick_device
from sceneloc.training.auto import (
    Validation,
    cycle_minutes,
    held_out_stretches,
    is_video,
    stop_reason,
    threshold_t,
    validate,
    validation_views,
)
from sceneloc.training.batches import make_batch
from sceneloc.training.buffer import build_buffer, head_flat
from sceneloc.training.config import TrainConfig, fill_speed_defaults
from sceneloc.training.consistency import Consistency, keyframe_errors, measure
from sceneloc.training.keyframes import build_keyframes, training_views
from sceneloc.training.memory import budget_bytes
from sceneloc.training.objective import PhaseContext, make_cells, phase_context, scene_loss
from sceneloc.training.sources import load_training_set
from sceneloc.training.trainset import TrainingSet
from sceneloc.training.view_check import ViewCheck, check_views, without_views

ARCH = {"name": "sceneloc-fcn", "version": 1, "encoder": "scratch", "encoder_width": 16, "channels": 256,
        "head_hidden": 256, "encoder_last_kernel": 3, "encoder_mid_channels": 256}


@dataclass
class TrainResult:
    model_path: Path
    iterations: int
    seconds: float
    final_loss: float
    inlier_fraction: float  # of output cells within 10 px (640 scale) in the last steps
    bytes: int
    supervision: str
    phase_steps: list[int]  # steps of the head warm-up, the end-to-end phase and the head on the buffer
    stop: str = ""  # --minutes auto: why training stopped
    excluded: list[dict] = dataclasses.field(default_factory=list)  # views left out: their poses disagree
    held_out: list[str] = dataclasses.field(default_factory=list)  # --minutes auto: views held out to validate
    # training views in the scene, loaded (fewer where they did not fit the memory budget), the budget in GB
    views: dict = dataclasses.field(default_factory=dict)
    queries: str = ""  # what the keyframes do at query time and why (training.consistency), "" without keyframes


def _scene_normalisation(ts: TrainingSet) -> tuple[np.ndarray, float]:
    pts = ts.sample_points(20000)
    if len(pts) < 100:  # poses only: centre on the cameras, scale of a room
        c = ts.centers.mean(0)
        return c, float(max(1.0, np.linalg.norm(ts.centers - c, axis=1).mean() + 1.0))
    c = np.median(pts, 0)
    return c, float(np.linalg.norm(pts - c, axis=1).mean())


def _scene_extent(ts: TrainingSet, center: np.ndarray, view_distance: float, metric: bool) -> dict:
    """How far the training cameras stand from the scene's centre and from what they see: the sizes the
    localizer's rules compare with (an object's cameras stand many of its radii away, a room's inside it)."""
    radius = np.linalg.norm(ts.centers - center, axis=1)
    return {"camera_radius": float(radius.max()) if len(radius) else 0.0, "view_distance": float(view_distance),
            "metric": bool(metric)}


def _metric(source: str | Path) -> bool:
    """Whether to take the training poses as metres: a scene's, and a map's made from a scene's poses
    (``--poses-from``); an SfM map of photos is in SfM units (training.keyframes.training_views says the same)."""
    doc_path = Path(source) / "map.json"
    if not doc_path.is_file():
        return True
    return bool((json.loads(doc_path.read_text()).get("options") or {}).get("poses_from"))


def _held_out(ts: TrainingSet, left_out: set[str], wanted: int, view_distance: float) -> tuple[list[str], list[str]]:
    """(views to validate on, more views left out with them): whole stretches of a video, else single views."""
    keep = [i for i, n in enumerate(ts.names) if n not in left_out]
    names = [ts.names[i] for i in keep]
    if is_video(ts.cam_from_world[keep], view_distance):
        return held_out_stretches(names, wanted)
    return validation_views(names, wanted), []


def checkpoint_path(model_path: Path) -> Path:
    return model_path.with_name(model_path.name + ".ckpt")


def new_state(kinds, phase: int = 0) -> dict:
    """Fresh progress of a training whose phases are ``kinds``, starting at ``phase`` (checkpointed as is)."""
    return {"phase": phase, "step": 0, "elapsed": 0.0, "tau_start": None, "phase_step": 0, "phase_elapsed": 0.0,
            "phases": list(kinds), "phase_steps": [0] * len(kinds)}


def train(scene: str | Path, model_path: str | Path, minutes: float | str | None = "auto", iterations: int | None = None,
          supervision: str = "auto", device: str = "auto", resume: bool = False, seed: int = 0,
          progress: bool = True, **options) -> TrainResult:
    """Train a model for one scene and write it to ``model_path`` (atomically).

    ``scene`` is a 7-Scenes-format scene (its training split) or a ``sceneloc map`` output folder.
    Phases share the budget (``minutes`` and/or ``iterations``, whichever ends first): for ``finetune``
    optionally the head alone on the pretrained features (``head_warmup`` of the budget), the whole network
    end to end on crops from many views, then (``head_fraction`` of the budget) the head alone on a shuffled
    buffer of frozen encoder features from all views. Each phase's schedule (learning rate, threshold)
    follows its share, so the model at the end is the one to keep. A checkpoint is written every
    ``checkpoint_minutes`` next to the model (and on Ctrl-C); ``resume=True`` continues from it.
    """
    threads_before = torch.get_num_threads()
    numpy_without_hugepages()  # the buffer's arrays: up to 5x faster to fill (see its docstring)
    try:
        return _train(scene, model_path, minutes, iterations, supervision, device, resume, seed, progress, **options)
    finally:  # ``threads`` is for this training only: the caller's queries afterwards get their own setting
        torch.set_num_threads(threads_before)


def _train(scene, model_path, minutes, iterations, supervision, device, resume, seed, progress, **options) -> TrainResult:
    cfg = TrainConfig(minutes=minutes, iterations=iterations, supervision=supervision, seed=seed, **options)
    if cfg.minutes == "auto" and cfg.iterations is not None:  # an iteration budget is a fixed budget
        cfg.minutes = None
    if cfg.minutes is None and cfg.iterations is None:
        raise InputError("train: give --minutes or --iterations")
    if cfg.minutes != "auto" and cfg.minutes is not None and not cfg.minutes > 0:
        raise InputError(f"train: --minutes must be positive or auto, got {cfg.minutes}")
    if cfg.encoder not in ENCODERS:
        raise InputError(f"train: --encoder {cfg.encoder}: unknown (one of {', '.join(ENCODERS)})")
    if cfg.encoder in FROZEN:
        cfg.head_fraction = 1.0
    elif not 0.0 <= cfg.head_fraction < 1.0:
        raise InputError(f"train: head_fraction must be in [0, 1), got {cfg.head_fraction}")
    warmup = cfg.head_warmup if cfg.encoder in FROM_PRETRAINED and cfg.encoder not in FROZEN else 0.0
    if not (0.0 <= warmup and warmup + cfg.head_fraction < 1.0) and cfg.encoder not in FROZEN:
        raise InputError(f"train: head_warmup + head_fraction must be below 1, got {warmup} + {cfg.head_fraction}")
    model_path = Path(model_path)
    dev = pick_device(device)
    fill_speed_defaults(cfg, fast=dev.type == "cuda" or cpu_has_fast_bf16())
    if not cfg.first_minutes > 0:
        raise InputError(f"train: --first-minutes must be positive, got {cfg.first_minutes}")
    torch.manual_seed(cfg.seed)
    if dev.type == "cpu" and cfg.threads:  # otherwise torch's default: OMP_NUM_THREADS, else all cores
        torch.set_num_threads(cfg.threads)
    if cfg.crop % OUTPUT_STRIDE:
        raise InputError(f"train: --crop must be a multiple of {OUTPUT_STRIDE}, got {cfg.crop}")
    arch = dict(ARCH, encoder=cfg.encoder, head_hidden=cfg.head_hidden)
    if cfg.encoder in FROM_PRETRAINED:
        encoder, arch["encoder_hash"], enc_meta = pretrained_encoder(cfg.encoder_file)
        arch.update(encoder_arch(enc_meta))  # the network is built around the file's encoder
    # on a CPU, about 320 px wide (half of 640x480) buys four times the views per minute; the pretrained
    # encoder learned its features at that scale (320x240, f = 262.5 px), so it keeps 320 on CUDA too
    t_load = time.monotonic()
    ts = load_training_set(scene, supervision=cfg.supervision, scale=cfg.scale,
                           target_width=320 if dev.type == "cpu" or cfg.encoder in FROM_PRETRAINED else 640,
                           progress=progress, passes=cfg.buffer_passes, memory_gb=cfg.memory_gb)
    timings = {"load": round(time.monotonic() - t_load, 1)}
    views = {"in_source": ts.views_in_source or len(ts.images), "loaded": len(ts.images),
             "memory_budget_gb": round(budget_bytes(cfg.memory_gb) / 2**30, 2)}
    view_check = None
    if cfg.check_views:
        t_check = time.monotonic()
        view_check = check_views(ts, progress)
        timings["view_check"] = round(time.monotonic() - t_check, 1)
        for e in view_check.excluded:
            _say(progress, f"train: leaving out {e['name']}: {e['reason']}")
    left_out = {e["name"] for e in view_check.excluded} if view_check else set()
    auto = cfg.minutes == "auto"
    view_distance = ts.typical_depth()
    held_out, stretches = _held_out(ts, left_out, cfg.validation_views, view_distance) if auto else ([], [])
    held_out_views, thr_t, metric = [], 0.0, _metric(scene)
    if held_out:
        found = training_views(scene, use_depth=False)
        by_name = {v.name: v for v in (found[0] if found else [])}
        held_out_views = [by_name[n] for n in held_out if n in by_name]
        held_out = [v.name for v in held_out_views]
        thr_t = threshold_t(metric, np.array([v.world_from_cam for v in held_out_views]), view_distance)
    left_out |= set(held_out) | set(stretches)
    ts = without_views(ts, left_out)
    center, scale = _scene_normalisation(ts)
    extent = _scene_extent(ts, center, view_distance, metric)
    net = SceneCoordNet(center=center, scale=scale, **arch_kwargs(arch))
    if cfg.encoder in FROM_PRETRAINED:
        net.encoder.load_state_dict(encoder.state_dict())
    elif cfg.encoder == "random":
        fit_batchnorm(net.encoder, ts.images, torch.device("cpu"), seed=cfg.seed)
    net.to(dev).to(memory_format=torch.channels_last)
    # head warm-up on the pretrained features (finetune only), end to end, then the head on the tuned features;
    # with --minutes auto the later cycles restart from end to end (the head is warm by then)
    kinds = ("head", "e2e", "head")
    if ts.supervision == "none":
        warmup = 0.0
    shares = (warmup, 1.0 - cfg.head_fraction - warmup, cfg.head_fraction)
    later_shares = (0.0, 1.0 - cfg.head_fraction, cfg.head_fraction)
    state = new_state(kinds)
    ckpt = checkpoint_path(model_path)
    saved = None
    if resume:
        if not ckpt.exists():
            raise InputError(f"{ckpt}: no checkpoint to resume from")
        saved = torch.load(ckpt, map_location="cpu", weights_only=True)
        if saved.get("state", {}).get("phases") != list(kinds):
            raise InputError(f"{ckpt}: a checkpoint of an older sceneloc version; train again without --resume")
        net.load_state_dict(saved["net"])
        state = saved["state"]
    state.setdefault("phase_steps", [0] * len(kinds))  # checkpoints from before phase_steps lack it
    state.setdefault("cycle", 0)
    state.setdefault("cycle_minutes", [])
    W, H = ts.images[0].shape[1], ts.images[0].shape[0]
    ctx = phase_context(ts, cfg, dev)
    recent: dict = {"loss": [], "inl": []}
    keyframes, keyframe_s, encoder_final = None, 0.0, False
    consistency, kf_errors = None, {}  # kf_errors: the keyframes' own disagreement, by their names (one per set)
    history = [Validation(**v) for v in state.get("validation", [])]
    stop = ""

    def finish_encoder() -> None:
        """The encoder is final (the last head phase): its int8 ranges and the keyframes, within that budget."""
        nonlocal keyframes, keyframe_s, encoder_final
        if "int8" not in state:  # checkpointed: a resumed run keeps it
            state["int8"] = _int8_record(net.encoder, ts)
        keyframes, keyframe_s = _build_keyframes(scene, net, ts, cfg, progress, left_out, view_distance)
        encoder_final = True

    while True:
        cycle = state["cycle"]
        if auto:
            minutes_c = cycle_minutes(cycle, cfg.first_minutes, cfg.max_minutes, sum(state["cycle_minutes"]))
        else:
            minutes_c = cfg.minutes
        encoder_final = False
        for phase in range(len(kinds)):
            share = (shares if cycle == 0 else later_shares)[phase]
            if phase < state["phase"] or share == 0:
                continue
            if phase > state["phase"]:
                state.update(phase=phase, phase_step=0, phase_elapsed=0.0, tau_start=None)
                saved = None
            budget_s = minutes_c * 60 * share if minutes_c is not None else None
            its = max(1, round(cfg.iterations * share)) if cfg.iterations is not None else None
            run_phase(kinds[phase], phase, net, ctx, state, budget_s, its, ckpt, saved, recent, progress,
                      on_final_encoder=finish_encoder)
        if not auto:
            break
        state["cycle_minutes"].append(minutes_c)
        if not encoder_final:  # no head phase ran last (head_fraction 0)
            keyframes, keyframe_s = _build_keyframes(scene, net, ts, cfg, progress, left_out, view_distance)
        done = sum(state["cycle_minutes"])
        if not held_out:
            stop = f"one cycle of {done:g} minutes: too few training views to hold some out"
            break
        meta = _meta(cfg, arch, scene, ts, center, scale, warmup, state, recent, dev, W, H, view_check, held_out,
                     history, "", extent, stretches)
        # the model as its file would hold it, in memory: an interrupted run leaves no side file behind
        trial = model_in_memory(net.eval(), meta, keyframes, dev, cfg.encoder_file)
        consistency = _consistency(trial, keyframes, ts, dev, kf_errors, progress)
        history.append(validate(trial, held_out_views, str(dev), done, thr_t, metric))
        state["validation"] = [dataclasses.asdict(v) for v in history]
        v = history[-1]
        # held-out poses are checked against ground truth no better than the keyframes' poses agree with each other
        noise_t, noise_r_deg = consistency.noise_floor() if consistency else (0.0, 0.0)
        stop = stop_reason(history, done, cfg.max_minutes, noise_t=noise_t, noise_r_deg=noise_r_deg)
        _say(progress, f"train: after {done:g} min, {v.right}/{v.views} held-out views right with keyframes, "
                       f"{v.right_network}/{v.views} with the network alone" + (f"; stop ({stop})" if stop else ""))
        if stop:
            break
        fresh = new_state(kinds, phase=1)  # the next cycle starts end to end; totals and history carry over
        fresh.update(step=state["step"], elapsed=state["elapsed"], cycle=cycle + 1, phase_steps=state["phase_steps"],
                     cycle_minutes=state["cycle_minutes"], validation=state["validation"])
        state = fresh
    meta = _meta(cfg, arch, scene, ts, center, scale, warmup, state, recent, dev, W, H, view_check, held_out, history,
                 stop, extent, stretches)
    if not encoder_final:  # no head phase ran last (head_fraction 0)
        keyframes, keyframe_s = _build_keyframes(scene, net, ts, cfg, progress, left_out, view_distance)
    if keyframes is not None:
        if consistency is None:  # else --minutes auto measured it on the last cycle's model, this one
            consistency = _consistency(model_in_memory(net.eval(), meta, keyframes, dev, cfg.encoder_file), keyframes,
                                       ts, dev, kf_errors, progress)
        meta["keyframes"] = {"count": len(keyframes), "points": int(keyframes.offsets[-1]),
                             "seconds": keyframe_s, "lift": keyframes.lift, "corner_kind": keyframes.corner_kind,
                             "cover_share": keyframes.cover_share, "bytes": keyframes.nbytes(),
                             "consistency": consistency.to_meta() if consistency else None}
    timings.update(train=round(state["elapsed"], 1), keyframes=keyframe_s)
    meta["training"].update(views=views, timings_s=timings)
    nbytes = save_model(model_path, net.eval(), meta, keyframes=keyframes)
    ckpt.unlink(missing_ok=True)
    return TrainResult(model_path=model_path, iterations=state["step"], seconds=state["elapsed"],
                       final_loss=float(np.mean(recent["loss"])), inlier_fraction=float(np.mean(recent["inl"])),
                       bytes=nbytes, supervision=ts.supervision, phase_steps=list(state["phase_steps"]), stop=stop,
                       excluded=view_check.excluded if view_check else [], held_out=held_out, views=views,
                       queries=consistency.summary(SceneExtent.from_meta(meta, scale).length) if consistency else "")


def _meta(cfg: TrainConfig, arch: dict, scene, ts: TrainingSet, center, scale: float, warmup: float, state: dict,
          recent: dict, dev, W: int, H: int, view_check: ViewCheck | None, held_out: list[str],
          history: list[Validation], stop: str, extent: dict, stretches: list[str]) -> dict:
    """The model file's metadata (docs/formats/model_file.md)."""
    meta = {"arch": arch, "sceneloc_version": __version__, "scene": str(Path(scene).resolve()),
            "train_size": [W, H], "K": ts.reference_K().tolist(), "center": center.tolist(), "scale": scale,
            "extent": extent,
            "supervision": ts.supervision,
            "training": {"iterations": state["step"], "seconds": round(state["elapsed"], 1), "batch": cfg.batch,
                         "crop": cfg.crop, "head_fraction": cfg.head_fraction, "head_warmup": warmup, "head_batch": cfg.head_batch,
                         "buffer_passes": cfg.buffer_passes, "tilt_deg": cfg.tilt_deg,
                         # steps per phase (head warm-up, end to end, head on buffer): on a shared machine a time
                         # budget buys a varying number of them, which explains most of the run-to-run spread
                         "phase_steps": list(state["phase_steps"]),
                         "frames": len(ts.images), "final_loss": float(np.mean(recent["loss"])),
                         "inlier_fraction_10px": float(np.mean(recent["inl"])), "device": str(dev), "seed": cfg.seed}}
    if ts.triangulation_s:  # a scene without depth maps: its SIFT points were triangulated first
        meta["training"]["triangulation_s"] = ts.triangulation_s
    if ts.cameras:  # the map's lenses: queries from those cameras are undistorted as the training views were
        meta["cameras"] = ts.cameras
    if state.get("int8"):  # activation ranges for int8 queries on a CPU (sceneloc/network/int8.py)
        meta["int8"] = state["int8"]
    if view_check is not None:  # the views left out because their poses disagree with their neighbours'
        meta["training"]["view_check"] = view_check.to_meta()
    if cfg.minutes == "auto":
        meta["training"]["auto"] = {"held_out": held_out, "held_out_stretches": stretches,
                                    "cycle_minutes": state["cycle_minutes"],
                                    "validation": [v.to_meta() for v in history], "stop": stop}
    return meta


def _say(progress: bool, line: str) -> None:
    if progress:
        tqdm.write(line, file=sys.stderr)


def run_phase(kind: str, phase: int, net: SceneCoordNet, ctx: PhaseContext, state: dict, budget_s: float | None,
              its: int | None, ckpt: Path, saved: dict | None, recent: dict, progress: bool,
              on_final_encoder: Callable[[], None] | None = None) -> None:
    """One phase: ``kind`` "e2e" = end to end on crops, "head" = head only on the feature buffer.

    ``state`` is the checkpointed progress (:func:`new_state`), updated in place; ``on_final_encoder`` is called
    once the last phase's buffer is built, when the encoder will not change any more."""
    cfg, ts, dev, px = ctx.cfg, ctx.ts, ctx.dev, ctx.px
    rng = np.random.default_rng(cfg.seed + 7919 * phase + 104729 * state.get("cycle", 0) + state["phase_step"])
    if kind == "e2e":
        params, lr0 = list(net.parameters()), cfg.lr
        net.train()
    else:
        t0 = time.monotonic()
        buf = build_buffer(net.encoder, ts, dev, passes=cfg.buffer_passes, seed=cfg.seed, progress=progress,
                           tilt_deg=cfg.tilt_deg,
                           max_seconds=cfg.buffer_max_share * budget_s if budget_s else None)
        t_final = time.monotonic()
        if phase == len(state["phases"]) - 1 and on_final_encoder is not None:  # the encoder is final from here on
            on_final_encoder()
        # building the buffer is part of the budget; the keyframes are not: their count grows with the ground a
        # scene covers, and 181 keyframes of 2,100 views took 12 s of a 45 s head phase, every cycle
        # (docs/experiments/2026-12-21_scenes-of-real-size.md)
        if state["phase_step"] == 0:
            state["elapsed"] += t_final - t0
            state["phase_elapsed"] += t_final - t0
        # each cell's geometry once, not per step: at 512 cells a step is small enough for that to count
        buf_cells = make_cells(buf.frame, buf.uv, buf.target, buf.depth, ctx.tens, dev)
        for prm in net.encoder.parameters():
            prm.requires_grad_(False)
        params, lr0 = list(net.head.parameters()), cfg.head_lr
        net.head.train()
    # fused: one kernel for all parameters, a fraction of the unfused update's time (docs/method.md, "Figures behind the code")
    opt = torch.optim.AdamW(params, lr=lr0, weight_decay=1e-4, fused=dev.type in ("cpu", "cuda"))
    if saved is not None and "opt" in saved:
        opt.load_state_dict(saved["opt"])

    def frac() -> float:
        fr = [state["phase_elapsed"] / budget_s] if budget_s else []
        fr += [state["phase_step"] / its] if its else []
        return min(1.0, max(fr))

    def save_ckpt():
        atomic_torch_save({"net": net.state_dict(), "opt": opt.state_dict(), "state": state}, ckpt)

    desc = "train: end to end" if kind == "e2e" else ("train: head warm-up" if phase == 0 else "train: head on buffer")
    bar = tqdm(total=1000, desc=desc, disable=not progress, dynamic_ncols=True,
               bar_format="{l_bar}{bar}| {percentage:3.0f}% [{elapsed}<{remaining}{postfix}]")
    last_ckpt = t_prev = time.monotonic()
    try:
        while frac() < 1.0:
            p = frac()
            lr = lr0 * min(1.0, p / 0.03 + 0.05) * (0.5 * (1 + math.cos(math.pi * p)) * 0.98 + 0.02)
            for gparam in opt.param_groups:
                gparam["lr"] = lr
            if kind == "e2e":
                imgs, frame, uv, target, depth, inside = make_batch(ts, rng, cfg.batch, cfg.crop, tilt_deg=cfg.tilt_deg)
                x = torch.from_numpy(imgs)[:, None].to(dev).contiguous(memory_format=torch.channels_last)
                with autocast(dev):
                    pred = net(x)
                xyz = pred.float().permute(0, 2, 3, 1).reshape(-1, 3)[torch.from_numpy(inside).to(dev)]
                cells = make_cells(frame[inside], uv[inside], target[inside], depth[inside], ctx.tens, dev)
            else:
                sel = rng.integers(0, len(buf), cfg.head_batch)
                cells = buf_cells.take(sel)
                with autocast(dev):
                    out = head_flat(net.head, buf.features[torch.from_numpy(sel)].to(dev).float())  # bf16 store
                xyz = out.float() * net.scale + net.center.view(1, 3)
            loss, ang, tau = scene_loss(xyz, cells, p, ctx, state, rng)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            now = time.monotonic()
            state["step"] += 1
            state["phase_step"] += 1
            state["elapsed"] += now - t_prev
            state["phase_elapsed"] += now - t_prev
            t_prev = now
            if state["phase_step"] % 10 == 1 or not recent["loss"]:  # every 10 steps: each costs a share of a head step
                recent["loss"] = (recent["loss"] + [loss.item()])[-50:]
                recent["inl"] = (recent["inl"] + [(ang < 10 * px).float().mean().item()])[-50:]
                bar.n = int(1000 * frac())
                bar.set_postfix_str(f"it={state['phase_step']} loss={np.mean(recent['loss']):.1f} "
                                    f"inl10px={np.mean(recent['inl']):.2f} tau={tau:.1f}px")
            if now - last_ckpt > cfg.checkpoint_minutes * 60:
                save_ckpt()
                last_ckpt = now
    except KeyboardInterrupt:
        save_ckpt()
        bar.close()
        raise
    bar.n = 1000
    bar.close()
    state["phase_steps"][phase] += state["phase_step"]  # summed over the cycles of --minutes auto
    for prm in net.parameters():
        prm.requires_grad_(True)


def _build_keyframes(scene, net: SceneCoordNet, ts: TrainingSet, cfg: TrainConfig, progress: bool,
                     exclude: set[str], view_distance: float) -> tuple[Keyframes | None, float]:
    """(keyframes or None where there are none, seconds), from the final encoder: as many as cover the poses of
    all the scene's training views (those not loaded for training too), at most ``cfg.keyframes``.

    Keyframes lift corners with the depth maps only where training may use them (``--supervision none`` or
    ``sfm`` on a scene with depth maps means: do as if there were none); elsewhere they triangulate them."""
    t0 = time.monotonic()
    keyframes = None if not cfg.keyframes else build_keyframes(
        scene, fuse_conv_bn(net.encoder).eval(), ts.reference_K(), cfg.keyframes, progress,
        use_depth=ts.supervision == "depth", exclude=exclude, view_distance=view_distance)
    return keyframes, round(time.monotonic() - t0, 1)


def _consistency(model, keyframes: Keyframes | None, ts: TrainingSet, dev, cache: dict,
                 progress: bool) -> Consistency | None:
    """Whether ``keyframes`` may replace ``model``'s network poses (:mod:`sceneloc.training.consistency`), written
    into ``model.meta`` for the queries that validate it; ``cache`` keeps the keyframes' own errors by their names."""
    if keyframes is None:
        return None
    names = tuple(keyframes.names)
    if names not in cache:
        cache.clear()
        cache[names] = keyframe_errors(keyframes, ts.reference_K(), ts.images[0].shape[1])
    row = {n: i for i, n in enumerate(ts.names)}
    views = {n: (ts.images[row[n]], ts.Ks[row[n]]) for n in names if n in row}
    c = measure(model, keyframes, views, str(dev), cache[names])
    model.meta.setdefault("keyframes", {})["consistency"] = c.to_meta()
    _say(progress, f"train: {c.summary(SceneExtent.from_meta(model.meta, float(model.net.scale)).length)}")
    return c


def _int8_record(encoder: torch.nn.Module, ts: TrainingSet) -> dict | None:
    """Activation ranges for int8 queries (:mod:`sceneloc.network.int8`) from evenly spaced training views."""
    if not int8.available():
        return None
    idx = np.linspace(0, len(ts.images) - 1, min(int8.CALIBRATION_VIEWS, len(ts.images))).round().astype(int)
    views = [torch.from_numpy(normalise_gray(ts.images[i]))[None, None] for i in idx]
    return int8.calibrate(fuse_conv_bn(encoder), views)


# --- CLI -------------------------------------------------------------------------------------------


