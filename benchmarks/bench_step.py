"""How fast this CPU runs sceneloc's training and query steps, in fp32 and in bf16.

Training accuracy per minute follows the step rate, and the step rate differs several-fold between CPUs:
bf16 autocast is fast only with native bf16 (AMX or AVX-512 BF16), so sceneloc uses it only there
(``sceneloc.runtime.cpu_has_fast_bf16``). Prints median milliseconds of: an end-to-end training step (8 crops of
128x128, forward, backward, AdamW), a head step on 4096 buffer cells (sceneloc uses 512), the encoder on one 320x240 view (one
view of the feature buffer) and the network on one 320x240 query, the last two also with BatchNorm folded into
the convolutions (``_folded``, what sceneloc runs), for each precision and thread count, and writes them to the
result JSON (``--out``; benchmarks/README.md).

    python benchmarks/bench_step.py --threads 1 2
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from sceneloc.network.model import SceneCoordNet, fuse_conv_bn
from sceneloc.runtime import environment
from sceneloc.training.buffer import head_flat

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, for common.py, however the script is started
import common  # noqa: E402


def _median_ms(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def measure(bf16: bool, repeats: int) -> dict:
    net = SceneCoordNet().to(memory_format=torch.channels_last)
    cast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)
    crops = torch.randn(8, 1, 128, 128).contiguous(memory_format=torch.channels_last)
    view = torch.randn(1, 1, 240, 320).contiguous(memory_format=torch.channels_last)
    cells = torch.randn(4096, 256)
    opt = torch.optim.AdamW(net.parameters(), 1e-4)
    head_opt = torch.optim.AdamW(net.head.parameters(), 1e-4)

    def e2e():
        net.train()
        with cast:
            y = net(crops)
        y.float().square().mean().backward()
        opt.step()
        opt.zero_grad()

    def head():
        with cast:
            y = head_flat(net.head, cells)
        y.float().square().mean().backward()
        head_opt.step()
        head_opt.zero_grad()

    @torch.no_grad()
    def encoder():
        net.eval()
        with cast:
            net.encoder(view)

    @torch.no_grad()
    def query():
        net.eval()
        with cast:
            net(view)

    fused = fuse_conv_bn(net.eval())  # what the buffer and the queries run (BatchNorm folded)

    @torch.no_grad()
    def fused_encoder():
        with cast:
            fused.encoder(view)

    @torch.no_grad()
    def fused_query():
        with cast:
            fused(view)

    return {"e2e_step_ms": _median_ms(e2e, repeats), "head_step_ms": _median_ms(head, repeats),
            "buffer_view_ms": _median_ms(encoder, repeats), "buffer_view_folded_ms": _median_ms(fused_encoder, repeats),
            "query_network_ms": _median_ms(query, repeats), "query_network_folded_ms": _median_ms(fused_query, repeats)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=10)
    common.add_results_argument(ap, "--out")
    args = ap.parse_args()
    env = environment("cpu")  # before the loop sets torch's threads
    print(f"cpu: {env['cpu']}, torch capability {torch.backends.cpu.get_cpu_capability()}, "
          f"native bf16: {env['cpu_fast_bf16']}")
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for bf16 in (False, True):
            row = {"threads": threads, "precision": "bf16" if bf16 else "fp32", **measure(bf16, args.repeats)}
            rows.append(row)
            print(f"threads {threads} {row['precision']}: " + ", ".join(
                f"{k} {v:.0f}" for k, v in row.items() if k.endswith("_ms")), flush=True)
    path = common.write_results(common.results_path("bench_step", args.out), {"repeats": args.repeats, "rows": rows},
                                env=env)
    print(f"result: {path}")


if __name__ == "__main__":
    main()
