"""Accuracy of `sceneloc train` against training minutes: the curve the train issue asks for.

For each budget and supervision, trains a fresh model on the scene's training split (a separate run per
budget, since the schedule follows the budget), localizes the test frames with `sceneloc.Localizer` and
scores them. Writes OUT/bench_train.json, OUT/bench_train.md and OUT/bench_train.png.

    python benchmarks/bench_train.py runs/room --minutes 2 5 10 --supervision depth none --out runs/bench_train
    python benchmarks/bench_train.py runs/room --minutes 1 2 5 10 --encoder pretrained scratch --supervision depth
    python benchmarks/bench_train.py runs/room --iterations 1500 --encoder finetune --supervision depth

``--iterations`` budgets (instead of minutes) compare settings by what a step learns, free of the step-count
noise of a shared machine (5-minute runs here got 1408 to 2234 steps); time each setting's steps apart.

Without SCENE (or with --synthetic) it renders the default synthetic scene into OUT/synthetic first.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from sceneloc.benchmark.metrics import frame_errors, json_safe, summarize
from sceneloc.benchmark.plots import PALETTE, Axes, write_png
from sceneloc.localization.localizer import Localizer
from sceneloc.runtime import environment
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.scenes.synthetic import synth_scene
from sceneloc.training.trainer import train


def evaluate(model_path: Path, scene, frames) -> dict:
    loc = Localizer(model_path, device="cpu")
    results = [loc.localize(f.color_path, K=scene.K, name=f.name) for f in frames]
    t_m, r_deg = frame_errors([r.cam_from_world if r.ok else None for r in results], [f.cam_from_world for f in frames])
    out = summarize(t_m, r_deg, [r.time_ms for r in results], None, model_path.stat().st_size)
    out["network_ms_median"] = float(np.median([r.time_ms_network for r in results]))
    out["ransac_ms_median"] = float(np.median([r.time_ms_ransac for r in results]))
    return out


def plot(rows: list[dict], path: Path) -> None:
    img = np.full((480, 720, 3), 255, np.uint8)
    xmax = max(r["minutes"] for r in rows) * 1.05
    ax = Axes(img, (80, 50, 700, 410), (0.0, xmax), (0.0, 100.0))
    ax.frame("training minutes (2 CPU cores)", "test frames within 5 cm / 5 deg (%)", "sceneloc train: accuracy vs minutes",
             yticks=np.arange(0, 101, 20))
    entries = []
    for i, (enc, sup) in enumerate(sorted({(r["encoder"], r["supervision"]) for r in rows})):
        pts = sorted((r["minutes"], 100 * r["acc_5cm_5deg"]) for r in rows
                     if r["supervision"] == sup and r["encoder"] == enc)
        colour = PALETTE[i % len(PALETTE)]
        ax.polyline([p[0] for p in pts], [p[1] for p in pts], colour)
        ax.dots([p[0] for p in pts], [p[1] for p in pts], colour, 5)
        entries.append((f"encoder {enc}, supervision {sup}", colour, "line"))
    ax.legend(entries, "tl")
    write_png(path, img)


def _parse_value(text: str):
    """'1' -> 1, '0.5' -> 0.5, 'true' -> True, anything else stays a string."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", nargs="?", help="7-Scenes-format scene (default: render the synthetic default)")
    ap.add_argument("--minutes", type=float, nargs="+", default=[2, 5, 10])
    ap.add_argument("--iterations", type=int, nargs="+", default=None,
                    help="iteration budgets instead of --minutes (the phases split the iterations)")
    ap.add_argument("--supervision", nargs="+", default=["depth", "none"])
    ap.add_argument("--encoder", nargs="+", default=["scratch"], help="pretrained, scratch and/or random")
    ap.add_argument("--max-test", type=int, default=150, help="test frames to localize (evenly spaced)")
    ap.add_argument("--out", default="runs/bench_train")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-option", action="append", default=[], metavar="KEY=VALUE",
                    help="extra trainer options, e.g. crop=256 (repeatable)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene_dir = Path(args.scene) if args.scene else out / "synthetic"
    if not args.scene and not (scene_dir / "TrainSplit.txt").exists():
        synth_scene(scene_dir, overwrite=True)
    scene = load_scene(scene_dir)
    step = max(1, len(scene.test) // args.max_test)
    frames = scene.test[::step][: args.max_test]
    extra = {k: _parse_value(v) for k, v in (o.split("=", 1) for o in args.train_option)}
    for key in ("seed", "minutes", "supervision", "encoder"):
        if key in extra:
            ap.error(f"--train-option {key}=...: use --{key} instead")
    if "device" in extra:
        ap.error("--train-option device=...: bench_train.py trains and scores on the CPU")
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
                   "iterations": r.iterations, "train_s": round(time.time() - t0, 1), **evaluate(model, scene, frames)}
            rows.append(row)
            print(f"{enc:10s} {sup:6s} {row['minutes']:5.1f} min  {r.iterations:6d} it {r.phase_steps}  5cm/5deg {100 * row['acc_5cm_5deg']:5.1f}%  "
                  f"median {100 * (row['median_t_m'] or np.nan):.1f} cm / {row['median_r_deg'] or np.nan:.2f} deg  "
                  f"query {row['query_ms_median']:.0f} ms", flush=True)
            (out / "bench_train.json").write_text(json.dumps(json_safe(
                {"scene": str(scene_dir), "test_frames": len(frames), "environment": environment("cpu"),
                 "train_options": extra, "seed": args.seed, "rows": rows}), indent=2))
    lines = ["| encoder | supervision | minutes | iterations | 2cm/2° | 5cm/5° | 10cm/10° | median cm | median ° | query ms |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['encoder']} | {r['supervision']} | {r['minutes']:g} | {r['iterations']} | {100 * r['acc_2cm_2deg']:.1f}% | "
                     f"{100 * r['acc_5cm_5deg']:.1f}% | {100 * r['acc_10cm_10deg']:.1f}% | {100 * (r['median_t_m'] or np.nan):.1f} | "
                     f"{r['median_r_deg'] or np.nan:.2f} | {r['query_ms_median']:.0f} |")
    (out / "bench_train.md").write_text("\n".join(lines) + "\n")
    plot(rows, out / "bench_train.png")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
