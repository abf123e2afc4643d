"""Training options: one home. Each field of :class:`TrainConfig` is a ``sceneloc train`` flag (``head_batch`` is
``--head-batch``) and a keyword of :func:`sceneloc.training.trainer.train`; the help text is in the field.

Each default is a decision; the figures behind it are in docs/method.md and the studies it links to.
"""
from __future__ import annotations

from dataclasses import dataclass

from sceneloc.network.encoders import ENCODERS
from sceneloc.network.keyframes import MAX_KEYFRAMES
from sceneloc.options import option


def minutes_value(text: str) -> float | str:
    """A ``--minutes`` value: "auto" or a number of minutes."""
    return "auto" if str(text).strip().lower() == "auto" else float(text)


@dataclass
class TrainConfig:
    # auto: one 1.5-minute cycle on the default room, 106 s for the whole build (docs/experiments/2026-12-18_numpy-hugepages.md)
    minutes: float | str | None = option("auto", "time budget in minutes, or auto: train in cycles (1.5, 1.5, 3 ... "
                                         "minutes) until a few held-out training views stop improving, at most "
                                         "--max-minutes (auto unless --iterations is given)", minutes_value)
    iterations: int | None = option(None, "iteration budget (with --minutes N: whichever ends first)", int)
    max_minutes: float = option(10.0, "with --minutes auto: the most training minutes")
    # 1.5: a network of 1 minute disagreed with its own keyframes on 6% of the default room's test frames, and a
    # second 1-minute cycle (a warm restart) left it worse than one 2-minute build (docs/experiments/2026-12-18_build-to-accuracy.md);
    # without the bookkeeping that 2-minute cycle spent outside training, 1.5 minutes train more steps than it
    # did (docs/experiments/2026-12-18_numpy-hugepages.md)
    # 4 without native bf16, where an end-to-end step costs about 4.5x as much: on the default room the 1.5-minute
    # start took cycles of 1.5, 1.5 and 3 minutes (379 s build, network alone 68%), one 4-minute cycle 259-260 s
    # (67-73%), one 3-minute cycle 199 s but 99.0% and 42% (docs/experiments/2026-12-19_first-cycle-without-bf16.md)
    first_minutes: float | None = option(None, "with --minutes auto: the first cycle's minutes (default: 1.5 on "
                                         "CUDA or a CPU with native bf16, else 4)", float)
    validation_views: int = option(8, "with --minutes auto: training views held out to decide when to stop (at "
                                   "most one in 12; none in scenes of fewer than 12 views, which train one cycle)")
    check_views: bool = option(True, "before training, leave out views whose poses disagree with their "
                               "neighbours' (matches that do not fit the given poses)")
    supervision: str = option("auto", "3D targets: depth maps, SfM points (a map folder's, or SIFT points "
                              "triangulated from a scene's poses), or none (poses only); auto: depth where the "
                              "scene has it, else SfM points", choices=("auto", "depth", "sfm", "none"))
    batch: int = option(8, "crops per end-to-end step, each from another training view")
    crop: int = option(128, "crop side in pixels at training resolution (a multiple of 8)")
    scale: float | None = option(None, "training resolution relative to the images (default: about 320 px wide on a "
                                 "CPU, 640 on CUDA)", float)
    lr: float = option(2e-3, "learning rate of the end-to-end phase")
    tau_end_px: float = option(2.0, "final soft-clamp threshold of the angle loss, pixels at 640 width")
    # the 3D targets' weight: 1 until coord_handover of each phase, then linearly down to coord_weight_end; handing
    # over early and fully to the angle loss measured best (docs/method.md, "Training options")
    coord_handover: float = option(0.2, "share of each phase after which the 3D-target weight starts to fall")
    coord_weight_end: float = option(0.0, "3D-target weight at the end of each phase")
    prior_depth_m: float | None = option(None, "poses-only warm start: a point this far along each ray (default: "
                                         "from the scene's size)", float)
    encoder: str = option("finetune", "pretrained: the shipped encoder, frozen, head-only training; finetune: start "
                          "from it, then train end to end and head only like scratch; scratch: learn the encoder "
                          "for this scene end to end first; random: a frozen random encoder (a baseline)",
                          choices=ENCODERS)
    encoder_file: str | None = option(None, "another pretrained encoder file (to evaluate one being pretrained); "
                                      "default: the one shipped in the package", str)
    head_fraction: float = option(0.5, "with --encoder scratch: share of the budget for training the head alone on "
                                  "a buffer of frozen encoder features (frozen encoders: all of it)")
    # linear probe, then fine-tune; not with --supervision none, where the warm-up head only learns the
    # constant-depth prior (docs/method.md, "Training options")
    head_warmup: float = option(0.1, "with --encoder finetune and depth or SfM targets: share of the budget for "
                                "training the head alone on the pretrained features before training end to end")
    # the head phase is compute-bound on a CPU: more, smaller steps learn more in its time (docs/method.md,
    # "Training options")
    head_batch: int = option(512, "buffer cells per head step, drawn from all views")
    head_hidden: int = option(256, "width of the head's 1x1 convolutions")
    head_lr: float = option(3e-3, "learning rate of the head phases")
    # without native bf16 the second pass costs head steps a short budget needs (docs/method.md, "Training options")
    buffer_passes: int | None = option(None, "copies of every view in the feature buffer, the first unaugmented "
                                       "(default: 2 on CUDA or a CPU with native bf16, else 1)", int)
    # without fast bf16 a full buffer costs ~100 s on one CPU thread, more than a short warm-up's budget
    buffer_max_share: float = option(0.5, "at most this share of a head phase's time goes to building its buffer")
    keyframes: int = option(MAX_KEYFRAMES, "at most this many training views kept as keyframes for precise queries "
                            "(as many as cover the training poses; about 44 kB each: ORB corners, SIFT in photo "
                            "collections, lifted with the depth maps or triangulated from the training poses); 0: none")
    memory_gb: float | None = option(None, "training's memory budget in GB: a scene with more views than fit trains "
                                     "on an evenly spread subset, and one where not even a few fit stops before "
                                     "loading (default: 15%% of the machine's memory)", float)
    tilt_deg: float = option(0.0, "perspective augmentation in degrees (end to end and the buffer's augmented "
                             "passes)")
    checkpoint_minutes: float = option(2.0, "minutes between checkpoints (MODEL.ckpt, for --resume)")
    threads: int | None = option(None, "torch CPU threads (default: all cores; on a machine busy with other work 1 "
                                 "is much faster)", int)
    seed: int = option(0, "random seed")


def fill_speed_defaults(cfg: TrainConfig, fast: bool) -> TrainConfig:
    """``cfg`` with the defaults that depend on the device's speed filled in where left None; ``fast``: CUDA or a
    CPU with native bf16."""
    if cfg.buffer_passes is None:
        cfg.buffer_passes = 2 if fast else 1
    if cfg.first_minutes is None:
        cfg.first_minutes = 1.5 if fast else 4.0
    return cfg
