"""An int8 encoder for queries: how much faster, how much less accurate.

Folds a trained model's encoder (conv + BatchNorm + ReLU), quantizes it with PyTorch's eager post-training
quantization (per-channel int8 weights, per-tensor uint8 activations calibrated on every 20th training view),
keeps the head in fp32, and scores fp32 against int8 variants on the test frames with the localizer's RANSAC
settings. The row "shipped" is what ``sceneloc localize`` runs (``sceneloc.network.int8``, calibrated on 12 views).

    python benchmarks/bench_int8.py MODEL SCENE [--max-test 300] [--threads 2]

Prints one table row per variant and writes all rows to the result JSON (benchmarks/README.md).
"""
from __future__ import annotations

import argparse
import copy
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from sceneloc.localization.localizer import DEFAULT_THRESHOLD_PX, threshold_for_width
from sceneloc.localization.pnp import solve_pose
from sceneloc.network.model import output_pixel_centers, to_network_input
from sceneloc.network.model_file import load_model
from sceneloc.scenes.sevenscenes import load_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402


def int8_encoder(fused_encoder: nn.Module, calibration: list[torch.Tensor], engine: str,
                 first: int = 0, last: int | None = None, exact_input: bool = False) -> nn.Module:
    """Layers ``first`` to ``last`` - 1 (default all) in int8, the others in fp32.

    ``exact_input`` quantizes the image with the grey levels' own step (1/64 of normalised input, zero at 127)
    instead of a calibrated range."""
    import torch.ao.quantization as tq

    torch.backends.quantized.engine = engine
    layers = []
    for seq in fused_encoder.layers:  # each is (conv, Identity, ReLU) once BatchNorm is folded
        layers += [copy.deepcopy(next(m for m in seq if isinstance(m, nn.Conv2d))), nn.ReLU()]
    last = len(fused_encoder.layers) if last is None else last
    body = nn.Sequential(*layers[2 * first: 2 * last])
    before = copy.deepcopy(nn.Sequential(*fused_encoder.layers[:first]))
    rest = copy.deepcopy(nn.Sequential(*fused_encoder.layers[last:]))
    model = nn.Sequential(before, tq.QuantStub(), body, tq.DeQuantStub(), rest).eval()
    n = 2 * (last - first)
    tq.fuse_modules(body, [[str(i), str(i + 1)] for i in range(0, n, 2)], inplace=True)
    rest.qconfig = before.qconfig = None
    model.qconfig = tq.get_default_qconfig(engine)
    if exact_input:
        model[1].qconfig = tq.QConfig(activation=tq.FixedQParamsObserver.with_args(
            scale=1 / 64, zero_point=127, dtype=torch.quint8, quant_min=0, quant_max=255), weight=None)
    tq.prepare(model, inplace=True)
    with torch.no_grad():
        for x in calibration:
            model(x)
    return tq.convert(model, inplace=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("scene")
    ap.add_argument("--max-test", type=int, default=300)
    ap.add_argument("--threads", type=int, default=2)
    common.add_results_argument(ap)
    args = ap.parse_args()
    warnings.filterwarnings("ignore", category=UserWarning)  # eager quantization's deprecation notice
    torch.set_num_threads(args.threads)
    model = load_model(args.model, torch.device("cpu"))
    net = model.inference_net
    scene = load_scene(args.scene)
    W, H = model.train_size

    def net_input(frame) -> torch.Tensor:
        rgb = cv2.resize(scene.load_color(frame), (W, H), interpolation=cv2.INTER_AREA)
        return to_network_input(rgb).contiguous(memory_format=torch.channels_last)

    frames = common.evenly_spaced(scene.test, args.max_test)
    inputs = [net_input(f) for f in frames]
    w, h = scene.load_color(frames[0]).shape[1::-1]
    uv = output_pixel_centers(H, W).reshape(-1, 2) * [w / W, h / H]
    thr = threshold_for_width(DEFAULT_THRESHOLD_PX, w)
    calibration = [net_input(f) for f in scene.train[::20]]
    encoders = {"fp32": net.encoder, **{f"int8 {e}": int8_encoder(net.encoder, calibration, e) for e in ("x86", "onednn")},
                "int8 onednn, exact input": int8_encoder(net.encoder, calibration, "onednn", exact_input=True),
                **{f"int8 onednn, layers {a + 1}-{b}": int8_encoder(net.encoder, calibration, "onednn", a, b)
                   for a, b in ((1, 8), (6, 8))}}
    if model.meta.get("int8"):
        encoders["shipped (the model's own calibration)"] = model.int8_encoder
    reference, rows = None, []
    print("| encoder | 2cm/2° | 5cm/5° | 10cm/10° | median | encoder ms | coordinates vs fp32 (median / p90) |")
    print("|---|---|---|---|---|---|---|")
    for name, enc in encoders.items():
        est, ms, coords = [], [], []
        with torch.no_grad():
            for x in inputs:
                t0 = time.perf_counter()
                f = enc(x)
                ms.append(1000 * (time.perf_counter() - t0))
                out = net.head(f)[0].permute(1, 2, 0).reshape(-1, 3).double()
                xyz = (out * float(net.scale) + net.center.view(1, 3).double()).numpy()
                coords.append(xyz)
                r = solve_pose(uv, xyz, scene.K, threshold_px=thr, min_inlier_ratio=0.05)
                est.append(r.cam_from_world if r.ok else None)
        score = common.score_frames(est, frames)
        coords = np.stack(coords)
        reference = coords if reference is None else reference
        diff = 100 * np.linalg.norm(coords - reference, axis=2)
        rows.append({"encoder": name, **score, "encoder_ms_median": float(np.median(ms)),
                     "coordinates_moved_cm_median": float(np.median(diff)),
                     "coordinates_moved_cm_p90": float(np.percentile(diff, 90))})
        print(f"| {name} | {100 * score['acc_2cm_2deg']:.1f}% | {100 * score['acc_5cm_5deg']:.1f}% | "
              f"{100 * score['acc_10cm_10deg']:.1f}% | {100 * score['median_t_m']:.2f} cm | "
              f"{np.median(ms):.1f} | {np.median(diff):.2f} / {np.percentile(diff, 90):.2f} cm |", flush=True)
    path = common.write_results(common.results_path("bench_int8", args.results), {
        "model": args.model, "scene": args.scene, "test_frames": len(frames), "threads": args.threads,
        "calibration_views": len(calibration), "rows": rows})
    print(f"result: {path}")


if __name__ == "__main__":
    main()
