"""Accuracy of `sceneloc train` against training minutes (or iterations), per encoder and supervision.

For each budget, encoder and supervision, trains a fresh model on the scene's training split (a separate run per
budget, since the schedule follows the budget), localizes the test frames with `sceneloc.Localizer` and
scores them. Writes the result JSON (benchmarks/README.md), and OUT/bench_train.md, OUT/bench_train.png and
the models in OUT.

    python benchmarks/bench_train.py runs/room --minutes 2 5 10 --supervision depth none --out runs/bench_train
    python benchmarks/bench_train.py runs/room --minutes 1 2 5 10 --encoder pretrained scratch --supervision depth
    python benchmarks/bench_train.py runs/room --iterations 1500 --encoder finetune --supervision depth --threads 1

``--iterations`` budgets (instead of minutes) compare settings by what a step learns, free of the step-count
noise of a shared machine; time each setting's steps apart. Every other training option is a flag of
``sceneloc.training.config.TrainConfig`` (``--crop 256``, ``--threads 1``, ...), the same for every run.

Without SCENE it renders the default synthetic scene into OUT/synthetic first.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from sceneloc.benchmark.plots import PALETTE, Axes, write_png
from sceneloc.cli.common import add_config_arguments, config_values
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.scenes.synthetic import synth_scene
from sceneloc.training.config import TrainConfig
from sceneloc.training.trainer import train

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402

SWEPT = ("minutes", "iterations", "supervision", "encoder", "seed")  # TrainConfig fields this script sweeps itself


def plot(rows: list[dict], path: Path) -> None:
    """Accuracy against the whole build time (training, buffer, keyframes, int8 calibration, loading), with
    keyframes (solid) and the network alone (thin) per encoder and supervision."""
    img = np.full((480, 720, 3), 255, np.uint8)
    xmax = max(r["train_s"] / 60 for r in rows) * 1.05
    ax = Axes(img, (80, 50, 700, 410), (0.0, xmax), (0.0, 100.0))
    ax.frame("build minutes, all included (2 CPU cores)", "test frames within 5 cm / 5 deg (%)",
             "sceneloc train: accuracy vs build time", yticks=np.arange(0, 101, 20))
    entries = []
    for i, (enc, sup) in enumerate(sorted({(r["encoder"], r["supervision"]) for r in rows})):
        mine = sorted((r for r in rows if r["supervision"] == sup and r["encoder"] == enc), key=lambda r: r["train_s"])
        x = [r["train_s"] / 60 for r in mine]
        colour = PALETTE[i % len(PALETTE)]
        for acc, thickness, what in (([100 * r["acc_5cm_5deg"] for r in mine], 2, "with keyframes"),
                                     ([100 * r["network"]["acc_5cm_5deg"] for r in mine], 1, "network alone")):
            ax.polyline(x, acc, colour, thickness)
            ax.dots(x, acc, colour, 2 + 2 * thickness)
            entries.append((f"{enc}, {sup}: {what}", colour, "line"))
    ax.legend(entries, "br")
    write_png(path, img)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", nargs="?", help="7-Scenes-format scene (default: render the synthetic default)")
    ap.add_argument("--minutes", type=float, nargs="+", default=[2, 5, 10])
    ap.add_argument("--iterations", type=int, nargs="+", default=None,
                    help="iteration budgets instead of --minutes (the phases split the iterations)")
    ap.add_argument("--supervision", nargs="+", default=["depth", "none"])
    ap.add_argument("--encoder", nargs="+", default=["scratch"], help="one or more of finetune, pretrained, scratch, random")
    ap.add_argument("--max-test", type=int, default=150, help="test frames to localize (evenly spaced)")
    ap.add_argument("--out", default="runs/bench_train")
    ap.add_argument("--seed", type=int, default=0)
    common.add_results_argument(ap)
    add_config_arguments(ap.add_argument_group("training options (TrainConfig, the same for every run)"),
                         TrainConfig, skip=SWEPT)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene_dir = Path(args.scene) if args.scene else out / "synthetic"
    if not args.scene and not (scene_dir / "TrainSplit.txt").exists():
        synth_scene(scene_dir, overwrite=True)
    scene = load_scene(scene_dir)
    frames = common.evenly_spaced(scene.test, args.max_test)
    # every option but the swept ones (args has those too, as lists); trains and scores on the CPU
    extra = config_values(args, TrainConfig, skip=SWEPT)
    results = common.results_path("bench_train", args.results)
    rows = []
    for enc, sup in ((e, s) for e in args.encoder for s in args.supervision):
        budgets = [(None, n) for n in args.iterations] if args.iterations else [(m, None) for m in args.minutes]
        for minutes, iterations in budgets:
            model = out / (f"model_{enc}_{sup}_{minutes:g}min.pt" if iterations is None else f"model_{enc}_{sup}_{iterations}it.pt")
            t0 = time.time()
            r = train(scene_dir, model, minutes=minutes, iterations=iterations, supervision=sup, device="cpu",
                      seed=args.seed, encoder=enc, **extra)
            row = {"encoder": enc, "supervision": sup, "minutes": minutes if minutes is not None else round(r.seconds / 60, 2),
                   "phase_steps": r.phase_steps,
                   "budget": f"{minutes:g} min" if iterations is None else f"{iterations} it",
                   "iterations": r.iterations, "train_s": round(time.time() - t0, 1),
                   **common.evaluate(model, scene, frames)}
            # the network alone on the same frames: the regressor's own accuracy, not hidden by the keyframes
            row["network"] = common.evaluate(model, scene, frames, refine="none")
            rows.append(row)
            print(f"{enc:10s} {sup:6s} {row['minutes']:5.1f} min  {r.iterations:6d} it {r.phase_steps}  5cm/5deg {100 * row['acc_5cm_5deg']:5.1f}%  "
                  f"median {100 * (row['median_t_m'] or np.nan):.1f} cm / {row['median_r_deg'] or np.nan:.2f} deg  "
                  f"query {row['query_ms_median']:.0f} ms  wrong ok {row['wrong_ok']}  network alone "
                  f"{100 * row['network']['acc_5cm_5deg']:5.1f}% (wrong ok {row['network']['wrong_ok']})", flush=True)
            common.write_results(results, {"scene": str(scene_dir), "test_frames": len(frames),
                                           "train_options": extra, "seed": args.seed, "rows": rows})
    lines = ["| encoder | supervision | minutes | build s | iterations | 2cm/2° | 5cm/5° | 10cm/10° | median cm | median ° "
             "| query ms | wrong ok | network alone 5cm/5° | network wrong ok |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['encoder']} | {r['supervision']} | {r['minutes']:g} | {r['train_s']:.0f} | {r['iterations']} | {100 * r['acc_2cm_2deg']:.1f}% | "
                     f"{100 * r['acc_5cm_5deg']:.1f}% | {100 * r['acc_10cm_10deg']:.1f}% | {100 * (r['median_t_m'] or np.nan):.1f} | "
                     f"{r['median_r_deg'] or np.nan:.2f} | {r['query_ms_median']:.0f} | {r['wrong_ok']} | "
                     f"{100 * r['network']['acc_5cm_5deg']:.1f}% | {r['network']['wrong_ok']} |")
    (out / "bench_train.md").write_text("\n".join(lines) + "\n")
    plot(rows, out / "bench_train.png")
    print("\n".join(lines))
    print(f"result: {results}")


if __name__ == "__main__":
    main()
