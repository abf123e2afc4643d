"""The head phase alone on one fixed encoder: which head-training options learn most in a time budget.

One full training's score varies by several points from run to run, since on a shared machine the
end-to-end phase gets a varying number of steps. This holds that phase fixed: it trains the warm-up and
end-to-end phases once (``--base``, reused when the file exists; 5 minutes are what a 10-minute default
training spends before its head phase), then runs the head phase alone for ``--seconds`` once per variant,
each from the same encoder and head, and scores every result on the scene's test frames (network alone) as
``benchmarks/bench_train.py`` does. Writes the result JSON (benchmarks/README.md) and OUT/bench_head.md.

    python benchmarks/bench_head.py runs/room --base runs/e2e.pt --seconds 300 \\
        --variants head_batch=4096 head_batch=512 head_batch=512,head_lr=0.002

A variant is ``KEY=VALUE[,KEY=VALUE...]`` over the fields of ``sceneloc.training.config.TrainConfig`` (the
names of ``sceneloc train``'s flags with ``_`` for ``-``); ``defaults`` is TrainConfig's defaults.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from sceneloc.network.model_file import load_model, save_model
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.training.config import TrainConfig
from sceneloc.training.objective import phase_context
from sceneloc.training.sources import load_training_set
from sceneloc.training.trainer import new_state, run_phase, train

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402

OWN = ("seed", "minutes", "iterations")  # TrainConfig fields a variant may not set: --seed, and the --seconds budget


def head_phase(base: Path, scene: Path, out: Path, seconds: float, seed: int, **options) -> list[int]:
    """The head phase of ``train`` alone, from ``base``'s encoder and head, for ``seconds``; writes ``out``."""
    mf = load_model(base, "cpu")
    net = mf.net.to(memory_format=torch.channels_last)
    cfg = TrainConfig(seed=seed, **options)
    cfg.buffer_passes = cfg.buffer_passes or 1
    ts = load_training_set(scene, supervision=mf.meta["supervision"], scale=None, target_width=mf.meta["train_size"][0],
                           progress=False)
    state = new_state(("head", "e2e", "head"), phase=2)  # train()'s phases, from the head phase on the buffer
    ctx = phase_context(ts, cfg, torch.device("cpu"))
    run_phase("head", 2, net, ctx, state, seconds, None, out.with_name(out.name + ".ckpt"), None,
              {"loss": [], "inl": []}, True)
    meta = {k: v for k, v in mf.meta.items() if k != "keyframes"}  # the base's keyframes are not in this file
    meta["training"] = dict(mf.meta["training"], head_only=dict(options, seconds=seconds, steps=state["phase_steps"][2]))
    save_model(out, net.eval(), meta)
    return state["phase_steps"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    ap.add_argument("--base", type=Path, required=True, help="warm-up + end-to-end model (trained here if absent)")
    ap.add_argument("--base-minutes", type=float, default=5.0)
    ap.add_argument("--seconds", type=float, default=300.0, help="head phase budget per variant")
    ap.add_argument("--variants", nargs="+", default=["defaults"], metavar="KEY=VALUE[,KEY=VALUE]",
                    help="training options per run, TrainConfig field names, e.g. head_batch=512 "
                         "head_batch=512,head_lr=0.002 (default: one run with TrainConfig's defaults)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_head"))
    common.add_results_argument(ap)
    args = ap.parse_args()
    variants = []
    for text in args.variants:
        try:
            options = common.parse_variant(text, TrainConfig)
        except ValueError as e:
            ap.error(f"--variants {text}: {e}")
        if set(options) & set(OWN):
            ap.error(f"--variants {text}: {', '.join(sorted(set(options) & set(OWN)))} cannot vary here")
        variants.append((text if options else "(defaults)", options))
    torch.set_num_threads(args.threads)
    if not args.base.exists():  # the phases before the head phase of a default training twice as long
        train(args.scene, args.base, minutes=args.base_minutes, head_warmup=0.2, head_fraction=0.0, threads=args.threads)
    scene = load_scene(args.scene)
    args.out.mkdir(parents=True, exist_ok=True)
    results = common.results_path("bench_head", args.results)
    rows = []
    for label, options in variants:
        model = args.out / f"head_{len(rows)}.pt"
        t0 = time.perf_counter()
        steps = head_phase(args.base, args.scene, model, args.seconds, args.seed, **options)[2]
        wall = time.perf_counter() - t0
        torch.set_num_threads(args.threads)
        row = dict(variant=label, options=options, steps=steps, train_s=wall,
                   **common.evaluate(model, scene, scene.test))
        rows.append(row)
        print(f"{row['variant']}: {steps} steps, {100 * row['acc_5cm_5deg']:.1f}% within 5cm/5deg", flush=True)
    common.write_results(results, {"scene": str(args.scene), "base": str(args.base), "seconds": args.seconds,
                                   "seed": args.seed, "threads": args.threads, "rows": rows})
    lines = [f"Head phase alone for {args.seconds:.0f} s on `{args.base}`, {len(scene.test)} test frames of `{args.scene}`",
             "", "| variant | head steps | 2cm/2° | 5cm/5° | 10cm/10° | median |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['variant']} | {r['steps']} | {100 * r['acc_2cm_2deg']:.1f}% | {100 * r['acc_5cm_5deg']:.1f}% | "
              f"{100 * r['acc_10cm_10deg']:.1f}% | {100 * r['median_t_m']:.2f} cm / {r['median_r_deg']:.2f}° |" for r in rows]
    (args.out / "bench_head.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"result: {results}")


if __name__ == "__main__":
    main()
